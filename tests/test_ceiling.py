"""The docking ceiling (`safe_metarl.evaluation.ceiling`): its plans are real dockings.

A plan's thrusts, held over each period and integrated independently (scipy's adaptive RK
on the system's own `f + g u`), reproduce the plan's states, stay in the thrust ball, keep
the chaser in the cone at every sample and dock by the env's own rule; the minimum time
and the least fuel are consistent with each other and with simple bounds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from safe_metarl.envs.docking import DockingEnv, default_settings
from safe_metarl.evaluation.bank import EvalBank
from safe_metarl.evaluation.ceiling import (
    INFEASIBLE,
    SOLVED,
    cw_zoh,
    docking_plan,
    min_steps_to_dock,
)
from safe_metarl.systems.docking import MU_EARTH, Docking

pytest.importorskip("clarabel")

S = default_settings()
KW = dict(dt=S.dt, dock_radius=S.dock_radius, dock_speed=S.dock_speed)


@pytest.fixture(scope="module")
def cases():
    env = DockingEnv(1, settings=S, seed=0)
    bank = EvalBank.draw(env, size=3, seed=2026)
    out = []
    for i in range(len(bank)):
        x0 = bank.x0[i].numpy().astype(float)
        out.append((x0, {k: float(v[i]) for k, v in bank.params.items()}))
    return out


def _tensor_params(p):
    return {k: torch.tensor([v], dtype=torch.float64) for k, v in p.items()}


def _replay(x0, p, u, dt):
    """Integrate the system's `f(x) + g(x) u` (5 states, `phi` included) with `u` held over
    each period, independently of the plan's matrices: `(N + 1, 5)`."""
    sys_, tp = Docking(), _tensor_params(p)

    def rhs(_t, x, uk):
        xt = torch.tensor(x, dtype=torch.float64)[None]
        dx = sys_.f(xt, tp) + (sys_.g(xt, tp) @ torch.tensor(uk, dtype=torch.float64))[..., 0]
        return dx[0].numpy()

    xs = [np.asarray(x0, float)]
    for uk in u:
        sol = solve_ivp(rhs, (0.0, dt), xs[-1], args=(uk[:, None],), rtol=1e-10, atol=1e-10)
        xs.append(sol.y[:, -1])
    return np.stack(xs)


def test_zoh_matches_the_systems_dynamics_over_one_period(cases):
    cs = cases
    p = cs[0][1]
    x = np.array([80.0, -3.0, -1.2, 0.4, 0.3])
    u = np.array([120.0, -60.0])
    n = math.sqrt(MU_EARTH / p["orbit_radius"] ** 3)
    A, B = cw_zoh(n, p["mass"], S.dt)
    ref = _replay(x, p, u[None], S.dt)[-1]
    np.testing.assert_allclose(A @ x[:4] + B @ u, ref[:4], rtol=0, atol=1e-9)


def test_a_plan_replayed_independently_docks_inside_the_cone(cases):
    cs = cases
    for x0, p in cs[:2]:
        plan = docking_plan(x0, p, S.horizon, **KW)
        assert plan.status == SOLVED and plan.docks
        N = S.horizon
        assert plan.x.shape == (N + 1, 4) and plan.u.shape == (N, 2)
        np.testing.assert_allclose(plan.x[0], x0[:4], atol=1e-6)
        xs = _replay(x0, p, plan.u, S.dt)
        np.testing.assert_allclose(xs[:, :4], plan.x, rtol=0, atol=1e-4)
        assert np.linalg.norm(plan.u, axis=1).max() <= p["u_max"] * (1 + 1e-6)
        tp = _tensor_params(p)
        h = Docking().barriers(torch.tensor(xs[1:]), {k: v.expand(N) for k, v in tp.items()})
        assert float(h.min()) >= -1e-6  # the cone at every sample (the paper's h)
        # docked by the env's own rule, with a hair of tolerance for the solver's accuracy
        final = torch.tensor(xs[-1:])
        dist, speed, _ = Docking().docking_errors(final, tp)
        assert float(dist) <= S.dock_radius + 1e-4 and float(speed) <= S.dock_speed + 1e-5
        tight = DockingEnv(1, settings=default_settings(dock_radius=3.001, dock_speed=0.5001))
        assert bool(tight.docked(final, tp))
        assert plan.fuel == pytest.approx(
            float(np.linalg.norm(plan.u, axis=1).sum() * S.dt / p["mass"])
        )


def test_too_few_steps_cannot_dock(cases):
    cs = cases
    x0, p = cs[0]
    # 10 s at <= 0.27 m/s^2 from rest covers < 14 m of the ~97 m to the port
    assert docking_plan(x0, p, 100, **KW).status == INFEASIBLE


def test_min_steps_is_the_first_that_docks_and_least_fuel_is_bounded(cases):
    cs = cases
    x0, p = cs[2]
    n = min_steps_to_dock(x0, p, S.horizon, **KW)
    assert n is not None and 200 < n <= S.horizon
    assert docking_plan(x0, p, n, **KW).docks
    assert docking_plan(x0, p, n - 1, **KW).status == INFEASIBLE
    # the premise of the bisection: once it can dock, it can later too
    for later in (n + 1, n + 25):
        assert docking_plan(x0, p, later, **KW).docks
    any_plan = docking_plan(x0, p, S.horizon, **KW)
    least = docking_plan(x0, p, S.horizon, minimize_fuel=True, **KW)
    assert least.docks and least.fuel <= any_plan.fuel + 1e-6
    # from rest, covering the distance to the capture ball within the horizon T needs a
    # peak speed of at least (D - R) / T, then braking to at most S: fuel >= 2 (D - R) / T - S
    # (the CW accelerations and the port's motion help by < 0.05 m/s here)
    d = math.hypot(x0[0] - p["rho"], x0[1]) - S.dock_radius
    assert least.fuel >= 2 * d / (S.horizon * S.dt) - S.dock_speed - 0.05
    # and the minimum time is at or beyond the bang-bang bound: accelerate at a = u_max / m
    # to v_p, brake to S, with v_p^2 = a d + S^2 / 2, in (2 v_p - S) / a
    a = p["u_max"] / p["mass"]
    v_p = math.sqrt(a * d + S.dock_speed**2 / 2)
    assert n * S.dt >= (2 * v_p - S.dock_speed) / a - 0.5


def test_bad_arguments_say_what_is_wrong(cases):
    cs = cases
    x0, p = cs[0]
    with pytest.raises(ValueError, match="steps must be >= 1"):
        docking_plan(x0, p, 0, **KW)
    with pytest.raises(ValueError, match="half-angle"):
        docking_plan(x0, {**p, "gamma": math.pi / 2}, 10, **KW)
    assert min_steps_to_dock(x0, p, 50, **KW) is None  # 5 s: cannot dock
