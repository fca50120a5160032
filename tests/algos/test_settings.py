"""The config schema: the dataclasses are the defaults, the packaged YAML files the deltas."""

import dataclasses
from importlib import resources

import pytest
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from safe_metarl.algos import settings as schema

#: group -> the schema node its files start from (`algo` files: one node per algorithm)
GROUPS = {
    "algo": None,
    "backbone": "backbone",
    "task": "task",
    "filter": "filter",
    "logger": "logger",
}


def _files():
    conf = resources.files("safe_metarl.conf")
    for group in GROUPS:
        for f in sorted(conf.joinpath(group).iterdir()):
            if f.name.endswith(".yaml"):
                yield group, f.name[:-5]


def _node(group, option):
    return f"schema/{group}/{option}" if GROUPS[group] is None else f"schema/{group}"


@pytest.mark.parametrize("group, option", list(_files()))
def test_every_packaged_file_holds_only_deltas_over_its_schema_node(group, option):
    path = resources.files("safe_metarl.conf").joinpath(group, f"{option}.yaml")
    raw = OmegaConf.to_container(OmegaConf.load(str(path)))
    node_path = _node(group, option)
    assert raw.pop("defaults") == [f"/{node_path}@_here_", "_self_"]
    node = schema.schema_nodes()[node_path]
    for k, v in raw.items():
        assert k in node, f"{group}/{option}.yaml: {k} is no field of {node_path}"
        if k not in ("name", "backend"):  # the file's identity is always stated
            assert v != node[k], f"{group}/{option}.yaml restates the default {k}={v!r}"
    loaded = OmegaConf.to_container(schema.load_option(group, option))
    assert loaded == {**node, **raw}


def test_composition_starts_from_the_dataclass_defaults():
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        # a pair without an algo x task preset (conf/preset/algo_task/)
        cfg = compose("config", overrides=["algo=sac", "task=docking_adversarial", "logger=none"])
    sac = schema.SACSettings()
    assert cfg.algo.batch_size == sac.batch_size and cfg.algo.lmbda == sac.lmbda
    assert cfg.algo.init_scale == 0.3 != schema.ModelOptions().init_scale  # a SAC delta
    assert dict(cfg.eval) == schema.defaults(schema.EvalConfig)
    assert cfg.logger.mode == schema.LoggerConfig().mode  # no longer a fallback in code
    assert cfg.seed == schema.RunConfig().seed and cfg.threads == schema.RunConfig().threads


def test_settings_from_cfg_fills_defaults_and_builds_nested_dataclasses():
    t = schema.settings_from_cfg(
        schema.TaskConfig, {"name": "docking", "fixed_gains": {"theta": [[1, 0.3, 0.3]]}}, "task"
    )
    assert isinstance(t.fixed_gains, schema.FixedGains)
    assert t.fixed_gains.theta == [[1, 0.3, 0.3]] and t.fixed_gains.cv is None
    assert t.theta_range == [0.01, 10.0]  # the dataclass default
    with pytest.raises(ValueError, match=r"task\.fixed_gains\.cv must be a number or null"):
        schema.settings_from_cfg(schema.TaskConfig, {"fixed_gains": {"cv": "x"}}, "task")


def test_the_algorithms_share_their_sequence_settings():
    shared = {f.name for f in dataclasses.fields(schema.SequenceSettings)}
    for cls in schema.ALGO_SETTINGS.values():
        assert shared <= {f.name for f in dataclasses.fields(cls)}


def test_load_option_names_a_missing_file():
    with pytest.raises(ValueError, match="no config algo=ppx"):
        schema.load_option("algo", "ppx")
