"""`python -m safe_metarl.study`: the CPU study, resumable, two cells at a time.

The grid (`conf/study.yaml`): PPO x {LSTM, GRU, Mamba2, MLP} on all five tasks, SAC x
{LSTM, GRU, Mamba2} on the three cooperative tasks, extra seeds for PPO on docking and
inspection, each cell at its task's frame budget. Every cell is one
`python -m safe_metarl.train` process writing to
`<root>/<algo>/<backbone>/<task>/seed<s>/` (`config.yaml`, `checkpoint.pt`, logs and,
when training and the 500-case evaluation paired with the fixed gains are done,
`eval.json`).

Stopping at any moment is safe: a cell with an `eval.json` is finished and skipped; a
cell with a checkpoint resumes from it (`resume=true`, exact: the checkpoint holds the
collector's and the environments' state); a cell with neither starts. `--jobs` cells run
at once (one thread each); each running cell holds a lock (`study.lock`: the host, the
runner's and the training process's pids), so two runners on one machine split a grid's
cells instead of training one twice, and a lock whose processes are gone is taken over.
`--commit` commits each finished cell's small files (JSON,
config, logs, the checkpoint when under `--max-ckpt-mb`) as soon as it finishes, and every
`--progress-every-min` (60) each running cell's checkpoint and evaluation partial when
changed and under `--max-progress-mb` (16): checkpoints are gitignored, and a session's
next checkout holds only what was committed.

    python -m safe_metarl.study --list                 # the cells and their state
    python -m safe_metarl.study --jobs 2 --commit      # run what is left (make study)
    python -m safe_metarl.study --only 'ppo/*/docking/*' --frames 50000   # a subset, a budget
    python -m safe_metarl.study --commit-progress      # commit running cells' checkpoints now
    python -m safe_metarl.study --jobs 2 --commit --no-eval-after 02:30  # no evaluation after

An evaluation's progress file (500 envs' rollout so far, hundreds of MB) is never
committed, so a cell's final evaluation must end within the session that starts it:
`--no-eval-after` stops a cell whose training ends past that time with its trained
checkpoint (committed), and the next run takes it straight to the evaluation.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import fnmatch
import json
import os
import re
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from omegaconf import OmegaConf

from safe_metarl.envs.registry import task_list
from safe_metarl.errors import ConfigError, exits_on_config_error
from safe_metarl.evaluation.episodes import FILE as EPISODES_FILE
from safe_metarl.runtime import DEFERRED, NO_EVAL_AFTER_ENV

CONF = Path(__file__).parent / "conf" / "study.yaml"
# `${tasks:}` / `${tasks:cooperative}` in the grid: the registered tasks, not a list by hand
OmegaConf.register_new_resolver("tasks", task_list, replace=True)


@dataclass(frozen=True)
class Cell:
    algo: str
    backbone: str
    task: str
    seed: int
    frames: int
    # the overrides of the grid's rules that match the cell, before the command line's
    overrides: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return f"{self.algo}/{self.backbone}/{self.task}/seed{self.seed}"

    def run_dir(self, root: Path) -> Path:
        return root / self.algo / self.backbone / self.task / f"seed{self.seed}"

    def state(self, root: Path) -> str:
        d = self.run_dir(root)
        if (d / "eval.json").exists():
            return "done"
        if lock_holder(d) is not None:
            return "running"
        if (d / "checkpoint.pt").exists():
            return "resumable"
        return "todo"


#: a cell's lock (JSON): the host, and the pid and start time of the runner that trains the
#: cell and of its training process. It is live while either process runs, so two `study`
#: commands on one machine split a grid's cells instead of training one twice, and a
#: training process that outlives its runner (a runner killed alone) still holds its cell.
#: A lock from another host is taken as live (its processes cannot be checked from here):
#: delete the file if that host is gone.
LOCK = "study.lock"


def _start_time(pid: int) -> str | None:
    """The process's start time (`/proc/<pid>/stat`, field 22), which tells a reused pid
    from the process that wrote the lock; `None` where there is no `/proc`."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[19]


def _alive(proc) -> bool:
    if not proc:
        return False
    pid, start = int(proc[0]), proc[1]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    now = _start_time(pid)
    return start is None or now is None or now == start


