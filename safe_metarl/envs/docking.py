"""Docking with a spinning chief as a batched TorchRL environment (see
[`safe_metarl.systems.docking`][safe_metarl.systems.docking]), and its adversarial variant.

Defaults (the paper's Tables 1 and 2; SI units):

* `dt = 0.1 s`, horizon 50 s (500 steps), RK4 with 4 substeps per step (float64);
* initial state `[100 m, p_y, 0, 0, 0]` with `p_y ~ U[-w, w]`,
  `w = 0.7 (100 m - rho) tan(gamma)` of the episode's port offset and cone: the chaser
  starts at rest inside the cone, at most 70 % of the cone's half-width off its axis (see
  `docs/scenarios/docking.md` for why not closer to the edge);
* state noise `sigma_r = 0.1 m`, `sigma_v = 2 mm/s` per axis (`phi` is measured
  exactly: Table 2 lists no attitude error), thrust magnitude error 5 %, in-plane direction
  error 0.1 deg;
* success ("docked", the port's capture range): `||r_cp|| <= dock_radius` (3 m) with a
  speed relative to the port of at most `dock_speed` (0.5 m/s), inside the cone; the
  episode then terminates (the goal), so safety is judged "until the goal was reached" as
  in the paper's protocol. 3 m is what the CLF can reach in 50 s: the QP never closes
  faster than its guidance law `v = -r_cp / 10 s`, and the CLF-only QP (no cone, no
  noise, a slack weight suited to newtons) reaches 3 m after 39 s in the median case but
  is still 0.8 m away at 50 s (see `docs/scenarios/docking.md`);
* fuel as total `Δv` (m/s); extra metrics (`episode_extras`): time of
  flight to the dock (s) and the approach-angle error at the dock (deg).

The adversarial variant ([`DockingAdversarialEnv`][safe_metarl.envs.docking.DockingAdversarialEnv]) lets the chief steer its spin rate
against the chaser (the paper's adversary) and tells the safety filter the rate one step
late; horizon 100 s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDictBase

from safe_metarl import keys
from safe_metarl.envs.base import EnvSettings, NoiseModel, RewardWeights, SafeControlEnv
from safe_metarl.envs.registry import register_scenario, step_fuel
from safe_metarl.systems.docking import BARRIER_FORMS, Docking

#: `DockingSettings.success`: the physical capture (ours) and the reference code's CLF rule
SUCCESS_RULES = ("dock", "clf")


@dataclass
class DockingSettings(EnvSettings):
    """`EnvSettings` plus the docking geometry of the initial states and of success.

    Attributes:
        init_range: initial `p_x` (m).
        init_cone_fraction: `p_y` is uniform within this fraction of the cone's
            half-width at `p_x = init_range`.
        dock_radius: success tolerance on `||r_cp||` (m).
        dock_speed: success tolerance on the speed relative to the port (m/s).
        success: the success rule. `"dock"` (default): within `dock_radius` of the port
            at most `dock_speed` relative to it, inside the cone. `"clf"`: the reference
            code's rule, the CLF of the true state at most `reward.rho_V` (0.03 (m/s)²,
            the chaser tracks the guidance law `v = -r_cp / 10 s` within 0.17 m/s), inside
            the cone; the law reaches it about 50 m from the port (see
            `docs/scenarios/docking.md`, "Our protocol and the reference code's").
        barrier: the cone's barrier function: `"cosine"` (the paper's, default),
            `"scaled"` (the same cone times `||r_cp||`, whose gradient does not vanish on
            the axis; a departure: see `docs/scenarios/docking.md`, "The scaled barrier")
            or `"wedge"` (the same cone as two half-planes, one barrier per edge, in m:
            three gains per edge in the action; "The wedge barrier"). It changes
            everything that reads `h`: the recorded `h` (then in m; with the wedge one
            column per edge), the reward's `w_h` term, and the adversary's comparison of
            its two probes (the tightest edge).
        omega_min, omega_max: admissible spin rates of the adversary (rad/s).
        omega_step: the adversary's probe `Δω` and rate step `Δω_max` (rad/s).
    """

    init_range: float = 100.0
    init_cone_fraction: float = 0.7
    dock_radius: float = 3.0
    dock_speed: float = 0.5
    success: Literal[SUCCESS_RULES] = "dock"
    barrier: Literal[BARRIER_FORMS] = "cosine"
    omega_min: float = 0.0
    omega_max: float = math.radians(0.7)
    omega_step: float = math.radians(0.02)


def default_settings(**overrides) -> DockingSettings:
    """Docking settings; keyword overrides replace fields of `DockingSettings`."""
    s = DockingSettings(
        dt=0.1,
        horizon=500,
        substeps=4,
        obs_low=(-120.0, -120.0, -10.0, -10.0, 0.0),
        obs_high=(120.0, 120.0, 10.0, 10.0, 1.3),
        # the box only documents the ranges: sample_initial_state draws p_y in the cone
        init_low=(100.0, -13.4, 0.0, 0.0, 0.0),
        init_high=(100.0, 13.4, 0.0, 0.0, 0.0),
        noise=NoiseModel(
            sigma_state=(0.1, 0.1, 0.002, 0.002, 0.0),
            sigma_u=0.05,
            sigma_gamma=math.radians(0.1),
        ),
        reward=RewardWeights(w_u=1e-4, w_fail=10.0, w_h=100.0, w_V=0.01, rho_V=0.03),
    )
    for k, v in overrides.items():
        setattr(s, k, v)
    return s


def adversarial_settings(**overrides) -> DockingSettings:
    """Adversarial docking: the cooperative defaults with a 100 s (1000-step) horizon."""
    return default_settings(**{"horizon": 1000, **overrides})


class DockingEnv(SafeControlEnv):
    """Batched planar docking environment.

    Examples:
        >>> from safe_metarl.envs.docking import DockingEnv
        >>> env = DockingEnv(num_envs=4, seed=0)
        >>> td = env.rollout(3)  # random thrusts, no safety filter
        >>> td["next", "state"].shape
        torch.Size([4, 3, 5])
    """

    system = Docking()
    settings: DockingSettings

    def __init__(self, num_envs: int = 1, settings: DockingSettings | None = None, **kwargs):
        settings = settings or default_settings()
        if settings.success not in SUCCESS_RULES:
            raise ValueError(
                f"task.settings.success must be one of {SUCCESS_RULES}, got {settings.success!r}"
            )
        super().__init__(num_envs, settings, **kwargs)

    @classmethod
    def system_for(cls, settings: DockingSettings) -> Docking:
        if settings.barrier not in BARRIER_FORMS:
            raise ValueError(
                f"task.settings.barrier must be one of {BARRIER_FORMS}, got {settings.barrier!r}"
            )
        sys0 = cls.system
        if settings.barrier == sys0.barrier:
            return sys0
        return type(sys0)(sys0.approach_time, sys0.mu, barrier=settings.barrier)

    # ------------------------------------------------------------------------ sampling
    def sample_initial_state(self, n: int, params: dict[str, torch.Tensor]) -> torch.Tensor:
        """`[init_range, p_y, 0, 0, 0]` with `p_y` uniform inside the episode's cone."""
        s = self.settings
        half = s.init_cone_fraction * (s.init_range - params["rho"]) * torch.tan(params["gamma"])
        py = self._uniform((n,), -1.0, 1.0) * half
        x = torch.zeros(n, self.system.state_dim, dtype=torch.float64, device=self.device)
        x[:, 0] = s.init_range
        x[:, 1] = py
        return x

    # --------------------------------------------------------------------------- success
    def docked(self, x: torch.Tensor, params: dict[str, torch.Tensor]) -> torch.Tensor:
        """`(B,)` bool: success by `settings.success`; inside the cone in both rules."""
        inside = (self.system.barriers(x, params) >= 0).all(-1)
        if self.settings.success == "clf":
            return (self.system.clf(x, params) <= self.settings.reward.rho_V) & inside
        dist, speed, _ = self.system.docking_errors(x, params)
        return (dist <= self.settings.dock_radius) & (speed <= self.settings.dock_speed) & inside

    def goal_reached(self, x: torch.Tensor) -> torch.Tensor:
        # the reported parameters, as the rollout records them (see completion)
        return self.docked(x, self.observed_params())

    def goal_distance(self, x: torch.Tensor) -> torch.Tensor:
        """`||r_cp||` (m), the distance to the port, with the reported parameters."""
        return self.system.docking_errors(x, self.observed_params())[0]

    def _docking_steps(self, rollout: TensorDictBase, valid: torch.Tensor):
        """Per step of a `(B, T)` rollout: docked flag (within `valid`), errors."""
        nxt = rollout.get("next")
        B, T = rollout.batch_size[:2]
        x = nxt.get(keys.STATE).reshape(B * T, -1)
        p = {k: v.reshape(B * T) for k, v in nxt.get(keys.PARAMS).items()}
        dist, _, ang = self.system.docking_errors(x, p)
        docked = self.docked(x, p).reshape(B, T)
        status = nxt.get(keys.QP_STATUS, None)
        if status is not None and self.settings.qp_failure == "terminate":
            # a failed QP ends the episode there; under "continue" the goal ends it anyway
            docked = docked & (status.reshape(B, T) == 0)
        return docked & valid, dist.reshape(B, T), ang.reshape(B, T)


