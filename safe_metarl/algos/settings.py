"""The config's schema: a dataclass per config node, and the type checks that read it.

Hydra passes whatever the command line says (`algo.lmbda=abc`, `seed=1.5`,
`total_frames=8k`, `+algo.learning_rate=1e-3`); a dataclass does not check its
annotations, and a key added with `+` is simply never read. The dataclasses here (and the
algorithms' own `PPOSettings` / `SACSettings`, the scenarios' `EnvSettings` and
`RewardWeights`) are the schema: `safe_metarl.validate.check_config` refuses a key that
is not a field, naming the valid ones, and a value that does not fit the field's annotation.
The packaged YAML files hold the defaults; every key they set must be declared here (a test
checks it).

Annotations are read with `typing.get_type_hints`, so any of `bool`, `int`, `float`, `str`,
`None`, `X | Y`, `list[X]`, `tuple[X, ...]`, `dict` and `Literal[...]` (a choice: the error
lists the valid ones) can be used.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Union

from omegaconf import DictConfig, ListConfig, OmegaConf

from safe_metarl.safety.qp import BACKENDS
from safe_metarl.transforms.safety_filter import MARGINS, PARAM_SOURCES

QP_BACKENDS = tuple(sorted(BACKENDS))
LOGGER_BACKENDS = ("csv", "tensorboard", "wandb", "none")
POLICIES = ("learned", "fixed")


# ---------------------------------------------------------------------------- the schema
@dataclass
class RunConfig:
    """The root keys of `config.yaml` (`python -m safe_metarl.train`)."""

    total_frames: int = 300_000
    num_envs: int = 32
    seed: int = 0
    device: str = "cpu"
    threads: int | None = 1
    progress: bool = True
    progress_interval_s: float = 30.0
    run_dir: str = "outputs"
    checkpoint_every_frames: int | None = 100_000
    resume: bool = True


@dataclass
class EvaluateConfig(RunConfig):
    """The root keys of `evaluate.yaml` (`python -m safe_metarl.evaluate`)."""

    policy: Literal[POLICIES] = "learned"
    run_dir_in: str | None = None
    save_trajectories: bool = False
    output_dir: str = "outputs/eval"


@dataclass
class EvalConfig:
    """`eval.*`: the evaluation bank and what runs on it."""

    episodes: int = 500
    bank_seed: int = 2026
    at_end: bool = True
    bank_file: str | None = None
    save_bank: bool = False
    compare_fixed: bool = True
    every_frames: int = 0
    periodic_episodes: int = 32


@dataclass
class ModelOptions:
    """`algo.*` keys read by the model builders (`safe_metarl.algos.common`)."""

    privileged_critic: bool = False
    init_scale: float | list[float] = 0.1
    max_scale: float | None = None


@dataclass
class BackboneConfig:
    """`backbone.*`; `kwargs` are the backbone's own options (`BACKBONE_KWARGS`)."""

    name: str = "gru"
    hidden_size: int = 64
    num_layers: int = 1
    mlp_cells: list[int] = field(default_factory=lambda: [64, 64])
    kwargs: dict = field(default_factory=dict)


@dataclass
class FixedGains:
    """`task.fixed_gains`: the fixed-gain baseline, `theta` one row per barrier."""

    theta: list[list[float]] = field(default_factory=list)
    cv: float | None = None


@dataclass
class TaskConfig:
    """`task.*`; `settings` and `reward` follow the scenario's dataclasses
    (`EnvSettings` subclass and `RewardWeights`), `null` keeping the default."""

    name: str = "cruise"
    #: the module that registers a task defined outside the package (imported first)
    module: str | None = None
    iccbf_order: int | list[int] = 1
    theta_range: list[float] = field(default_factory=lambda: [0.01, 10.0])
    cv_range: list[float] = field(default_factory=lambda: [0.01, 10.0])
    nominal_control: bool = False
    noise: bool = True
    randomize_params: bool = True
    settings: dict = field(default_factory=dict)
    reward: dict = field(default_factory=dict)
    fixed_gains: FixedGains = field(default_factory=FixedGains)
    init_at_fixed_gains: bool = True
    infimum_smoothing: float | list[float | None] | None = None
    tune_rule: Literal["fuel", "completion"] = "fuel"


@dataclass
class FilterConfig:
    """`filter.*`: the options of the `SafetyFilter` that are not the task's."""

    qp: Literal[QP_BACKENDS] = "batched"
    margin: Literal[MARGINS] = "da"
    slack_weight: float = 100.0
    param_source: Literal[PARAM_SOURCES] = "true"
    substeps: int = 1


@dataclass
class LoggerConfig:
    """`logger.*`."""

    backend: Literal[LOGGER_BACKENDS] = "csv"
    project: str = "safe_metarl"
    mode: Literal["offline", "online"] = "offline"
    group: str | None = None


