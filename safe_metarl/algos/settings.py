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
import re
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Union

from omegaconf import DictConfig, ListConfig, OmegaConf

from safe_metarl.modules.registry import backbone_names, get_backbone
from safe_metarl.runtime import ALLOCATORS
from safe_metarl.safety.qp_backends import BACKENDS
from safe_metarl.transforms.safety_filter import MARGINS, PARAM_SOURCES, STATE_SOURCES

QP_BACKENDS = tuple(sorted(BACKENDS))
#: the package each logger backend needs, and the extra of `safe-metarl` that installs it
LOGGER_PACKAGES = {"csv": None, "tensorboard": "tensorboard", "wandb": "wandb", "none": None}
LOGGER_BACKENDS = tuple(LOGGER_PACKAGES)
POLICIES = ("learned", "fixed")


# ---------------------------------------------------------------------------- the schema
@dataclass
class RunConfig:
    """The root keys of `config.yaml` (`python -m safe_metarl.train`)."""

    # environment steps over all envs
    total_frames: int = 300_000
    # batched environments
    num_envs: int = 32
    seed: int = 0
    device: str = "cpu"
    # torch intra-op threads (1 is as fast for these sizes and never stalls; null: torch default)
    threads: int | None = 1
    # the C allocator: tuned (large blocks from the heap, freed memory kept: about 2x on
    # the margin's filtered steps, the same numbers) | system (glibc's defaults); see
    # safe_metarl.runtime
    allocator: Literal[ALLOCATORS] = "tuned"
    # progress bar in a terminal (not a TTY: a log line every progress_interval_s instead)
    progress: bool = True
    # least seconds between two progress lines in logs (piped output, Slurm, train.log)
    progress_interval_s: float = 30.0
    run_dir: str = "outputs"
    checkpoint_every_frames: int | None = 100_000
    # a re-run of the same job continues from its last checkpoint
    resume: bool = True


@dataclass
class EvaluateConfig(RunConfig):
    """The root keys of `evaluate.yaml` (`python -m safe_metarl.evaluate`)."""

    # learned (needs run_dir=DIR) | fixed (task.fixed_gains, no network)
    policy: Literal[POLICIES] = "learned"
    # set by `run_dir=DIR` on the command line
    run_dir_in: str | None = None
    # also write trajectories.npz beside eval.json (for the report's figures)
    save_trajectories: bool = False
    # with run_dir: write eval.json (and trajectories.npz, bank.npz) here instead of in the
    # run directory (e.g. an evaluation on another bank that keeps the training's eval.json)
    out_dir: str | None = None
    output_dir: str = "outputs/eval"


@dataclass
class EvalConfig:
    """`eval.*`: the evaluation bank and what runs on it."""

    # size of the fixed evaluation bank
    episodes: int = 500
    # the bank is the same for every policy
    bank_seed: int = 2026
    # evaluate the trained policy on the bank when training ends
    at_end: bool = True
    # a saved bank (.npz) to evaluate on instead of generating one
    bank_file: str | None = None
    # evaluate: also write the bank used to bank.npz beside eval.json
    save_bank: bool = False
    # also run the fixed gains on the same cases: paired fuel difference (vs_fixed_*)
    compare_fixed: bool = True
    # keep the fixed gains' per-episode results in this folder, keyed by task, filter,
    # bank and code, and reuse them (a study's cells on one task run the baseline once)
    fixed_cache: str | None = None
    # a long bank rollout (train's final evaluation and its fixed baseline, evaluate) saves
    # its progress this often (s) beside its results and resumes from it (0: never)
    partial_every_s: float = 600.0
    # also evaluate every this many frames during training, logged as eval/* (0: off)
    every_frames: int = 0
    # cases in the periodic evaluation's bank (drawn from bank_seed)
    periodic_episodes: int = 32


