"""A training job killed (SIGKILL) after a checkpoint resumes to the same total frames."""

import json
import signal
import subprocess
import sys
import time

import pytest

ARGS = [
    "total_frames=600",
    "num_envs=3",
    "algo.rollout_len=20",
    "algo.chunk_len=10",
    "algo.burn_in=4",
    "backbone.hidden_size=8",
    "backbone.mlp_cells=[8]",
    "eval.episodes=4",
    "task.settings.horizon=20",
    "progress=false",
    "checkpoint_every_frames=60",
    "algo.epochs=20",
]


def _train(run_dir, extra=()):
    return subprocess.Popen(
        [sys.executable, "-m", "safe_metarl.train", *ARGS, *extra, f"hydra.run.dir={run_dir}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _wait_for_checkpoint(run_dir, proc, timeout=180):
    t0 = time.time()
    while not (run_dir / "checkpoint.pt").exists():
        assert proc.poll() is None, proc.stdout.read()
        assert time.time() - t0 < timeout
        time.sleep(0.2)


@pytest.mark.timeout(600)
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_kill_and_resume(tmp_path, sig):
    run_dir = tmp_path / "run"
    proc = _train(run_dir)
    _wait_for_checkpoint(run_dir, proc)
    time.sleep(1.0)
    proc.send_signal(sig)
    out = proc.communicate(timeout=120)[0]
    if sig == signal.SIGTERM:
        assert proc.returncode == 143, out
        assert "checkpoint saved" in out
    assert not (run_dir / "eval.json").exists()
    proc2 = _train(run_dir)
    out2 = proc2.communicate(timeout=400)[0]
    assert proc2.returncode == 0, out2
    assert "resumed from" in out2
    ev = json.loads((run_dir / "eval.json").read_text())
    assert ev["frames"] == 600
    # the training time counts every process of the run, the killed one up to its checkpoint
    elapsed = [float(r.split(",")[1]) for r in (run_dir / "logs/scalars/time/elapsed_s.csv")
               .read_text().split()]  # fmt: skip
    assert elapsed == sorted(elapsed) and ev["train_seconds"] >= elapsed[-1] > 0
    steps = [
        int(r.split(",")[0]) for r in (run_dir / "logs/scalars/train/lr.csv").read_text().split()
    ]
    assert steps == list(range(60, 601, 60))  # continuous: no gap, no duplicate