def lock_holder(run_dir: Path) -> dict | None:
    """The lock of `run_dir` if it is live (see `LOCK`), else `None` (no lock, or a
    stale one: its runner and training process are gone)."""
    try:
        info = json.loads((run_dir / LOCK).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):  # unreadable: not ours to judge, keep off the cell
        return {"unreadable": True}
    if isinstance(info, int):  # an older runner's lock: its pid alone, on this machine
        info = {"host": socket.gethostname(), "runner": [info, None], "child": None}
    elif not isinstance(info, dict):
        return {"unreadable": True}
    if info.get("host") != socket.gethostname():
        return info
    return info if _alive(info.get("runner")) or _alive(info.get("child")) else None


@contextlib.contextmanager
def _guard(run_dir: Path):
    """Serialises the check-and-take of a cell's lock between runners on this machine."""
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / f"{LOCK}.guard", "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _write_lock(run_dir: Path, child: int | None) -> None:
    me = os.getpid()
    info = {
        "host": socket.gethostname(),
        "runner": [me, _start_time(me)],
        "child": None if child is None else [child, _start_time(child)],
    }
    tmp = run_dir / f"{LOCK}.{me}.tmp"
    tmp.write_text(json.dumps(info))
    tmp.replace(run_dir / LOCK)  # atomic: a reader sees the old lock or the new, whole


def take_lock(run_dir: Path) -> bool:
    """Lock `run_dir` for this runner; `False` if a live lock holds it (a stale lock is
    replaced)."""
    with _guard(run_dir):
        if lock_holder(run_dir) is not None:
            return False
        _write_lock(run_dir, None)
        return True


def lock_child(run_dir: Path, pid: int) -> None:
    """Record the training process `pid` in this runner's lock of `run_dir`."""
    with _guard(run_dir):
        _write_lock(run_dir, pid)


def release_lock(run_dir: Path) -> None:
    """Remove `run_dir`'s lock if this runner holds it."""
    with _guard(run_dir):
        info = lock_holder(run_dir)
        if info and (info.get("runner") or [None])[0] == os.getpid():
            (run_dir / LOCK).unlink(missing_ok=True)


def load_grid(path: Path = CONF, frames: int | None = None) -> tuple[list[Cell], dict]:
    """The study's cells from its YAML (`frames` overrides every cell's budget)."""
    spec = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    for key in ("budgets", "groups"):
        if key not in spec:
            raise ConfigError(f"{path}: missing '{key}'")
    rules = _rules(spec.get("rules") or [], path)
    cells, seen = [], set()
    for g in spec["groups"]:
        for algo in g["algos"]:
            for backbone in g["backbones"]:
                tasks = g["tasks"]
                for task in tasks.split(",") if isinstance(tasks, str) else tasks:
                    if task not in spec["budgets"]:
                        raise ConfigError(
                            f"{path}: no budget for task {task!r}; "
                            f"budgets: {sorted(spec['budgets'])}"
                        )
                    for seed in g.get("seeds", [0]):
                        c = Cell(
                            algo,
                            backbone,
                            task,
                            int(seed),
                            int(frames or spec["budgets"][task]),
                            _matching(rules, algo, backbone, task),
                        )
                        if c.name not in seen:
                            seen.add(c.name)
                            cells.append(c)
    return cells, spec


RULE_KEYS = ("algos", "backbones", "tasks")


def _rules(rules, path: Path) -> list[dict]:
    """The grid's `rules`: each `{algos?, backbones?, tasks?, overrides}`, checked."""
    if not isinstance(rules, list):
        raise ConfigError(f"{path}: rules must be a list, got {rules!r}")
    out = []
    for r in rules:
        if not isinstance(r, dict) or "overrides" not in r:
            raise ConfigError(f"{path}: a rule needs 'overrides' (and optionally {RULE_KEYS})")
        extra = sorted(set(r) - {"overrides", *RULE_KEYS})
        if extra:
            raise ConfigError(f"{path}: a rule has no key {extra}; valid: overrides, {RULE_KEYS}")
        ov = r["overrides"]
        if not isinstance(ov, list) or not all(isinstance(o, str) and "=" in o for o in ov):
            raise ConfigError(
                f"{path}: a rule's overrides must be a list of Hydra overrides "
                f"(key=value strings), got {ov!r}"
            )
        out.append(r)
    return out


