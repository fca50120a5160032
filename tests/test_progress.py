"""Progress output: a bar in a terminal, a log line at most every `interval_s` elsewhere."""

import io
import logging

import pytest

from safe_metarl import progress as progress_mod
from safe_metarl.progress import TrainingProgress, format_duration


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _lines(caplog):
    return [r.getMessage() for r in caplog.records if getattr(r, "progress_line", False)]


class TestTrainingProgress:
    def test_lines_at_most_every_interval_with_the_numbers(self, caplog):
        clock = FakeClock()
        caplog.set_level(logging.INFO, logger="safe_metarl.train")
        p = TrainingProgress(total=1200, enabled=True, interval_s=30.0, clock=clock)
        assert p.bar.disable  # pytest's output is not a terminal: no bar, lines instead
        for t, frames, m in [
            (5.0, 120, {"time/fps": 24.0}),
            (10.0, 240, {"train/return": -3.25, "train/safe_rate": 0.5}),
            (35.0, 360, {}),
            (60.0, 480, {}),
            (64.0, 600, {"train/return": -1.0, "train/safe_rate": 1.0}),
        ]:
            clock.t = t
            p.update(frames, m)
        p.close()
        lines = _lines(caplog)
        # t = 5 (first batch), t = 35 (30 s later); t = 60 and 64 are within 30 s of 35
        assert lines == [
            "frames 120/1,200 (10%) | 24 fps | ETA 45s",
            "frames 360/1,200 (30%) | 10 fps | return -3.25 | safe 50% | ETA 1m22s",
        ]

    def test_the_bar_keeps_lines_off_the_terminal_but_not_off_the_log_file(self, monkeypatch):
        class Tty(io.StringIO):
            def isatty(self):
                return True

        monkeypatch.setattr(progress_mod, "interactive", lambda: True)
        tty, file = Tty(), io.StringIO()
        handlers = [logging.StreamHandler(tty), logging.StreamHandler(file)]
        root = logging.getLogger()
        for h in handlers:
            root.addHandler(h)
        old = progress_mod.log.level
        progress_mod.log.setLevel(logging.INFO)
        try:
            p = TrainingProgress(total=100, enabled=True, interval_s=0.0, bar_file=io.StringIO())
            assert not p.bar.disable
            p.update(50, {"train/return": 1.0})
            p.close()
            progress_mod.log.info("after the bar")  # the filter goes with the bar
        finally:
            for h in handlers:
                root.removeHandler(h)
            progress_mod.log.setLevel(old)
        assert "frames 50/100" in file.getvalue() and "frames 50/100" not in tty.getvalue()
        assert "after the bar" in tty.getvalue()


@pytest.mark.parametrize(
    ("seconds", "text"), [(0, "0s"), (9.4, "9s"), (232, "3m52s"), (3725, "1h02m")]
)
def test_format_duration(seconds, text):
    assert format_duration(seconds) == text
