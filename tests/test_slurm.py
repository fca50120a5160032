"""The smoke grid on a real (single-node) Slurm, with one job preempted and resumed.

`tools/slurm_local.sh` installs `slurm-wlm` + `munge` (apt) and starts munged, slurmctld
and slurmd on localhost. The grid goes through `hydra/launcher=slurm` (submitit); once
the PPO + GRU job has written its first checkpoint, `scontrol requeue` preempts it: Slurm
sends SIGTERM (training checkpoints at the next batch), kills it `KillWait` seconds later
and starts it again; the job resumes from its checkpoint and must end with the same
`eval.json` as the same cell trained without interruption.

Marked `slurm` (not in the default selection): `make test-slurm` and `.ci/run` run it
where the daemons can start (root, apt or Slurm installed), and it skips, saying why,
where they cannot.
"""

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from safe_metarl.algos import algo_names
from safe_metarl.modules.registry import backbone_names

pytestmark = [pytest.mark.slurm, pytest.mark.timeout(900)]
pytest.importorskip("hydra_plugins.hydra_submitit_launcher")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "slurm_local.sh"
#: the smoke grid, long enough for the preempted job to be caught mid-run
GRID = [
    "experiment=smoke",
    "total_frames=1200",
    "checkpoint_every_frames=240",
    "eval.episodes=4",
    "eval.compare_fixed=false",
]
SLURM = [
    "hydra/launcher=slurm",
    "hydra.launcher.gpus_per_node=0",
    "hydra.launcher.cpus_per_task=1",
    "hydra.launcher.mem_gb=1",
    "hydra.launcher.timeout_min=20",
]
CELL = "ppo/gru/cruise/seed0"


def _script(*args, timeout=300):
    return subprocess.run(
        ["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def cluster():
    check = _script("check")
    if check.returncode != 0:
        pytest.skip(f"no local Slurm here: {check.stderr.strip()}")
    install = _script("install")
    if install.returncode != 0:
        pytest.skip(f"could not install slurm-wlm + munge: {install.stderr.strip()[-500:]}")
    start = _script("start", timeout=120)
    assert start.returncode == 0, start.stdout + start.stderr
    yield
    _script("stop", timeout=60)


def _train(*args, **kw):
    return subprocess.Popen(
        [sys.executable, "-m", "safe_metarl.train", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=ROOT,
        **kw,
    )


def _job_of(sweep: Path, run_dir: Path) -> str | None:
    """The Slurm job id (`<array>_<index>`) whose log names `run_dir`."""
    for log in (sweep / ".submitit").rglob("*_log.out"):
        if str(run_dir) in log.read_text(errors="replace"):
            return log.name.removesuffix("_0_log.out")
    return None


def _start_now(job: str, timeout: float = 120.0) -> None:
    """Slurm holds a requeued job back (`Reason=BeginTime`, eligible 120 s later): once it
    is back in the queue, make it eligible now (a cluster would just wait)."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        show = subprocess.run(["scontrol", "show", "job", job], capture_output=True, text=True)
        if "JobState=PENDING" in show.stdout and "Reason=BeginTime" in show.stdout:
            subprocess.run(["scontrol", "update", f"JobId={job}", "StartTime=now"], check=True)
            return
        if "Restarts=1" in show.stdout and "JobState=RUNNING" in show.stdout:
            return  # already restarted
        time.sleep(0.2)
    raise AssertionError(f"job {job} did not come back to the queue: {show.stdout}")


def _frames(run_dir: Path) -> list[int]:
    return [
        int(r.split(",")[0]) for r in (run_dir / "logs/scalars/train/lr.csv").read_text().split()
    ]


def test_smoke_grid_on_slurm_with_a_preempted_job_resumes_exactly(cluster, tmp_path):
    ref = _train(*GRID, "algo=ppo", "backbone=gru", f"hydra.run.dir={tmp_path / 'ref'}")
    sweep = tmp_path / "sweep"
    grid = _train("-m", *GRID, *SLURM, f"hydra.sweep.dir={sweep}")
    run = sweep / CELL
    t0 = time.time()
    job = None
    while job is None or not (run / "checkpoint.pt").exists():
        assert grid.poll() is None, grid.stdout.read()[-3000:]
        assert time.time() - t0 < 400, "the PPO + GRU job wrote no checkpoint in 400 s"
        job = job or _job_of(sweep, run)
        time.sleep(0.2)
    r = subprocess.run(["scontrol", "requeue", job], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    _start_now(job)
    out = grid.communicate(timeout=600)[0]
    assert grid.returncode == 0, out[-3000:]

    # every cell of the grid finished on Slurm
    runs = sorted(p.parent.relative_to(sweep).as_posix() for p in sweep.rglob("eval.json"))
    assert runs == sorted(f"{a}/{b}/cruise/seed0" for a in algo_names() for b in backbone_names())
    # the preempted job ran twice and the second run resumed mid-way from the checkpoint
    show = subprocess.run(["scontrol", "show", "job", job], capture_output=True, text=True).stdout
    assert re.search(r"Restarts=1\b", show), show
    log = "".join(p.read_text() for p in (sweep / ".submitit").rglob(f"{job}_0_log.out"))
    resumed = re.search(r"resumed from \S+ at (\d+) frames", log)
    assert resumed, log[-3000:]
    assert 0 < int(resumed.group(1)) < 1200
    assert _frames(run) == list(range(120, 1201, 120))  # the log stays continuous

    ref_out = ref.communicate(timeout=600)[0]
    assert ref.returncode == 0, ref_out[-3000:]
    want = json.loads((tmp_path / "ref" / "eval.json").read_text())
    got = json.loads((run / "eval.json").read_text())
    for d in (want, got):
        d.pop("train_seconds")
    assert got == want