def _matching(rules: list[dict], algo: str, backbone: str, task: str) -> tuple[str, ...]:
    """The overrides of every rule that matches the cell (a missing key matches all)."""
    ov: list[str] = []
    for r in rules:
        if all(v in r.get(k, [v]) for k, v in zip(RULE_KEYS, (algo, backbone, task))):
            ov += r["overrides"]
    return tuple(ov)


_FRAMES = re.compile(r"frames ([\d,]+)/([\d,]+)")


def progress_line(run_dir: Path) -> str:
    """Where an unfinished cell stands, from its training log: `"frames 176,256/313,344,
    evaluating"` (the last progress line; "evaluating" once training has ended), or `""`."""
    try:
        text = (run_dir / "train.log").read_text(errors="replace")
    except OSError:
        return ""
    hits = _FRAMES.findall(text)
    if not hits:
        return ""
    done, total = hits[-1]
    trained = " - trained " in text or done == total
    return f"frames {done}/{total}" + (", evaluating" if trained else "")


def command(cell: Cell, root: Path, extra: list[str]) -> list[str]:
    """The training command of one cell (one thread, no progress bar, resumable)."""
    return [
        sys.executable, "-m", "safe_metarl.train",
        f"algo={cell.algo}", f"backbone={cell.backbone}", f"task={cell.task}",
        f"seed={cell.seed}", f"total_frames={cell.frames}", "threads=1", "progress=false",
        "resume=true", f"hydra.run.dir={cell.run_dir(root)}", *cell.overrides, *extra,
    ]  # fmt: skip


def commit_cell(cell: Cell, root: Path, max_ckpt_mb: float, cache: Path | None = None,
                max_progress_mb: float = 0.0) -> None:  # fmt: skip
    """`git add` the cell's small files and commit them (nothing large, never a failure),
    with the fixed-gain baselines in `cache` (`eval.fixed_cache`: a few kB per task, so a
    later session's cells read them instead of rerunning them; progress files stay out).
    A checkpoint an in-progress commit made tracked is committed in its final state when
    under `max_progress_mb`, so the committed checkpoint is the one `eval.json` measured."""
    d = cell.run_dir(root)
    files = [p for p in d.rglob("*") if p.is_file()]
    tracked = set(_tracked(d))

    def ckpt_limit_mb(p: Path) -> float:  # a tracked checkpoint: the progress commits' limit
        return max(max_ckpt_mb, max_progress_mb) if str(p) in tracked else max_ckpt_mb

    keep = [
        str(p)
        for p in files
        if p.suffix in (".json", ".yaml", ".csv", ".txt", ".log")
        or p.name == EPISODES_FILE  # each case's results (tens of kB)
        or (p.name == "checkpoint.pt" and p.stat().st_size <= ckpt_limit_mb(p) * 2**20)
    ]
    if cache is not None and Path(cache).is_dir():
        keep += [
            str(p)
            for p in sorted(Path(cache).glob("*.pt"))
            # a rollout in progress (`X.partial-<key>.pt`) or a save in flight never
            if ".partial" not in p.name and p.stat().st_size <= max_ckpt_mb * 2**20
        ]
    # files an in-progress commit left tracked and the run has since removed (the
    # evaluation's partial, a checkpoint now over the limit): their removal goes in too
    keep += [f for f in _tracked(d) if f not in keep and not Path(f).exists()]
    _git_commit(keep, f"Study: {cell.name} finished")


def _tracked(d: Path) -> list[str]:
    out = subprocess.run(["git", "ls-files", "--", str(d)], capture_output=True, text=True)
    return out.stdout.split() if out.returncode == 0 else []


