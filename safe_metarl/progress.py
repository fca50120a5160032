"""Progress output that suits where it goes: a bar in a terminal, lines in a log.

In a terminal, training shows a `tqdm` bar. When stdout is not a terminal (piped, a batch
log, `make train | tee`, a Slurm job's output), a bar would print nothing useful, so
`TrainingProgress` writes a line through `logging` at most every `interval_s`
seconds instead (`frames 12,800/300,000 (4%) | 1,230 fps | return -12.3 | safe 98% |
ETA 3m52s`). The lines go through the `safe_metarl.train` logger, so under Hydra they
also land in the run's `train.log`; while a bar is on screen they are kept off the
terminal (the bar shows the same numbers) but still written to the log files.
"""

from __future__ import annotations

import logging
import sys
import time

from tqdm.auto import tqdm

log = logging.getLogger("safe_metarl.train")


def interactive() -> bool:
    return sys.stdout.isatty() or sys.stderr.isatty()


def progress_bar(
    iterable=None,
    total=None,
    desc: str = "",
    enabled: bool = True,
    unit: str = "it",
    initial=0,
    file=None,
):
    """A `tqdm` bar, disabled when `enabled` is false or output is not a terminal."""
    return tqdm(
        iterable,
        file=file,
        total=total,
        initial=initial,
        desc=desc,
        unit=unit,
        disable=not (enabled and interactive()),
        dynamic_ncols=True,
        leave=True,
    )


def format_duration(seconds: float) -> str:
    """`3725` -> `"1h02m"`, `232` -> `"3m52s"`, `9` -> `"9s"`."""
    s = max(0, round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


class _NotOnTerminal(logging.Filter):
    """Drops progress lines from handlers that write to a terminal (the bar is there)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not getattr(record, "progress_line", False)


class TrainingProgress:
    """Training progress: a bar in a terminal, a log line at most every `interval_s`.

    Args:
        total: frames of the whole run.
        initial: frames already done (a resumed run).
        desc: the bar's label.
        enabled: show the bar (`progress=true`); the log lines do not depend on it.
        interval_s: least time between two log lines (the first comes after the first
            batch).
        clock: the time source (tests pass a fake one).
        bar_file: where the bar is drawn (default: stderr).

    Examples:
        >>> p = TrainingProgress(total=1000, enabled=False, interval_s=30.0)
        >>> p.line(250, {"train/return": -3.5, "train/safe_rate": 1.0}, fps=100.0)
        'frames 250/1,000 (25%) | 100 fps | return -3.50 | safe 100% | ETA 8s'
    """

    def __init__(
        self,
        total: int,
        initial: int = 0,
        desc: str = "",
        enabled: bool = True,
        interval_s: float = 30.0,
        clock=time.monotonic,
        bar_file=None,
    ):
        self.total, self.initial = int(total), int(initial)
        self.frames = int(initial)
        self.interval_s = float(interval_s)
        self.clock = clock
        self.t0 = clock()
        self.last_line: float | None = None
        self.latest: dict[str, float] = {}
        self.bar = progress_bar(
            total=total, initial=initial, desc=desc, enabled=enabled, unit="frames", file=bar_file
        )
        bar_shown = not self.bar.disable
        self._filtered: list[logging.Handler] = []
        if bar_shown:  # the bar says it all on the terminal; the log files still get lines
            for h in logging.getLogger().handlers:
                stream = getattr(h, "stream", None)
                if isinstance(h, logging.StreamHandler) and getattr(stream, "isatty", None):
                    if _is_tty(stream):
                        h.addFilter(_filter)
                        self._filtered.append(h)

    def fps(self) -> float:
        return (self.frames - self.initial) / max(self.clock() - self.t0, 1e-9)

    def line(self, frames: int, latest: dict, fps: float) -> str:
        """One progress line (the numbers of the latest batch that ended episodes)."""
        parts = [f"frames {frames:,}/{self.total:,} ({100 * frames / max(self.total, 1):.0f}%)"]
        parts.append(f"{fps:,.0f} fps")
        if "train/return" in latest:
            parts.append(f"return {latest['train/return']:.2f}")
        if "train/safe_rate" in latest:
            parts.append(f"safe {100 * latest['train/safe_rate']:.0f}%")
        if "train/goal_rate" in latest:
            parts.append(f"goal {100 * latest['train/goal_rate']:.0f}%")
        if fps > 0:
            parts.append(f"ETA {format_duration((self.total - frames) / fps)}")
        return " | ".join(parts)

    def update(self, frames: int, metrics: dict) -> None:
        """After a batch: `frames` in total now, `metrics` of the batch."""
        self.bar.update(int(frames) - self.frames)
        self.frames = int(frames)
        for k in ("train/return", "train/safe_rate", "train/goal_rate"):
            if k in metrics:
                self.latest[k] = float(metrics[k])
        post = {"fps": f"{metrics.get('time/fps', 0.0):.0f}"}
        if "train/return" in self.latest:
            post["return"] = f"{self.latest['train/return']:.1f}"
        if "train/safe_rate" in self.latest:
            post["safe"] = f"{100 * self.latest['train/safe_rate']:.0f}%"
        if "train/goal_rate" in self.latest:
            post["goal"] = f"{100 * self.latest['train/goal_rate']:.0f}%"
        self.bar.set_postfix(post)
        now = self.clock()
        if self.last_line is None or now - self.last_line >= self.interval_s:
            self.last_line = now
            log.info(self.line(self.frames, self.latest, self.fps()), extra={"progress_line": True})

    def close(self) -> None:
        self.bar.close()
        for h in self._filtered:
            h.removeFilter(_filter)
        self._filtered = []


_filter = _NotOnTerminal()


def _is_tty(stream) -> bool:
    """``stream.isatty()``, false for a closed stream (a handler left by someone else)."""
    try:
        return bool(stream.isatty())
    except ValueError:
        return False