def completion(env: DockingEnv, rollout: TensorDictBase, valid: torch.Tensor) -> torch.Tensor:
    """Docking success per episode (float `(B,)`, 1 = docked before any violation)."""
    docked, _, _ = env._docking_steps(rollout, valid)
    return docked.any(-1).to(torch.float64)


def episode_extras(
    env: DockingEnv, rollout: TensorDictBase, valid: torch.Tensor
) -> dict[str, torch.Tensor]:
    """`tof` (s) and `dock_angle_error` (deg) of docked episodes (NaN otherwise), and
    `final_distance` (m) to the port at the episode's last step."""
    docked, dist, ang = env._docking_steps(rollout, valid)
    T = valid.shape[1]
    steps = torch.arange(1, T + 1, device=valid.device).expand_as(valid)
    k = torch.where(docked, steps, torch.full_like(steps, T + 1)).min(-1).values  # first dock
    hit = k <= T
    idx = (k.clamp(max=T) - 1).unsqueeze(-1)
    nan = torch.full(k.shape, float("nan"), dtype=torch.float64, device=valid.device)
    last = (valid.sum(-1) - 1).clamp(min=0).unsqueeze(-1)
    return {
        "tof": torch.where(hit, k.to(torch.float64) * env.settings.dt, nan),
        "dock_angle_error": torch.where(hit, torch.rad2deg(ang.gather(1, idx)[:, 0]), nan),
        "final_distance": dist.gather(1, last)[:, 0],
        **reference_rule(env, rollout, valid),
    }


