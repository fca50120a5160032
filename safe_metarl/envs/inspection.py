"""Inspection of a spherical chief as a batched TorchRL environment (see
[`safe_metarl.systems.inspection`][safe_metarl.systems.inspection]), and its adversarial variant.

Defaults (the paper's Tables 1 and 2; SI units):

* `dt = 10 s`; horizon 1224 steps (3.4 h, about two revolutions of the Sun in the LVLH
  frame at the nominal mean motion), as the reference; RK4 with 5 substeps of 2 s (float64);
* initial state: range `U[50, 100] m` in a direction uniform on the sphere, at rest, Sun
  angle `θ_S ~ U[0, 2π)`; a position whose boresight is within 40 deg of the Sun is
  mirrored through the chief (as the reference), so every episode starts with a Sun angle
  `θ_b >= 40 deg` (the barrier needs `>= 30 deg`);
* 100 surface points on the chief's sphere (Fibonacci lattice, scaled by the episode's
  chief radius); a point is *inspected* once it is in the sensor's 60 deg field of view,
  faces the deputy and is lit by the Sun (`visible_points`);
* observation (11-D, min-max scaled): the noisy `[x, y, z, v_x, v_y, v_z]`, the Sun angle
  `θ_S` wrapped to `[0, 2π)`, the number of inspected points, and the unit vector from
  the deputy to the largest cluster of uninspected points (batched, deterministic K-means
  with 4 clusters, `largest_cluster_direction`);
* state noise `σ_r = 0.1 m`, `σ_v = 2 mm/s` per axis (the Sun angle is known exactly),
  thrust magnitude error 5 %, in-plane and out-of-plane direction errors 0.1 deg;
* action: the ICCBF gains (two per barrier) and a nominal thrust `u_nom = a u_max` that
  the QP minimally modifies (`nominal_control: true`); no CLF;
* reward: the paper's per-step terms plus `w_cov` per newly inspected point;
  completion: the fraction of points inspected by the end of the episode.

The adversarial variant ([`InspectionAdversarialEnv`][safe_metarl.envs.inspection.InspectionAdversarialEnv]) pushes the deputy away from
the chief with a per-episode budget `Δv_total ~ U(0.5, 5) m/s`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded

from safe_metarl.envs.base import EnvSettings, NoiseModel, RewardWeights, SafeControlEnv
from safe_metarl.envs.registry import TimeSeries, register_scenario
from safe_metarl.systems.inspection import (
    SUN_BARRIER_FORMS,
    Inspection,
    InspectionAdversarial,
    cluster_direction,
    fibonacci_sphere,
    largest_cluster_centroid,
    visible_points,
)

#: int64 (1,): number of surface points inspected so far (inspection tasks)
POINTS_INSPECTED = "points_inspected"


@dataclass
class InspectionSettings(EnvSettings):
    """`EnvSettings` plus the inspection geometry.

    Attributes:
        n_points: surface points on the chief.
        n_clusters, kmeans_iters: K-means of the uninspected points (observation).
        init_range: `(min, max)` initial range (m).
        init_sun_angle: smallest initial boresight-Sun angle `θ_b` (rad); closer
            positions are mirrored through the chief.
        sun_barrier: `"angle"` (the paper's `θ_b - α_FOV/2`, default) or `"cosine"`
            (`cos(α_FOV/2) - cos θ_b`: the same set, smooth where the angle has its kink,
            at `θ_b = π`; see `safe_metarl.systems.inspection.Inspection`).
    """

    n_points: int = 100
    n_clusters: int = 4
    kmeans_iters: int = 10
    init_range: tuple[float, float] = (50.0, 100.0)
    init_sun_angle: float = math.radians(40.0)
    sun_barrier: str = "angle"


def default_settings(**overrides) -> InspectionSettings:
    """Inspection settings; keyword overrides replace fields of `InspectionSettings`."""
    s = InspectionSettings(
        dt=10.0,
        horizon=1224,
        substeps=5,
        obs_low=(-800.0, -800.0, -800.0, -5.0, -5.0, -5.0, 0.0, 0.0, -1.0, -1.0, -1.0),
        obs_high=(800.0, 800.0, 800.0, 5.0, 5.0, 5.0, 2 * math.pi, 100.0, 1.0, 1.0, 1.0),
        # the box only documents the ranges: sample_initial_state draws them
        init_low=(-100.0, -100.0, -100.0, 0.0, 0.0, 0.0, 0.0),
        init_high=(100.0, 100.0, 100.0, 0.0, 0.0, 0.0, 2 * math.pi),
        noise=NoiseModel(
            sigma_state=(0.1, 0.1, 0.1, 0.002, 0.002, 0.002, 0.0),
            sigma_u=0.05,
            sigma_gamma=math.radians(0.1),
            sigma_beta=math.radians(0.1),
        ),
        reward=RewardWeights(w_u=0.02, w_fail=10.0, w_h=1.0, w_cov=0.1),
    )
    for k, v in overrides.items():
        setattr(s, k, v)
    return s


class InspectionEnv(SafeControlEnv):
    """Batched 3-D inspection environment.

    Examples:
        >>> from safe_metarl.envs.inspection import InspectionEnv
        >>> env = InspectionEnv(num_envs=4, seed=0)
        >>> td = env.rollout(3)  # random thrusts, no safety filter
        >>> td["next", "observation"].shape, td["next", "points_inspected"].shape
        (torch.Size([4, 3, 11]), torch.Size([4, 3, 1]))
    """

    system: Inspection = Inspection()
    settings: InspectionSettings

    def __init__(self, num_envs: int = 1, settings: InspectionSettings | None = None, **kwargs):
        settings = settings or default_settings()
        if settings.obs_high[7] != settings.n_points:
            # keep the count's scaling consistent with the number of points
            hi = (*settings.obs_high[:7], float(settings.n_points), *settings.obs_high[8:])
            settings = dataclasses.replace(settings, obs_high=hi)
        super().__init__(num_envs, settings, **kwargs)
        self._normals = fibonacci_sphere(settings.n_points, device=self.device)
        B = self.batch_size[0]
        self._inspected = torch.zeros(B, settings.n_points, dtype=torch.bool, device=self.device)
        self._n_new = torch.zeros(B, dtype=torch.float64, device=self.device)
        # K-means of the uninspected points, redone only where the inspected set changed
        self._centroid = torch.zeros(B, 3, dtype=torch.float64, device=self.device)
        self._stale = torch.ones(B, dtype=torch.bool, device=self.device)

    @classmethod
    def system_for(cls, settings: InspectionSettings) -> Inspection:
        if settings.sun_barrier not in SUN_BARRIER_FORMS:
            raise ValueError(
                f"task.settings.sun_barrier must be one of {SUN_BARRIER_FORMS}, "
                f"got {settings.sun_barrier!r}"
            )
        sys0 = cls.system
        if settings.sun_barrier == sys0.sun_barrier:
            return sys0
        return type(sys0)(sys0.fov, sys0.mu, sun_barrier=settings.sun_barrier)

    @classmethod
    def observation_size(cls) -> int:
        return 11

    def _make_specs(self, n: int, m: int) -> None:
        super()._make_specs(n, m)
        self.observation_spec[POINTS_INSPECTED] = Unbounded(
            shape=(*self.batch_size, 1), dtype=torch.int64, device=self.device
        )

    # ------------------------------------------------------------------------ sampling
    def sample_initial_state(self, n: int, params: dict[str, torch.Tensor]) -> torch.Tensor:
        """Range `U[50, 100]` m, uniform direction, at rest, `θ_S ~ U[0, 2π)`; mirrored
        through the chief where the boresight would be within `init_sun_angle` of the Sun."""
        s = self.settings
        f64 = dict(dtype=torch.float64, device=self.device)
        rng = self._uniform((n,), s.init_range[0], s.init_range[1])
        d = torch.randn((n, 3), generator=self.rng, **f64)
        d = d / d.norm(dim=-1, keepdim=True)
        theta_s = self._uniform((n,), 0.0, 2 * math.pi)
        sun = torch.stack((torch.cos(theta_s), torch.sin(theta_s), torch.zeros_like(theta_s)), -1)
        near_sun = (-d * sun).sum(-1) > math.cos(s.init_sun_angle)  # θ_b < init_sun_angle
        d = torch.where(near_sun[:, None], -d, d)
        x = torch.zeros(n, self.system.state_dim, **f64)
        x[:, :3] = rng[:, None] * d
        x[:, 6] = theta_s
        return x

    # ------------------------------------------------------------------------ coverage
    def visible(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, N)` bool: points the sensor inspects at the true state `x`."""
        return visible_points(
            x[:, :3], x[:, 6], self._normals, self._params["chief_radius"], self.system.fov
        )

    def _on_reset(self, mask: torch.Tensor | None) -> None:
        seen = self.visible(self._x)
        zero = torch.zeros_like(self._n_new)
        if mask is None:
            self._inspected, self._n_new = seen, zero
            self._stale = torch.ones_like(self._stale)
        else:
            self._inspected = torch.where(mask[:, None], seen, self._inspected)
            self._n_new = torch.where(mask, zero, self._n_new)
            self._stale = self._stale | mask

    def _on_step(self, x_prev: torch.Tensor, x_next: torch.Tensor) -> None:
        seen = self.visible(x_next)
        new = seen & ~self._inspected
        self._n_new = new.sum(-1).to(torch.float64)
        self._stale = self._stale | new.any(-1)
        self._inspected = self._inspected | seen

    def extra_reward(self, x_prev, x_next) -> torch.Tensor:
        """`w_cov` times the number of points inspected for the first time this step."""
        return self.settings.reward.w_cov * self._n_new

    # ----------------------------------------------------------------------- observation
    def observe(self, x_meas: torch.Tensor) -> torch.Tensor:
        """`[x, y, z, v_x, v_y, v_z, θ_S mod 2π, n_inspected, d̂]` scaled to `[-1, 1]`."""
        s = self.settings
        remaining = ~self._inspected
        if bool(self._stale.any()):  # re-cluster only the envs whose coverage changed
            idx = self._stale.nonzero()[:, 0]
            c = largest_cluster_centroid(
                remaining[idx], self._normals, s.n_clusters, s.kmeans_iters
            )
            self._centroid = self._centroid.index_copy(0, idx, c)
            self._stale = torch.zeros_like(self._stale)
        d = cluster_direction(
            x_meas[:, :3], self._centroid, self._params["chief_radius"], remaining.any(-1)
        )
        count = self._inspected.sum(-1, keepdim=True).to(x_meas.dtype)
        raw = torch.cat(
            (x_meas[:, :6], torch.remainder(x_meas[:, 6:7], 2 * math.pi), count, d), dim=-1
        )
        return super().observe(raw)

    def _observation_td(self, x_meas, thrust, h, V, thrust_norm=None) -> dict:
        out = super()._observation_td(x_meas, thrust, h, V, thrust_norm)
        out[POINTS_INSPECTED] = self._inspected.sum(-1, keepdim=True)
        return out


def completion(env: InspectionEnv, rollout: TensorDictBase, valid: torch.Tensor) -> torch.Tensor:
    """Fraction of the surface points inspected by the end of each episode: `(B,)`."""
    last = (valid.sum(-1) - 1).clamp(min=0).unsqueeze(-1)
    count = rollout.get(("next", POINTS_INSPECTED))[..., 0].gather(1, last)[:, 0]
    return count.to(torch.float64) / env.settings.n_points


def trajectory_extras(env: InspectionEnv, over_time) -> dict:
    """`coverage` `(E, T+1)`: the fraction of points inspected."""
    return {"coverage": over_time(POINTS_INSPECTED)[..., 0] / env.settings.n_points}


def plot_xy(ax, z, episodes, colour) -> None:
    """The `XY` path over the keep-in annulus and the keep-out zone."""
    import numpy as np

    e = episodes[0]
    r_in = float(z["chief_radius"][e] + z["deputy_radius"][e])
    r_out = float(z["keep_in_radius"][e])
    reach = r_in
    for e in episodes:
        x, y = z["state"][e, :, 0], z["state"][e, :, 1]
        ax.plot(x, y, color=colour(e), lw=0.8, alpha=0.8, zorder=2)
        ax.plot(x[0], y[0], "o", color=colour(e), ms=3, zorder=2, label="initial position")
        reach = max(reach, float(np.nanmax(np.hypot(x, y))))
    # zoom on the paths (the keep-in radius is ~10x the usual range), the annulus behind
    lim = min(1.15 * r_out, max(1.2 * reach, 3.0 * r_in))
    a = np.linspace(0.0, 2.0 * np.pi, 361)
    ax.fill(
        np.concatenate((r_out * np.cos(a), r_in * np.cos(a[::-1]))),
        np.concatenate((r_out * np.sin(a), r_in * np.sin(a[::-1]))),
        color="C2",
        alpha=0.12,
        lw=0,
        label=f"keep-in annulus ($R_{{max}}$ = {r_out:.0f} m)",
    )
    ax.plot(r_out * np.cos(a), r_out * np.sin(a), color="C2", lw=0.8)
    ax.fill(r_in * np.cos(a), r_in * np.sin(a), color="0.5", alpha=0.6, lw=0, label="keep-out zone")
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("$x$ (m)")
    ax.set_ylabel("$y$ (m)")


def adversarial_settings(**overrides) -> InspectionSettings:
    """Adversarial inspection: the cooperative defaults (the push uses their horizon)."""
    return default_settings(**overrides)


class InspectionAdversarialEnv(InspectionEnv):
    """Inspection of a chief that pushes the deputy away (the paper's adversarial target).

    The paper writes the push on the discrete CW dynamics as
    `x_{k+1} = Φ(T) x_k + Γ(T) u_k - Γ(T) d_k` with `d_k = -Δv_k r_k / ||r_k||`, and a
    per-episode budget `Δv_total ~ U(0.5, 5) m/s` spread evenly over the `N`-step
    horizon, `Δv_k = Δv_total / N`. Here `Γ(T)` is the zero-order-hold input matrix of an
    *acceleration*, so `d_k` is taken as an acceleration of magnitude `Δv_k / T` held
    over the step, directed along `r_k / ||r_k||` at the sample: each step then changes the
    velocity by exactly `Δv_k` (in the absence of other forces) and the pushes of a full
    episode add up to `Δv_total`. It enters the RK4 integration as the external force
    `m Δv_k / T r̂_k` ([`external_force`][safe_metarl.envs.base.SafeControlEnv.external_force]), which is not the deputy's fuel and which the
    safety filter does not model. `Δv_total` is the episode's hidden parameter
    `push_dv_total`; `N` is the configured horizon.

    Examples:
        >>> from safe_metarl.envs.inspection import InspectionAdversarialEnv
        >>> env = InspectionAdversarialEnv(num_envs=2, seed=0)
        >>> td = env.reset()
        >>> bool(((td["params", "push_dv_total"] >= 0.5) & (td["params", "push_dv_total"] <= 5)).all())
        True
    """

    system: Inspection = InspectionAdversarial()

    def __init__(self, num_envs: int = 1, settings: InspectionSettings | None = None, **kwargs):
        super().__init__(num_envs, settings or adversarial_settings(), **kwargs)

    def push_per_step(self) -> torch.Tensor:
        """`Δv_k = Δv_total / N` of each environment (m/s): `(B,)`."""
        return self._params["push_dv_total"] / self.settings.horizon

    def external_force(self, x: torch.Tensor) -> torch.Tensor:
        r = x[:, :3]
        rhat = r / r.norm(dim=-1, keepdim=True).clamp_min(1e-300)
        accel = self.push_per_step() / self.settings.dt
        return (self._params["mass"] * accel)[:, None] * rhat

    def disturbance_bound(self) -> torch.Tensor:
        return self._params["mass"] * self.push_per_step() / self.settings.dt


register_scenario(
    "inspection",
    "Inspection",
    (InspectionEnv, default_settings),
    (InspectionAdversarialEnv, adversarial_settings),
    fuel_unit="m/s",
    fuel_per_mass=True,
    plot=plot_xy,
    plot_needs=("chief_radius", "deputy_radius", "keep_in_radius"),
    series=(TimeSeries("coverage", "coverage (%)", 100.0),),
    completion=completion,
    trajectory_extras=trajectory_extras,
    separate_states={"theta_s": "sun_angle"},
)
