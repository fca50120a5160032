"""Progress bars that stay quiet in non-interactive logs (Slurm, CI, pipes)."""

from __future__ import annotations

import sys

from tqdm.auto import tqdm


def interactive() -> bool:
    return sys.stdout.isatty() or sys.stderr.isatty()


def progress_bar(
    iterable=None, total=None, desc: str = "", enabled: bool = True, unit: str = "it", initial=0
):
    """A `tqdm` bar, disabled when `enabled` is false or output is not a terminal."""
    return tqdm(
        iterable,
        total=total,
        initial=initial,
        desc=desc,
        unit=unit,
        disable=not (enabled and interactive()),
        dynamic_ncols=True,
        leave=True,
    )