def _git_commit(paths: list[str], message: str) -> bool:
    """Stage `paths` (additions and removals) and commit them alone (`-- paths`: whatever
    else is staged stays out); `False`, with a line saying why, where git refused."""
    if not paths:
        return False
    add = subprocess.run(["git", "add", "-f", "-A", "--", *paths], capture_output=True,
                         text=True)  # fmt: skip
    staged = subprocess.run(["git", "diff", "--cached", "--quiet", "--", *paths])
    if add.returncode == 0 and staged.returncode == 0:  # these paths are as committed
        return False
    done = subprocess.run(["git", "commit", "-q", "-m", message, "--", *paths],
                          capture_output=True, text=True)  # fmt: skip
    if add.returncode or done.returncode:
        why = (add.stderr + done.stderr + done.stdout).strip().splitlines()
        if not any("nothing" in w and "commit" in w for w in why):
            print(f"study: git commit '{message}' failed: {' '.join(why)[:300]}", flush=True)
        return False
    return True


#: what `commit_progress` commits of a running cell: its checkpoint and the evaluation's
#: partial rollout (each when under `--max-progress-mb`), config and logs
PROGRESS_FILES = ("checkpoint.pt", "eval.partial-*.pt", "fixed.partial-*.pt")
_TOO_BIG: set[str] = set()  # progress files already reported as over the limit


def commit_progress(cell: Cell, root: Path, max_mb: float,
                    last: dict[str, float] | None = None) -> bool:  # fmt: skip
    """Commit a running cell's progress (`PROGRESS_FILES` under `max_mb` MB, config, logs)
    if it changed since `last` (path -> mtime, updated): the checkpoints are gitignored, so
    without this a session that ends mid-run leaves the next checkout nothing to resume
    from (a recurrent PPO cell's checkpoint is about 9 MB: the networks, Adam's moments and
    the burn-in context; an evaluation's partial of 500 envs is hundreds of MB and stays
    out, with a line saying so). `True` when a commit was made."""
    d = cell.run_dir(root)
    last = {} if last is None else last
    found = [p for pat in PROGRESS_FILES for p in sorted(d.glob(pat)) if p.is_file()]
    big = [p for p in found if p.stat().st_size <= max_mb * 2**20]
    for p in found:
        if p not in big and str(p) not in _TOO_BIG:
            _TOO_BIG.add(str(p))
            print(f"study: {p} ({p.stat().st_size / 2**20:.0f} MB) is over --max-progress-mb "
                  f"{max_mb:g}: not committed", flush=True)  # fmt: skip
    changed = [p for p in big if last.get(str(p)) != p.stat().st_mtime]
    if not changed:
        return False
    small = [
        p for p in d.rglob("*") if p.is_file() and p.suffix in (".yaml", ".csv", ".txt", ".log")
    ]
    paths = [str(p) for p in (*big, *small)]
    # a partial the run has swept since the last commit: its removal goes in too
    paths += [f for f in _tracked(d) if f not in paths and not Path(f).exists()]
    what = ", ".join(sorted({p.name.split("-")[0] for p in changed}))
    if not _git_commit(paths, f"Study: {cell.name} in progress ({what})"):
        return False
    for p in big:
        last[str(p)] = p.stat().st_mtime
    return True


