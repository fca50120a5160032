"""Wrong input gets a clear message that names the key and says what to do."""

import re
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


def test_train_entry_point_reports_the_config_error_before_building(tmp_path):
    """In a fresh process: one line on stderr, no traceback, exit status 2, nothing built."""
    run = tmp_path / "run"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "safe_metarl.train",
            "backbone=mamba2",
            "backbone.hidden_size=20",
            f"hydra.run.dir={run}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: invalid config: backbone=mamba2")
    assert "headdim" in lines[0] and "Traceback" not in r.stderr
    assert not (run / "config.yaml").exists() and not (run / "checkpoint.pt").exists()


# ------------------------------------------------------------------- strict config (schema)
@pytest.mark.parametrize(
    "overrides,needles",
    [
        (["+algo.learning_rate=1e-3"], ["algo.learning_rate is not an option of algo=ppo", "lr,"]),
        (["algo=sac", "+algo.learnig_rate=1"], ["algo.learnig_rate is not an option of algo=sac"]),
        (["+task.settings.horizn=5"], ["task.settings.horizn", "valid keys: dt, horizon"]),
        (["+task.reward.w_x=1"], ["task.reward.w_x", "w_u"]),
        (["+filter.margn=da"], ["filter.margn is not an option of filter", "margin"]),
        (["+backbone.kwargs.d_stat=4", "backbone=mamba2"], ["backbone.kwargs.d_stat", "d_state"]),
        (["+eval.episode=3"], ["eval.episode is not an option of eval", "episodes"]),
        (["+sed=3"], ["sed is not an option of the root config", "seed"]),
        (["seed=1.5"], ["seed must be an integer, got 1.5"]),
        (["total_frames=8k"], ["total_frames must be an integer, got '8k'", "8000"]),
        (["num_envs=2.0"], ["num_envs must be an integer, got 2.0"]),
        (["progress=maybe"], ["progress must be true or false, got 'maybe'"]),
        (["task.settings.horizon=abc"], ["task.settings.horizon must be an integer or null"]),
        (["filter.margin=DA"], ["filter.margin='DA'; valid choices: da, none"]),
        (
            ["filter.state_source=true"],
            ["valid choices: measured, true", "filter.state_source='true'"],
        ),
        (["filter.robust=-1"], ["filter.robust must be >= 0"]),
        (["task=docking", "task.settings.success=capture"], ["task.settings.success", "dock"]),
        (["task.settings.qp_failure=ignore"], ["task.settings.qp_failure", "continue"]),
        (["logger=wandb", "logger.mode=onlin"], ["logger.mode='onlin'; valid choices: offline"]),
        (
            ["task=inspection", "task.iccbf_order=[2,2]"],
            ["task.iccbf_order=[2, 2] has 2 entries", "3 barrier(s)"],
        ),
        (["task=docking", "task.iccbf_order=[2,2,1]"], ["has 3 entries but task=docking has 1"]),
        (["task.iccbf_order=two"], ["task.iccbf_order must be an integer or a list of integers"]),
    ],
)
def test_strict_config_names_the_key_and_the_valid_keys(overrides, needles):
    with pytest.raises(ConfigError) as e:
        check_config(_cfg(*overrides))
    assert len(e.value.errors) == 1, e.value.errors
    (line,) = e.value.lines()
    for needle in needles:
        assert needle in line


def test_evaluate_policy_choice_lists_the_choices():
    with pytest.raises(ConfigError, match="policy='random'; valid choices: fixed, learned"):
        check_config(_cfg("policy=random", name="evaluate"), training=False)
    with pytest.raises(ConfigError, match="policy=learned needs run_dir=DIR"):
        check_config(_cfg(name="evaluate"), training=False)
    check_config(_cfg("policy=fixed", name="evaluate"), training=False)


