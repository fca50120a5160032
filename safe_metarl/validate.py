"""Checks of a composed config before anything is built: clear messages, not mid-run crashes.

Hydra itself rejects an unknown group option (`algo=ppx` lists the valid ones) and an
unknown key given without `+`. `check_config` adds the rest, in two passes:

1. **Schema.** Every key of every node must be a field of its schema
   (`safe_metarl.algos.settings`: the algorithm's settings dataclass, the scenario's
   `EnvSettings` and `RewardWeights`, `FilterConfig`, ...) and its value must fit the
   field's annotation. So `+algo.learning_rate=1e-3` (a key nothing reads),
   `seed=1.5` and `total_frames=8k` are refused with the key and the valid keys.
2. **Cross-field.** Values left missing (`???`), sizes that cannot fit together and
   combinations that cannot work, each with the key to change and why.

The entry points wrap their `main` in `exits_on_config_error`: a `ConfigError` prints one
line per mistake on stderr (no traceback) and exits with status 2.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Iterable
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from safe_metarl.algos import settings as schema
from safe_metarl.errors import EXIT_CONFIG_ERROR, ConfigError, exits_on_config_error

__all__ = [
    "EXIT_CONFIG_ERROR",
    "ConfigError",
    "budget_note",
    "check_config",
    "check_env_config",
    "exits_on_config_error",
    "iccbf_orders",
    "schema_errors",
    "task_schema",
]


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


def check_config(cfg: DictConfig, training: bool = True) -> list[str]:
    """Raise `ConfigError` for a config that cannot run.

    Args:
        cfg: a composed config (`train`'s `config.yaml`, or `evaluate.yaml` with
            `training=False`).
        training: check the training keys (budget, algorithm settings) too.

    Returns:
        Notes on keys this run ignores though another choice of its group reads them (an
        experiment file that sets `algo.rollout_len` for PPO, run with `algo=sac`);
        the entry points print them.
    """
    missing = [k for k in _missing_keys(cfg) if not k.startswith("hydra.")]
    if missing:
        raise ConfigError(
            f"missing required value(s): {', '.join(missing)}; set them on the command line, "
            f"e.g. `{missing[0]}=...`"
        )
    notes: list[str] = []
    errors = schema_errors(cfg, training, notes)
    if errors:  # the cross-field checks below read these values: stop here
        raise ConfigError(errors, header="invalid config")
    device = str(cfg.get("device", "cpu"))
    if device.startswith("cuda") and not torch.cuda.is_available():
        errors.append(f"device={device} but no CUDA device is visible to torch; use device=cpu")
    for key in ("num_envs", "total_frames") if training else ():
        if int(cfg.get(key, 1)) < 1:
            errors.append(f"{key} must be >= 1, got {cfg.get(key)}")
    if int(cfg.eval.episodes) < 1:
        errors.append(f"eval.episodes must be >= 1, got {cfg.eval.episodes}")
    errors += _backbone_errors(cfg)
    if training:
        errors += _algo_errors(cfg)
    else:
        errors += _evaluate_errors(cfg)
    errors += _task_filter_errors(cfg, training)
    errors += _prior_errors(cfg)
    if errors:
        raise ConfigError(errors, header="invalid config")
    reuse = int(cfg.filter.get("margin_reuse", 1))
    held = cfg.filter.get("robust") is None and cfg.task.get("prior") is None
    if reuse > 1 and str(cfg.filter.get("margin")) == "da" and not held:
        notes.append(
            f"note: filter.margin_reuse={reuse} does not apply with filter.robust or task.prior "
            f"(their bounds are not reused): the margin is expanded at every filter substep"
        )
    return notes


# --------------------------------------------------------------------------- the schema
def _node_schemas(cfg: DictConfig) -> tuple[dict[str, tuple[dict, str]], list[str]]:
    """Each group node's schema `{key: annotation}` and its name in messages."""
    errs: list[str] = []
    out: dict[str, tuple[dict, str]] = {
        "eval": (schema.hints(schema.EvalConfig), "eval"),
        "filter": (schema.hints(schema.FilterConfig), "filter"),
    }
    if "logger" in cfg:
        what = f"logger={cfg.logger.get('backend')}"
        out["logger"] = (schema.hints(schema.LoggerConfig), what)
    for node, make in (("algo", _algo_schema), ("backbone", _backbone_schema)):
        if node in cfg:
            fields, what, err = make(str(cfg[node].get("name")))
            out[node] = (fields, what)
            errs += err
    fields, what, err = task_schema(str(cfg.task.get("name")))
    out["task"] = (fields, what)
    return out, errs + err


