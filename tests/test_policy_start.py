"""`tools/policy_start.py`: the first step of a bank at the fixed gains, at an untrained
policy's start and at one gain changed (session 18's clipped start on inspection)."""

import json

import pytest

from tests.tools_loader import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("policy_start")


@pytest.mark.parametrize("top, start", [(1.0, 0.7947), (2.0, 1.0)])
def test_the_start_is_clipped_only_where_a_fixed_gain_sits_at_the_range_top(
    tool, tmp_path, top, start
):
    out = tmp_path / "rows.json"
    argv = ["--task", "inspection", "--episodes", "3", "--gain", "1=0.5", "--out", str(out),
            f"task.theta_range=[1e-4,{top}]"]  # fmt: skip
    assert tool.main(argv) == 0
    rows = {r["row"]: r for r in json.loads(out.read_text())["rows"]}
    assert list(rows) == ["fixed gains", "policy start", "theta_1 = 0.5"]
    for barrier in rows["fixed gains"]["gains"]:
        assert barrier == pytest.approx([0.003, 1.0, 0.3], rel=1e-6)
    for barrier in rows["policy start"]["gains"]:  # the head's small weights: ~0.2 %
        assert barrier == pytest.approx([0.003, start, 0.3], rel=0.01)
    for barrier in rows["theta_1 = 0.5"]["gains"]:
        assert barrier == pytest.approx([0.003, 0.5, 0.3], rel=1e-6)
    for r in rows.values():
        assert set(r["qp_failed"]) <= set(r["ended"]) <= {0, 1, 2}


def test_a_gain_level_outside_the_hierarchy_is_refused(tool):
    with pytest.raises(SystemExit, match=r"levels 0\.\.2"):
        tool.main(["--task", "inspection", "--episodes", "2", "--gain", "3=0.5"])
    with pytest.raises(SystemExit, match="--episodes must be >= 1"):
        tool.main(["--task", "inspection", "--episodes", "0"])
    with pytest.raises(SystemExit, match="LEVEL=VALUE"):
        tool.main(["--task", "inspection", "--episodes", "2", "--gain", "x"])
