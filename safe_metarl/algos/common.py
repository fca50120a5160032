"""Builders shared by the training loops and entry points: config in, components out.

This is the one place that turns a Hydra config into TorchRL components (env + safety
filter + init tracker + recurrent primers, actor and critic, logger), so `train`,
`evaluate` and every algorithm build them identically.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from collections.abc import Mapping
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf, open_dict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.modules.utils import get_primers_from_module

from safe_metarl import keys
from safe_metarl.algos.settings import (
    LOGGER_PACKAGES,
    BackboneConfig,
    FilterConfig,
    ModelOptions,
    TaskConfig,
    settings_from_cfg,
)
from safe_metarl.envs import get_task
from safe_metarl.envs.base import SafeControlEnv
from safe_metarl.envs.filtered import FilteredEnv
from safe_metarl.errors import ConfigError
from safe_metarl.modules.backbones import make_actor_critic
from safe_metarl.modules.registry import recurrent_state_keys
from safe_metarl.transforms.safety_filter import GainCodec, SafetyFilter


def _as_dict(cfg) -> dict:
    if cfg is None:
        return {}
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)
    return dict(cfg)


# ----------------------------------------------------------------- typed settings, once
def task_config(task_cfg) -> TaskConfig:
    """`task.*` as a typed [`TaskConfig`][safe_metarl.algos.settings.TaskConfig] (defaults
    from the dataclass; a `TaskConfig` passes through)."""
    if isinstance(task_cfg, TaskConfig):
        return task_cfg
    return settings_from_cfg(TaskConfig, task_cfg, prefix="task")


def filter_config(filter_cfg) -> FilterConfig:
    """`filter.*` as a typed [`FilterConfig`][safe_metarl.algos.settings.FilterConfig]."""
    if isinstance(filter_cfg, FilterConfig):
        return filter_cfg
    return settings_from_cfg(FilterConfig, filter_cfg, prefix="filter")


def model_options(cfg) -> ModelOptions:
    """The `algo.*` keys the model builders read, typed."""
    return settings_from_cfg(ModelOptions, cfg.algo, prefix="algo")


def backbone_config(cfg) -> BackboneConfig:
    """`backbone.*`, typed."""
    return settings_from_cfg(BackboneConfig, cfg.backbone, prefix="backbone")


def make_settings(task_cfg):
    """The task's `EnvSettings` with the config's overrides applied."""
    t = task_config(task_cfg)
    settings_factory = get_task(t.name).settings_factory
    settings = settings_factory()
    for k, v in t.settings.items():
        if v is None:
            continue
        if not hasattr(settings, k):
            fields = [f.name for f in dataclasses.fields(settings)]
            raise ValueError(f"task.settings.{k} is not a setting; valid: {fields}")
        setattr(settings, k, v)
    for k, v in t.reward.items():
        if v is None:
            continue
        if not hasattr(settings.reward, k):
            fields = [f.name for f in dataclasses.fields(settings.reward)]
            raise ValueError(f"task.reward.{k} is not a reward weight; valid: {fields}")
        setattr(settings.reward, k, float(v))
    settings.noise.enabled = t.noise
    settings.randomize_params = t.randomize_params
    return settings


def make_base_env(
    task_cfg,
    num_envs: int,
    seed: int,
    device="cpu",
    critic_observation: bool = False,
):
    t = task_config(task_cfg)
    env_cls = get_task(t.name).env_class
    settings = make_settings(t)
    settings.critic_observation = bool(critic_observation)
    return env_cls(num_envs, settings, device=device, seed=seed)


def privileged_critic(cfg) -> bool:
    """`algo.privileged_critic`: the critic reads [`CRITIC_OBS`][safe_metarl.keys.CRITIC_OBS]."""
    return model_options(cfg).privileged_critic


def critic_obs_dim(cfg) -> int | None:
    """Size of the privileged critic's input, or `None` when the critic reads the obs."""
    if not privileged_critic(cfg):
        return None
    env_cls = get_task(cfg.task.name).env_class
    return env_cls.critic_observation_size()


def _orders(t: TaskConfig) -> int | list[int]:
    return t.iccbf_order if isinstance(t.iccbf_order, int) else [int(o) for o in t.iccbf_order]