# ---------------------------------------------------------------- the algorithms' settings
@dataclass
class SequenceSettings:
    """The options both algorithms share: discount, training sequences, exploration noise."""

    gamma: float = 0.995
    # L: loss steps per training sequence (PPO: rollout_len must be a multiple)
    chunk_len: int = 50
    # K: steps that warm the recurrent states, masked from the loss
    burn_in: int = 20
    # steps each exploration draw is held (1: white noise; see modules/exploration.py)
    noise_period: int = 1


@dataclass
class PPOSettings(SequenceSettings):
    """`algo=ppo`: the settings of `safe_metarl.algos.ppo.RecurrentPPO`."""

    lr: float = 3e-4
    # constant | linear (decay to 0 over total_frames)
    lr_schedule: str = "constant"
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coef: float = 0.01
    critic_coef: float = 0.5
    # T: steps per env per rollout
    rollout_len: int = 200
    # sequences per minibatch
    minibatch_chunks: int = 32
    epochs: int = 10
    max_grad_norm: float = 0.5
    # stop the epoch loop when the approximate KL exceeds this
    target_kl: float = 0.03
    # rewards are multiplied by this inside the loss
    reward_scale: float = 0.1
    # bootstrap V(s_T) where the horizon cuts an episode (false: the horizon ends the task)
    bootstrap_truncation: bool = True
    # where each sequence's burn-in starts: a zero state (Algorithm 1), or the recurrent
    # state the collector recorded at that step (the rollout's own policy: the first
    # epoch's ratio is exactly 1 even for a policy with a long memory)
    burn_in_state: Literal["zero", "stored"] = "zero"

    @classmethod
    def from_cfg(cls, cfg) -> PPOSettings:
        """From `cfg.algo`: every field's type checked ([`safe_metarl.algos.settings`][safe_metarl.algos.settings])."""
        return settings_from_cfg(cls, cfg)

    def validate(self) -> None:
        T, L, K = self.rollout_len, self.chunk_len, self.burn_in
        if L < 1 or T % L:
            raise ValueError(
                f"algo=ppo cuts each rollout of algo.rollout_len={T} steps into training "
                f"sequences of algo.chunk_len={L}: make rollout_len a multiple of chunk_len"
            )
        if not 0 <= K <= T:
            raise ValueError(
                f"algo.burn_in={K} must be in [0, rollout_len={T}]: the burn-in context is "
                f"the tail of the previous rollout"
            )
        if int(self.noise_period) < 1:
            raise ValueError(
                f"algo.noise_period={self.noise_period} must be >= 1 (1: white exploration noise)"
            )
        if self.lr_schedule not in ("constant", "linear"):
            raise ValueError(f"algo.lr_schedule must be constant|linear, got {self.lr_schedule!r}")


