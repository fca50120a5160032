"""The package works installed non-editable, from any directory: Hydra finds its configs."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(600)
def test_non_editable_install_finds_configs(tmp_path):
    target = tmp_path / "site"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "--target",
            str(target),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    assert (target / "safe_metarl" / "conf" / "task" / "cruise.yaml").exists()
    env = {"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"}
    code = (
        "import safe_metarl, sys; print(safe_metarl.__file__); "
        "from safe_metarl.train import main; sys.argv=['train', '--cfg', 'job']; main()"
    )
    run = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert run.returncode == 0, run.stderr
    assert str(target) in run.stdout  # the installed copy, not the source tree
    assert "name: cruise" in run.stdout and "name: gru" in run.stdout
