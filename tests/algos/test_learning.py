"""Learning, measured: short PPO runs (GRU, LSTM, Mamba2) on cruise control beat their start.

The untrained policy starts at the centre of the gain ranges with wide exploration
(``init_scale=0.5``); sampled that way, most episodes end in an infeasible QP. Both
policies are scored the same way, sampling actions as in training, on the same bank.
"""

import pytest
import torch
from hydra import compose, initialize_config_module

from safe_metarl.algos.common import make_models
from safe_metarl.evaluation.rollout import run_bank
from safe_metarl.train import train


@pytest.mark.slow
@pytest.mark.timeout(1800)
@pytest.mark.parametrize("backbone", ["gru", "lstm", "mamba2"])
def test_ppo_improves_return_on_cruise_without_nans(tmp_path, backbone):
    overrides = [
        "total_frames=100_000",
        "eval.episodes=200",
        "progress=false",
        f"run_dir={tmp_path}",
        "logger=csv",
        "seed=0",
        f"backbone={backbone}",
        "task.init_at_fixed_gains=false",
        "algo.init_scale=0.5",
        "algo.lr=3e-4",
        "algo.lr_schedule=constant",
        "algo.lmbda=0.95",
    ]
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
    torch.manual_seed(int(cfg.seed))
    untrained, _ = make_models(cfg)
    before, _, _ = run_bank(cfg, untrained, progress=False, deterministic=False)
    train(cfg)
    from safe_metarl.evaluate import load_run

    _, actor = load_run(tmp_path)
    assert all(torch.isfinite(p).all() for p in actor.parameters())
    for name in ("loss/objective", "loss/critic", "loss/entropy"):
        f = tmp_path / "logs" / "scalars" / f"{name}.csv"
        if f.exists():
            vals = [float(r.split(",")[1]) for r in f.read_text().split()]
            assert vals and all(v == v and abs(v) != float("inf") for v in vals), name
    after, _, _ = run_bank(cfg, actor, progress=False, deterministic=False)
    print(
        f"{backbone}: stochastic return {before['return_mean']:.2f} -> {after['return_mean']:.2f}, "
        f"QP failures {before['qp_failure_rate']:.3f} -> {after['qp_failure_rate']:.3f}"
    )
    assert after["return_mean"] > before["return_mean"] + 10.0, (before, after)
    assert after["qp_failure_rate"] < before["qp_failure_rate"]
