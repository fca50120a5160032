"""Batched TorchRL environments, one per scenario, and the task registry.

Examples:
    >>> from torchrl.envs.utils import check_env_specs
    >>> from safe_metarl.envs import DockingEnv
    >>> check_env_specs(DockingEnv(num_envs=2, seed=0))  # the bare scenario (no filter)

`safe_metarl.make_env` builds a scenario with its safety filter as training does.
"""

from __future__ import annotations

from safe_metarl.envs import cruise, docking, inspection
from safe_metarl.envs.base import EnvSettings, EvalBank, NoiseModel, RewardWeights, SafeControlEnv
from safe_metarl.envs.cruise import CruiseEnv
from safe_metarl.envs.docking import DockingAdversarialEnv, DockingEnv, DockingSettings
from safe_metarl.envs.filtered import FilteredEnv, QPFailureWarning
from safe_metarl.envs.inspection import (
    InspectionAdversarialEnv,
    InspectionEnv,
    InspectionSettings,
)

#: task name -> (env class, settings factory)
TASKS = {
    "cruise": (cruise.CruiseEnv, cruise.default_settings),
    "docking": (docking.DockingEnv, docking.default_settings),
    "docking_adversarial": (docking.DockingAdversarialEnv, docking.adversarial_settings),
    "inspection": (inspection.InspectionEnv, inspection.default_settings),
    "inspection_adversarial": (
        inspection.InspectionAdversarialEnv,
        inspection.adversarial_settings,
    ),
}


def task_names() -> list[str]:
    return sorted(TASKS)


def get_task(name: str):
    """`(env_class, settings_factory)` of a task, with a clear error for unknown names."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid choices: {task_names()}")
    return TASKS[name]


__all__ = [
    "TASKS",
    "CruiseEnv",
    "DockingAdversarialEnv",
    "DockingEnv",
    "DockingSettings",
    "EnvSettings",
    "EvalBank",
    "FilteredEnv",
    "InspectionAdversarialEnv",
    "InspectionEnv",
    "InspectionSettings",
    "NoiseModel",
    "QPFailureWarning",
    "RewardWeights",
    "SafeControlEnv",
    "get_task",
    "task_names",
]