def test_per_barrier_iccbf_orders_pass_and_set_the_action_layout():
    from safe_metarl.algos.common import action_dim

    rows = "[[1e-3,0.4,0.4],[1e-3,0.4,0.4],[1e-3,0.4]]"
    cfg = _cfg("task=inspection", "task.iccbf_order=[2,2,1]", f"task.fixed_gains.theta={rows}")
    check_config(cfg)
    assert action_dim(cfg) == 3 + 3 + 2 + 3  # gains per barrier, then the nominal thrust
    # the fixed gains must follow the orders where they are read, and only there
    with pytest.raises(ConfigError, match=r"iccbf_order \+ 1 = \[3, 3, 2\]"):
        check_config(_cfg("task=inspection", "task.iccbf_order=[2,2,1]"))
    off = ["task.init_at_fixed_gains=false", "eval.compare_fixed=false"]
    check_config(_cfg("task=inspection", "task.iccbf_order=[2,2,1]", *off))


def test_fixed_gains_at_the_edge_of_their_range_cannot_be_the_policys_start():
    # session 18: inspection's theta_1 = 1.0 at the top of [1e-4, 1] started every policy
    # clipped at 0.794, which fails 5 of the 500 bank cases' first QP
    with pytest.raises(
        ConfigError,
        match=r"task.fixed_gains \[1.0, 1.0, 1.0\] lie at or beyond "
        r"the edge of task.theta_range \[0.0001, 1.0\].*about \[0.0001, 1.27\]",
    ):
        check_config(_cfg("task=inspection", "task.theta_range=[1e-4,1.0]"))
    with pytest.raises(ConfigError, match=r"task.fixed_gains \[0.01\] .* task.cv_range"):
        check_config(_cfg("task=cruise", "task.fixed_gains.cv=0.01", "task.cv_range=[0.01,10]"))
    # not the start: nothing to refuse (and evaluate reads old runs' configs as they are)
    check_config(_cfg("task=inspection", "task.theta_range=[1e-4,1.0]",
                      "task.init_at_fixed_gains=false"))  # fmt: skip
    check_config(
        _cfg("task=inspection", "task.theta_range=[1e-4,1.0]", "policy=fixed", name="evaluate"),
        training=False,
    )


def test_a_key_of_the_other_algorithm_is_a_note_not_an_error():
    notes = check_config(_cfg("algo=sac", "+algo.rollout_len=40"))
    assert notes == ["note: algo.rollout_len is an option of algo=ppo; algo=sac ignores it"]
    assert check_config(_cfg()) == []


def test_every_packaged_yaml_key_is_declared_in_the_schema():
    """A key added to a packaged YAML file needs its field in the schema
    (safe_metarl/algos/settings.py, or the algorithm / scenario dataclass)."""
    from safe_metarl.validate import schema_errors

    for task in (
        "cruise",
        "docking",
        "inspection",
        "docking_adversarial",
        "inspection_adversarial",
    ):
        for algo in ("ppo", "sac"):
            assert schema_errors(_cfg(f"task={task}", f"algo={algo}", "backbone=mamba2")) == []
        assert schema_errors(_cfg(f"task={task}", name="evaluate"), training=False) == []
    for logger in ("csv", "tensorboard", "wandb", "none"):
        assert schema_errors(_cfg(f"logger={logger}")) == []


def test_total_frames_rounding_is_stated():
    from safe_metarl.algos.ppo import RecurrentPPO
    from safe_metarl.validate import budget_note
    from tests.tiny import TINY

    cfg = _cfg(*TINY, "total_frames=130")  # 3 envs x 40 steps = 120 frames per iteration
    algo = RecurrentPPO.from_config(cfg)
    assert algo.total_frames == 240
    note = budget_note(cfg, algo.total_frames, algo.frames_per_batch)
    assert "total_frames=130" in note and "training 240 frames (2 iterations)" in note
    assert "num_envs * algo.rollout_len = 120" in note
    assert budget_note(_cfg(*TINY), 120, 120) is None


# --------------------------------------------------------- entry points: one line, status 2
def _run_main(module, argv, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["prog", *argv])
    with pytest.raises(SystemExit) as e:
        module.main()
    return e.value.code, capsys.readouterr().err


