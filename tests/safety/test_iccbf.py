"""The ICCBF recursion against hand-derived forms and an independent finite-difference build."""

import numpy as np
import pytest
import torch

from safe_metarl.safety.iccbf import clf_lie_derivatives, iccbf_hierarchy
from safe_metarl.systems.cruise import CruiseControl

G0 = 9.81


def _random_cruise(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    sys = CruiseControl()
    p = {
        k: hp.low + (hp.high - hp.low) * torch.rand(B, generator=g, dtype=torch.float64)
        for k, hp in sys.params.items()
    }
    x = torch.stack(
        [
            20 + 100 * torch.rand(B, generator=g, dtype=torch.float64),
            5 + 25 * torch.rand(B, generator=g, dtype=torch.float64),
        ],
        -1,
    )
    return sys, x, p, g


def _np_hierarchy(x, p, thetas):
    """Independent build: b_{i+1} by central finite differences of b_i (numpy, scalar)."""
    m, v0, umax = p["mass"], p["v0"], p["u_max"]

    def f(s):
        _d, v = s
        return np.array([v0 - v, -(0.1 + 5 * v + 0.25 * v * v) / m])

    gvec = np.array([0.0, G0])
    bs = [lambda s: s[0] - 1.8 * s[1]]

    def grad(fun, s, eps=2e-3):
        out = np.zeros(2)
        for k in range(2):
            e = np.zeros(2)
            e[k] = eps * max(1.0, abs(s[k]))
            out[k] = (fun(s + e) - fun(s - e)) / (2 * e[k])
        return out

    for th in thetas:
        prev = bs[-1]

        def nxt(s, prev=prev, th=th):
            gr = grad(prev, s)
            return gr @ f(s) - umax * abs(gr @ gvec) + th * prev(s)

        bs.append(nxt)
    return [b(np.asarray(x)) for b in bs]


class TestICCBF:
    def test_b1_closed_form(self):
        sys, x, p, g = _random_cruise(64)
        theta0 = 0.1 + 5 * torch.rand(64, 1, generator=g, dtype=torch.float64)
        r = iccbf_hierarchy(sys, x, p, [theta0])
        d, v = x[:, 0], x[:, 1]
        F = 0.1 + 5 * v + 0.25 * v * v
        # Lf h = (v0 - v) + 1.8 F/m ;  Lg h = -1.8 g0 ;  inf_u = -1.8 g0 u_max
        b1 = (
            (p["v0"] - v)
            + 1.8 * F / p["mass"]
            - 1.8 * G0 * p["u_max"]
            + theta0[:, 0] * (d - 1.8 * v)
        )
        assert torch.allclose(r.values[0][:, 0], d - 1.8 * v, rtol=1e-13)
        assert torch.allclose(r.b_N[:, 0], b1, rtol=1e-12, atol=1e-10)
        # Lie derivatives of b1: db1/dd = theta0, db1/dv = -1 + 1.8 F'(v)/m - 1.8 theta0
        db_dv = -1 + 1.8 * (5 + 0.5 * v) / p["mass"] - 1.8 * theta0[:, 0]
        Lf = theta0[:, 0] * (p["v0"] - v) + db_dv * (-F / p["mass"])
        assert torch.allclose(r.Lf_bN[:, 0], Lf, rtol=1e-12, atol=1e-10)
        assert torch.allclose(r.Lg_bN[:, 0, 0], db_dv * G0, rtol=1e-12)

    @pytest.mark.parametrize("N", [1, 2, 3])
    def test_matches_finite_differences(self, N):
        sys, x, p, g = _random_cruise(12, seed=N)
        thetas = 0.2 + 2 * torch.rand(12, N, generator=g, dtype=torch.float64)
        r = iccbf_hierarchy(sys, x, p, [thetas])
        for i in range(12):
            ref = _np_hierarchy(
                x[i].numpy(), {k: v[i].item() for k, v in p.items()}, thetas[i].tolist()
            )
            got = r.values[0][i].numpy()
            scale = np.maximum(1.0, np.abs(ref))
            # nested central differences lose accuracy level by level
            tol = np.array([1e-12, 1e-7, 1e-5, 1e-4])[: N + 1]
            assert np.all(np.abs(got - ref) / scale < tol), (got, ref)

    def test_ball_hierarchy_hand_derived(self):
        """Double integrator in 2-D with a wall, ball inputs: b1 = Lf h - u||Lg h|| + θ h."""

        from tests.safety.toy_systems import Wall

        sys = Wall()
        x = torch.tensor([[1.0, 2.0, 0.5, -1.5]], dtype=torch.float64)
        p = sys.nominal_params(1)
        r = iccbf_hierarchy(sys, x, p, [torch.tensor([[3.0]], dtype=torch.float64)])
        h = 10 - 1 - 2
        b1 = -(0.5 - 1.5) - 0.0 + 3.0 * h  # Lg h = 0: relative degree 2
        assert r.b_N.item() == pytest.approx(b1)
        # b1 = -vx - vy + 3 (10 - x - y): Lg b1 = [-1, -1], Lf b1 = -3 vx - 3 vy
        assert r.Lg_bN[0, 0].tolist() == pytest.approx([-1.0, -1.0])
        assert r.Lf_bN.item() == pytest.approx(-3 * (0.5 - 1.5))
        r2 = iccbf_hierarchy(sys, x, p, [torch.tensor([[3.0, 1.0]], dtype=torch.float64)])
        b2 = -3 * (0.5 - 1.5) - 2.0 * np.sqrt(2.0) + 1.0 * b1
        assert r2.b_N.item() == pytest.approx(b2)

    def test_clf_lie_derivatives(self):
        sys, x, p, _ = _random_cruise(8)
        V, LfV, LgV = clf_lie_derivatives(sys, x, p)
        v = x[:, 1]
        F = 0.1 + 5 * v + 0.25 * v * v
        assert torch.allclose(V, (v - p["v_max"]) ** 2)
        assert torch.allclose(LfV, 2 * (v - p["v_max"]) * (-F / p["mass"]))
        assert torch.allclose(LgV[:, 0], 2 * (v - p["v_max"]) * G0)

    def test_gain_count_checked(self):
        sys, x, p, _ = _random_cruise(2)
        with pytest.raises(ValueError, match="barriers"):
            iccbf_hierarchy(sys, x, p, [])
