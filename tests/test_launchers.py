"""Sweeps through Hydra's launchers, and preemption under submitit (time-out → requeue)."""

import json
import os
import signal
import subprocess
import sys

import pytest

from safe_metarl.algos import algo_names
from safe_metarl.modules.backbones import BACKBONES
from safe_metarl.train import Preempted, PreemptionSignals

pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
pytest.importorskip("hydra_plugins.hydra_joblib_launcher")


def _train(*args, timeout=900):
    return subprocess.run(
        [sys.executable, "-m", "safe_metarl.train", "-m", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.mark.timeout(900)
def test_smoke_grid_with_submitit_local(tmp_path):
    r = _train(
        "experiment=smoke",
        "hydra/launcher=submitit_local",
        f"hydra.sweep.dir={tmp_path}",
        "total_frames=120",
        "eval.episodes=3",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    runs = sorted(p.parent.relative_to(tmp_path) for p in tmp_path.rglob("eval.json"))
    want = sorted(
        (tmp_path / a / b / "cruise" / "seed0").relative_to(tmp_path)
        for a in algo_names()
        for b in BACKBONES
    )
    assert runs == want
    for run in runs:  # each job wrote its resolved config and checkpoint
        assert (tmp_path / run / "config.yaml").exists()
        assert (tmp_path / run / "checkpoint.pt").exists()
    assert any((tmp_path / ".submitit").rglob("*_log.out"))


@pytest.mark.timeout(600)
def test_local_parallel_jobs_with_joblib(tmp_path):
    r = _train(
        "experiment=smoke",
        "hydra/launcher=local",
        "hydra.launcher.n_jobs=2",
        f"hydra.sweep.dir={tmp_path}",
        "algo=ppo",
        "backbone=gru,mlp",
        "seed=0,1",
        "total_frames=120",
        "eval.episodes=3",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    evals = {
        p.parent.relative_to(tmp_path).as_posix(): json.loads(p.read_text())
        for p in tmp_path.rglob("eval.json")
    }
    assert set(evals) == {f"ppo/{b}/cruise/seed{s}" for b in ("gru", "mlp") for s in (0, 1)}
    assert all(e["frames"] == 120 and e["seed"] == int(k[-1]) for k, e in evals.items())


@pytest.mark.timeout(900)
def test_submitit_time_out_checkpoints_requeues_and_resumes(tmp_path):
    """submitit signals USR2 30 s before a 1-min limit; training checkpoints, is requeued by
    submitit and the requeued job resumes from the checkpoint to the full frame count."""
    frames = 96_000  # more than any machine here trains in 30 s
    r = _train(
        "hydra/launcher=submitit_local",
        "hydra.launcher.timeout_min=1",
        f"hydra.sweep.dir={tmp_path}",
        f"total_frames={frames}",
        "checkpoint_every_frames=0",
        "eval.episodes=4",
        "progress=false",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    log = "".join(p.read_text() for p in (tmp_path / ".submitit").rglob("*_log.out"))
    assert "requeued: checkpoint saved at" in log, log[-3000:]
    assert "resumed from" in log
    run = tmp_path / "ppo" / "gru" / "cruise" / "seed0"
    assert json.loads((run / "eval.json").read_text())["frames"] == frames
    steps = [int(r.split(",")[0]) for r in (run / "logs/scalars/train/lr.csv").read_text().split()]
    assert steps == sorted(set(steps)) and steps[-1] == frames  # no duplicate after resume


def test_signals_checkpoint_then_exit_or_hand_over(monkeypatch):
    calls = []
    old_usr2 = signal.signal(signal.SIGUSR2, lambda s, f: calls.append(s))  # a launcher's
    old_term = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        sig = PreemptionSignals()
        os.kill(os.getpid(), signal.SIGUSR2)
        assert sig.pending and calls == []  # only flagged: the checkpoint comes first
        sig.handle()
        assert calls == [signal.SIGUSR2] and not sig.pending  # the launcher's handler ran
        os.kill(os.getpid(), signal.SIGTERM)  # no launcher handler: stop after the checkpoint
        assert sig.pending
        with pytest.raises(Preempted):
            sig.handle()
        sig.restore()
    finally:
        signal.signal(signal.SIGUSR2, old_usr2)
        signal.signal(signal.SIGTERM, old_term)