def _algo_schema(algo: str) -> tuple[dict, str, list[str]]:
    from safe_metarl.algos import ALGOS, algo_names

    fields = {"name": str, **schema.hints(schema.ModelOptions)}
    if algo not in ALGOS:
        return (
            fields,
            f"algo={algo}",
            [f"algo.name={algo!r}; valid choices: {', '.join(algo_names())}"],
        )
    return {**fields, **schema.hints(_settings_class(algo))}, f"algo={algo}", []


def _backbone_schema(bb: str) -> tuple[dict, str, list[str]]:
    from safe_metarl.modules.registry import backbone_names

    valid = backbone_names()
    errs = [] if bb in valid else [f"backbone.name={bb!r}; valid choices: {', '.join(valid)}"]
    fields = schema.hints(schema.BackboneConfig)
    fields["kwargs"] = _Nested(schema.backbone_kwargs(bb), f"backbone={bb}'s kwargs")
    return fields, f"backbone={bb}", errs


def task_schema(task: str) -> tuple[dict, str, list[str]]:
    """The schema of `task.*` for task `task`: `(fields, name in messages, errors)`.

    `task.settings` follows the scenario's settings dataclass and `task.reward`
    `RewardWeights`, every value nullable (`null` keeps the scenario's default).
    """
    from safe_metarl.envs.base import RewardWeights
    from safe_metarl.envs.registry import find_task, task_names

    fields = schema.hints(schema.TaskConfig)
    errs = []
    spec = find_task(task)
    if spec is not None:
        settings = spec.settings_factory()
        fields["settings"] = _Nested(
            {
                k: typing.Optional[tp]  # noqa: UP045 (null keeps the scenario's default)
                for k, tp in schema.hints(type(settings)).items()
                if k not in schema.DERIVED_SETTINGS
            },
            f"task={task}'s settings ({type(settings).__name__})",
        )
    else:
        errs.append(f"task.name={task!r}; valid choices: {', '.join(task_names())}")
        fields.pop("settings")
    fields["reward"] = _Nested(
        {k: float | None for k in schema.hints(RewardWeights)}, "RewardWeights"
    )
    return fields, f"task={task}", errs


def check_env_config(cfg: DictConfig) -> None:
    """Check the `task` and `filter` nodes alone (what building a filtered env reads);
    raise `ConfigError` naming the keys."""
    fields, what, errors = task_schema(str(cfg.task.get("name")))
    if not errors:
        _check_node(cfg.task, fields, "task", what, errors)
        _check_node(cfg.filter, schema.hints(schema.FilterConfig), "filter", "filter", errors)
    if not errors:
        errors = _task_filter_errors(cfg, training=False)
    if errors:
        raise ConfigError(errors, header="invalid config")


@dataclasses.dataclass
class _Nested:
    """A mapping-valued key whose own keys follow `fields`."""

    fields: dict
    what: str


def _settings_class(algo: str):
    return schema.ALGO_SETTINGS[algo]


def schema_errors(
    cfg: DictConfig, training: bool = True, notes: list[str] | None = None
) -> list[str]:
    """Keys that are no field of their schema, and values that do not fit their field.

    An `algo` key that only another algorithm reads is not an error (experiment files
    set them for a grid over both): its note is appended to `notes`.
    """
    root = schema.hints(schema.RunConfig if training else schema.EvaluateConfig)
    nodes, errors = _node_schemas(cfg)
    valid_root = sorted([*root, *nodes])
    for k in cfg.keys():
        if k == "hydra":
            continue
        if k in nodes:
            fields, what = nodes[k]
            if isinstance(cfg[k], DictConfig):
                ignored = _other_algo_keys(cfg) if k == "algo" else {}
                if notes is not None:
                    notes.extend(ignored.values())
                fields = {**fields, **dict.fromkeys(ignored, typing.Any)}
                _check_node(cfg[k], fields, str(k), what, errors)
            else:
                errors.append(f"{k} must be a mapping (the {k} group), got {cfg[k]!r}")
        elif k in root:
            _check_leaf(cfg, k, str(k), root[k], errors)
        else:
            errors.append(_unknown(str(k), "the root config", valid_root))
    return errors


