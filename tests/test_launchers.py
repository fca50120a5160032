"""Sweeps through Hydra's launchers, and preemption under submitit (time-out → requeue)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safe_metarl.algos import algo_names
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
        # one job per algorithm (every cell of the grid: test_grid, marked slow)
        "backbone=gru",
        "total_frames=120",
        "eval.episodes=3",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    runs = sorted(p.parent.relative_to(tmp_path) for p in tmp_path.rglob("eval.json"))
    want = sorted(Path(a, "gru", "cruise", "seed0") for a in algo_names())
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
        "backbone=gru",
        "seed=0,1",
        "total_frames=120",
        "eval.episodes=3",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    evals = {
        p.parent.relative_to(tmp_path).as_posix(): json.loads(p.read_text())
        for p in tmp_path.rglob("eval.json")
    }
    assert set(evals) == {f"ppo/gru/cruise/seed{s}" for s in (0, 1)}
    assert all(e["frames"] == 120 and e["seed"] == int(k[-1]) for k, e in evals.items())
    # each job seeds itself from its config: the basic launcher gives the same numbers
    basic = tmp_path / "basic"
    r = _train(
        "experiment=smoke",
        f"hydra.sweep.dir={basic}",
        "algo=ppo",
        "backbone=gru",
        "seed=1",
        "total_frames=120",
        "eval.episodes=3",
    )
    assert r.returncode == 0, r.stderr[-3000:]
    again = json.loads((basic / "ppo/gru/cruise/seed1/eval.json").read_text())
    for key in ("fuel_mean", "return_mean", "safe_rate"):
        assert again[key] == evals["ppo/gru/cruise/seed1"][key], key


def _pids_with(*needles: str) -> list[int]:
    """Processes whose command line contains every needle (Linux /proc)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if all(n in cmd for n in needles):
            pids.append(int(d.name))
    return pids


@pytest.mark.timeout(900)
def test_submitit_preemption_checkpoints_requeues_and_resumes(tmp_path):
    """USR2 to a running submitit job (what Slurm sends on preemption or before a time
    limit): training checkpoints at the next batch, submitit requeues the job and the
    requeued job resumes from the checkpoint to the full frame count."""
    # 8 envs x 40 steps = 320 frames a batch, a checkpoint (and a log row) every batch:
    # ten batches, the signal after the first checkpoint
    frames, every = 3_200, 320
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "safe_metarl.train",
            "-m",
            "hydra/launcher=submitit_local",
            f"hydra.sweep.dir={tmp_path}",
            f"total_frames={frames}",
            "num_envs=8",
            "algo.rollout_len=40",
            "algo.chunk_len=20",
            "algo.burn_in=5",
            "backbone.hidden_size=8",
            "backbone.mlp_cells=[8]",
            "task.settings.horizon=40",
            f"checkpoint_every_frames={every}",
            "eval.episodes=4",
            "progress=false",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    run = tmp_path / "ppo" / "gru" / "cruise" / "seed0"
    t0 = time.time()
    while not (run / "checkpoint.pt").exists():
        assert proc.poll() is None, proc.stdout.read()
        assert time.time() - t0 < 300, "no checkpoint after 300 s"
        time.sleep(0.1)
    jobs = _pids_with("submitit.core._submit", str(tmp_path))
    assert len(jobs) == 1, jobs
    os.kill(jobs[0], signal.SIGUSR2)
    out = proc.communicate(timeout=600)[0]
    assert proc.returncode == 0, out[-3000:]
    log = "".join(p.read_text() for p in (tmp_path / ".submitit").rglob("*_log.out"))
    assert "requeued: checkpoint saved at" in log, log[-3000:]
    assert "resumed from" in log
    assert json.loads((run / "eval.json").read_text())["frames"] == frames
    steps = [int(r.split(",")[0]) for r in (run / "logs/scalars/train/lr.csv").read_text().split()]
    assert steps == list(range(every, frames + 1, every))  # continuous: no gap, no duplicate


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


def test_sigterm_under_a_launcher_waits_for_the_kill_or_usr2():
    """submitit ignores SIGTERM; after the checkpoint training waits for what follows
    (SIGKILL, or USR2 -> the launcher's requeue) instead of going on."""
    import threading

    calls = []
    old_usr2 = signal.signal(signal.SIGUSR2, lambda s, f: calls.append(s))
    old_term = signal.signal(signal.SIGTERM, lambda s, f: calls.append(s))  # submitit's bypass
    try:
        sig = PreemptionSignals(term_wait_s=0.3)
        os.kill(os.getpid(), signal.SIGTERM)
        t0 = time.monotonic()
        sig.handle()  # nothing follows: back to training after term_wait_s
        assert time.monotonic() - t0 >= 0.3 and calls == [signal.SIGTERM]
        sig.term_wait_s = 30.0
        os.kill(os.getpid(), signal.SIGTERM)
        threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGUSR2)).start()
        t0 = time.monotonic()
        sig.handle()  # USR2 comes during the wait: handed to the launcher at once
        assert time.monotonic() - t0 < 10 and calls[1:] == [signal.SIGTERM, signal.SIGUSR2]
        sig.restore()
    finally:
        signal.signal(signal.SIGUSR2, old_usr2)
        signal.signal(signal.SIGTERM, old_term)
