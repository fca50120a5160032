"""`tools/filter_table.py`: the rows of some orders only, merged into the task's JSON."""

import json

import pytest

from tests.tools_loader import load_tool


def test_orders_run_alone_and_merge(tmp_path):
    ft = load_tool("filter_table")
    out = tmp_path / "cruise.json"
    n1 = {"theta": [[1.0, 0.3]], "cv": 0.03}
    one = ft.run("cruise", 2, 2026, n1, "a tune.json", orders=["1"])
    assert sorted(one["rows"]) == ["N=1, margin da", "N=1, margin none"]
    assert all(r["order"] == 1 and r["theta"] == [[1.0, 0.3]] for r in one["rows"].values())
    ft.write(out, one)
    default = ft.run("cruise", 2, 2026, orders=["default"])
    assert sorted(default["rows"]) == ["N=default, margin da", "N=default, margin none"]
    ft.write(out, default)
    merged = json.loads(out.read_text())
    assert len(merged["rows"]) == 4 and merged["n1_gains"] == "a tune.json"
    assert merged["rows"]["N=1, margin none"] == json.loads(
        json.dumps(one["rows"]["N=1, margin none"])
    )
    ft.write(out, ft.run("cruise", 3, 2026, orders=["default"]))  # another bank size: replaced
    assert len(json.loads(out.read_text())["rows"]) == 2
    with pytest.raises(ValueError, match="'default' and/or '1'"):
        ft.run("cruise", 2, 2026, orders=["2"])