def _other_algo_keys(cfg) -> dict[str, str]:
    """`algo` keys of this config that only other algorithms read -> a note on each."""
    from safe_metarl.algos import ALGOS

    algo = str(cfg.algo.get("name"))
    if algo not in ALGOS:
        return {}
    own = {"name", *schema.hints(schema.ModelOptions), *schema.hints(_settings_class(algo))}
    out = {}
    for other in sorted(set(ALGOS) - {algo}):
        for k in schema.hints(_settings_class(other)):
            if k in cfg.algo and k not in own and k not in out:
                out[k] = f"note: algo.{k} is an option of algo={other}; algo={algo} ignores it"
    return out


def _unknown(key: str, what: str, valid: Iterable[str]) -> str:
    return f"{key} is not an option of {what}: nothing would read it; valid keys: " + ", ".join(
        sorted(valid)
    )


def _check_node(node: DictConfig, fields: dict, path: str, what: str, errors: list) -> None:
    for k in node.keys():
        key = f"{path}.{k}"
        if k not in fields:
            errors.append(_unknown(key, what, fields))
            continue
        tp = fields[k]
        if isinstance(tp, _Nested) or dataclasses.is_dataclass(tp):
            nested = tp if isinstance(tp, _Nested) else _Nested(schema.hints(tp), key)
            if node[k] is None:
                continue
            if isinstance(node[k], DictConfig):
                _check_node(node[k], nested.fields, key, nested.what, errors)
            else:
                errors.append(f"{key} must be a mapping, got {node[k]!r}")
            continue
        _check_leaf(node, k, key, tp, errors)


def _check_leaf(node: DictConfig, k, key: str, tp, errors: list) -> None:
    if OmegaConf.is_interpolation(node, k):
        return  # ${hydra:...} resolves only inside a Hydra run; its target is checked itself
    try:
        schema.check_value(key, node[k], tp)
    except ValueError as e:
        errors.append(str(e))


# ------------------------------------------------------------------------ cross-field
def _backbone_errors(cfg) -> list[str]:
    bb = cfg.backbone
    errs = []
    if int(bb.hidden_size) < 1:
        errs.append(f"backbone.hidden_size must be >= 1, got {bb.hidden_size}")
    if any(int(c) < 1 for c in bb.mlp_cells):
        errs.append(f"backbone.mlp_cells must be positive widths, got {list(bb.mlp_cells)}")
    if bb.name == "mamba2":
        import inspect

        from safe_metarl.modules.mamba2 import Mamba2Module

        params = inspect.signature(Mamba2Module).parameters  # the constructor's defaults
        kw = {k: p.default for k, p in params.items()} | dict(bb.kwargs or {})
        expand, headdim = int(kw["expand"]), int(kw["headdim"])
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
    """The algorithm's own settings checks (`PPOSettings` / `SACSettings.validate`)."""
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
    try:
        _settings_class(str(cfg.algo.name)).from_cfg(cfg.algo)
    except (ValueError, TypeError) as e:
        errs.append(str(e))
    errs += _clone_errors(cfg)
    return errs


def _clone_errors(cfg) -> list[str]:
    """`algo.clone`: its numbers, and a teacher that exists, fits the task and its options."""
    from safe_metarl.algos.common import make_codec
    from safe_metarl.algos.teachers import make_teacher

    try:
        c = schema.settings_from_cfg(schema.ModelOptions, cfg.algo, prefix="algo").clone
    except (ValueError, TypeError) as e:
        return [] if "algo.clone" not in str(e) else [str(e)]
    if c.teacher is None:
        return []
    try:
        make_teacher(str(c.teacher), str(cfg.task.name), make_codec(cfg.task), c.options)
    except (ValueError, TypeError) as e:
        return [str(e)]
    return []


def _prior_errors(cfg) -> list[str]:
    """`task.prior`: a teacher that exists and fits the task, its options and scale, and
    no cloning beside it (the policy's action is a residual: a clone of the teacher's
    action would add the teacher twice)."""
    from safe_metarl.algos.common import make_codec, make_prior, prior_scale
    from safe_metarl.transforms.safety_filter import prior_scales

    prior = cfg.task.get("prior")
    if prior is None:
        return []
    errs = []
    try:
        codec = make_codec(cfg.task)
        make_prior(cfg.task, codec)
    except (ValueError, TypeError) as e:
        return [str(e)]
    try:
        prior_scales(prior_scale(cfg.task), codec.action_dim)
    except (ValueError, TypeError) as e:
        errs.append(f"task.{e}")
    clone = cfg.get("algo", {}).get("clone", {}) or {}
    if clone.get("teacher") is not None:
        errs.append(
            f"task.prior={prior} makes the policy's action a residual on that teacher; "
            f"algo.clone.teacher={clone.get('teacher')} would fit the residual to a teacher's "
            "whole action: set algo.clone.teacher=null (the untrained residual policy already "
            "starts at the prior)"
        )
    return errs


