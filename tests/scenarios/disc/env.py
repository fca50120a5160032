"""The disc scenario as a batched env, and its registry entry (importing this registers
the task `disc`; its task YAML, `task/disc.yaml` beside this file, names this module).

Defaults: `dt = 0.1 s`, 30 s (300 steps), the vehicle starts at rest at
`(-10 m, p_y)`, `p_y ~ U[-1, 1] m`, on the far side of the disc from the goal; small
state noise and a 5 % thrust-magnitude error. Completion: the final distance to the goal
is under 2 m.
"""

from __future__ import annotations

from pathlib import Path

import torch

from safe_metarl import keys
from safe_metarl.envs.base import EnvSettings, NoiseModel, RewardWeights, SafeControlEnv
from safe_metarl.envs.registry import TaskSpec, register_task
from tests.scenarios.disc.system import GOAL, DiscAvoidance


def default_settings(**overrides) -> EnvSettings:
    """The disc scenario's settings; keyword overrides replace fields."""
    s = EnvSettings(
        dt=0.1,
        horizon=300,
        substeps=4,
        obs_low=(-15.0, -15.0, -5.0, -5.0),
        obs_high=(15.0, 15.0, 5.0, 5.0),
        init_low=(-10.0, -1.0, 0.0, 0.0),
        init_high=(-10.0, 1.0, 0.0, 0.0),
        noise=NoiseModel(sigma_state=(0.01, 0.01, 0.001, 0.001), sigma_u=0.05),
        reward=RewardWeights(w_u=0.1, w_fail=10.0, w_h=1.0, w_V=0.01, rho_V=4.0),
    )
    for k, v in overrides.items():
        setattr(s, k, v)
    return s


class DiscEnv(SafeControlEnv):
    """Batched disc-avoidance environment."""

    system = DiscAvoidance()

    def __init__(self, num_envs: int = 1, settings: EnvSettings | None = None, **kwargs):
        super().__init__(num_envs, settings or default_settings(), **kwargs)


def completion(env: DiscEnv, rollout, valid: torch.Tensor) -> torch.Tensor:
    """1 where the episode's last state is within 2 m of the goal: `(B,)` float."""
    last = (valid.sum(-1) - 1).clamp(min=0)
    x = rollout.get(("next", keys.STATE))[torch.arange(valid.shape[0]), last]
    goal = torch.tensor(GOAL, dtype=x.dtype)
    return ((x[:, :2] - goal).norm(dim=-1) < 2.0).to(torch.float64)


def plot_xy(ax, z, episodes, colour) -> None:
    """The paths around the disc (the first episode's radius) and the goal."""
    import numpy as np

    for e in episodes:
        ax.plot(z["state"][e, :, 0], z["state"][e, :, 1], color=colour(e), lw=0.8)
    a = np.linspace(0.0, 2.0 * np.pi, 181)
    r = float(z["radius"][episodes[0]])
    ax.fill(r * np.cos(a), r * np.sin(a), color="0.5", alpha=0.6, lw=0, label="disc")
    ax.plot(*GOAL, "k*", ms=8, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("$p_x$ (m)")
    ax.set_ylabel("$p_y$ (m)")


register_task(
    TaskSpec(
        name="disc",
        env_class=DiscEnv,
        settings_factory=default_settings,
        label="Disc Avoidance",
        fuel_unit="m/s",  # ∫||u|| dt of an acceleration: Δv
        fuel_per_mass=False,
        clf_unit="m²",
        plot=plot_xy,
        plot_needs=("radius",),
        completion=completion,
        config_dir=str(Path(__file__).parent),
    )
)
