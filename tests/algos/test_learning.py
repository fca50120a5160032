"""Learning, measured: a short PPO + GRU run on cruise control beats its untrained start."""

import pytest
import torch
from hydra import compose, initialize_config_module

from safe_metarl.algos.common import make_models
from safe_metarl.evaluate import run_bank
from safe_metarl.train import train


@pytest.mark.slow
def test_ppo_gru_improves_return_on_cruise(tmp_path):
    overrides = [
        "total_frames=150_000",
        "eval.episodes=200",
        "progress=false",
        f"run_dir={tmp_path}",
        "logger=none",
        "seed=0",
    ]
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
    torch.manual_seed(int(cfg.seed))
    untrained, _ = make_models(cfg)
    before, _, _ = run_bank(cfg, untrained.eval(), progress=False)
    after = train(cfg)
    assert after["return_mean"] > before["return_mean"] + 10.0, (before, after)
    assert after["qp_failure_rate"] < before["qp_failure_rate"]
