"""The Python entry point: filtered envs and the fixed-gain policy without Hydra.

`make_env` builds the environment that training and evaluation build (the scenario, the
`SafetyFilter` with the task's ICCBF orders, gain ranges, nominal control and filter
settings, `InitTracker`, the primers of any recurrent modules) from the packaged YAML
defaults (`safe_metarl/conf/task/<task>.yaml` and `conf/filter/default.yaml` over their
schema defaults, [`load_option`][safe_metarl.algos.settings.load_option]: no Hydra run, so it works in notebooks, tests and inside your own Hydra
app), with keyword overrides applied and checked against the config schema:

    >>> from safe_metarl import make_env, fixed_gain_policy
    >>> env = make_env("docking", num_envs=4, seed=0, noise=False, horizon=100)
    >>> td = env.rollout(100, fixed_gain_policy("docking"))
    >>> td.shape
    torch.Size([4, 100])

Override names (`override_names` lists them for a task):

- a key of `task` (`iccbf_order`, `theta_range`, `cv_range`, `nominal_control`,
  `noise`, `randomize_params`, `fixed_gains`, `init_at_fixed_gains`);
- a key of `filter` (`qp`, `margin`, `slack_weight`, `param_source`, ...);
- a field of the scenario's settings (`dt`, `horizon`, `substeps`, ...) or of its
  reward weights (`w_u`, `w_fail`, ...), by name;
- `settings={...}`, `reward={...}`, `filter={...}`: several at once (and the way to
  say which one a name means if two places have it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from importlib import resources
from typing import Any

from omegaconf import DictConfig, OmegaConf

from safe_metarl.algos import settings as schema

#: keyword arguments of `make_env` that are no override
_NESTED = ("settings", "reward", "filter")


def _task_preset(task: str) -> DictConfig:
    """`conf/preset/task/<task>.yaml` (with the presets it lists as defaults): the
    `task` and `filter` keys training's composition applies for `task`."""
    path = resources.files("safe_metarl.conf").joinpath("preset", "task", f"{task}.yaml")
    if not path.is_file():
        return OmegaConf.create({})
    with resources.as_file(path) as p:
        node = OmegaConf.load(p)
    out = OmegaConf.create({})
    for parent in node.get("defaults", []) or []:
        if isinstance(parent, str) and parent != "_self_":
            out = OmegaConf.merge(out, _task_preset(parent))
    body = {k: node[k] for k in ("task", "filter") if k in node}
    return OmegaConf.merge(out, body)


def override_names(task: str) -> dict[str, str]:
    """Override name -> the config key it sets, for `make_env` on `task`.

    A name two places share (none today) is left out: pass it inside `settings={...}`,
    `reward={...}` or `filter={...}`.
    """
    from safe_metarl.validate import task_schema

    fields, _, errs = task_schema(task)
    if errs:
        from safe_metarl.errors import ConfigError

        raise ConfigError(errs)
    paths: dict[str, list[str]] = {}
    for k in fields:
        if k not in ("name", "settings", "reward"):
            paths.setdefault(k, []).append(f"task.{k}")
    for k in schema.hints(schema.FilterConfig):
        paths.setdefault(k, []).append(f"filter.{k}")
    for node in ("settings", "reward"):
        for k in fields[node].fields:
            paths.setdefault(k, []).append(f"task.{node}.{k}")
    return {k: v[0] for k, v in sorted(paths.items()) if len(v) == 1}


def env_config(task: str = "cruise", **overrides: Any) -> DictConfig:
    """The `task` and `filter` config training composes for `task`, overridden.

    Args:
        task: a task name (`safe_metarl.envs.task_names()`).
        **overrides: see the module docstring; unknown names raise a `ValueError`
            listing the valid ones, and values are checked against the config schema
            (`safe_metarl.validate.ConfigError`, a `ValueError`, naming the key).

    Returns:
        `{"task": ..., "filter": ..., "device": "cpu", "algo": {...}}`, what
        `safe_metarl.algos.common.make_env` reads.
    """
    return _config(task, overrides)


def _config(task: str, overrides: Mapping[str, Any], fixed_gains: bool = False) -> DictConfig:
    from safe_metarl.envs import get_task
    from safe_metarl.validate import check_env_config

    get_task(task)  # unknown task: a ValueError with the valid choices
    names = override_names(task)
    preset = _task_preset(task)
    cfg = OmegaConf.create(
        {
            "task": OmegaConf.merge(schema.load_option("task", task), preset.get("task", {})),
            "filter": OmegaConf.merge(
                schema.load_option("filter", "default"), preset.get("filter", {})
            ),
            "device": "cpu",
            "algo": {"privileged_critic": False},
        }
    )
    dotted: dict[str, Any] = {}
    for name, value in overrides.items():
        if name in _NESTED:
            if not isinstance(value, Mapping):
                raise ValueError(f"{name}= takes a mapping of its keys, got {value!r}")
            prefix = "filter" if name == "filter" else f"task.{name}"
            dotted.update({f"{prefix}.{k}": v for k, v in value.items()})
        elif name in names:
            dotted[names[name]] = value
        else:
            raise ValueError(
                f"make_env({task!r}): unknown override {name!r}; valid: "
                f"{', '.join([*names, *_NESTED])}"
            )
    for key, value in dotted.items():
        if isinstance(value, tuple):
            value = list(value)
        OmegaConf.update(cfg, key, value, merge=False, force_add=True)
    if fixed_gains:
        cfg.policy = "fixed"  # check_env_config then checks the fixed gains' shape too
    check_env_config(cfg)
    return cfg


def make_env(
    task: str = "cruise",
    num_envs: int = 1,
    seed: int = 0,
    *,
    device: str = "cpu",
    modules: Sequence = (),
    critic_observation: bool = False,
    **overrides: Any,
):
    """The filtered env of `task`, built as `train` builds it.

    Args:
        task: a task name (`safe_metarl.envs.task_names()`).
        num_envs: batch size (`batch_size=(num_envs,)`).
        seed: seed of the env's generator (initial states, hidden parameters, noise).
        device: torch device of the env.
        modules: policy/critic modules whose recurrent-state primers to append (e.g.
            the actor of `safe_metarl.modules.make_actor_critic`).
        critic_observation: also emit `"critic_observation"` (the privileged
            critic's input: true state, hidden parameters, time left).
        **overrides: config overrides (module docstring; `override_names`).

    Returns:
        A `FilteredEnv` (a `TransformedEnv`): scenario -> `SafetyFilter` ->
        `InitTracker` (-> primers).
    """
    from safe_metarl.algos.common import make_env as build

    cfg = env_config(task, **overrides)
    cfg.device = str(device)
    cfg.algo.privileged_critic = bool(critic_observation)
    return build(cfg, int(num_envs), int(seed), modules=tuple(modules))


def fixed_gain_policy(task: str = "cruise", **overrides: Any):
    """The fixed-gain baseline as a TorchRL policy: writes the action that decodes to
    `task.fixed_gains` (zero nominal thrust where the action has one) for every env.

    Pass the overrides given to `make_env` (the orders and gain ranges fix the action
    layout); `fixed_gains={"theta": [[...], ...], "cv": ...}` sets other gains. Works with
    `env.rollout(n, policy)` and a `Collector`; move it with `.to(device)`.
    """
    from safe_metarl.algos.common import fixed_gain_action
    from safe_metarl.evaluation.rollout import FixedGainPolicy

    cfg = _config(task, overrides, fixed_gains=True)
    return FixedGainPolicy(fixed_gain_action(cfg))