def run(cells: list[Cell], root: Path, jobs: int, extra: list[str], commit: bool,
        max_ckpt_mb: float, poll_s: float = 5.0, cache: Path | None = None,
        progress_every_s: float = 0.0, max_progress_mb: float = 16.0,
        no_eval_after: float | None = None) -> dict[str, int]:  # fmt: skip
    """Run the unfinished cells, `jobs` at a time; returns `{cell name: exit code}`.
    With `commit`, each finished cell is committed, and every `progress_every_s` (when
    > 0) each running cell's progress (`commit_progress`). `no_eval_after` (a Unix time):
    a cell whose training ends later does not start its final evaluation; it stops with
    its trained checkpoint (committed with `commit`) and the next run evaluates it, so
    an evaluation (which cannot be committed midway) is not begun too late in a session."""
    queue = [c for c in cells if c.state(root) != "done"]
    env = dict(os.environ)
    if no_eval_after is not None:
        env[NO_EVAL_AFTER_ENV] = f"{no_eval_after:.0f}"
        stamp = time.strftime("%H:%M", time.localtime(no_eval_after))
        print(f"study: no final evaluation starts after {stamp}", flush=True)
    running: dict[str, tuple[Cell, subprocess.Popen, float, object]] = {}
    codes: dict[str, int] = {}
    seen: dict[str, float] = {}  # progress files committed: path -> mtime
    last_progress = time.time()
    print(f"study: {len(cells) - len(queue)} of {len(cells)} cells done, {len(queue)} to run")
    try:
        while queue or running:
            while queue and len(running) < jobs:
                cell = queue.pop(0)
                d = cell.run_dir(root)
                # checked again now: another runner may have finished or taken it meanwhile
                if cell.state(root) == "done" or not take_lock(d):
                    print(f"skip {cell.name} ({cell.state(root)} elsewhere)", flush=True)
                    continue
                if (
                    no_eval_after is not None
                    and time.time() > no_eval_after
                    and progress_line(d).endswith("evaluating")
                ):  # trained: all that is left is the evaluation, deferred
                    release_lock(d)
                    print(f"skip {cell.name} (trained; evaluation deferred)", flush=True)
                    continue
                state = "resumable" if (d / "checkpoint.pt").exists() else "todo"
                print(f"start {cell.name} ({state}, {cell.frames} frames)", flush=True)
                try:
                    log = open(d / "study.log", "a")  # closed when the process ends
                    proc = subprocess.Popen(
                        command(cell, root, extra), stdout=log, stderr=log, env=env
                    )
                except BaseException:
                    release_lock(d)
                    raise
                lock_child(d, proc.pid)
                running[cell.name] = (cell, proc, time.time(), log)
            time.sleep(poll_s)
            for name, (cell, proc, t0, log) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                log.close()
                release_lock(cell.run_dir(root))
                del running[name]
                codes[name] = rc
                ok = rc == 0 and cell.state(root) == "done"
                deferred = rc == 0 and not ok and _deferred(cell.run_dir(root))
                word = "done" if ok else "trained (evaluation deferred)" if deferred else "FAILED"
                print(f"{word} {name} in {(time.time() - t0) / 60:.1f} min "
                      f"(exit {rc}; log {cell.run_dir(root) / 'study.log'})", flush=True)  # fmt: skip
                if ok and commit:
                    commit_cell(cell, root, max_ckpt_mb, cache, max_progress_mb)
                elif deferred and commit and commit_progress(cell, root, max_progress_mb, seen):
                    print(f"committed {name}'s trained checkpoint", flush=True)
            if commit and progress_every_s > 0 and time.time() - last_progress >= progress_every_s:
                last_progress = time.time()
                for cell, _, _, _ in running.values():
                    if commit_progress(cell, root, max_progress_mb, seen):
                        print(f"committed {cell.name}'s progress", flush=True)
    finally:  # stopped early (an error, Ctrl-C): free the cells whose training has ended;
        # a training process still running keeps its cell's lock live by itself
        for cell, proc, _, _ in running.values():
            if proc.poll() is not None:
                release_lock(cell.run_dir(root))
    return codes


def _deferred(run_dir: Path) -> bool:
    """The cell's last run stopped trained, its evaluation deferred (`--no-eval-after`)."""
    try:
        tail = (run_dir / "study.log").read_text(errors="replace")[-4000:]
    except OSError:
        return False
    return DEFERRED in tail