#: scenario settings that other keys set (``task.noise``, ``task.randomize_params``,
#: ``algo.privileged_critic``): not ``task.settings.*`` keys
DERIVED_SETTINGS = ("noise", "reward", "randomize_params", "critic_observation")

#: backbone name -> the constructor whose keyword options ``backbone.kwargs`` may set, and
#: the parameters the factory fills itself
_KWARGS_EXCLUDED = {
    "self",
    "input_size",
    "hidden_size",
    "num_layers",
    "in_key",
    "in_keys",
    "out_key",
    "out_keys",
    "device",
}


@functools.cache
def backbone_kwargs(name: str) -> dict[str, Any]:
    """`backbone.kwargs` keys of backbone `name` and their types."""
    if name == "mamba2":
        from safe_metarl.modules.mamba2 import Mamba2Module

        hints = typing.get_type_hints(Mamba2Module.__init__)
        return {k: v for k, v in hints.items() if k not in _KWARGS_EXCLUDED and k != "return"}
    if name in ("gru", "lstm"):
        return {"recurrent_backend": str}
    return {}


def hints(cls) -> dict[str, Any]:
    """Field name -> resolved annotation of dataclass `cls`."""
    resolved = typing.get_type_hints(cls)
    return {f.name: resolved[f.name] for f in dataclasses.fields(cls)}


# ------------------------------------------------------------------------------ checks
def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _plain(value: Any) -> Any:
    if isinstance(value, DictConfig | ListConfig):
        return OmegaConf.to_container(value, resolve=True)
    return value


def accepts(value: Any, tp: Any) -> bool:
    """Whether `value` (plain Python, as YAML/Hydra parse it) fits annotation `tp`."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return True
    if tp is type(None) or tp is None:
        return value is None
    if origin in (Union, types.UnionType):
        return any(accepts(value, a) for a in typing.get_args(tp))
    if origin is Literal:
        return isinstance(value, str | int | float) and any(
            value == c and type(value) is type(c) for c in typing.get_args(tp)
        )
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is float:
        return _is_number(value)
    if tp is str:
        return isinstance(value, str)
    if origin in (list, tuple, Sequence) or tp in (list, tuple):
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        elem = args[0] if args else Any
        return isinstance(value, list | tuple) and all(accepts(v, elem) for v in value)
    if origin is dict or tp is dict or dataclasses.is_dataclass(tp):
        return isinstance(value, Mapping)
    return True


_NOUN = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
_PLURAL = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}


def describe(tp: Any, plural: bool = False) -> str:
    """What annotation `tp` asks for, in words (`float | None` -> "a number or null")."""
    origin = typing.get_origin(tp)
    if tp is type(None) or tp is None:
        return "null"
    if origin in (Union, types.UnionType):
        return " or ".join(describe(a, plural) for a in typing.get_args(tp))
    if origin is Literal:
        return "one of " + ", ".join(str(c) for c in typing.get_args(tp))
    if tp in _NOUN:
        return _PLURAL[tp] if plural else _NOUN[tp]
    if origin in (list, tuple, Sequence):
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        inner = describe(args[0], plural=True) if args else "values"
        return f"lists of {inner}" if plural else f"a list of {inner}"
    if origin is dict or tp is dict or dataclasses.is_dataclass(tp):
        return "mappings" if plural else "a mapping"
    return str(tp)


_SUFFIXED = re.compile(r"^\s*\d+(\.\d+)?\s*[kKmM]\s*$")


def check_value(key: str, value: Any, annotation: Any) -> None:
    """Raise `ValueError` naming `key` if `value` does not fit `annotation` (a type,
    e.g. `float | None`, as `hints` returns them)."""
    value = _plain(value)
    if accepts(value, annotation):
        return
    if typing.get_origin(annotation) is Literal:
        choices = ", ".join(str(c) for c in sorted(typing.get_args(annotation), key=str))
        raise ValueError(f"{key}={value!r}; valid choices: {choices}")
    hint = ""
    if isinstance(value, str) and _SUFFIXED.match(value):
        hint = " (write the number out, e.g. 8000: Hydra reads 8k as text)"
    raise ValueError(f"{key} must be {describe(annotation)}, got {value!r}{hint}")


def settings_from_cfg(cls, cfg: Mapping, prefix: str = "algo"):
    """`cls(**fields of cfg)` with every field's type checked, then `validate()`d."""
    kw = {}
    for name, tp in hints(cls).items():
        if name not in cfg:
            continue
        value = _plain(cfg[name])
        check_value(f"{prefix}.{name}", value, tp)
        kw[name] = float(value) if tp is float else value
    s = cls(**kw)
    s.validate()
    return s
