"""The ICCBF recursion on DA against the autograd recursion (values and gradients)."""

import pytest
import torch

from safe_metarl.safety.iccbf import da_order, iccbf_hierarchy, iccbf_hierarchy_da
from safe_metarl.systems import ops
from safe_metarl.systems.cruise import CruiseControl
from tests.safety.toy_systems import Wall

F64 = torch.float64


def random_cruise(B, seed):
    g = torch.Generator().manual_seed(seed)
    sys = CruiseControl()
    p = {
        k: hp.low + (hp.high - hp.low) * torch.rand(B, generator=g, dtype=F64)
        for k, hp in sys.params.items()
    }
    x = torch.stack(
        [
            20 + 100 * torch.rand(B, generator=g, dtype=F64),
            5 + 25 * torch.rand(B, generator=g, dtype=F64),
        ],
        -1,
    )
    return sys, x, p, g


class Disc(Wall):
    """The double integrator outside the unit disc, ``h = x^2 + y^2 - 1``: relative degree 2
    with a state-dependent ``grad h``, so ``L_g h = 0`` still depends on ``x`` in autograd."""

    barrier_names = ("disc",)

    def barriers(self, x, p):
        return ops.stack((x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] - 1.0,), dim=-1)


def autograd_reference(sys, x, p, theta):
    """Values and gradients of b_N, Lf b_N, Lg b_N by (nested) autograd."""
    xr = x.clone().requires_grad_(True)
    r = iccbf_hierarchy(sys, xr, p, [theta], differentiable=True)
    grads = []
    for q in (r.b_N[:, 0], r.Lf_bN[:, 0], *r.Lg_bN[:, 0].unbind(-1)):
        if not q.requires_grad:  # a constant (e.g. L_g b_N of a linear system)
            grads.append(torch.zeros_like(x))
            continue
        (gq,) = torch.autograd.grad(q.sum(), xr, retain_graph=True)
        grads.append(gq)
    return r, grads


class TestICCBFOnDA:
    @pytest.mark.parametrize("N", [1, 2, 3])
    def test_cruise_matches_autograd(self, N):
        sys, x, p, g = random_cruise(32, seed=10 + N)
        theta = torch.exp(torch.empty(32, N, dtype=F64).uniform_(-2.0, 2.0, generator=g))
        r, (g_b, g_f, g_g) = autograd_reference(sys, x, p, theta)
        scale = torch.tensor([3.0, 0.4], dtype=F64)  # a box x_k +- r
        xd = ops.expand_state(x, order=N + 2, scale=scale)
        t = iccbf_hierarchy_da(sys, xd, p, [theta], scale=scale)
        bN, Lf, Lg = t.values[0][-1], t.Lf_bN[0], t.Lg_bN[0]
        assert Lg.shape == (32, 1)
        for got, ref in ((bN.const, r.b_N[:, 0]), (Lf.const, r.Lf_bN[:, 0])):
            assert torch.allclose(got, ref, rtol=1e-12, atol=1e-12)
        assert torch.allclose(Lg[..., 0].const, r.Lg_bN[:, 0, 0], rtol=1e-12, atol=1e-12)
        assert torch.allclose(
            torch.stack([b.const for b in t.values[0]], -1), r.values[0], rtol=1e-12, atol=1e-11
        )
        # linear coefficients in dx are the gradients times the half-widths
        for da_q, ref in ((bN, g_b), (Lf, g_f), (Lg[..., 0], g_g)):
            assert torch.allclose(da_q.linear() / scale, ref, rtol=1e-10, atol=1e-13)
        # the arguments of the infima: L_g b_i, one per recursion level
        assert len(t.Lg_levels[0]) == N
        assert torch.allclose(
            t.Lg_levels[0][0][1][..., 0].const, torch.full((32,), -1.8 * 9.81, dtype=F64)
        )

    def test_ball_input_and_identically_zero_Lg(self):
        sys = Wall()
        g = torch.Generator().manual_seed(3)
        x = torch.randn(8, 4, generator=g, dtype=F64)
        p = sys.nominal_params(8)
        theta = torch.tensor([[3.0, 1.5]], dtype=F64).expand(8, 2)
        r, grads = autograd_reference(sys, x, p, theta)
        t = iccbf_hierarchy_da(sys, ops.expand_state(x, order=4), p, [theta])
        assert torch.equal(
            t.Lg_levels[0][0][1].coeffs, torch.zeros_like(t.Lg_levels[0][0][1].coeffs)
        )
        assert torch.allclose(t.values[0][-1].const, r.b_N[:, 0], rtol=1e-13)
        assert torch.allclose(t.Lf_bN[0].const, r.Lf_bN[:, 0], rtol=1e-13, atol=1e-13)
        assert torch.allclose(t.Lg_bN[0].coeffs[..., 0], r.Lg_bN[:, 0], rtol=1e-13)
        assert torch.allclose(t.values[0][-1].linear(), grads[0], rtol=1e-12, atol=1e-13)
        assert torch.allclose(t.Lf_bN[0].linear(), grads[1], rtol=1e-12, atol=1e-13)

    def test_relative_degree_two_ball_is_finite(self):
        """Regression: N = 2 under a ball input with L_g h = 0 gave NaN L_f b_2 (autograd)."""
        sys = Disc()
        g = torch.Generator().manual_seed(6)
        x = torch.randn(8, 4, generator=g, dtype=F64) + torch.tensor([3.0, 1.0, 0.0, 0.0])
        p = sys.nominal_params(8)
        theta = torch.tensor([[2.0, 1.0]], dtype=F64).expand(8, 2)
        r, grads = autograd_reference(sys, x, p, theta)
        assert torch.isfinite(r.Lf_bN).all() and torch.isfinite(r.Lg_bN).all()
        t = iccbf_hierarchy_da(sys, ops.expand_state(x, order=4), p, [theta])
        assert torch.allclose(t.Lf_bN[0].const, r.Lf_bN[:, 0], rtol=1e-12, atol=1e-12)
        assert torch.allclose(t.Lg_bN[0].coeffs[..., 0], r.Lg_bN[:, 0], rtol=1e-12, atol=1e-13)
        assert torch.allclose(t.Lf_bN[0].linear(), grads[1], rtol=1e-10, atol=1e-12)

    def test_order_checks(self):
        sys, x, p, _ = random_cruise(2, 0)
        theta = torch.ones(2, 2, dtype=F64)
        with pytest.raises(ValueError, match="too low"):
            iccbf_hierarchy_da(sys, ops.expand_state(x, order=2), p, [theta])
        with pytest.raises(TypeError, match="DA state"):
            iccbf_hierarchy_da(sys, x, p, [theta])
        assert da_order(2, 1) == 5 and da_order(0, 2) == 4
