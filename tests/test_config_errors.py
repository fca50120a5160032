"""Wrong input gets a clear message that names the key and says what to do."""

import subprocess
import sys

import pytest
from hydra import compose, initialize_config_module
from hydra.errors import ConfigCompositionException

from safe_metarl.validate import ConfigError, check_config


def _cfg(*overrides, name="config"):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        return compose(config_name=name, overrides=list(overrides))


def test_default_config_and_every_preset_cell_pass():
    for task in (
        "cruise",
        "docking",
        "inspection",
        "docking_adversarial",
        "inspection_adversarial",
    ):
        for backbone in ("lstm", "gru", "mamba2", "mlp"):
            for algo in ("ppo", "sac"):
                check_config(_cfg(f"algo={algo}", f"backbone={backbone}", f"task={task}"))


def test_unknown_group_option_lists_the_valid_ones():
    with pytest.raises(ConfigCompositionException) as e:
        _cfg("backbone=transformer")
    msg = str(e.value)
    assert "backbone" in msg and all(b in msg for b in ("gru", "lstm", "mamba2", "mlp"))


def test_missing_required_value_names_the_key():
    with pytest.raises(ConfigError, match=r"missing required value\(s\): algo\.lr"):
        check_config(_cfg("algo.lr=???"))


@pytest.mark.parametrize(
    "overrides,needle",
    [
        (["backbone=mamba2", "backbone.hidden_size=20"], "backbone.kwargs.headdim=32"),
        (["algo.rollout_len=90", "algo.chunk_len=50"], "multiple of chunk_len"),
        (["algo.burn_in=500"], "algo.burn_in=500"),
        (["algo=sac", "algo.buffer_size=100"], "raise buffer_size"),
        (["task.theta_range=[1.0,0.1]"], "task.theta_range"),
        (["task.fixed_gains.theta=[[1.0,1.0]]"], "iccbf_order + 1 = 3"),
        (["filter.qp=osqp"], "valid choices: batched, clarabel"),
        (["device=cuda:0"], "no CUDA device"),
        (["num_envs=0"], "num_envs must be >= 1"),
        (["algo.noise_period=0"], "algo.noise_period=0 must be >= 1"),
        (["algo=sac", "algo.noise_period=0"], "algo.noise_period must be >= 1"),
        (["algo.max_scale=0.01"], "algo.max_scale=0.01 must exceed algo.init_scale"),
        (["algo.init_scale=[0.1,0.2]"], "algo.init_scale has 2 entries; give one std or 4"),
        (["algo=sac", "algo.anchor_coef=[1,1]"], "algo.anchor_coef has 2 entries; give one weight"),
        (["algo.privileged_critic=maybe"], "algo.privileged_critic must be true or false"),
        (["algo=sac", "algo.lmbda=abc"], "algo.lmbda must be a number, got 'abc'"),
        (["algo.epochs=2.5"], "algo.epochs must be an integer, got 2.5"),
        (["algo.init_scale=-1"], "algo.init_scale must be above the std floor 0.001"),
        (["algo.max_scale=big"], "algo.max_scale must be a number or null"),
        (["eval.compare_fixed=perhaps"], "eval.compare_fixed must be true or false"),
    ],
)
def test_impossible_combination_says_why(overrides, needle):
    if "device=cuda:0" in overrides:
        import torch

        if torch.cuda.is_available():
            pytest.skip("CUDA present")
    with pytest.raises(ConfigError, match="invalid config") as e:
        check_config(_cfg(*overrides))
    assert needle in str(e.value)


def test_train_entry_point_reports_the_config_error_before_building():
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "safe_metarl.train",
            "backbone=mamba2",
            "backbone.hidden_size=20",
            "hydra.run.dir=/tmp/never",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode != 0 and "headdim" in r.stderr


def test_every_cell_of_the_paper_experiment_is_valid():
    import itertools

    for task, algo, backbone in itertools.product(
        ("cruise", "docking", "inspection", "docking_adversarial", "inspection_adversarial"),
        ("ppo", "sac"),
        ("lstm", "gru", "mamba2"),
    ):
        cfg = _cfg("experiment=paper", f"task={task}", f"algo={algo}", f"backbone={backbone}")
        assert cfg.total_frames == 20_000_000 and cfg.eval.episodes == 500
        check_config(cfg)