def parse_clock(text: str, now: float | None = None) -> float:
    """`--no-eval-after`'s value as a Unix time: `HH:MM` (local; the occurrence nearest to
    now, so `01:30` at 23:00 is tomorrow's and `03:30` at 03:45 today's, already past) or
    `+90m` / `+1.5h` (from now)."""
    now = time.time() if now is None else now
    t = text.strip()
    rel = re.fullmatch(r"\+(\d+(?:\.\d+)?)([mh])", t)
    if rel:
        return now + float(rel.group(1)) * (60.0 if rel.group(2) == "m" else 3600.0)
    clock = re.fullmatch(r"(\d{1,2}):(\d{2})", t)
    if not clock or int(clock.group(1)) > 23 or int(clock.group(2)) > 59:
        raise ConfigError(
            f"--no-eval-after {text!r}: give a local time HH:MM (e.g. 02:30) or a delay "
            f"+90m / +1.5h"
        )
    lt = time.localtime(now)
    day = time.mktime((lt.tm_year, lt.tm_mon, lt.tm_mday, int(clock.group(1)),
                       int(clock.group(2)), 0, 0, 0, -1))  # fmt: skip
    return min((day - 86400.0, day, day + 86400.0), key=lambda t: abs(t - now))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m safe_metarl.study", description=__doc__.split("\n")[0]
    )
    p.add_argument("--root", type=Path, default=Path("results/study"), help="cells' run dirs")
    p.add_argument("--jobs", type=int, default=2, help="cells at once (one thread each)")
    p.add_argument(
        "--only",
        action="append",
        default=None,
        help="glob on algo/backbone/task/seedS (repeat it for several)",
    )
    p.add_argument("--frames", type=int, default=None, help="override every cell's budget")
    p.add_argument("--config", type=Path, default=CONF, help="the study grid (YAML)")
    p.add_argument("--list", action="store_true", help="print the cells and their state")
    p.add_argument("--commit", action="store_true", help="git commit each finished cell")
    p.add_argument(
        "--commit-progress",
        action="store_true",
        help="commit the checkpoint and evaluation partial of every running or resumable "
        "cell once, and exit (for cells another runner trains)",
    )
    p.add_argument("--max-ckpt-mb", type=float, default=5.0, help="largest checkpoint committed")
    p.add_argument(
        "--max-progress-mb",
        type=float,
        default=16.0,
        help="largest in-progress checkpoint or partial committed (a recurrent PPO cell's "
        "checkpoint is about 9 MB)",
    )
    p.add_argument(
        "--progress-every-min",
        type=float,
        default=60.0,
        help="with --commit: commit each running cell's checkpoint and evaluation partial "
        "this often when they changed (0: only finished cells), so a session that ends "
        "mid-run leaves the next checkout something to resume",
    )
    p.add_argument(
        "--fixed-cache",
        default="results/fixed_cache",
        help="eval.fixed_cache of every cell: the fixed gains' bank results, run once per "
        "task, filter and code version and committed with the cells ('' to rerun them in "
        "every cell)",
    )
    p.add_argument(
        "--no-eval-after",
        default=None,
        metavar="HH:MM|+90m",
        help="a cell whose training ends after this time stops with its trained checkpoint "
        "instead of starting its final evaluation (which cannot be committed midway); the "
        "next run evaluates it. Set it to the session's end minus an evaluation's length",
    )
    p.add_argument("overrides", nargs="*", help="extra Hydra overrides for every cell")
    return p


@exits_on_config_error
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    for flag, v in (("--max-ckpt-mb", args.max_ckpt_mb), ("--max-progress-mb", args.max_progress_mb),
                    ("--progress-every-min", args.progress_every_min)):  # fmt: skip
        if not v >= 0:
            raise ConfigError(f"{flag} must be >= 0 (0: none / never), got {v:g}")
    no_eval_after = None if args.no_eval_after is None else parse_clock(args.no_eval_after)
    cells, _ = load_grid(args.config, args.frames)
    if args.only:
        cells = [c for c in cells if any(fnmatch.fnmatch(c.name, g) for g in args.only)]
        if not cells:
            raise ConfigError(f"--only {args.only!r} matches no cell of {args.config}")
    if args.list:
        for c in cells:
            state = c.state(args.root)
            where = progress_line(c.run_dir(args.root)) if state != "done" else ""
            print(f"{state:<10} {c.frames:>10} {c.name}{'  (' + where + ')' if where else ''}")
        return 0
    if args.commit_progress:
        for c in cells:
            if c.state(args.root) in ("running", "resumable"):
                made = commit_progress(c, args.root, args.max_progress_mb)
                print(f"{'committed' if made else 'unchanged'} {c.name}")
        return 0
    extra = ([f"eval.fixed_cache={args.fixed_cache}"] if args.fixed_cache else []) + list(
        args.overrides
    )
    cache = Path(args.fixed_cache) if args.fixed_cache else None
    codes = run(cells, args.root, args.jobs, extra, args.commit, args.max_ckpt_mb, cache=cache,
                progress_every_s=60.0 * args.progress_every_min,
                max_progress_mb=args.max_progress_mb, no_eval_after=no_eval_after)  # fmt: skip
    return 0 if all(rc == 0 for rc in codes.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