def _evaluate_errors(cfg) -> list[str]:
    """`evaluate`: something to evaluate, and a run directory that is one."""
    run_dir = cfg.get("run_dir_in")
    if cfg.get("out_dir") and not run_dir:
        return [
            "out_dir=DIR places a trained run's evaluation (with run_dir=...); policy=fixed "
            "writes to output_dir=DIR"
        ]
    if not run_dir:
        if str(cfg.get("policy", "learned")) == "learned":
            return [
                "policy=learned needs run_dir=DIR (a training run directory, with its "
                "config.yaml and checkpoint.pt); or policy=fixed for the task's fixed gains; "
                f"valid policies: {', '.join(schema.POLICIES)}"
            ]
        return []
    missing = [f for f in ("config.yaml", "checkpoint.pt") if not (Path(run_dir) / f).exists()]
    if missing:
        return [f"run_dir={run_dir} is not a training run directory: no {', '.join(missing)}"]
    return []


#: algo options that take one value or one per action dimension
PER_DIMENSION = {"init_scale": "std", "anchor_coef": "weight"}


def _per_dimension_errors(cfg) -> list[str]:
    """Lists given for `PER_DIMENSION` options must have one entry per action dim."""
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


def iccbf_orders(task_cfg) -> tuple[list[int] | None, str | None]:
    """`task.iccbf_order` as one order per barrier, or `(None, error)`.

    One int applies to every barrier; a list gives one order per barrier, in the order of
    the system's `barrier_names`.
    """
    from safe_metarl.algos.common import make_settings
    from safe_metarl.envs import get_task

    env_cls = get_task(str(task_cfg.name)).env_class
    try:
        system = env_cls.system_for(make_settings(task_cfg))
    except ValueError:  # a bad setting: reported by its own check
        system = env_cls.system
    names, nb = list(system.barrier_names), system.n_barriers
    raw = task_cfg.iccbf_order
    orders = [int(raw)] * nb if isinstance(raw, int) else [int(o) for o in raw]
    if len(orders) != nb:
        return None, (
            f"task.iccbf_order={list(orders)} has {len(orders)} entries but task="
            f"{task_cfg.name} has {nb} barrier(s) {names}; give one order for all or {nb}"
        )
    if min(orders) < 0:
        return None, f"task.iccbf_order must be >= 0, got {raw}"
    return orders, None


def _fixed_gains_used(cfg, training: bool) -> list[str]:
    """The keys that make the run read `task.fixed_gains` (empty: it is not read)."""
    used = []
    if training and cfg.task.get("init_at_fixed_gains", True):
        used.append("task.init_at_fixed_gains")
    if training and cfg.get("eval", {}).get("compare_fixed", True):  # evaluate: the run's own task
        used.append("eval.compare_fixed")
    if not training and not cfg.get("run_dir_in") and str(cfg.get("policy")) == "fixed":
        used.append("policy=fixed")
    return used