def make_codec(task_cfg) -> GainCodec:
    """The task's action layout ([`GainCodec`][safe_metarl.transforms.safety_filter.GainCodec]):
    what sizes the policy and encodes the fixed gains, without building a filter."""
    t = task_config(task_cfg)
    env_cls = get_task(t.name).env_class
    return GainCodec(
        env_cls.system_for(make_settings(t)),
        _orders(t),
        tuple(t.theta_range),
        tuple(t.cv_range),
        t.nominal_control,
    )


def make_prior(task_cfg, codec: GainCodec):
    """The filter's prior of `task.prior` (a teacher built for `codec`), or `None`."""
    t = task_config(task_cfg)
    if t.prior is None:
        return None
    from safe_metarl.algos.teachers import make_teacher

    return make_teacher(
        str(t.prior), t.name, codec, t.prior_options, "task.prior", "task.prior_options"
    )


def prior_scale(task_cfg) -> float | list[float]:
    v = task_config(task_cfg).prior_scale
    return float(v) if isinstance(v, int | float) else [float(x) for x in v]


def without_prior(cfg):
    """`cfg` with `task.prior` off (a copy): the fixed-gain baseline is the paper's
    filter, whatever residual the learned policy adds to a prior."""
    if task_config(cfg.task).prior is None:
        return cfg
    out = copy.deepcopy(cfg)
    with open_dict(out):
        out.task.prior = None
    return out


def make_filter(system, task_cfg, filter_cfg) -> SafetyFilter:
    t, f = task_config(task_cfg), filter_config(filter_cfg)
    return SafetyFilter(
        system,
        orders=_orders(t),
        theta_range=tuple(t.theta_range),
        cv_range=tuple(t.cv_range),
        nominal_control=t.nominal_control,
        qp=f.qp,
        margin=f.margin,
        slack_weight=f.slack_weight,
        param_source=f.param_source,
        state_source=f.state_source,
        robust=f.robust,
        robust_model_error=f.robust_model_error,
        smoothing=_smoothing(t.infimum_smoothing),
        substeps=f.substeps,
        margin_reuse=f.margin_reuse,
        prior=make_prior(task_cfg, make_codec(task_cfg)),
        prior_scale=prior_scale(task_cfg),
    )


def _smoothing(spec):
    """`task.infimum_smoothing`: a number, a per-barrier list, or null (exact)."""
    if spec is None or isinstance(spec, int | float):
        return spec
    return [None if v is None else float(v) for v in spec]


def make_env(
    cfg,
    num_envs: int,
    seed: int,
    modules: tuple[TensorDictModuleBase, ...] = (),
) -> TransformedEnv:
    """Base env + [`SafetyFilter`][safe_metarl.transforms.safety_filter.SafetyFilter] + `InitTracker` + primers of `modules`
    (`None` entries, e.g. an absent exploration module, are skipped)."""
    base = make_base_env(
        cfg.task,
        num_envs,
        seed,
        device=cfg.device,
        critic_observation=privileged_critic(cfg),
    )
    env = FilteredEnv(base, Compose(make_filter(base.system, cfg.task, cfg.filter), InitTracker()))
    for m in modules:
        if m is None:
            continue
        if not recurrent_state_keys(m):
            continue  # memoryless (MLP): no recurrent state to prime
        primer = get_primers_from_module(m)
        if primer is not None:
            env.append_transform(primer)
    return env


def action_dim(cfg) -> int:
    return make_codec(cfg.task).action_dim


def obs_dim(cfg) -> int:
    env_cls = get_task(cfg.task.name).env_class
    return env_cls.observation_size()


def fixed_gain_action(cfg) -> torch.Tensor:
    """The action that decodes to the task's fixed gains (`task.fixed_gains`)."""
    t = task_config(cfg.task)
    fg = t.fixed_gains
    return make_codec(t).encode([[float(v) for v in row] for row in fg.theta], fg.cv)


def make_models(cfg):
    """Actor and critic for the config's backbone (see [`make_actor_critic`][safe_metarl.modules.backbones.make_actor_critic]).

    With `task.init_at_fixed_gains` the untrained policy's mean is the fixed-gain
    baseline, so learning starts from a known-feasible filter instead of from random gains
    that mostly make the QP infeasible at the first step.
    """
    t = task_config(cfg.task)
    # with a prior the action is a residual: its centre (0) is the prior itself
    init = fixed_gain_action(cfg) if t.init_at_fixed_gains and t.prior is None else None
    opts = model_options(cfg)
    return make_actor_critic(
        **model_args(cfg),
        init_scale=init_scale(cfg),
        init_action=init,
        critic_obs_dim=critic_obs_dim(cfg),
        max_scale=None if opts.max_scale is None else float(opts.max_scale),
    )


