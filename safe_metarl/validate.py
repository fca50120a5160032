"""Checks of a composed config before anything is built: clear messages, not mid-run crashes.

Hydra itself rejects an unknown group option (``algo=ppx`` lists the valid ones) and an
unknown key. :func:`check_config` adds what only the whole config knows: values left
missing (``???``), sizes that cannot fit together, and combinations that cannot work, each
with the key to change and why.
"""

from __future__ import annotations

import torch
from omegaconf import DictConfig, OmegaConf


class ConfigError(ValueError):
    """A config that cannot run; the message names the key(s) and what to do."""


def _missing_keys(cfg: DictConfig, prefix: str = "") -> list[str]:
    # not OmegaConf.missing_keys: that resolves interpolations, and ${hydra:...} ones fail
    # outside a Hydra run (composed configs in tests and notebooks)
    out = []
    for k in cfg.keys() if isinstance(cfg, DictConfig) else []:
        path = f"{prefix}{k}"
        if OmegaConf.is_missing(cfg, k):
            out.append(path)
            continue
        v = cfg._get_node(k)
        if isinstance(v, DictConfig):
            out.extend(_missing_keys(v, path + "."))
    return out


def check_config(cfg: DictConfig, training: bool = True) -> None:
    """Raise :class:`ConfigError` for a config that cannot run; silent otherwise."""
    missing = [k for k in _missing_keys(cfg) if not k.startswith("hydra.")]
    if missing:
        raise ConfigError(
            f"missing required value(s): {', '.join(missing)}; set them on the command line, "
            f"e.g. `{missing[0]}=...`"
        )
    errors: list[str] = []
    device = str(cfg.get("device", "cpu"))
    if device.startswith("cuda") and not torch.cuda.is_available():
        errors.append(f"device={device} but no CUDA device is visible to torch; use device=cpu")
    for key in ("num_envs", "total_frames") if training else ():
        if int(cfg.get(key, 1)) < 1:
            errors.append(f"{key} must be >= 1, got {cfg.get(key)}")
    if not isinstance(cfg.eval.get("compare_fixed", True), bool):
        errors.append(f"eval.compare_fixed must be true or false, got {cfg.eval.compare_fixed!r}")
    if int(cfg.eval.episodes) < 1:
        errors.append(f"eval.episodes must be >= 1, got {cfg.eval.episodes}")
    errors += _backbone_errors(cfg)
    if training:
        errors += _algo_errors(cfg)
    errors += _task_filter_errors(cfg)
    if errors:
        raise ConfigError("invalid config:\n  - " + "\n  - ".join(errors))


def _backbone_errors(cfg) -> list[str]:
    bb = cfg.backbone
    errs = []
    if int(bb.hidden_size) < 1:
        errs.append(f"backbone.hidden_size must be >= 1, got {bb.hidden_size}")
    if any(int(c) < 1 for c in bb.mlp_cells):
        errs.append(f"backbone.mlp_cells must be positive widths, got {list(bb.mlp_cells)}")
    if bb.name == "mamba2":
        kw = bb.get("kwargs", {}) or {}
        expand, headdim = int(kw.get("expand", 2)), int(kw.get("headdim", 32))
        inner = expand * int(bb.hidden_size)
        if headdim < 1 or inner % headdim:
            errs.append(
                f"backbone=mamba2 splits expand * hidden_size = {expand} * {bb.hidden_size} = "
                f"{inner} channels into heads of backbone.kwargs.headdim={headdim}, which does "
                f"not divide it; pick hidden_size a multiple of {max(1, headdim // expand)} or "
                f"a headdim that divides {inner}"
            )
    return errs


def _algo_errors(cfg) -> list[str]:
    """The algorithm's own settings checks (``PPOSettings`` / ``SACSettings.validate``)."""
    from safe_metarl.algos.ppo import PPOSettings
    from safe_metarl.algos.sac import SACSettings
    from safe_metarl.algos.settings import check_value

    errs = []
    for key, annotation in MODEL_OPTIONS.items():  # read by the model builders, not settings
        if key in cfg.algo:
            try:
                check_value(f"algo.{key}", cfg.algo[key], annotation)
            except ValueError as e:
                errs.append(str(e))
    if errs:
        return errs
    errs = _per_dimension_errors(cfg)
    top, start = cfg.algo.get("max_scale"), cfg.algo.get("init_scale")
    if start is not None:
        scales = [start] if isinstance(start, int | float) else list(start)
        if min(float(x) for x in scales) <= 1e-3:
            errs.append(f"algo.init_scale must be above the std floor 0.001, got {start}")
    if start is not None and not isinstance(start, int | float):
        start = max(float(x) for x in start)
    if top is not None and start is not None and not float(start) < float(top):
        errs.append(
            f"algo.max_scale={top} must exceed algo.init_scale={start}: the bound caps the "
            f"policy std the actor starts at"
        )
    settings = {"ppo": PPOSettings, "sac": SACSettings}.get(str(cfg.algo.name))
    if settings is None:
        return errs
    try:
        settings.from_cfg(cfg.algo)
    except (ValueError, TypeError) as e:
        errs.append(str(e))
    return errs


#: algo keys the model builders read (``algos.common``), with their types
MODEL_OPTIONS = {
    "privileged_critic": "bool",
    "init_scale": "float | list[float]",
    "max_scale": "float | None",
}

#: algo options that take one value or one per action dimension
PER_DIMENSION = {"init_scale": "std", "anchor_coef": "weight"}


def _per_dimension_errors(cfg) -> list[str]:
    """Lists given for :data:`PER_DIMENSION` options must have one entry per action dim."""
    lists = {
        k: cfg.algo[k]
        for k in PER_DIMENSION
        if cfg.algo.get(k) is not None and not isinstance(cfg.algo[k], int | float)
    }
    if not lists:
        return []
    from safe_metarl.algos.common import action_dim

    try:
        n = action_dim(cfg)
    except ValueError:  # a bad task/filter setting: reported by its own check
        return []
    return [
        f"algo.{k} has {len(v)} entries; give one {PER_DIMENSION[k]} or {n} (one per action "
        f"dimension: the class-K gains, then c_V, then any nominal thrust)"
        for k, v in lists.items()
        if len(v) != n
    ]


def _task_filter_errors(cfg) -> list[str]:
    errs = []
    f = cfg.filter
    from safe_metarl.safety.qp import BACKENDS  # the QP registry

    if str(f.qp) not in BACKENDS:
        errs.append(f"filter.qp={f.qp!r}; valid choices: {', '.join(sorted(BACKENDS))}")
    if str(f.margin) not in ("none", "da"):
        errs.append(f"filter.margin={f.margin!r}; valid choices: none, da")
    if float(f.get("slack_weight", 1.0)) <= 0:
        errs.append(f"filter.slack_weight must be > 0, got {f.slack_weight}")
    t = cfg.task
    if int(t.iccbf_order) < 0:
        errs.append(f"task.iccbf_order must be >= 0, got {t.iccbf_order}")
    for name in ("theta_range", "cv_range"):
        lo, hi = (float(v) for v in t[name])
        if not 0 < lo < hi:
            errs.append(f"task.{name} must be [lo, hi] with 0 < lo < hi, got {list(t[name])}")
    theta = t.fixed_gains.theta
    n_gain = int(t.iccbf_order) + 1
    if any(len(row) != n_gain for row in theta):
        errs.append(
            f"task.fixed_gains.theta rows must hold iccbf_order + 1 = {n_gain} gains each "
            f"(one per level of the hierarchy), got {[len(r) for r in theta]}"
        )
    return errs
