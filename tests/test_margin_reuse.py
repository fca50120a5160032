"""tools/margin_reuse.py: the probe of one margin expansion per policy step (tiny, cruise)."""

import json

from tests.tools_loader import load_tool


def test_reused_bound_on_cruise_is_the_substep_margin_within_one_percent(tmp_path):
    tool = load_tool("margin_reuse")
    out = tmp_path / "r.json"
    argv = ["--task", "cruise", "--episodes", "6", "--steps", "4", "--every", "2",
            "--out", str(out), "filter.substeps=4"]  # fmt: skip
    assert tool.main(argv) == 0
    res = json.loads(out.read_text())
    assert res["substeps"] == 4 and [r["step"] for r in res["rows"]] == [0, 2]
    for r in res["rows"]:
        assert r["episodes"] == 6 and r["certified_substep"] == r["certified_reused"] == 6
        assert r["infeasible_substep"] == r["infeasible_reused"] == 0
        # cruise's hierarchy is nearly affine over either box: the larger box costs < 1 %
        assert 1.0 <= r["nu_ratio_median"] <= r["nu_ratio_max"] < 1.01
    assert res["total"] == {"episodes": 12, "infeasible_substep": 0, "infeasible_reused": 0}
