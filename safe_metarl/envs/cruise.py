"""Cruise control as a batched TorchRL environment (see [`safe_metarl.systems.cruise`][safe_metarl.systems.cruise]).

Defaults: `dt = 0.1 s`, horizon 20 s (200 steps), initial state `[d, v]` uniform in
`[90, 110] m x [18, 22] m/s` around the paper's `[100, 20]`, state noise `σ_d = 2 m`,
`σ_v = 0.5 m/s` and a 10 % thrust-magnitude error (Table 2), observation `[d, v]`
scaled from `[0, 150] m x [0, 35] m/s` to `[-1, 1]`.
"""

from __future__ import annotations

from safe_metarl.envs.base import EnvSettings, NoiseModel, RewardWeights, SafeControlEnv
from safe_metarl.envs.registry import TaskSpec, register_task
from safe_metarl.systems.cruise import CruiseControl


def default_settings(**overrides) -> EnvSettings:
    """Cruise-control settings; keyword overrides replace fields of `EnvSettings`."""
    s = EnvSettings(
        dt=0.1,
        horizon=200,
        substeps=10,
        obs_low=(0.0, 0.0),
        obs_high=(150.0, 35.0),
        init_low=(90.0, 18.0),
        init_high=(110.0, 22.0),
        noise=NoiseModel(sigma_state=(2.0, 0.5), sigma_u=0.1),
        reward=RewardWeights(w_u=1.0, w_fail=100.0, w_h=10.0, w_V=0.1, rho_V=1.0),
    )
    for k, v in overrides.items():
        setattr(s, k, v)
    return s


class CruiseEnv(SafeControlEnv):
    """Batched cruise-control environment.

    Examples:
        >>> from safe_metarl.envs.cruise import CruiseEnv
        >>> env = CruiseEnv(num_envs=4, seed=0)
        >>> td = env.rollout(3)  # random controls, no safety filter
        >>> td.shape
        torch.Size([4, 3])
    """

    system = CruiseControl()

    def __init__(self, num_envs: int = 1, settings: EnvSettings | None = None, **kwargs):
        super().__init__(num_envs, settings or default_settings(), **kwargs)


def plot_phase(ax, z, episodes, colour) -> None:
    """The `(d, v)` phase plane coloured by the thrust `|u|` (the report's first panel)."""
    import numpy as np
    from matplotlib.collections import LineCollection

    segs, mags = [], []
    for e in episodes:
        d, v = z["state"][e, :, 0], z["state"][e, :, 1]
        u = np.abs(z["control"][e, :, 0])
        pts = np.stack((d, v), -1)
        seg = np.stack((pts[:-1], pts[1:]), 1)  # segment k runs under the control of step k
        ok = np.isfinite(seg).all((1, 2)) & np.isfinite(u)
        segs.append(seg[ok])
        mags.append(u[ok])
    seg, mag = np.concatenate(segs), np.concatenate(mags)
    lc = LineCollection(seg, cmap="viridis", linewidths=1.2)
    lc.set_array(mag)
    # one scale for every column of the figure: the bank's input bound, else the data's
    top = float(np.nanmax(z["u_max"][episodes])) if "u_max" in z else float(mag.max(initial=0.0))
    lc.set_clim(0.0, top if top > 0 else 1.0)
    ax.add_collection(lc)
    for e in episodes:
        ax.plot(
            *z["state"][e, 0, :2], "o", color="k", mfc="w", ms=4, zorder=3, label="initial state"
        )
    ax.autoscale()
    ax.figure.colorbar(lc, ax=ax, label="thrust $|u|$ ($g_0$)")
    ax.set_xlabel("distance to the lead car $d$ (m)")
    ax.set_ylabel("speed $v$ (m/s)")


register_task(
    TaskSpec(
        name="cruise",
        env_class=CruiseEnv,
        settings_factory=default_settings,
        label="Cruise Control",
        # ∫|u| dt with u the paper's dimensionless thrust (units of g0); the paper: N·s
        fuel_unit="g0*s",
        fuel_per_mass=False,
        clf_unit="m²/s²",
        plot=plot_phase,
        plot_needs=("control",),
    )
)
