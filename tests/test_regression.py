"""Numbers that a structural change must not move.

`tests/data/regression/*.json` hold the `eval.json` files of the entry points as they were
before the "one home per idea" refactor (commit ae61a7c, recorded by
`tools/regression_values.py`): the fixed gains of every task (8 cases and 30 steps in the
default suite; a 50-case bank with full episodes, slow) and `make train`'s run (slow). Each
test re-runs the same command and compares every recorded field (fields added since, listed
in `ADDED`, are new metrics and not compared).
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "regression"

_spec = importlib.util.spec_from_file_location(
    "regression_values", ROOT / "tools" / "regression_values.py"
)
rv = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rv)

#: float fields agree to this relative tolerance: the refactor may reorder a sum, nothing more
RTOL = 1e-9


#: `eval.json` fields added after the recording (session 7: the reference protocol's and the
#: true state's metrics); the recorded fields must not move, these are new
ADDED = {
    "h_safe_rate",
    "h_safe_rate_continuous",
    "qp_failure_steps_mean",
    "violation_steps_total",
    *(f"ref_{m}_{s}" for m in ("success", "safe", "fuel", "tof") for s in ("mean", "defined")),
}


def assert_same(got: dict, want: dict, where: str) -> None:
    fields = set(got) - (ADDED - set(want))
    assert sorted(fields) == sorted(want), f"{where}: fields differ: {fields ^ set(want)}"
    for k, w in want.items():
        g = got[k]
        if isinstance(w, float) and isinstance(g, (int, float)):
            assert math.isclose(g, w, rel_tol=RTOL, abs_tol=1e-12), f"{where}.{k}: {g} != {w}"
        else:
            assert g == w, f"{where}.{k}: {g!r} != {w!r}"


def _want(profile: str) -> dict:
    return json.loads((DATA / f"{profile}.json").read_text())


class TestFixedGainRegression:
    @pytest.mark.parametrize("task", rv.TASKS)
    def test_quick(self, task, tmp_path):
        spec = rv.PROFILES["quick"]
        got = rv.fixed_gain_eval(task, spec["episodes"], spec["extra"], tmp_path / task)
        assert_same(got, _want("quick")[task], task)

    @pytest.mark.slow
    @pytest.mark.parametrize("task", rv.TASKS)
    def test_full_bank(self, task, tmp_path):
        spec = rv.PROFILES["full"]
        got = rv.fixed_gain_eval(task, spec["episodes"], spec["extra"], tmp_path / task)
        assert_same(got, _want("full")[task], task)


@pytest.mark.slow
def test_make_train(tmp_path):
    """`make train`'s run trains and evaluates to the same numbers (threads=1, seed 0)."""
    assert_same(rv.train_eval(tmp_path / "train"), _want("train")["cruise"], "train")


def test_assert_same_catches_a_change():
    want = {"safe_rate": 0.96, "task": "docking", "episodes": 8}
    assert_same(dict(want), want, "same")
    with pytest.raises(AssertionError, match="safe_rate"):
        assert_same({**want, "safe_rate": 0.96 + 1e-6}, want, "moved")
    with pytest.raises(AssertionError, match="fields differ"):
        assert_same({**want, "extra": 1}, want, "extra")
    assert_same({**want, "h_safe_rate": 1.0}, want, "a declared new field")
    with pytest.raises(AssertionError, match="fields differ"):
        assert_same({"task": "docking", "episodes": 8}, want, "a recorded field lost")


def test_recording_one_tasks_entries_keeps_the_others(tmp_path, monkeypatch):
    monkeypatch.setattr(rv, "OUT", tmp_path)
    (tmp_path / "quick.json").write_text(json.dumps({"cruise": {"a": 1}, "docking": {"b": 2}}))
    monkeypatch.setattr(rv, "profile_values", lambda p, tasks: {t: {"new": p} for t in tasks})
    rv.main(["quick", "--tasks", "docking"])
    assert json.loads((tmp_path / "quick.json").read_text()) == {
        "cruise": {"a": 1},
        "docking": {"new": "quick"},
    }
    for bad in (["quick", "--tasks", "nope"], ["quick", "--tasks"], ["train", "--tasks", "cruise"]):
        with pytest.raises(SystemExit, match="--tasks"):
            rv.main(bad)