def reference_rule(
    env: DockingEnv, rollout: TensorDictBase, valid: torch.Tensor
) -> dict[str, torch.Tensor]:
    r"""The episode as the reference code would have scored it, read off the same rollout.

    The reference ended an episode with success at the first sample where the true
    state's CLF $V \le \rho_V$ (`reward.rho_V`, 0.03 (m/s)²) while no barrier had been
    negative, whatever came after (`settings.success="clf"` trains and evaluates with
    that rule); it applied its control whether its QP solved or not. With
    `settings.qp_failure="terminate"` a QP failure ends the rollout, so it counts as a
    failure here too; with `"continue"` only a negative barrier does.

    Per episode: `ref_success` (1/0), `ref_safe` (1 if successful under that rule or safe
    over the whole episode), `ref_fuel` (fuel up to the first such sample,
    or over the episode) and `ref_tof` (its time, s; NaN without one). With
    `settings.success="clf"` the rollout already ends there and these equal the
    episode's own metrics.
    """
    nxt = rollout.get("next")
    B, T = valid.shape
    V = nxt.get(keys.CLF_TRUE).reshape(B, T)
    ok = (nxt.get(keys.BARRIER_TRUE).reshape(B, T, -1) >= 0).all(-1)
    status = nxt.get(keys.QP_STATUS, None)
    if status is not None and env.settings.qp_failure == "terminate":
        # the reference went on after a failed QP; a run that stopped there cannot tell
        ok = ok & (status.reshape(B, T) == 0)
    # an episode ends at its first violation, so a hit inside `valid` precedes any
    hit = (V <= env.settings.reward.rho_V) & ok & valid
    steps = torch.arange(1, T + 1, device=valid.device).expand_as(valid)
    k = torch.where(hit, steps, torch.full_like(steps, T + 1)).min(-1).values
    success = k <= T
    failed = (~ok & valid).any(-1)
    upto = valid & (steps <= k.unsqueeze(-1))
    fuel = (step_fuel(rollout, env.settings.dt, mass_normalised=True) * upto).sum(-1)
    nan = torch.full(k.shape, float("nan"), dtype=torch.float64, device=valid.device)
    return {
        "ref_success": success.to(torch.float64),
        "ref_safe": (success | ~failed).to(torch.float64),
        "ref_fuel": fuel.to(torch.float64),
        "ref_tof": torch.where(success, k.to(torch.float64) * env.settings.dt, nan),
    }


