"""The learning goal on cruise control: PPO and SAC with a GRU against the fixed gains.

Each runs the documented command (the task's presets, ``seed=0``) and is scored on the
500-case evaluation bank together with the fixed-gain baseline on the same cases and the
same noise (``eval.compare_fixed``): the learned policy must be at least 98 % safe and use
less fuel than the fixed gains by a paired difference at least three standard errors
below zero. About 6 min (PPO, 600k frames) and 8 min (SAC, 200k frames) on 2 CPU cores.
"""

import pytest
from hydra import compose, initialize_config_module

from safe_metarl.train import train


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_gru_beats_the_fixed_gains_on_cruise(tmp_path, algo):
    overrides = [f"algo={algo}", "backbone=gru", "task=cruise", "seed=0", "progress=false"]
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(config_name="config", overrides=[*overrides, f"run_dir={tmp_path}"])
    assert cfg.eval.episodes == 500 and cfg.eval.compare_fixed
    s = train(cfg)
    d, se = s["vs_fixed_fuel_diff_mean"], s["vs_fixed_fuel_diff_se"]
    print(
        f"{algo}+gru: fuel {s['fuel_mean']:.4f} (fixed {s['vs_fixed_fuel_mean']:.4f}), "
        f"paired {d:+.4f} ± {se:.4f}, safe {s['safe_rate']:.3f}, {s['frames']} frames, "
        f"{s['train_seconds']:.0f} s"
    )
    assert s["safe_rate"] >= 0.98, s
    assert s["fuel_mean"] < s["vs_fixed_fuel_mean"], s
    assert d < -3 * se, s
