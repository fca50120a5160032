"""`tools/coast_after_coverage.py`: an inspection policy whose action a rule replaces once every
surface point is inspected."""

import json

import pytest
import torch
from hydra import compose, initialize_config_module
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from safe_metarl.train import train
from tests.tiny import TINY
from tests.tools_loader import load_tool


@pytest.fixture(scope="module")
def tool():
    return load_tool("coast_after_coverage")


def test_the_rule_zeroes_the_nominal_thrust_of_covered_envs_only(tool):
    policy = TensorDictModule(
        lambda obs: torch.full((obs.shape[0], 9), 0.5), ["observation"], ["action"]
    )
    coast = tool.AfterCoverage(policy, n_points=100, control_dim=3)
    td = TensorDict(
        {"observation": torch.zeros(3, 11), "points_inspected": torch.tensor([[100], [99], [100]])},
        [3],
    )
    a = coast(td).get("action")
    assert torch.equal(a[1], torch.full((9,), 0.5))  # not yet covered: the policy's action
    for i in (0, 2):
        assert torch.equal(a[i, :6], torch.full((6,), 0.5))  # the gains are kept
        assert torch.equal(a[i, 6:], torch.zeros(3))
    with pytest.raises(ValueError, match="n_points"):
        tool.AfterCoverage(policy, n_points=0, control_dim=3)


def test_the_fixed_rule_hands_covered_envs_the_given_action(tool):
    policy = TensorDictModule(
        lambda obs: torch.full((obs.shape[0], 9), 0.5), ["observation"], ["action"]
    )
    fixed = torch.linspace(-0.4, 0.4, 9)
    then = tool.AfterCoverage(policy, n_points=100, control_dim=3, action=fixed)
    td = TensorDict(
        {"observation": torch.zeros(2, 11), "points_inspected": torch.tensor([[3], [100]])}, [2]
    )
    a = then(td).get("action")
    assert torch.equal(a[0], torch.full((9,), 0.5)) and torch.equal(a[1], fixed)
    wrong = tool.AfterCoverage(policy, n_points=100, control_dim=3, action=torch.zeros(4))
    with pytest.raises(ValueError, match="shape"):
        wrong(td)


def _tiny_run(run_dir, *overrides, horizon: int, episodes: int) -> None:
    """Train a tiny run (`TINY` plus `overrides`) into `run_dir`."""
    over = [*TINY, *overrides, f"task.settings.horizon={horizon}", f"eval.episodes={episodes}"]
    over += [f"run_dir={run_dir}", "logger=none"]
    with initialize_config_module("safe_metarl.conf", version_base=None):
        train(compose("config", overrides=over))


def test_on_a_tiny_run_uncovered_episodes_match_its_evaluation(tool, tmp_path):
    inspection = ("task=inspection", "filter.margin=none", "filter.substeps=1")
    _tiny_run(tmp_path / "run", *inspection, horizon=6, episodes=2)
    plain = json.loads((tmp_path / "run" / "eval.json").read_text())
    assert plain["completion_rate"] < 1.0  # 6 steps cover a few points: the rule never acts
    for then in ("coast", "fixed"):
        out = tmp_path / then
        res = tool.main(
            [str(tmp_path / "run"), "--out", str(out), "--fixed-cache", "", "--then", then]
        )
        written = json.loads((out / "eval.json").read_text())
        assert written["policy_rule"] == tool.RULES[then] and (out / "eval_episodes.npz").exists()
        for k in ("fuel_mean", "fuel_std", "completion_rate", "safe_rate", "return_mean"):
            assert res[k] == pytest.approx(plain[k], rel=1e-12), (then, k)
        assert "vs_fixed_fuel_diff_mean" in written


def test_refuses_a_task_without_surface_points(tool, tmp_path):
    _tiny_run(tmp_path, horizon=4, episodes=1)
    with pytest.raises(ValueError, match="no surface points"):
        tool.main([str(tmp_path), "--out", str(tmp_path / "c")])