def init_scale(cfg) -> float | list[float]:
    """`algo.init_scale`: one std, or a list of one per action dimension."""
    v = model_options(cfg).init_scale
    if isinstance(v, int | float):
        return float(v)
    return [float(x) for x in v]


def make_exploration(cfg, period: int):
    """[`HeldNoise`][safe_metarl.modules.exploration.HeldNoise] for `period > 1`, else `None`."""
    if int(period) <= 1:
        return None
    from safe_metarl.modules.exploration import HeldNoise

    return HeldNoise(action_dim(cfg), int(period))


def model_args(cfg) -> dict:
    """Sizes and backbone options shared by every network factory of `modules.backbones`."""
    b = backbone_config(cfg)
    return {
        "obs_dim": obs_dim(cfg),
        "action_dim": action_dim(cfg),
        "backbone": b.name,
        "hidden_size": b.hidden_size,
        "mlp_cells": tuple(b.mlp_cells),
        "backbone_kwargs": {**b.kwargs, "num_layers": b.num_layers},
    }


def step_outcomes(
    nxt, qp_failure: str = "terminate"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per step of a rollout's `"next"` tensordict `(B, T)`: `(qp_failed, unsafe, goal)`.

    An episode terminates on a QP failure (with `task.settings.qp_failure="terminate"`,
    the default), on `h < 0` at a sample, or at the task's goal
    (`SafeControlEnv.goal_reached`): a terminated step with neither of the first two is a
    goal. Read at an episode's last step they say how it ended. With `qp_failure=
    "continue"` a failed QP ends nothing: a terminated step is unsafe or a goal, and a
    failure reported at the last step is only that step's (earlier ones are not seen).
    """
    failed = (nxt.get(keys.QP_STATUS) != 0).reshape(nxt.shape)
    unsafe = (nxt.get(keys.BARRIER_TRUE) < 0).any(-1)
    terminated = nxt.get(keys.TERMINATED).reshape(nxt.shape)
    if qp_failure == "continue":
        return failed & ~unsafe, unsafe, terminated & ~unsafe
    unsafe = unsafe & ~failed
    return failed, unsafe, terminated & ~failed & ~unsafe


def base_env_of(env) -> SafeControlEnv:
    while hasattr(env, "base_env"):
        env = env.base_env
    return env


# ------------------------------------------------------------------------------ logging


class MissingLoggerError(ConfigError, ImportError):
    """The chosen `logger.backend` needs a package that is not installed."""


def check_logger_available(cfg) -> None:
    """Fail before the run starts (before its directory is written) if the logger's
    package is missing, naming the extra that installs it.

    Raises:
        ConfigError: an unknown backend (listing the valid ones).
        MissingLoggerError: its package is not importable (a `ConfigError` and an
            `ImportError`, printed as one line).
    """
    import importlib.util

    backend = str(cfg.logger.backend)
    if backend not in LOGGER_PACKAGES:
        raise ConfigError(
            f"logger.backend={backend!r} is not a logger; valid choices: "
            f"{', '.join(LOGGER_PACKAGES)}"
        )
    package = LOGGER_PACKAGES[backend]
    if package is not None and importlib.util.find_spec(package) is None:
        raise MissingLoggerError(
            f"logger={backend} needs the {package} package: pip install 'safe-metarl[{package}]' "
            f"(or pip install {package}); logger=csv needs nothing"
        )


def make_logger(cfg, run_dir: Path):
    """TorchRL logger from `cfg.logger` (csv | tensorboard | wandb | none)."""
    check_logger_available(cfg)
    lc = cfg.logger
    name = f"{cfg.algo.name}_{cfg.backbone.name}_{cfg.task.name}_seed{cfg.seed}"
    backend = lc.backend
    if backend == "none":
        return None
    if backend == "csv":
        from torchrl.record.loggers import CSVLogger

        return CSVLogger(exp_name="logs", log_dir=str(run_dir))
    if backend == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name="tb", log_dir=str(run_dir))
    from torchrl.record.loggers import WandbLogger

    os.environ.setdefault("WANDB_SILENT", "true")
    mode = str(lc.get("mode", "offline"))
    if mode not in ("offline", "online"):
        raise ConfigError(f"logger.mode={mode!r}; valid choices: offline, online")
    return WandbLogger(
        exp_name=name,
        offline=mode != "online",
        save_dir=str(run_dir),
        project=lc.project,
        group=lc.get("group") or sweep_name(),
        config=OmegaConf.to_container(cfg, resolve=True),
    )


def flat_config(cfg) -> dict[str, int | float | str | bool]:
    """The resolved config as `{"algo.lr": 1e-4, ...}` (lists and `None` as text), the
    form TensorBoard's hparams table takes."""
    out: dict = {}

    def walk(node, prefix):
        if isinstance(node, Mapping):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        elif isinstance(node, bool | int | float | str):
            out[prefix[:-1]] = node
        else:
            out[prefix[:-1]] = str(node)

    walk(_as_dict(cfg), "")
    return out


def log_config(logger, cfg) -> None:
    """Hyper-parameters and the resolved config, once per run.

    TensorBoard: the flat config in its HPARAMS tab and the YAML under TEXT (`config`);
    wandb: the run's config (also given at `wandb.init`) and the YAML as `config.yaml`
    among the run's files; CSV: `logs/texts/hparams0.txt`.
    """
    if logger is None:
        return
    from torchrl.record.loggers import CSVLogger, TensorboardLogger, WandbLogger

    yaml = OmegaConf.to_yaml(cfg, resolve=True) if isinstance(cfg, DictConfig) else str(cfg)
    if isinstance(logger, TensorboardLogger):
        writer = logger.experiment
        writer.add_hparams(flat_config(cfg), metric_dict={}, run_name=".")
        writer.add_text("config", "```yaml\n" + yaml + "\n```")
        writer.flush()
    elif isinstance(logger, WandbLogger):
        logger.log_hparams(_as_dict(cfg))
        run = logger.experiment
        path = Path(run.dir) / "config.yaml"
        path.write_text(yaml)
        run.save(str(path), base_path=str(path.parent), policy="now")
    elif isinstance(logger, CSVLogger):
        logger.log_hparams(_as_dict(cfg))


def sweep_name() -> str | None:
    """The multirun's sweep directory name (the wandb group of its jobs), else `None`."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return None
    hc = HydraConfig.get()
    if hc.mode != RunMode.MULTIRUN:
        return None
    return Path(str(hc.sweep.dir)).name


def close_logger(logger) -> None:
    """Finish the logger's run (one wandb run per job, also inside a multirun)."""
    exp = getattr(logger, "experiment", None)
    if exp is not None and hasattr(exp, "finish"):
        exp.finish()
    elif exp is not None and hasattr(exp, "close"):  # TensorBoard's SummaryWriter
        exp.close()


def constant_metrics(cfg) -> set[str]:
    """Metrics whose value the config fixes for the whole run: not logged as series.

    The schedule's learning rate when it is constant, PPO's entropy term without an
    entropy bonus, the time-sampled margin with `filter.margin=none` (zero at every
    step). They are in the config (the hparams), not in the history.
    """
    out = set()
    if str(cfg.algo.get("lr_schedule", "constant")) == "constant":
        out.add("train/lr")
    if cfg.algo.name == "ppo" and float(cfg.algo.get("entropy_coef", 0.0)) == 0.0:
        out.add("loss/entropy")
    if str(cfg.filter.get("margin", "none")) == "none":
        out |= {"safety/margin_mean", "safety/margin_max"}
    return out


#: keys of an evaluation summary that describe it rather than measure the policy
EVAL_DESCRIPTORS = frozenset({"episodes", "bank_seed", "seed", "frames", "train_seconds"})


def eval_metrics(summary: Mapping, prefix: str = "eval/") -> dict[str, float]:
    """The measurements of an evaluation summary as `eval/<name>` scalars (counts,
    seeds, frame numbers and strings left out: they are not series)."""
    return {
        f"{prefix}{k}": float(v)
        for k, v in summary.items()
        if isinstance(v, int | float)
        and not isinstance(v, bool)
        and k not in EVAL_DESCRIPTORS
        and not k.endswith("_defined")
    }


def log_metrics(logger, metrics: Mapping[str, float], step: int) -> None:
    """All of one iteration's metrics in one call (one wandb history row per iteration)."""
    if logger is None:
        return
    values = {k: float(v) for k, v in metrics.items() if v is not None}
    if values:
        logger.log_metrics(values, step=step)


def write_json(path: Path, obj) -> None:
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    tmp.replace(path)