@pytest.mark.parametrize(
    "entry,argv,needle",
    [
        ("train", ["+algo.learning_rate=1e-3"], "algo.learning_rate is not an option"),
        ("train", ["seed=1.5"], "seed must be an integer, got 1.5"),
        ("train", ["total_frames=8k"], "total_frames must be an integer, got '8k'"),
        ("train", ["task=inspection", "task.iccbf_order=[2,2]"], "task.iccbf_order=[2, 2]"),
        ("evaluate", ["policy=random"], "policy='random'; valid choices: fixed, learned"),
        ("evaluate", ["run_dir_in=/nonexistent"], "run_dir=/nonexistent is not a training run"),
    ],
)
def test_hydra_entry_points_print_one_line_and_exit_2(
    entry, argv, needle, tmp_path, monkeypatch, capsys
):
    import importlib

    module = importlib.import_module(f"safe_metarl.{entry}")
    run = tmp_path / "run"
    code, err = _run_main(module, [*argv, f"hydra.run.dir={run}"], monkeypatch, capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], err
    assert not (run / "config.yaml").exists() and not (run / "checkpoint.pt").exists()
    assert not (run / "eval.json").exists()


def test_bench_choice_errors_list_the_choices(capsys):
    from safe_metarl.bench.cli import main

    for argv, needle in (
        (["env", "--tasks", "dockin"], "--tasks: unknown tasks ['dockin']; valid choices: cruise"),
        (["inference", "--backbones", "rnn"], "unknown backbones ['rnn']; valid choices: gru"),
        (["env", "--backends", "osqp"], "unknown QP backends ['osqp']; valid choices: batched"),
    ):
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and needle in err[0], err


def test_report_usage_errors_exit_2(capsys, tmp_path):
    from safe_metarl.report import main

    with pytest.raises(SystemExit) as e:
        main([str(tmp_path), "--trajectories", "0"])
    assert e.value.code == 2 and "--trajectories must be >= 1" in capsys.readouterr().err


def test_every_cell_of_the_paper_experiment_is_valid():
    import itertools

    from safe_metarl.envs.registry import task_names

    for task, algo, backbone in itertools.product(
        task_names(),  # the tasks `experiment=paper` sweeps (`${tasks:}`)
        ("ppo", "sac"),
        ("lstm", "gru", "mamba2"),
    ):
        cfg = _cfg("experiment=paper", f"task={task}", f"algo={algo}", f"backbone={backbone}")
        assert cfg.total_frames == 20_000_000 and cfg.eval.episodes == 500
        check_config(cfg)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("filter.substeps=0", "filter.substeps must be an int >= 1"),
        ("filter.margin_reuse=0", "filter.margin_reuse must be an int >= 1"),
        ("task.infimum_smoothing=-1.0", "task.infimum_smoothing must be >= 0"),
    ],
)
def test_filter_options_of_the_papers_filter_are_checked(override, message):
    from hydra import compose, initialize_config_module

    from safe_metarl.validate import ConfigError, check_config

    with initialize_config_module("safe_metarl.conf", version_base=None):
        cfg = compose("config", overrides=["task=docking", *override.split()])
    with pytest.raises(ConfigError, match=re.escape(message)):
        check_config(cfg)


def test_margin_reuse_not_in_effect_is_noted():
    from hydra import compose, initialize_config_module

    from safe_metarl.validate import check_config

    with initialize_config_module("safe_metarl.conf", version_base=None):
        reuse = ["task=inspection", "filter.margin_reuse=5"]
        robust = compose("config", overrides=[*reuse, "filter.robust=1"])
        plain = compose("config", overrides=reuse)
    assert any("margin_reuse=5 does not apply" in n for n in check_config(robust))
    assert not any("margin_reuse" in n for n in check_config(plain))


def test_tune_rule_is_a_config_error():
    from hydra import compose, initialize_config_module

    from safe_metarl.tune import tune
    from safe_metarl.validate import ConfigError

    with initialize_config_module("safe_metarl.conf", version_base=None):
        cfg = compose("tune", overrides=["task=cruise", "tune.rule=cheapest", "output_dir=/tmp/x"])
    with pytest.raises(ConfigError, match=r"tune.rule must be one of \['fuel', 'completion'\]"):
        tune(cfg)
