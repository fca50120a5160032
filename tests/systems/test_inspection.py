"""Inspection maths against independent computations (SciPy, closed-form CW, geometry)."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from safe_metarl.envs.inspection import InspectionEnv
from safe_metarl.systems import ops
from safe_metarl.systems.docking import mean_motion
from safe_metarl.systems.inspection import (
    Inspection,
    InspectionAdversarial,
    fibonacci_sphere,
    largest_cluster_direction,
    visible_points,
)

F64 = torch.float64
FOV = math.radians(60.0)


def _rhs(t, x, u, m, n):
    px, _py, pz, vx, vy, vz, _ts = x
    return [
        vx,
        vy,
        vz,
        3 * n * n * px + 2 * n * vy + u[0] / m,
        -2 * n * vx + u[1] / m,
        -n * n * pz + u[2] / m,
        -n,
    ]


def _cw(x0, n, t):
    """Closed-form free drift of the 3-D CW equations plus the Sun angle."""
    px, py, pz, vx, vy, vz, ts = x0
    s, c = math.sin(n * t), math.cos(n * t)
    return np.array(
        [
            (4 - 3 * c) * px + s / n * vx + 2 / n * (1 - c) * vy,
            6 * (s - n * t) * px + py - 2 / n * (1 - c) * vx + (4 * s - 3 * n * t) / n * vy,
            c * pz + s / n * vz,
            3 * n * s * px + c * vx + 2 * s * vy,
            -6 * n * (1 - c) * px - 2 * s * vx + (4 * c - 3) * vy,
            -n * s * pz + c * vz,
            ts - n * t,
        ]
    )


def _random_case(B, seed):
    env = InspectionEnv(B, seed=seed)
    p = env.sample_params(B)
    x = env.sample_initial_state(B, p)
    gen = torch.Generator().manual_seed(seed)
    x[:, 3:6] = torch.rand(B, 3, generator=gen, dtype=F64) - 0.5
    u = (2 * torch.rand(B, 3, generator=gen, dtype=F64) - 1) * p["u_max"][:, None]
    return env, x, u, p


class TestInspection:
    def test_table1_parameters(self):
        P = Inspection.params
        want = {
            "mass": 12.0,
            "u_max": 1.0,
            "deputy_radius": 5.0,
            "chief_radius": 10.0,
            "orbit_radius": 6.771e6,
            "keep_in_radius": 800.0,
        }
        assert {k: v.nominal for k, v in P.items()} == want
        assert all(hp.delta == 0.1 for hp in P.values())
        adv = InspectionAdversarial.params["push_dv_total"]
        assert (adv.low, adv.high) == pytest.approx((0.5, 5.0), rel=1e-12)

    def test_rk4_step_matches_dop853(self):
        """One env step (10 s) vs DOP853 at rtol 1e-12: random states, controls, params."""
        B = 10
        env, x, u, p = _random_case(B, seed=4)
        x1 = env.integrate(x, u, p)
        n = mean_motion(p["orbit_radius"])
        for i in range(B):
            sol = solve_ivp(
                _rhs,
                (0.0, env.settings.dt),
                x[i].numpy(),
                method="DOP853",
                rtol=1e-12,
                atol=1e-14,
                args=(u[i].numpy(), p["mass"][i].item(), n[i].item()),
            )
            ref = sol.y[:, -1]
            rel = np.abs(x1[i].numpy() - ref) / np.maximum(np.abs(ref), 1.0)
            assert rel.max() < 1e-8

    def test_free_drift_matches_closed_form(self):
        B = 6
        env, x, _, p = _random_case(B, seed=6)
        x_t = x
        for _ in range(30):  # 300 s
            x_t = env.integrate(x_t, torch.zeros(B, 3, dtype=F64), p)
        n = mean_motion(p["orbit_radius"])
        for i in range(B):
            ref = _cw(x[i].tolist(), n[i].item(), 300.0)
            assert np.allclose(x_t[i].numpy(), ref, rtol=1e-10, atol=1e-9)

    def test_barriers_at_chosen_geometries(self):
        sys = Inspection()
        p = sys.nominal_params(5)
        pi = math.pi
        x = torch.tensor(
            [
                [100.0, 0, 0, 0, 0, 0, 0.0],  # Sun behind the deputy: theta_b = pi
                [-100.0, 0, 0, 0, 0, 0, 0.0],  # deputy behind the chief, facing the Sun: 0
                [0.0, 60.0, 0, 0, 0, 0, 0.0],  # boresight along -y, Sun along +x: pi/2
                [0.0, 0.0, 20.0, 0, 0, 0, 2.0],  # above the orbit plane: pi/2
                [30.0, 30.0 * math.sqrt(3), 0, 0, 0, 0, 0.0],  # 60 deg off the Sun line
            ],
            dtype=F64,
        )
        h = sys.barriers(x, p)
        r = torch.tensor([100.0, 100.0, 60.0, 20.0, 60.0], dtype=F64)
        assert torch.allclose(h[:, 0], r - 15.0)
        assert torch.allclose(h[:, 1], 800.0 - r)
        theta_b = torch.tensor([pi, 0.0, pi / 2, pi / 2, pi - pi / 3], dtype=F64)
        assert torch.allclose(h[:, 2], theta_b - pi / 6, atol=1e-12)

    def test_sun_barrier_smooth_near_the_boundary(self):
        # h3 and its autograd gradient agree with a finite difference around theta_b = 30 deg
        sys = Inspection()
        p = sys.nominal_params(1)
        a = math.radians(150.0)  # deputy at 150 deg from the Sun: boresight 30 deg off it
        x = torch.tensor([[80 * math.cos(a), 80 * math.sin(a), 5.0, 0, 0, 0, 0.0]], dtype=F64)
        xg = x.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(sys.barriers(xg, p)[:, 2].sum(), xg)
        eps = 1e-6
        fd = []
        for i in range(7):
            d = torch.zeros_like(x)
            d[0, i] = eps
            hp, hm = sys.barriers(x + d, p)[0, 2], sys.barriers(x - d, p)[0, 2]
            fd.append(((hp - hm) / (2 * eps)).item())
        assert g[0].tolist() == pytest.approx(fd, rel=1e-6, abs=1e-9)

    def test_cosine_sun_barrier_is_the_same_set_without_the_kink(self):
        """`sun_barrier="cosine"`: cos(fov/2) - cos(theta_b) has the angle's sign everywhere
        and its zero set; at theta_b = pi (boresight straight away from the Sun) the angle
        has a kink and the margin's bounds over a box around it blow up, the cosine's not."""
        from safe_metarl.safety.margin import TimeSampledMargin

        ang, cos = Inspection(), Inspection(sun_barrier="cosine")
        _, x, _, p = _random_case(256, seed=3)
        ha, hc = ang.barriers(x, p), cos.barriers(x, p)
        assert torch.equal(ha[:, :2], hc[:, :2])
        assert (torch.sign(ha[:, 2]) == torch.sign(hc[:, 2])).all()
        assert torch.allclose(hc[:, 2], math.cos(math.pi / 6) - torch.cos(ha[:, 2] + math.pi / 6))
        # on the cone's boundary both vanish
        a = math.pi - math.pi / 6  # deputy 150 deg from the Sun: boresight 30 deg off it
        edge = torch.tensor([[80 * math.cos(a), 80 * math.sin(a), 0, 0, 0, 0, 0.0]], dtype=F64)
        q = ang.nominal_params(1)
        assert abs(float(ang.barriers(edge, q)[0, 2])) < 1e-12
        assert abs(float(cos.barriers(edge, q)[0, 2])) < 1e-12
        # the Sun straight behind the deputy, moving across the Sun line: theta_b = pi
        B = 4
        q = ang.nominal_params(B)
        x = torch.tensor([[100.0, 0.0, 0.05, 0.0, 0.05, 0.0, 0.0]] * B, dtype=F64)
        x[:, 1] = torch.tensor([-0.05, -0.01, 0.01, 0.05], dtype=F64)
        th = [torch.tensor([[0.003, 1.0]] * B, dtype=F64)] * 3
        thN = torch.full((B, 3), 0.3, dtype=F64)
        nu = {}
        for name, sys in (("angle", ang), ("cosine", cos)):
            res = TimeSampledMargin(sys, 2, smoothing=1e-9)(x, q, th, thN, 1.0)
            nu[name] = torch.where(res.ok, res.nu[:, 2], torch.full_like(res.nu[:, 2], math.inf))
        # the kink: the angle's margin at least 100x the cosine's (or not certified at all)
        assert (nu["cosine"] < 1e-2).all()
        assert (nu["angle"] > 100 * nu["cosine"]).all()
        with pytest.raises(ValueError, match="sun_barrier"):
            Inspection(sun_barrier="degrees")
        assert cos.barrier_names[2] == "sun_cos" and Inspection.barrier_names[2] == "sun"

    def test_da_path_constant_parts_equal_tensor_results(self):
        for sys in (Inspection(), InspectionAdversarial(), Inspection(sun_barrier="cosine")):
            _, x, _, p = _random_case(4, seed=12)
            if "push_dv_total" in sys.params:
                p["push_dv_total"] = torch.full((4,), 2.0, dtype=F64)
            xd = ops.expand_state(x, order=3)
            for name in ("f", "g", "barriers"):
                t = getattr(sys, name)(x, p)
                d = getattr(sys, name)(xd, p)
                const = d.const if ops.is_da(d) else d
                assert const.shape == t.shape, name
                assert torch.allclose(const, t, rtol=1e-13, atol=1e-15), name
            xg = x.clone().requires_grad_(True)
            for j in range(3):
                (grad,) = torch.autograd.grad(sys.barriers(xg, p)[:, j].sum(), xg)
                assert torch.allclose(sys.barriers(xd, p)[..., j].linear(), grad, rtol=1e-10)
        with pytest.raises(NotImplementedError):
            Inspection().clf(x, p)


class TestSurfacePoints:
    def test_fibonacci_lattice(self):
        n = fibonacci_sphere(100)
        assert n.shape == (100, 3)
        assert torch.allclose(n.norm(dim=-1), torch.ones(100, dtype=F64))
        assert n.mean(0).abs().max() < 0.02  # evenly spread: centroid near the centre
        # nearest-neighbour distances are nearly uniform
        d = torch.cdist(n, n) + 10 * torch.eye(100, dtype=F64)
        nn = d.min(-1).values
        assert nn.max() / nn.min() < 1.6

    def test_visibility_and_lighting_hand_cases(self):
        R = torch.tensor([10.0], dtype=F64)
        deg = math.radians
        normals = torch.tensor(
            [
                [1.0, 0.0, 0.0],  # sub-deputy point
                [math.cos(deg(5)), math.sin(deg(5)), 0.0],  # near it
                [math.cos(deg(30)), math.sin(deg(30)), 0.0],  # faces the deputy, outside FOV
                [-1.0, 0.0, 0.0],  # far side
                [0.0, 1.0, 0.0],  # on the limb
            ],
            dtype=F64,
        )
        r = torch.tensor([[12.0, 0.0, 0.0]], dtype=F64)  # 2 m above the surface
        lit = visible_points(r, torch.tensor([0.0], dtype=F64), normals, R, FOV)  # Sun at +x
        assert lit[0].tolist() == [True, True, False, False, False]
        dark = visible_points(r, torch.tensor([math.pi], dtype=F64), normals, R, FOV)
        assert not dark.any()  # the Sun lights the far side only
        # from 100 m the 30-degree point is inside the field of view too
        far = visible_points(100 * r / 12, torch.tensor([0.0], dtype=F64), normals, R, FOV)
        assert far[0].tolist() == [True, True, True, False, False]
        # the Sun just past 90 deg: the sub-deputy point is in the dark, the 5-deg one lit
        side = visible_points(r, torch.tensor([math.pi / 2 + 0.01], dtype=F64), normals, R, FOV)
        assert side[0].tolist() == [False, True, False, False, False]

    def test_kmeans_on_separated_clusters(self):
        gen = torch.Generator().manual_seed(0)

        def blob(d, k):
            v = torch.tensor(d, dtype=F64) + 0.05 * torch.randn(k, 3, generator=gen, dtype=F64)
            return v / v.norm(dim=-1, keepdim=True)

        normals = torch.cat(
            (
                blob([0, 0, 1.0], 8),
                blob([1.0, 0, 0], 20),
                blob([0, 0, -1.0], 6),
                blob([-1.0, 0, 0], 12),
            ),
            0,
        )
        R = torch.tensor([10.0, 10.0], dtype=F64)
        r = torch.tensor([[0.0, 0.0, 100.0], [0.0, 50.0, 0.0]], dtype=F64)
        remaining = torch.ones(2, 46, dtype=torch.bool)
        d = largest_cluster_direction(r, remaining, normals, R, n_clusters=4)
        c = 10 * normals[8:28].mean(0)  # the 20-point blob
        assert torch.allclose(d, (c - r) / (c - r).norm(dim=-1, keepdim=True), atol=1e-12)
        remaining[:, 8:28] = False  # the big blob is inspected: three blobs for three clusters
        d = largest_cluster_direction(r, remaining, normals, R, n_clusters=3)
        c = 10 * normals[34:46].mean(0)  # the 12-point blob
        assert torch.allclose(d, (c - r) / (c - r).norm(dim=-1, keepdim=True), atol=1e-12)
        assert torch.equal(d, largest_cluster_direction(r, remaining, normals, R, 3))
        none = largest_cluster_direction(r, torch.zeros(2, 46, dtype=torch.bool), normals, R, 3)
        assert torch.equal(none, torch.zeros(2, 3, dtype=F64))
