"""Batched TorchRL environments, one per scenario, and the task registry (`envs.registry`).

Examples:
    >>> from torchrl.envs.utils import check_env_specs
    >>> from safe_metarl.envs import DockingEnv
    >>> check_env_specs(DockingEnv(num_envs=2, seed=0))  # the bare scenario (no filter)

`safe_metarl.make_env` builds a scenario with its safety filter as training does.
"""

from __future__ import annotations

from safe_metarl.envs.base import EnvSettings, NoiseModel, RewardWeights, SafeControlEnv
from safe_metarl.envs.cruise import CruiseEnv
from safe_metarl.envs.docking import DockingAdversarialEnv, DockingEnv, DockingSettings
from safe_metarl.envs.filtered import FilteredEnv, QPFailureWarning
from safe_metarl.envs.inspection import (
    InspectionAdversarialEnv,
    InspectionEnv,
    InspectionSettings,
)
from safe_metarl.envs.registry import TaskSpec, get_task, register_task, task_names

__all__ = [
    "CruiseEnv",
    "DockingAdversarialEnv",
    "DockingEnv",
    "DockingSettings",
    "EnvSettings",
    "FilteredEnv",
    "InspectionAdversarialEnv",
    "InspectionEnv",
    "InspectionSettings",
    "NoiseModel",
    "QPFailureWarning",
    "RewardWeights",
    "SafeControlEnv",
    "TaskSpec",
    "get_task",
    "register_task",
    "task_names",
]