@dataclass
class SACSettings(SequenceSettings):
    """`algo=sac`: the settings of `safe_metarl.algos.sac.RecurrentSAC`."""

    # twin critics, and the actor unless actor_lr is set (Adam)
    lr: float = 1e-3
    # null: lr. A slow actor lets the critic lead (see sac.py, item 10)
    actor_lr: float | None = 1e-4
    # log-alpha (Adam)
    alpha_lr: float = 3e-4
    # Polyak factor of the target critics
    tau: float = 0.005
    # start at the floor (see sac.py, item 10)
    alpha_init: float = 0.05
    # floor of the automatically tuned entropy coefficient
    min_alpha: float = 0.05
    # null: -action_dim
    target_entropy: float | None = None
    # sequences per gradient step
    batch_size: int = 32
    # transitions (stored as buffer_size / chunk_len chunks of K+L+1 steps)
    buffer_size: int = 100_000
    # uniform actions in [-1, 1] before the policy acts
    init_random_frames: int = 2048
    # batched env steps per collector batch (frames = num_envs * train_freq)
    train_freq: int = 16
    # updates after every batch (replay ratio 4 * 32 * 50 / 512 = 12.5)
    gradient_steps: int = 4
    # actor and critics clipped separately
    max_grad_norm: float = 1.0
    # rewards are multiplied by this inside the loss
    reward_scale: float = 1.0
    # save the replay buffer in checkpoints (resume keeps its experience)
    checkpoint_buffer: bool = True
    # ... unless it holds more than this many MB (then a resumed run refills it)
    checkpoint_buffer_max_mb: float = 1024.0
    # 0: TD(0) targets (Algorithm 2); > 0: TD(lambda) along the replayed sequence
    lmbda: float = 0.0
    # > 0: penalise the policy mean's squared distance from the fixed gains (pre-tanh)
    anchor_coef: float | list[float] = 0.0

    @classmethod
    def from_cfg(cls, cfg) -> SACSettings:
        """From `cfg.algo`: every field's type checked ([`safe_metarl.algos.settings`][safe_metarl.algos.settings])."""
        return settings_from_cfg(cls, cfg)

    def validate(self) -> None:
        for name in ("chunk_len", "batch_size", "train_freq", "gradient_steps", "noise_period"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"algo.{name} must be >= 1, got {getattr(self, name)}")
        if self.burn_in < 0:
            raise ValueError(f"algo.burn_in must be >= 0, got {self.burn_in}")
        if self.buffer_size < self.chunk_len * self.batch_size:
            raise ValueError(
                f"algo.buffer_size={self.buffer_size} transitions cannot hold one batch of "
                f"algo.batch_size={self.batch_size} chunks of algo.chunk_len={self.chunk_len}; "
                f"raise buffer_size"
            )
        if any(c < 0 for c in self.anchor_coefs()):
            raise ValueError(f"algo.anchor_coef must be >= 0 (0: off), got {self.anchor_coef}")
        if not 0.0 <= self.lmbda <= 1.0:
            raise ValueError(f"algo.lmbda must be in [0, 1] (0: TD(0) targets), got {self.lmbda}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"algo.tau must be in (0, 1], got {self.tau}")
        if self.min_alpha is not None and self.min_alpha < 0:
            raise ValueError(f"algo.min_alpha must be >= 0 or null, got {self.min_alpha}")

    def anchor_coefs(self) -> list[float]:
        """`anchor_coef` as a list: one weight, or one per action dimension."""
        c = self.anchor_coef
        return [float(c)] if isinstance(c, int | float) else [float(x) for x in c]

    @property
    def anchored(self) -> bool:
        return any(c > 0 for c in self.anchor_coefs())


#: `algo.name` -> its settings dataclass
ALGO_SETTINGS = {"ppo": PPOSettings, "sac": SACSettings}


@dataclass
class CloneSettings:
    """`algo.clone`: start the policy by behaviour cloning a teacher
    ([`safe_metarl.algos.clone`][safe_metarl.algos.clone]); off while `teacher` is null."""

    # a name of safe_metarl.algos.teachers.TEACHERS (e.g. docking_schedule); null: no cloning
    teacher: str | None = None
    # the teacher's options (its options dataclass; unknown keys are refused)
    options: dict = field(default_factory=dict)
    # teacher rollout frames on the training envs (not counted in total_frames)
    frames: int = 100_000
    # passes over the teacher's sequences
    epochs: int = 30
    lr: float = 1e-3
    # sequences per minibatch
    minibatch_chunks: int = 64
    # PPO: fit the critic to the teacher's discounted returns as well
    critic: bool = True

    def validate(self) -> None:
        for name in ("frames", "epochs", "minibatch_chunks"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"algo.clone.{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"algo.clone.lr must be > 0, got {self.lr}")


@dataclass
class ModelOptions:
    """`algo.*` keys read by the model builders (`safe_metarl.algos.common`)."""

    # the critic(s) read the true state, hidden params and time left (asymmetric actor-critic)
    privileged_critic: bool = False
    # initial policy std (pre-tanh): wider exploration makes most QPs infeasible (SAC: 0.3)
    init_scale: float | list[float] = 0.1
    # upper bound of the policy std (pre-tanh); null: unbounded
    max_scale: float | None = None
    # start from a teacher by behaviour cloning (off by default)
    clone: CloneSettings = field(default_factory=CloneSettings)


@dataclass
class BackboneConfig:
    """`backbone.*`; `kwargs` are the backbone's own options (`BACKBONE_KWARGS`)."""

    name: str = "gru"
    # matched across backbones for a fair comparison
    hidden_size: int = 64
    num_layers: int = 1
    # feature extractor before the sequence module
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
    # log-uniform range of every class-K gain
    theta_range: list[float] = field(default_factory=lambda: [0.01, 10.0])
    # log-uniform range of the CLF gain c_V
    cv_range: list[float] = field(default_factory=lambda: [0.01, 10.0])
    nominal_control: bool = False
    # state and thrust noise of Table 2
    noise: bool = True
    # hidden parameters of Table 1
    randomize_params: bool = True
    settings: dict = field(default_factory=dict)
    reward: dict = field(default_factory=dict)
    fixed_gains: FixedGains = field(default_factory=FixedGains)
    # the untrained policy's mean starts at the fixed gains
    init_at_fixed_gains: bool = True
    infimum_smoothing: float | list[float | None] | None = None
    tune_rule: Literal["fuel", "completion"] = "fuel"
    # residual learning: a teacher of safe_metarl.algos.teachers (e.g. docking_guidance) as
    # the filter's prior; the policy's action is added to the teacher's, scaled by prior_scale
    # (one number or one per action dimension), so a zero action is the teacher. null: off
    prior: str | None = None
    # the prior teacher's options (its options dataclass; unknown keys are refused)
    prior_options: dict = field(default_factory=dict)
    prior_scale: float | list[float] = 0.1


@dataclass
class FilterConfig:
    """`filter.*`: the options of the `SafetyFilter` that are not the task's."""

    # batched (torch dual active-set, exact; enumeration fallback) | enumerate (the active-set
    # enumeration) | clarabel (the reference)
    qp: Literal[QP_BACKENDS] = "batched"
    # da: DA time-sampled margin (safe between samples, the default) | none: plain sampled condition
    # (no inter-sample guarantee)
    margin: Literal[MARGINS] = "da"
    # p in p * eps^2 of the CLF slack
    slack_weight: float = 100.0
    # true: the episode's parameters (as the reference); nominal
    param_source: Literal[PARAM_SOURCES] = "true"
    # measured: the filter works on the noisy state the policy observes; true: on the true state
    # (the reference code's filter; the state noise then reaches the policy only)
    state_source: Literal[STATE_SOURCES] = "measured"
    # k >= 0: the noise-robust margin (the true state within k sigma of the measurement, thrust
    # errors within k sigma, the task's known disturbances; needs margin=da); null: off
    robust: float | None = None
    # with robust: also cover the parameters the filter is told late (the adversarial chief's
    # spin rate, SafeControlEnv.model_error_bound); false leaves them out (an ablation)
    robust_model_error: bool = True
    # k: the filter re-solves every dt / k (margin for dt / k), the policy's gains held for dt
    substeps: int = 1
    # r in [1, substeps]: one DA margin expansion serves r substeps (its box covers their r
    # periods; the others reuse its bounds, SafetyFilter(margin_reuse)); 1: one per substep
    margin_reuse: int = 1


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


def backbone_kwargs(name: str) -> dict[str, Any]:
    """`backbone.kwargs` keys of backbone `name` and their types (its registry entry's
    options; none for an unknown name, which `validate` reports)."""
    if name not in backbone_names():
        return {}
    return get_backbone(name).options()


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
        hint = ""
        if isinstance(value, bool) and str(value).lower() in typing.get_args(annotation):
            hint = f" (quote it, {key}='{str(value).lower()}': Hydra reads {value} as a boolean)"
        raise ValueError(f"{key}={value!r}; valid choices: {choices}{hint}")
    hint = ""
    if isinstance(value, str) and _SUFFIXED.match(value):
        hint = " (write the number out, e.g. 8000: Hydra reads 8k as text)"
    raise ValueError(f"{key} must be {describe(annotation)}, got {value!r}{hint}")


def settings_from_cfg(cls, cfg: Mapping, prefix: str = "algo"):
    """`cls(**fields of cfg)` with every field's type checked (a dataclass-typed field
    built the same way), then `validate()`d if `cls` has that method; keys `cfg` lacks
    keep the dataclass default, keys that are no field are left to the schema check."""
    kw = {}
    for name, tp in hints(cls).items():
        if name not in cfg:
            continue
        value = _plain(cfg[name])
        key = f"{prefix}.{name}"
        if dataclasses.is_dataclass(tp) and isinstance(value, Mapping):
            kw[name] = settings_from_cfg(tp, value, prefix=key)
            continue
        check_value(key, value, tp)
        kw[name] = float(value) if tp is float else value
    s = cls(**kw)
    if callable(getattr(s, "validate", None)):
        s.validate()
    return s


# ------------------------------------------------------------------- Hydra's ConfigStore
def defaults(*classes) -> dict[str, Any]:
    """The default values of the fields of `classes` as one plain mapping (nested
    dataclasses as mappings): what a config node holds before its YAML deltas."""
    out: dict[str, Any] = {}
    for cls in classes:
        inst = cls()
        for f in dataclasses.fields(cls):
            v = getattr(inst, f.name)
            out[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return out


def schema_nodes() -> dict[str, dict[str, Any]]:
    """ConfigStore path (`schema/<group>/<name>`) -> the defaults it holds.

    The packaged YAML files start from these nodes (`defaults: [/schema/...@_here_]`) and
    hold only what differs. The nodes are plain (untyped): OmegaConf 2.3 has no `Union`
    or `Literal`, which the schema uses (`float | list[float]`, choice lists), so types
    are checked by [`check_config`][safe_metarl.validate.check_config] against the same
    dataclasses.
    """
    root = {k: v for k, v in defaults(EvaluateConfig).items() if k not in defaults(RunConfig)}
    nodes = {
        "schema/run": {**defaults(RunConfig), "eval": defaults(EvalConfig)},
        "schema/evaluate": root,
        "schema/backbone": defaults(BackboneConfig),
        "schema/task": defaults(TaskConfig),
        "schema/filter": defaults(FilterConfig),
        "schema/logger": defaults(LoggerConfig),
    }
    for name, cls in ALGO_SETTINGS.items():
        nodes[f"schema/algo/{name}"] = {"name": name, **defaults(cls, ModelOptions)}
    return nodes


def register_configs() -> None:
    """Store [`schema_nodes`][safe_metarl.algos.settings.schema_nodes] in Hydra's
    ConfigStore (idempotent); importing this module does it."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for path, node in schema_nodes().items():
        group, name = path.rsplit("/", 1)
        cs.store(group=group, name=name, node=node)


def load_option(group: str, option: str) -> DictConfig:
    """`conf/<group>/<option>.yaml` composed without a Hydra run: its schema node with
    the file's deltas merged on top (for code that reads one group's file, e.g. `api`).

    Examples:
        >>> load_option("algo", "ppo").rollout_len
        200
    """
    from importlib import resources

    from hydra.core.config_store import ConfigStore

    path = resources.files("safe_metarl.conf").joinpath(group, f"{option}.yaml")
    if not path.is_file():
        raise ValueError(f"no config {group}={option} (safe_metarl/conf/{group}/{option}.yaml)")
    with resources.as_file(path) as p:
        node = OmegaConf.load(p)
    out = OmegaConf.create({})
    for entry in node.pop("defaults", []) or []:
        if entry == "_self_":
            continue
        if not (isinstance(entry, str) and entry.startswith("/schema/")):
            raise ValueError(f"load_option({group!r}, {option!r}) cannot compose {entry!r}")
        stored = ConfigStore.instance().load(entry.split("@")[0].lstrip("/") + ".yaml")
        out = OmegaConf.merge(out, stored.node)
    return OmegaConf.merge(out, node)


register_configs()
