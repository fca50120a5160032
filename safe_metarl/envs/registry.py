"""The task registry: one entry per task, read by every layer above the envs.

A [`TaskSpec`][safe_metarl.envs.registry.TaskSpec] carries what the rest of the package needs
about a task: the env class and its settings factory (training, evaluation, tuning,
benchmarks), how it is reported (display name, cooperative or adversarial group, the
units of fuel and of the CLF, the trajectory plot) and its evaluation
schema (the completion metric, per-episode extras, the arrays `trajectories.npz` adds).
Each scenario registers its tasks next to its env with
[`register_task`][safe_metarl.envs.registry.register_task]; lists of task names are read
from here ([`task_names`][safe_metarl.envs.registry.task_names]), never kept by hand.

A task outside the package (e.g. the test tree's disc scenario) registers itself when its
module is imported. Its task YAML names that module (`task.module`), the entry points
import it when they read the config ([`load_task_module`][safe_metarl.envs.registry.load_task_module]),
and an `eval.json` of such a task records it as `task_module`, so `report` finds the
entry too.

Examples:
    >>> from safe_metarl.envs.registry import get_task, task_names
    >>> spec = get_task("docking_adversarial")
    >>> spec.label, spec.group, spec.fuel_unit
    ('Adversarial Docking', 'adversarial', 'm/s')
    >>> task_names(group="cooperative")
    ['cruise', 'docking', 'inspection']
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from safe_metarl import keys

if TYPE_CHECKING:
    import torch
    from tensordict import TensorDictBase

#: the groups a task belongs to, in the order `report` shows them
GROUPS = ("cooperative", "adversarial")

#: `draw(ax, z, episodes, colour)`: a task's trajectory panel on a matplotlib `Axes` from
#: the arrays `z` of `trajectories.npz`, for the episode indices `episodes`, each drawn in
#: `colour(e)`; it labels the artists its legend needs (nothing to import to define one)
TrajectoryPlot = Callable[[Any, Mapping[str, Any], list[int], Callable[[int], str]], None]


@dataclass(frozen=True)
class TimeSeries:
    """An extra per-task panel of the trajectory figure: `scale * z[key]` over time.

    Attributes:
        key: the `(E, T+1)` array of `trajectories.npz` (e.g. `coverage`).
        label: the y-axis label, in words with its unit.
        scale: factor applied before plotting (e.g. 100 for a percentage).
    """

    key: str
    label: str
    scale: float = 1.0


@dataclass(frozen=True)
class TaskSpec:
    """A registered task.

    Attributes:
        name: the task's name (`task.name` in the config, `task` in `eval.json`).
        env_class: its `SafeControlEnv` subclass.
        settings_factory: `settings_factory()` returns the default settings.
        label: display name in tables and figures (e.g. `"Cooperative Docking"`).
        group: `"cooperative"` or `"adversarial"` (the report's meta-scatter figures).
        fuel_unit: unit of the fuel metric (`"m/s"` for `Δv`, `"g0*s"` for cruise).
        fuel_per_mass: fuel is `Δv` (thrust over the episode's `mass`), else `∫||u|| dt`.
        clf_unit: unit of the CLF `V` in figures (`"-"` when unknown or none).
        plot: the trajectory panel (`TrajectoryPlot`: `draw(ax, z, episodes, colour)`),
            drawn when `trajectories.npz` holds `plot_needs`; `None`: barriers and CLF only.
        plot_needs: the arrays `plot` reads besides `state`.
        series: extra panels over time after the barriers and the CLF.
        completion: `completion(env, rollout, valid) -> (B,)` float: the task's completion
            of each episode of a `(B, T)` rollout (`valid`: the `(B, T)` steps of each
            first episode); `None`: the task has none.
        episode_extras: `episode_extras(env, rollout, valid) -> {name: (B,)}`: extra
            per-episode metrics (NaN where undefined), reported as `<name>_mean`.
        trajectory_extras: `trajectory_extras(env, over_time) -> {name: array}`: extra
            arrays of `trajectories.npz`; `over_time(key)` is the `(E, T+1, ...)` array
            of a rollout key (the reset sample, then every step's), NaN after the end.
        separate_states: state components saved as arrays of their own instead of in
            `state` (inspection's Sun angle: `{"theta_s": "sun_angle"}`).
        named_states: state components also saved as arrays of their own.
        module: the module that registered the task (imported to find it again).
        config_dir: for a task outside the package, the Hydra config directory that holds
            its `task/<name>.yaml` (added to `hydra.searchpath` where the package
            composes a config itself, e.g. the benchmarks); empty for the package's own.
    """

    name: str
    env_class: type
    settings_factory: Callable[[], Any]
    label: str
    group: str = "cooperative"
    fuel_unit: str = "m/s"
    fuel_per_mass: bool = True
    clf_unit: str = "-"
    plot: TrajectoryPlot | None = None
    plot_needs: tuple[str, ...] = ()
    series: tuple[TimeSeries, ...] = ()
    completion: Callable | None = None
    episode_extras: Callable | None = None
    trajectory_extras: Callable | None = None
    separate_states: Mapping[str, str] = field(default_factory=dict)
    named_states: Mapping[str, str] = field(default_factory=dict)
    module: str = ""
    config_dir: str = ""

    def __post_init__(self):
        if self.group not in GROUPS:
            raise ValueError(
                f"task {self.name!r}: group={self.group!r}; valid choices: {', '.join(GROUPS)}"
            )
        if not self.module:
            object.__setattr__(self, "module", self.env_class.__module__)

    @property
    def external(self) -> bool:
        """Registered outside the package (its module must be imported to find it)."""
        return not self.module.startswith("safe_metarl.")


_TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec) -> TaskSpec:
    """Add `spec` to the registry (again from the same module: replaced).

    Raises:
        ValueError: another module already registered a task of that name.
    """
    old = _TASKS.get(spec.name)
    if old is not None and old.module != spec.module:
        raise ValueError(
            f"task {spec.name!r} is already registered by {old.module}; {spec.module} "
            f"cannot register it again (choose another name)"
        )
    _TASKS[spec.name] = spec
    return spec


def _builtins() -> None:
    import safe_metarl.envs  # noqa: F401 (registers the package's own tasks)


def load_task_module(module: str | None) -> None:
    """Import `module` (a task's `task.module`) so that its tasks register; `None`: none.

    Raises:
        ConfigError: the module cannot be imported.
    """
    if not module:
        return
    try:
        importlib.import_module(str(module))
    except ImportError as e:
        from safe_metarl.errors import ConfigError

        raise ConfigError(f"task.module={module!r} cannot be imported: {e}") from e


def find_task(name: str, module: str | None = None) -> TaskSpec | None:
    """The entry of task `name`, importing `module` first if given; `None` if unknown."""
    _builtins()
    if name not in _TASKS and module:
        try:
            importlib.import_module(str(module))
        except ImportError:
            return None
    return _TASKS.get(name)


def get_task(name: str, module: str | None = None) -> TaskSpec:
    """The entry of task `name` (importing `module` first if it is not registered).

    Raises:
        ValueError: no such task; the message lists the registered ones.
    """
    spec = find_task(name, module)
    if spec is None:
        hint = f" (module {module} was imported)" if module else ""
        raise ValueError(f"unknown task {name!r}{hint}; valid choices: {task_names()}")
    return spec


def task_names(group: str | None = None) -> list[str]:
    """Registered task names: cooperative tasks first, then adversarial ones, each in
    registration order (the paper's order); `group` keeps one group."""
    _builtins()
    if group is not None and group not in GROUPS:
        raise ValueError(f"group={group!r}; valid choices: {', '.join(GROUPS)}")
    names = [n for g in GROUPS for n, s in _TASKS.items() if s.group == g]
    return [n for n in names if group is None or _TASKS[n].group == group]


def task_list(group: str = "") -> str:
    """`task_names(group)` as one comma-separated string: the `${tasks:}` resolver
    (`${tasks:cooperative}`, `${tasks:adversarial}`) of the sweep files
    (`conf/experiment/`, `conf/study.yaml`), registered by `train` and `study`."""
    return ",".join(task_names(group or None))


def unregister_task(name: str) -> None:
    """Remove a task (tests that register a scenario of their own clean up with it)."""
    _TASKS.pop(name, None)


def register_scenario(
    name: str,
    label: str,
    cooperative: tuple[type, Callable],
    adversarial: tuple[type, Callable] | None = None,
    **reporting: Any,
) -> None:
    """Register a scenario's cooperative task `name` ("Cooperative <label>") and, if given,
    its adversarial variant `name_adversarial` ("Adversarial <label>"), sharing `reporting`
    (the [`TaskSpec`][safe_metarl.envs.registry.TaskSpec] fields after the group)."""
    variants = [(name, "Cooperative", "cooperative", cooperative)]
    if adversarial is not None:
        variants.append((f"{name}_adversarial", "Adversarial", "adversarial", adversarial))
    for task, word, group, (env_class, factory) in variants:
        register_task(TaskSpec(task, env_class, factory, f"{word} {label}", group, **reporting))


# ------------------------------------------------------------- shared by evaluation hooks
def step_fuel(rollout: TensorDictBase, dt: float, mass_normalised: bool = False) -> torch.Tensor:
    """`(B, T)` fuel of each step: the executed thrust's norm times `dt` (over the mass:
    `Δv`, where `mass_normalised`)."""
    nxt = rollout.get("next")
    thrust_norm = nxt.get(keys.THRUST_NORM, None)
    mag = nxt.get(keys.THRUST).norm(dim=-1) if thrust_norm is None else thrust_norm.squeeze(-1)
    if mass_normalised:  # the episode's mass (a rollout of bare env steps has it under next)
        mass = rollout.get((keys.PARAMS, "mass"), None)
        mag = mag / (nxt.get((keys.PARAMS, "mass")) if mass is None else mass)
    return mag * dt
