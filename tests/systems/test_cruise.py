"""Cruise-control maths against independent computations."""

import numpy as np
import torch
from scipy.integrate import solve_ivp

from safe_metarl.envs.cruise import CruiseEnv, default_settings
from safe_metarl.maths.sets import Box
from safe_metarl.systems.cruise import CruiseControl


def _numpy_rhs(t, x, u, m, v0, g0=9.81):
    _d, v = x
    F = 0.1 + 5 * v + 0.25 * v**2
    return [v0 - v, -F / m + g0 * u]


class TestCruiseControl:
    def test_barrier_and_clf_values(self):
        sys = CruiseControl()
        p = sys.nominal_params(2)
        x = torch.tensor([[100.0, 20.0], [30.0, 24.0]], dtype=torch.float64)
        assert torch.allclose(
            sys.barriers(x, p)[:, 0], torch.tensor([64.0, 30.0 - 43.2], dtype=torch.float64)
        )
        assert torch.allclose(sys.clf(x, p), torch.tensor([16.0, 0.0], dtype=torch.float64))

    def test_f_g_match_paper(self):
        sys = CruiseControl()
        p = {
            "mass": torch.tensor([1500.0]),
            "v0": torch.tensor([12.0]),
            "v_max": torch.tensor([24.0]),
            "u_max": torch.tensor([0.3]),
        }
        p = {k: v.double() for k, v in p.items()}
        x = torch.tensor([[80.0, 15.0]], dtype=torch.float64)
        u = torch.tensor([[0.1]], dtype=torch.float64)
        xdot = sys.dynamics(x, u, p)
        expected = _numpy_rhs(0, [80.0, 15.0], 0.1, 1500.0, 12.0)
        assert np.allclose(xdot.numpy()[0], expected, rtol=1e-14)

    def test_rk4_step_matches_fine_reference(self):
        """One env step (RK4, 10 substeps) vs DOP853 at rtol 1e-12, random states and params."""
        B = 16
        env = CruiseEnv(B, default_settings(), seed=3)
        gen = torch.Generator().manual_seed(1)
        p = env.sample_params(B)
        x = env.sample_initial_state(B, p)
        u = (torch.rand(B, 1, generator=gen, dtype=torch.float64) * 2 - 1) * p["u_max"][:, None]
        x1 = env.integrate(x, u, p)
        x1b, hmin = env.integrate(x, u, p, track=True)
        assert torch.equal(x1, x1b) and (hmin <= env.system.barriers(x1, p) + 1e-12).all()
        for i in range(B):
            sol = solve_ivp(
                _numpy_rhs,
                (0.0, env.settings.dt),
                x[i].numpy(),
                method="DOP853",
                rtol=1e-12,
                atol=1e-12,
                args=(u[i, 0].item(), p["mass"][i].item(), p["v0"][i].item()),
            )
            ref = sol.y[:, -1]
            assert np.allclose(x1[i].numpy(), ref, rtol=1e-10, atol=1e-10)

    def test_integration_error_shrinks_with_substeps(self):
        # a long step (20 s) makes the truncation error visible above round-off
        env = CruiseEnv(4, default_settings(substeps=8), seed=0)
        p = env.sample_params(4)
        x = env.sample_initial_state(4, p)
        u = torch.full((4, 1), 0.2, dtype=torch.float64)
        ref = CruiseEnv(4, default_settings(substeps=2000)).integrate(x, u, p, dt=20.0)
        e1 = (env.integrate(x, u, p, dt=20.0) - ref).abs().max()
        env.settings.substeps = 16
        e2 = (env.integrate(x, u, p, dt=20.0) - ref).abs().max()
        assert 8 < e1 / e2 < 24  # fourth order: ~16x per halving of the substep

    def test_project_input(self):
        sys = CruiseControl()
        assert sys.input_set == Box()
        p = sys.nominal_params(3)
        u = torch.tensor([[1.0], [-1.0], [0.1]], dtype=torch.float64)
        assert torch.allclose(
            sys.project_input(u, p)[:, 0], torch.tensor([0.25, -0.25, 0.1], dtype=torch.float64)
        )
