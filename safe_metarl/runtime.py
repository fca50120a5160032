r"""The process's runtime settings: torch's threads and the C allocator (`threads`,
`allocator` in every entry point's config).

**Why the allocator.** A filtered step allocates and frees tensors of a few to a few
dozen MB (the DA coefficients of a batch: 256 envs x 105 polynomials x 36 monomials is
7.7 MB in float64). glibc serves an allocation above its mmap threshold (128 kB at start,
raised only when such a block is freed) with a fresh `mmap`, and returns freed memory at
the top of the heap above its trim threshold; every fresh page then costs a page fault
and a zero fill on first touch. For the margin's many short-lived tensors that is most of
the time: the filtered inspection step at 256 envs went from 3.2 s to 1.5 s, the same
numbers, with the thresholds raised (`bench allocator` measures it in one run).

`allocator=tuned` (the default) raises them with `mallopt`: blocks up to 1 GB come from
the heap and freed memory is kept for the next step (the resident size stays at the run's
peak, a few GB at most here). `allocator=system` leaves glibc's defaults. Where the C
library is not glibc (macOS, musl) `tune_allocator` changes nothing and says why. The
setting never changes a number, only where memory comes from.

**A deadline for the final evaluation.** `python -m safe_metarl.study --no-eval-after`
sets `NO_EVAL_AFTER_ENV` for the runs it starts; a run whose training ends past it exits
with its trained checkpoint instead of starting an evaluation the session cannot finish
(`eval_deferred`). It lives here, below both entry points, so that neither imports the other.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import time

import torch

from safe_metarl.errors import ConfigError

ALLOCATORS = ("tuned", "system")

# mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
#: `allocator=tuned`: blocks up to 1 GB from the heap, freed memory kept, 64 MB of pad
TUNED = {"mmap_threshold": 1 << 30, "trim_threshold": (1 << 31) - 1, "top_pad": 64 << 20}
#: glibc's starting values (its thresholds then move with the program; these stay fixed):
#: what `bench allocator` compares `TUNED` with in one process
SYSTEM = {"mmap_threshold": 128 << 10, "trim_threshold": 128 << 10, "top_pad": 128 << 10}
#: the largest mmap threshold glibc before 2.35 accepts (HEAP_MAX_SIZE / 2 on 64-bit)
_OLD_GLIBC_MAX = 32 << 20
_PARAMS = {
    "mmap_threshold": _M_MMAP_THRESHOLD,
    "trim_threshold": _M_TRIM_THRESHOLD,
    "top_pad": _M_TOP_PAD,
}


def _glibc():
    """The process's glibc (`None` elsewhere)."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def tune_allocator(mode: str = "tuned", values: dict[str, int] | None = None) -> str:
    """Set the C allocator's thresholds for this process (see the module doc).

    Args:
        mode: `"tuned"` (`TUNED`) or `"system"`: at start-up glibc's own defaults are in
            force, so `"system"` changes nothing unless `values` are given (the benchmark
            gives `SYSTEM` to switch back within one process).
        values: thresholds to set instead of `mode`'s.

    Returns:
        One line saying what was set (or why nothing was).
    """
    if mode not in ALLOCATORS:
        raise ValueError(f"allocator must be one of {ALLOCATORS}, got {mode!r}")
    if mode == "system" and values is None:  # nothing to undo at start-up (see above)
        return "allocator: the C library's defaults (unless set earlier in this process)"
    libc = _glibc()
    if libc is None:
        return f"allocator: not glibc ({platform.system()}, {platform.libc_ver()}); unchanged"
    values = dict(TUNED if values is None else values)
    # the mmap threshold first: glibc before 2.35 refuses one above 32 MB (half its heap
    # size), and setting the others alone would freeze its own moving threshold at 128 kB
    mmap = values.pop("mmap_threshold", None)
    if mmap is not None and libc.mallopt(_M_MMAP_THRESHOLD, int(mmap)) != 1:
        mmap = min(int(mmap), _OLD_GLIBC_MAX)
        if libc.mallopt(_M_MMAP_THRESHOLD, mmap) != 1:
            return "allocator: mallopt refused the mmap threshold; unchanged"
    failed = [k for k, v in values.items() if libc.mallopt(_PARAMS[k], int(v)) != 1]
    done = ({} if mmap is None else {"mmap_threshold": mmap}) | {
        k: v for k, v in values.items() if k not in failed
    }
    line = "allocator: " + ", ".join(f"{k} {_size(v)}" for k, v in done.items())
    return line + (f" (mallopt refused {failed})" if failed else "")


def _size(v: int) -> str:
    return f"{v >> 20} MB" if v >= 1 << 20 else f"{v >> 10} kB"


def configure_process(cfg) -> str:
    """An entry point's process settings, before it builds anything.

    Args:
        cfg: its config, or a dict (as in `tools/`): `threads` (torch's intra-op threads;
            null or absent: torch's default) and `allocator` (`tune_allocator`; absent:
            tuned).

    Returns:
        The allocator's line (`tune_allocator`), for the run's log.
    """
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg.get("threads")))
    return tune_allocator(str(cfg.get("allocator", "tuned")))


#: set by `python -m safe_metarl.study --no-eval-after`: a Unix time after which a run
#: whose training has ended does not start its final evaluation (it exits with its
#: trained checkpoint; re-run, it goes straight to the evaluation)
NO_EVAL_AFTER_ENV = "SAFE_METARL_NO_EVAL_AFTER"
#: the line such a run logs (the study runner reads it)
DEFERRED = "final evaluation deferred"


def eval_deferred(now: float | None = None) -> str | None:
    """Why the final evaluation is not started now (`NO_EVAL_AFTER_ENV` has passed), or
    `None`. A value that is not a number is a configuration error."""
    raw = os.environ.get(NO_EVAL_AFTER_ENV, "").strip()
    if not raw:
        return None
    try:
        limit = float(raw)
    except ValueError:
        raise ConfigError(
            f"{NO_EVAL_AFTER_ENV}={raw!r} is not a Unix time (seconds); unset it or pass "
            f"a number (python -m safe_metarl.study --no-eval-after HH:MM sets it)"
        ) from None
    now = time.time() if now is None else now
    if now <= limit:
        return None
    stamp = time.strftime("%H:%M", time.localtime(limit))
    return f"{DEFERRED}: past {stamp} ({NO_EVAL_AFTER_ENV}); re-run to evaluate"
