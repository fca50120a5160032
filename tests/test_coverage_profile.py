"""`tools/coverage_profile.py`: coverage and cumulative delta-v of a policy beside the fixed
gains, at chosen times, on a cut bank."""

import pytest
from hydra import compose, initialize_config_module

from safe_metarl.train import train
from tests.tiny import TINY
from tests.tools_loader import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("coverage_profile")


def test_profile_of_a_tiny_inspection_run(tool, tmp_path, capsys):
    over = [*TINY, "task=inspection", "filter.margin=none", "filter.substeps=1"]
    over += ["task.settings.horizon=6", "eval.episodes=2", f"run_dir={tmp_path}", "logger=none"]
    with initialize_config_module("safe_metarl.conf", version_base=None):
        train(compose("config", overrides=over))
    res = tool.main([str(tmp_path), "--episodes", "3", "--horizon", "5", "--times", "1,3,5"])
    table = capsys.readouterr().out
    assert "| time (s) | 10 | 30 | 50 |" in table and "fixed: coverage" in table
    assert "fixed: every point inspected in" in table
    for name in ("policy", "fixed"):
        r = res[name]
        assert r["times"] == [1, 3, 5]
        assert all(0.0 <= c <= 1.0 for c in r["coverage"])
        assert r["coverage"] == sorted(r["coverage"]) and r["dv"] == sorted(r["dv"])
        if r["safe_rate"] == 1.0:  # full episodes: the last delta-v is the bank's fuel
            assert r["dv"][-1] == pytest.approx(r["fuel_mean"], rel=1e-9)
        assert 0.0 <= r["full_coverage_rate"] <= 1.0 and 0.0 <= r["dv_after_full_share"] <= 1.0
    with pytest.raises(ValueError, match="outside"):
        tool.main([str(tmp_path), "--episodes", "2", "--horizon", "3", "--times", "4"])


def test_delta_v_after_full_coverage(tool):
    import torch

    cov = torch.tensor([[1.0, 2.0, 4.0, 4.0], [1.0, 1.0, 2.0, 3.0]])  # case 0 full at step 3
    dv = torch.tensor([[0.5, 1.0, 1.5, 4.0], [1.0, 2.0, 3.0, 4.0]])
    r = tool.after_full_coverage(cov, dv, n_points=4, dt=10.0)
    assert r["full_coverage_rate"] == 0.5
    assert r["full_coverage_time_s"] == [30.0, None]
    assert r["dv_after_full"] == pytest.approx((4.0 - 1.5) / 2)  # 0 for the other case
    assert r["dv_after_full_share"] == pytest.approx(2.5 / 8.0)
    none = tool.after_full_coverage(cov, torch.zeros_like(dv), n_points=9, dt=10.0)
    assert none["full_coverage_rate"] == 0.0 and none["dv_after_full_share"] == 0.0