class DockingAdversarialEnv(DockingEnv):
    r"""Docking against a chief that steers its spin rate to reduce the chaser's safety.

    After each step the chief probes the cone barrier one step ahead with its rate perturbed
    by `±Δω`,

    $$
    h^\pm = h\big(p_{k+1}, v_{k+1}, \phi_{k+1} + (\omega_k \pm \Delta\omega) T\big),
    $$

    steps its rate towards the lower value, `ω_{k+1} = ω_k - Δω_max` if `h^- < h^+` else
    `ω_k + Δω_max`, and clips it to `[ω_min, ω_max] = [0, 0.7] deg/s`
    (`Δω = Δω_max = 0.02 deg/s`). The safety filter reads the parameters from the
    tensordict, where this env reports the rate one step late: at step `k` it sees
    `ω_{k-1}` (at the first step the initial rate). The initial rate is the episode's
    hidden parameter (0.6 deg/s ±10 %). Horizon 100 s.

    Examples:
        >>> from safe_metarl.envs.docking import DockingAdversarialEnv
        >>> env = DockingAdversarialEnv(num_envs=2, seed=0)
        >>> td = env.rollout(2)
        >>> td["next", "params", "omega"].shape
        torch.Size([2, 2])
    """

    tells_stale_params = True

    def __init__(self, num_envs: int = 1, settings: DockingSettings | None = None, **kwargs):
        super().__init__(num_envs, settings or adversarial_settings(), **kwargs)
        self._omega_seen = self._params["omega"].clone()

    def observed_params(self) -> dict[str, torch.Tensor]:
        return {**self._params, "omega": self._omega_seen}

    def model_error_bound(self) -> torch.Tensor:
        r"""`(5,)`: the port angle's rate is told one step late, and the chief changes it by
        at most `Δω_max` a step, so $|\dot\phi - \omega_{seen}| \le \Delta\omega_{max}$
        (the rest of the model is exact)."""
        bound = torch.zeros(self.system.state_dim, dtype=torch.float64, device=self.device)
        bound[4] = self.settings.omega_step
        return bound

    def _on_reset(self, mask: torch.Tensor | None) -> None:
        s = self.settings
        w = self._params["omega"].clamp(s.omega_min, s.omega_max)
        self._params["omega"] = w
        self._omega_seen = w.clone() if mask is None else torch.where(mask, w, self._omega_seen)

    def adversary_rate(self, x_next: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """The chief's next spin rate `(B,)` from the state after the step `(B, 5)`."""
        s = self.settings
        phi = x_next[:, 4]
        h = []
        for sign in (1.0, -1.0):
            probe = x_next.clone()
            probe[:, 4] = phi + (omega + sign * s.omega_step) * s.dt
            h.append(self.system.barriers(probe, self._params).amin(-1))
        h_plus, h_minus = h
        step = torch.full_like(omega, s.omega_step)
        step = torch.where(h_minus < h_plus, -step, step)
        return (omega + step).clamp(s.omega_min, s.omega_max)

    def _on_step(self, x_prev: torch.Tensor, x_next: torch.Tensor) -> None:
        omega = self._params["omega"]
        self._omega_seen = omega
        self._params = {**self._params, "omega": self.adversary_rate(x_next, omega)}


def plot_xy(ax, z, episodes, colour) -> None:
    """The `XY` path with the line-of-sight cone at the start and at the end."""
    import numpy as np

    reach = 1.0
    for e in episodes:
        px, py = z["state"][e, :, 0], z["state"][e, :, 1]
        ax.plot(px, py, color=colour(e), lw=0.8, alpha=0.7)
        ax.plot(px[0], py[0], "o", color=colour(e), ms=3, label="initial position")
        reach = max(reach, float(np.nanmax(np.hypot(px, py))))
    e = episodes[0]
    rho, gamma = float(z["rho"][e]), float(z["gamma"][e])
    phi = z["port_angle"][e]
    ok = np.flatnonzero(np.isfinite(phi))
    last = int(ok[-1]) if ok.size else 0
    for k, ls, name in ((0, "-", "cone at start"), (last, ":", "cone at end")):
        apex = rho * np.array([np.cos(phi[k]), np.sin(phi[k])])
        for s in (-1.0, 1.0):
            edge = apex + 1.1 * reach * np.array(
                [np.cos(phi[k] + s * gamma), np.sin(phi[k] + s * gamma)]
            )
            ax.plot(
                [apex[0], edge[0]],
                [apex[1], edge[1]],
                color="0.4",
                ls=ls,
                lw=1.0,
                label=name if s > 0 else None,
            )
    ax.plot(0.0, 0.0, "k+", ms=8, label="target centre")
    ax.set_xlabel("$p_x$ (m)")
    ax.set_ylabel("$p_y$ (m)")


register_scenario(
    "docking",
    "Docking",
    (DockingEnv, default_settings),
    (DockingAdversarialEnv, adversarial_settings),
    fuel_unit="m/s",
    fuel_per_mass=True,
    clf_unit="m²/s²",
    plot=plot_xy,
    plot_needs=("rho", "gamma", "port_angle"),
    completion=completion,
    episode_extras=episode_extras,
    named_states={"phi": "port_angle"},
)
