"""The disc scenario (three files in `tests/scenarios/disc/`) through every entry point.

The package knows nothing of it: the task YAML is found through `hydra.searchpath`, it
names its module (`task.module`), the entry points import that module, which registers
the task; `eval.json` records the module so that `report` finds the task in a fresh
process; the benchmarks import it with `--task-module`.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module

from safe_metarl.envs.registry import find_task, task_names, unregister_task
from tests.tiny import TINY

DISC = Path(__file__).parent / "disc"
MODULES = ("tests.scenarios.disc.env", "tests.scenarios.disc.system")
ROOT = Path(__file__).resolve().parents[2]


def _compose(overrides, name="config"):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        return compose(
            config_name=name,
            overrides=[f"hydra.searchpath=[file://{DISC}]", "task=disc", *overrides],
        )


@pytest.fixture(scope="module")
def registered():
    """Leave the registry as it was: other tests list every registered task."""
    yield
    unregister_task("disc")
    for m in MODULES:
        sys.modules.pop(m, None)


@pytest.fixture(scope="module")
def trained(registered, tmp_path_factory):
    """A tiny PPO run on the disc, then `evaluate run_dir=` with its trajectories."""
    from safe_metarl.evaluate import evaluate
    from safe_metarl.train import train

    run = tmp_path_factory.mktemp("disc") / "ppo" / "gru" / "disc" / "seed0"
    cfg = _compose([*TINY, f"run_dir={run}", "logger=none", "eval.compare_fixed=false"])
    assert find_task("disc") is None  # not registered before the config is read
    trained = train(cfg)
    ev = _compose(
        [f"run_dir_in={run}", "eval.episodes=6", "save_trajectories=true", "progress=false"],
        "evaluate",
    )
    return run, trained, evaluate(ev)


class TestDiscScenario:
    def test_train_registers_and_evaluates(self, trained):
        _, summary, _ = trained
        assert "disc" in task_names(group="cooperative")
        assert summary["task"] == "disc" and summary["task_module"] == "tests.scenarios.disc.env"
        assert summary["fuel_unit"] == "m/s" and summary["episodes"] == 6
        assert 0.0 <= summary["completion_rate"] <= 1.0 and summary["fuel_mean"] > 0.0

    def test_evaluate_run_dir_and_fixed_gains(self, trained, tmp_path):
        from safe_metarl.evaluate import evaluate

        run, summary, got = trained
        assert json.loads((run / "eval.json").read_text()) == got
        assert got["algo"] == "ppo" and got["fuel_mean"] == summary["fuel_mean"]
        assert "vs_fixed_fuel_diff_mean" in got and (run / "trajectories.npz").is_file()
        cfg = _compose(
            [f"output_dir={tmp_path}", "policy=fixed", "eval.episodes=6", "progress=false"],
            "evaluate",
        )
        out = evaluate(cfg)
        # the fixed gains of the YAML avoid the disc and reach the goal on every case
        assert out["safe_rate"] == 1.0 and out["completion_rate"] == 1.0
        assert out["qp_failure_rate"] == 0.0 and out["episodes"] == 6

    def test_report_in_a_fresh_process(self, trained, tmp_path):
        run, _, _ = trained
        r = subprocess.run(
            [sys.executable, "-m", "safe_metarl.report", str(run), "--out", str(tmp_path)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, r.stderr
        table = (tmp_path / "table3.md").read_text()
        assert "Disc Avoidance (m/s)" in table and "GRU+PPO" in table
        assert (tmp_path / "traj_disc_ppo.png").is_file()
        assert (tmp_path / "scatter_cooperative.png").is_file()

    def test_bench(self, registered):
        from safe_metarl.bench.cli import main

        res = main(["env", "--quick", "--task-module", MODULES[0], "--tasks", "disc"])
        assert [t["task"] for t in res["tasks"]] == ["disc"]
        assert all(r["env_steps_per_s"] > 0 for r in res["results"])
