"""Planar docking maths against independent computations (SciPy, closed-form CW, geometry)."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from safe_metarl.envs.docking import DockingEnv, default_settings
from safe_metarl.systems import ops
from safe_metarl.systems.docking import MU_EARTH, Docking, mean_motion

F64 = torch.float64


def _rhs(t, x, u, m, n, omega):
    px, _py, vx, vy, _phi = x
    return [vx, vy, 3 * n * n * px + 2 * n * vy + u[0] / m, -2 * n * vx + u[1] / m, omega]


def _cw_planar(x0, n, omega, t):
    """Closed-form free drift of the in-plane CW equations (x radial, y along-track)."""
    px, py, vx, vy, phi = x0
    s, c = math.sin(n * t), math.cos(n * t)
    return np.array(
        [
            (4 - 3 * c) * px + s / n * vx + 2 / n * (1 - c) * vy,
            6 * (s - n * t) * px + py - 2 / n * (1 - c) * vx + (4 * s - 3 * n * t) / n * vy,
            3 * n * s * px + c * vx + 2 * s * vy,
            -6 * n * (1 - c) * px - 2 * s * vx + (4 * c - 3) * vy,
            phi + omega * t,
        ]
    )


def _random_case(B, seed):
    env = DockingEnv(B, seed=seed)
    p = env.sample_params(B)
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=gen, dtype=F64)  # noqa: E731
    x = torch.stack(
        (
            100 * r(B),
            40 * r(B) - 20,
            4 * r(B) - 2,
            4 * r(B) - 2,
            r(B),
        ),
        -1,
    )
    ang = 2 * math.pi * r(B)
    u = (p["u_max"] * r(B))[:, None] * torch.stack((torch.cos(ang), torch.sin(ang)), -1)
    return env, x, u, p


class TestDocking:
    def test_table1_parameters(self):
        P = Docking.params
        assert P["mass"].nominal == 1000.0 and P["u_max"].nominal == 250.0
        assert P["rho"].nominal == 2.4 and P["orbit_radius"].nominal == 6.771e6
        assert P["omega"].nominal == pytest.approx(math.radians(0.6))
        assert P["gamma"].nominal == pytest.approx(math.radians(10.0))
        assert all(hp.delta == 0.1 for hp in P.values())
        n = mean_motion(torch.tensor([6.771e6], dtype=F64)).item()
        assert n == pytest.approx(math.sqrt(398600.0 / 6771.0**3), rel=1e-12)
        assert n == pytest.approx(1.1331e-3, rel=1e-4)

    def test_rk4_step_matches_dop853(self):
        """One env step (0.1 s) vs DOP853 at rtol 1e-12: random states, controls, params."""
        B = 12
        env, x, u, p = _random_case(B, seed=3)
        x1 = env.integrate(x, u, p)
        n = mean_motion(p["orbit_radius"], MU_EARTH)
        for i in range(B):
            sol = solve_ivp(
                _rhs,
                (0.0, env.settings.dt),
                x[i].numpy(),
                method="DOP853",
                rtol=1e-12,
                atol=1e-14,
                args=(u[i].numpy(), p["mass"][i].item(), n[i].item(), p["omega"][i].item()),
            )
            ref = sol.y[:, -1]
            rel = np.abs(x1[i].numpy() - ref) / np.maximum(np.abs(ref), 1.0)
            assert rel.max() < 1e-8

    def test_free_drift_matches_closed_form(self):
        B = 6
        env, x, _, p = _random_case(B, seed=5)
        zero = torch.zeros(B, 2, dtype=F64)
        x_t = x
        for _ in range(20):  # 20 steps of 0.1 s
            x_t = env.integrate(x_t, zero, p)
        n = mean_motion(p["orbit_radius"])
        for i in range(B):
            ref = _cw_planar(x[i].tolist(), n[i].item(), p["omega"][i].item(), 2.0)
            assert np.allclose(x_t[i].numpy(), ref, rtol=1e-10, atol=1e-10)

    def test_cone_barrier_on_and_off_axis(self):
        sys = Docking()
        p = sys.nominal_params(5)
        gam, rho = math.radians(10.0), 2.4
        phi = 0.3
        e = np.array([math.cos(phi), math.sin(phi)])
        perp = np.array([-math.sin(phi), math.cos(phi)])
        port = rho * e
        pts = [
            port + 50 * e,  # on the axis
            port + 50 * (math.cos(0.1) * e + math.sin(0.1) * perp),  # 0.1 rad off the axis
            port + 50 * (math.cos(gam) * e - math.sin(gam) * perp),  # on the cone's edge
            port + 50 * (math.cos(0.3) * e + math.sin(0.3) * perp),  # outside
            port - 50 * e,  # behind the port
        ]
        x = torch.tensor([[*q, 0.1, -0.2, phi] for q in pts], dtype=F64)
        h = sys.barriers(x, p)[:, 0]
        want = [1 - math.cos(gam), math.cos(0.1) - math.cos(gam), 0.0]
        want += [math.cos(0.3) - math.cos(gam), -1 - math.cos(gam)]
        assert h.tolist() == pytest.approx(want, abs=1e-12)

    def test_clf_value(self):
        sys = Docking()
        p = sys.nominal_params(1)
        x = torch.tensor([[22.4, 10.0, -1.0, 0.5, 0.0]], dtype=F64)  # r_cp = (20, 10)
        assert sys.clf(x, p).item() == pytest.approx((-1 + 2.0) ** 2 + (0.5 + 1.0) ** 2)
        x0 = torch.tensor([[12.4, 0.0, -1.0, 0.0, 0.0]], dtype=F64)  # on the guidance law
        assert sys.clf(x0, p).item() == pytest.approx(0.0, abs=1e-24)

    def test_dynamics_and_input_set(self):
        sys = Docking()
        p = sys.nominal_params(1)
        x = torch.tensor([[10.0, 2.0, 0.3, -0.1, 0.2]], dtype=F64)
        u = torch.tensor([[100.0, -50.0]], dtype=F64)
        n = mean_motion(p["orbit_radius"]).item()
        want = _rhs(0, x[0].tolist(), u[0].tolist(), 1000.0, n, math.radians(0.6))
        assert sys.dynamics(x, u, p)[0].tolist() == pytest.approx(want, rel=1e-14)
        big = sys.project_input(torch.tensor([[300.0, 400.0]], dtype=F64), p)
        assert big.norm().item() == pytest.approx(250.0) and big[0, 0] / big[0, 1] == 0.75

    def test_da_path_constant_parts_equal_tensor_results(self):
        sys = Docking()
        _, x, _, p = _random_case(4, seed=11)
        xd = ops.expand_state(x, order=3)
        for name in ("f", "g", "barriers", "clf"):
            t = getattr(sys, name)(x, p)
            d = getattr(sys, name)(xd, p)
            const = d.const if ops.is_da(d) else d
            assert const.shape == t.shape, name
            assert torch.allclose(const, t, rtol=1e-13, atol=1e-15), name
        # the barrier's DA gradient equals autograd's
        xg = x.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(sys.barriers(xg, p).sum(), xg)
        assert torch.allclose(sys.barriers(xd, p)[..., 0].linear(), grad, rtol=1e-10)

    def test_scaled_barrier_is_the_same_cone_with_a_gradient_that_never_vanishes(self):
        cos_sys, sc_sys = Docking(), Docking(barrier="scaled")
        _, x, _, p = _random_case(400, seed=5)
        h, hs = cos_sys.barriers(x, p)[:, 0], sc_sys.barriers(x, p)[:, 0]
        r = (x[:, :2] - p["rho"][:, None] * torch.stack((x[:, 4].cos(), x[:, 4].sin()), -1)).norm(
            dim=-1
        )
        assert torch.allclose(hs, r * h, rtol=1e-12, atol=1e-12)  # same sign: same safe set
        assert (h >= 0).any() and (h < 0).any()
        # inside the cone, |grad_p h_s| lies in [1 - cos(gamma), sin(gamma)]; the paper's
        # |grad_p h| is 0 on the axis
        xg = x.clone().requires_grad_(True)
        (g_s,) = torch.autograd.grad(sc_sys.barriers(xg, p).sum(), xg)
        inside = h >= 0
        gn = g_s[inside, :2].norm(dim=-1)
        gam = p["gamma"][inside]
        assert (gn >= 1 - torch.cos(gam) - 1e-12).all() and (gn <= torch.sin(gam) + 1e-12).all()
        axis = torch.tensor([[52.4, 0.0, 0.1, 0.0, 0.0]], dtype=F64, requires_grad=True)
        p1 = cos_sys.nominal_params(1)
        (g_c,) = torch.autograd.grad(cos_sys.barriers(axis, p1).sum(), axis)
        (g_a,) = torch.autograd.grad(sc_sys.barriers(axis, p1).sum(), axis)
        assert g_c[0, :2].norm().item() < 1e-15
        assert g_a[0, :2].norm().item() == pytest.approx(1 - math.cos(math.radians(10.0)))
        # the DA path agrees with the tensor path and autograd
        xd = ops.expand_state(x, order=3)
        d = sc_sys.barriers(xd, p)[..., 0]
        assert torch.allclose(d.const, hs, rtol=1e-13, atol=1e-13)
        assert torch.allclose(d.linear(), g_s, rtol=1e-10, atol=1e-13)
        with pytest.raises(ValueError, match="cosine"):
            Docking(barrier="cone")

    def test_wedge_is_the_same_cone_as_two_half_planes_with_unit_gradients(self):
        cos_sys, w_sys = Docking(), Docking(barrier="wedge")
        assert w_sys.barrier_names == ("los_lead", "los_trail") and w_sys.n_barriers == 2
        assert Docking.barrier_names == ("los_cone",)  # the class keeps the paper's cone
        _, x, _, p = _random_case(400, seed=5)
        h, hw = cos_sys.barriers(x, p)[:, 0], w_sys.barriers(x, p)
        inside = h >= 0
        assert inside.any() and (~inside).any()
        assert torch.equal(inside, (hw >= 0).all(-1))  # the same safe set
        # geometry: h_lead = |r| sin(gamma - beta), h_trail = |r| sin(gamma + beta), with beta
        # the signed angle from the axis to r_cp (positive towards the leading edge)
        r_cp, e = Docking.port_vector(x, p)
        beta = torch.atan2(e[:, 0] * r_cp[:, 1] - e[:, 1] * r_cp[:, 0], (e * r_cp).sum(-1))
        rn, gam = r_cp.norm(dim=-1), p["gamma"]
        assert torch.allclose(hw[:, 0], rn * torch.sin(gam - beta), rtol=1e-12, atol=1e-10)
        assert torch.allclose(hw[:, 1], rn * torch.sin(gam + beta), rtol=1e-12, atol=1e-10)
        # a unit gradient in the position everywhere (the axis included): L_g L_f h = n / m
        xg = x.clone().requires_grad_(True)
        for j in range(2):
            (g,) = torch.autograd.grad(w_sys.barriers(xg, p)[:, j].sum(), xg)
            assert torch.allclose(g[:, :2].norm(dim=-1), torch.ones(400, dtype=F64), atol=1e-12)
        # the DA path agrees with the tensor path and autograd
        xd = ops.expand_state(x, order=3)
        d = w_sys.barriers(xd, p)
        for j in range(2):
            (g,) = torch.autograd.grad(w_sys.barriers(xg, p)[:, j].sum(), xg)
            assert torch.allclose(d[..., j].const, hw[:, j], rtol=1e-13, atol=1e-12)
            assert torch.allclose(d[..., j].linear(), g, rtol=1e-10, atol=1e-12)

    def test_wedge_env_and_action_have_two_barriers(self):
        from safe_metarl.algos.common import make_codec
        from safe_metarl.api import env_config

        env = DockingEnv(3, settings=default_settings(barrier="wedge"), seed=0)
        assert env.system.n_barriers == 2 and DockingEnv.system.n_barriers == 1
        assert env.observation_spec["h"].shape[-1] == 2
        # the codec reads the settings' system: 3 gains per edge and the CLF gain
        cfg = env_config("docking", barrier="wedge")
        assert make_codec(cfg.task).action_dim == 7
        assert make_codec(env_config("docking").task).action_dim == 4
        td = env.rollout(2)
        x, p = td["next", "state"][:, -1], env.observed_params()
        want = Docking(barrier="wedge").barriers(x, p)
        assert torch.allclose(td["next", "h"][:, -1], want.to(td["next", "h"].dtype))

    def test_env_uses_the_configured_barrier(self):
        env = DockingEnv(3, settings=default_settings(barrier="scaled"), seed=0)
        assert env.system.barrier == "scaled" and DockingEnv.system.barrier == "cosine"
        td = env.rollout(2)
        x, p = td["next", "state"][:, -1], env.observed_params()
        want = Docking(barrier="scaled").barriers(x, p)
        assert torch.allclose(td["next", "h"][:, -1], want.to(td["next", "h"].dtype))
        with pytest.raises(ValueError, match=r"task\.settings\.barrier"):
            DockingEnv(1, settings=default_settings(barrier="cone"))


class TestDockingSettings:
    def test_defaults(self):
        s = default_settings()
        assert s.dt == 0.1 and s.horizon == 500
        assert s.noise.sigma_state == (0.1, 0.1, 0.002, 0.002, 0.0)
        assert s.noise.sigma_u == 0.05
        assert s.noise.sigma_gamma == pytest.approx(math.radians(0.1))
