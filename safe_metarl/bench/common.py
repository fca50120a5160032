"""Helpers every benchmark shares: configs, adaptive timing, memory, machine, tables.

Timing is adaptive: a measurement repeats its step until a time budget is spent (and at
least a minimum number of times), so one default works from batch 1 to batch 4096 and a
slow cell cannot run away with the wall clock. Every figure is the median over the
repeats after a warm-up (the mean is kept beside it): the machine these run on is shared,
and a median shrugs off the bursts of other jobs. Speed-ups are ratios of two figures
measured in the same run.
"""

from __future__ import annotations

import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch


def compose_cfg(
    task: str = "cruise",
    backbone: str = "gru",
    qp: str = "batched",
    margin: str = "none",
    overrides: Sequence[str] = (),
):
    """The project's Hydra config for one cell (`logger=none`), as `train` composes it.

    Args:
        task: a registered task name (`safe_metarl.envs.registry.task_names()`); a task
            registered outside the package brings its config directory (`config_dir`).
        backbone: backbone name (`gru | lstm | mamba2 | mlp`).
        qp: `filter.qp` (`batched | clarabel`).
        margin: `filter.margin` (`none | da`).
        overrides: further Hydra overrides, e.g. `["num_envs=256", "algo.epochs=10"]`.
    """
    from hydra import compose, initialize_config_module

    from safe_metarl.envs.registry import get_task

    spec = get_task(task)
    search = [f"hydra.searchpath=[file://{spec.config_dir}]"] if spec.config_dir else []
    base = [
        *search,
        f"task={task}",
        f"backbone={backbone}",
        f"filter.qp={qp}",
        f"filter.margin={margin}",
        "logger=none",
        "progress=false",
    ]
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        return compose(config_name="config", overrides=[*base, *overrides])


def parse_list(text: str, cast=str) -> list:
    """`"1,32,256"` -> `[1, 32, 256]` (with `cast=int`)."""
    return [cast(t.strip()) for t in str(text).split(",") if t.strip()]


def check_tasks(tasks: Sequence[str]) -> list[str]:
    """Validate task names against the registry; the error lists the valid choices."""
    from safe_metarl.envs.registry import task_names

    valid = task_names()
    bad = [t for t in tasks if t not in valid]
    if bad:
        raise ValueError(f"unknown task(s) {bad}; valid choices: {valid}")
    return list(tasks)


@dataclass
class Timing:
    """Outcome of `time_adaptive`: `reps` timed calls.

    Attributes:
        reps: timed calls.
        seconds: the median seconds per call, the figure every benchmark reports (robust
            to the bursts of a machine shared with other jobs).
        mean: the mean seconds per call.
        cpu_seconds: the median CPU seconds per call of this process (`time.process_time`,
            all its threads): what the call cost, without the time it waited for a core.
            On a machine shared with other jobs the wall-clock figure moves with their
            load (up to 4x between identical runs here) and this one much less; with one
            torch thread the two agree on a quiet machine.
    """

    reps: int
    seconds: float
    mean: float
    cpu_seconds: float = math.nan


def time_adaptive(
    fn: Callable[[], object],
    budget_s: float,
    min_reps: int = 3,
    max_reps: int = 100_000,
    warmup: int = 1,
) -> Timing:
    """Seconds per call of `fn` after `warmup` calls, repeating until the budget.

    Args:
        fn: the step to time (called for its side effects).
        budget_s: stop once this much time has been spent timing (after `min_reps`).
        min_reps: fewest timed calls.
        max_reps: most timed calls.
        warmup: untimed calls first (allocator, caches, lazy specs).
    """
    for _ in range(warmup):
        fn()
    times: list[float] = []
    cpu: list[float] = []
    while len(times) < max_reps and (len(times) < min_reps or sum(times) < budget_s):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return Timing(
        reps=len(times),
        seconds=statistics.median(times),
        mean=statistics.fmean(times),
        cpu_seconds=statistics.median(cpu),
    )


class WallBudget:
    """A wall-clock allowance for a whole subcommand, so cells can be skipped, not overrun.

    Args:
        seconds: the allowance; `None` or `<= 0` means unlimited.
    """

    def __init__(self, seconds: float | None):
        self.seconds = seconds if seconds and seconds > 0 else math.inf
        self.t0 = time.perf_counter()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    @property
    def left(self) -> float:
        return self.seconds - self.elapsed


# -------------------------------------------------------------------------------- memory
def rss_bytes() -> int:
    """Current resident set size of this process (bytes; 0 where unknown)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _hwm_bytes() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return None
    return None


def _trim_heap() -> None:
    """Return freed heap pages to the OS (glibc `malloc_trim`) so RSS deltas are honest."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class PeakMemory:
    """Peak resident memory of a block, above the resident memory at its start.

    Torch's CPU tensors are not Python objects that `tracemalloc` sees, so the peak is
    read from the kernel: on Linux the heap's free pages are handed back (glibc
    `malloc_trim`, so memory freed by an earlier block is not silently reused), the
    high-water mark is reset to the current RSS (`/proc/self/clear_refs`, value 5) and
    read back as `VmHWM`; elsewhere the delta of `getrusage` `ru_maxrss` (which only
    ever grows: run blocks in increasing size).

    Examples:
        >>> with PeakMemory() as mem:
        ...     x = torch.ones(1 << 20)
        >>> mem.method in ("vmhwm", "maxrss")
        True
    """

    def __enter__(self) -> PeakMemory:
        _trim_heap()
        self.method = "maxrss"
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            if _hwm_bytes() is not None:
                self.method = "vmhwm"
        except OSError:
            pass
        self.start = rss_bytes()
        self._maxrss0 = self._maxrss()
        return self

    @staticmethod
    def _maxrss() -> int:
        r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return r if sys.platform == "darwin" else r * 1024  # Linux reports KiB

    def __exit__(self, *exc) -> None:
        if self.method == "vmhwm":
            peak = _hwm_bytes() or self.start
        else:
            peak = max(self._maxrss(), self.start)
            peak = self.start + max(0, peak - max(self._maxrss0, self.start))
        self.peak = peak
        self.delta = max(0, peak - self.start)

    @property
    def delta_mb(self) -> float:
        return self.delta / 2**20

    @property
    def peak_mb(self) -> float:
        return self.peak / 2**20


# ------------------------------------------------------------------------------- machine
def cpu_model() -> str:
    """The CPU's model name (`lscpu`), or the platform's processor string."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict:
    """What the figures were measured on."""
    import torchrl

    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchrl": getattr(torchrl, "__version__", "?"),
        "cpu_threads": torch.get_num_threads(),
    }


def finite_positive(x) -> bool:
    """`x` is a positive finite number (the contract of every `ratio` field)."""
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


# -------------------------------------------------------------------------------- tables
def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def print_table(rows: Sequence[dict], title: str | None = None, file=None) -> None:
    """A readable `|`-separated table of `rows` (the union of their keys) on stderr."""
    file = sys.stderr if file is None else file
    if not rows:
        return
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols and not isinstance(r[k], (dict, list))]
    cells = [[_fmt(r.get(c)) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    if title:
        print(f"\n## {title}", file=file)
    print(" | ".join(c.ljust(w) for c, w in zip(cols, widths)), file=file)
    print("-+-".join("-" * w for w in widths), file=file)
    for row in cells:
        print(" | ".join(v.ljust(w) for v, w in zip(row, widths)), file=file)