def _task_filter_errors(cfg, training: bool = True) -> list[str]:
    errs = []
    f = schema.settings_from_cfg(schema.FilterConfig, cfg.filter, prefix="filter")
    if f.slack_weight <= 0:
        errs.append(f"filter.slack_weight must be > 0, got {f.slack_weight:g}")
    if f.substeps < 1:
        errs.append(f"filter.substeps must be an int >= 1, got {f.substeps}")
    if f.margin_reuse < 1:
        errs.append(
            f"filter.margin_reuse must be an int >= 1 (the filter substeps one margin "
            f"expansion serves; 1: one per substep), got {f.margin_reuse}"
        )
    if f.robust is not None and not f.robust >= 0:
        errs.append(f"filter.robust must be >= 0 (null: off), got {f.robust:g}")
    if f.robust is not None and f.margin != "da":
        errs.append(f"filter.robust={f.robust:g} widens the DA margin: set filter.margin=da")
    t = schema.settings_from_cfg(schema.TaskConfig, cfg.task, prefix="task")
    smoothing = t.infimum_smoothing
    if smoothing is not None:
        vals = [smoothing] if isinstance(smoothing, int | float) else list(smoothing)
        if any(v is not None and not float(v) >= 0 for v in vals):
            errs.append(f"task.infimum_smoothing must be >= 0 (null: exact), got {smoothing}")
    orders, err = iccbf_orders(t)
    if err:
        errs.append(err)
    for name in ("theta_range", "cv_range"):
        rng = [float(v) for v in getattr(t, name)]
        if len(rng) != 2 or not 0 < rng[0] < rng[1]:
            errs.append(f"task.{name} must be [lo, hi] with 0 < lo < hi, got {getattr(t, name)}")
    used = _fixed_gains_used(cfg, training)
    if orders is None or not used:
        return errs
    theta = t.fixed_gains.theta
    want = [o + 1 for o in orders]
    if [len(row) for row in theta] != want:
        uniform = len(set(orders)) == 1
        need = f"iccbf_order + 1 = {want[0]}" if uniform else f"iccbf_order + 1 = {want}"
        errs.append(
            f"task.fixed_gains.theta must hold one row per barrier ({len(orders)}) of "
            f"{need} gains each (one per level of the hierarchy), got rows of "
            f"{[len(r) for r in theta]}; it is read by {', '.join(used)}"
        )
    elif "task.init_at_fixed_gains" in used and t.prior is None:
        errs += _start_errors(t)
    return errs


def _start_errors(t) -> list[str]:
    """The policy starts at the fixed gains (`task.init_at_fixed_gains`) only if each lies
    inside its range by the tanh mean's reach (`INIT_ACTION_LIMIT`): a gain at the range's
    edge would start clipped (session 18: inspection's theta_1 = 1.0 at the top of
    [1e-4, 1] started every policy at 0.794, which fails 5 of the 500 bank cases' first
    QP, while the fixed gains fail none)."""
    import math

    from safe_metarl.modules.backbones import INIT_ACTION_LIMIT as lim
    from safe_metarl.transforms.safety_filter import GainCodec

    def action(g, rng):  # the action the codec encodes the gain to
        lo_hi = (math.log(rng[0]), math.log(rng[1]))
        return float(GainCodec._from_log(torch.tensor(g, dtype=torch.float64), lo_hi))

    out = []
    checks = [("theta_range", [float(g) for row in t.fixed_gains.theta for g in row])]
    if t.fixed_gains.cv is not None:
        checks.append(("cv_range", [float(t.fixed_gains.cv)]))
    for name, gains in checks:
        rng = [float(v) for v in getattr(t, name)]
        bad = [g for g in gains if not g > 0 or abs(action(g, rng)) > lim + 1e-9]
        if bad:
            lo, hi = (math.log(v) for v in rng)
            # the range end that puts the worst gain at |a| = lim, for the message
            g_hi, g_lo = max(gains), min(gains)
            need_hi = math.exp(lo + 2.0 * (math.log(g_hi) - lo) / (1.0 + lim)) if g_hi > 0 else hi
            need_lo = math.exp(hi - 2.0 * (hi - math.log(g_lo)) / (1.0 + lim)) if g_lo > 0 else lo
            out.append(
                f"task.fixed_gains {bad} lie at or beyond the edge of task.{name} {rng}: the "
                f"policy's tanh mean starts no closer than |a| = {lim} to an end, so with "
                f"task.init_at_fixed_gains=true it would not start at the fixed gains; widen "
                f"task.{name} (to about [{min(rng[0], need_lo):.3g}, {max(rng[1], need_hi):.3g}] "
                f"or wider) or set task.init_at_fixed_gains=false"
            )
    return out


# --------------------------------------------------------------------------- the budget
def budget_note(cfg, total_frames: int, frames_per_batch: int) -> str | None:
    """What the run does when `total_frames` is not a whole number of iterations."""
    asked = int(cfg.total_frames)
    if total_frames == asked:
        return None
    per = "algo.rollout_len" if str(cfg.algo.name) == "ppo" else "algo.train_freq"
    return (
        f"note: total_frames={asked} is not a whole number of iterations of num_envs * {per} "
        f"= {frames_per_batch} frames; training {total_frames} frames "
        f"({total_frames // frames_per_batch} iterations). Set total_frames={total_frames} "
        f"to silence this note"
    )
