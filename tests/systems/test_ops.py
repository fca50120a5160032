"""The polymorphic ops layer: one formula on tensors and on DA, checked against autograd."""

import math

import pytest
import torch

from safe_metarl.maths.da import DA
from safe_metarl.systems import ops
from safe_metarl.systems.cruise import CruiseControl

F64 = torch.float64


def _grad(fn, x):
    """Autograd gradient of ``fn`` (batch of scalars) at ``x (B, n)``."""
    xg = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(fn(xg).sum(), xg)
    return g


UNARY = {
    "sqrt": (ops.sqrt, lambda x: x[..., 0] * x[..., 1] + 2.0),
    "rsqrt": (ops.rsqrt, lambda x: x[..., 0] * x[..., 1] + 2.0),
    "exp": (ops.exp, lambda x: 0.3 * x[..., 0] - x[..., 1]),
    "log": (ops.log, lambda x: x[..., 0] * x[..., 0] + x[..., 1] + 3.0),
    "sin": (ops.sin, lambda x: x[..., 0] - 2.0 * x[..., 1]),
    "cos": (ops.cos, lambda x: x[..., 0] * x[..., 1]),
    "atan": (ops.atan, lambda x: x[..., 0] + x[..., 1] * x[..., 1]),
    "asin": (ops.asin, lambda x: 0.4 * x[..., 0] * x[..., 1]),
    "acos": (ops.acos, lambda x: 0.3 * (x[..., 0] - x[..., 1])),
}


class TestOps:
    def setup_method(self):
        g = torch.Generator().manual_seed(0)
        self.x = torch.rand(16, 2, generator=g, dtype=F64) * 1.6 - 0.8

    @pytest.mark.parametrize("name", sorted(UNARY))
    def test_unary_matches_torch_and_autograd(self, name):
        op, inner = UNARY[name]
        fn = lambda x: op(inner(x))  # noqa: E731
        xd = ops.expand_state(self.x, order=3)
        out = fn(xd)
        assert isinstance(out, DA) and out.shape == (16,)
        assert torch.allclose(out.const, fn(self.x), rtol=1e-13, atol=1e-14)
        assert torch.allclose(out.linear(), _grad(fn, self.x), rtol=1e-11, atol=1e-13)

    def test_atan2_norm_dot_on_vectors(self):
        def fn(x):
            r = ops.stack((x[..., 0] + 2.0, x[..., 1] - 1.0), dim=-1)
            e = ops.stack((ops.cos(x[..., 1]), ops.sin(x[..., 1])), dim=-1)
            return ops.atan2(ops.norm(r), ops.dot(r, e)) + ops.sum(r * r, -1)

        xd = ops.expand_state(self.x, order=2)
        out = fn(xd)
        assert torch.allclose(out.const, fn(self.x), rtol=1e-13)
        assert torch.allclose(out.linear(), _grad(fn, self.x), rtol=1e-11, atol=1e-13)

    def test_scaled_expansion(self):
        scale = torch.tensor([0.5, 2.0], dtype=F64)
        xd = ops.expand_state(self.x, order=2, scale=scale)
        assert torch.equal(xd[..., 0].const, self.x[:, 0])
        assert torch.equal(xd[..., 1].linear(), torch.tensor([0.0, 2.0], dtype=F64).expand(16, 2))

    def test_stack_and_matrix_types(self):
        x = self.x
        t = ops.stack((x[:, 0], 1.0), dim=-1)  # numbers broadcast to the batch
        assert isinstance(t, torch.Tensor) and t.shape == (16, 2) and (t[:, 1] == 1).all()
        xd = ops.expand_state(x, order=2)
        d = ops.stack((xd[..., 0], 1.0, x[:, 1]), dim=-1)
        assert isinstance(d, DA) and d.shape == (16, 3)
        assert torch.equal(d[..., 1].const, torch.ones(16, dtype=F64))
        assert torch.equal(d[..., 2].const, x[:, 1]) and (d[..., 2].linear() == 0).all()
        # a constant matrix stays a tensor on the DA path; a DA entry makes a DA
        g = ops.matrix([[0.0, 1.0], [2.0, 0.0], [0.0, 3.0]], like=xd[..., 0])
        assert isinstance(g, torch.Tensor) and g.shape == (16, 3, 2) and g[0, 2, 1] == 3.0
        gd = ops.matrix([[xd[..., 0], 1.0], [0.0, x[:, 1]]], like=xd[..., 0])
        assert isinstance(gd, DA) and gd.shape == (16, 2, 2)
        assert torch.equal(gd[..., 0, 0].const, x[:, 0])
        assert torch.equal(gd[..., 1, 1].const, x[:, 1])
        with pytest.raises(ValueError, match="rows differ"):
            ops.matrix([[1.0], [1.0, 2.0]], like=x[:, 0])

    def test_norm_of_zero_and_degenerate_vectors(self):
        xd = ops.expand_state(self.x, order=2)
        zero = ops.stack((0.0 * xd[..., 0], 0.0 * xd[..., 1]), dim=-1)
        n0 = ops.norm(zero)
        assert torch.equal(n0.coeffs, torch.zeros_like(n0.coeffs))
        # zero value but a non-zero slope: the norm is not analytic there, reported as NaN
        kink = ops.stack((xd[..., 0] - self.x[:, 0], 0.0 * xd[..., 1]), dim=-1)
        assert torch.isnan(ops.norm(kink).coeffs).all()


class TestCruiseOnDA:
    def test_one_definition_two_number_types(self):
        sys = CruiseControl()
        g = torch.Generator().manual_seed(1)
        B = 8
        p = {
            k: hp.low + (hp.high - hp.low) * torch.rand(B, generator=g, dtype=F64)
            for k, hp in sys.params.items()
        }
        x = torch.stack(
            [20 + 80 * torch.rand(B, generator=g, dtype=F64), 5 + 20 * torch.rand(B, generator=g)],
            -1,
        ).to(F64)
        xd = ops.expand_state(x, order=3)
        f, fd = sys.f(x, p), sys.f(xd, p)
        assert isinstance(fd, DA) and fd.shape == (B, 2)
        assert torch.allclose(fd.coeffs[..., 0], f, rtol=1e-14)
        for i in range(2):
            jac = _grad(lambda s, i=i: sys.f(s, p)[:, i], x)
            assert torch.allclose(fd[..., i].linear(), jac, rtol=1e-13, atol=1e-16)
        # drag is quadratic: dv^2 coefficient of v' is -0.25 / m, nothing above degree 2
        assert torch.allclose(fd[..., 1].coefficient([0, 2]), -0.25 / p["mass"])
        assert (fd.coeffs[..., fd.basis.degrees > 2] == 0).all()
        gt, gd = sys.g(x, p), sys.g(xd, p)
        assert torch.equal(gt, gd) and gt.shape == (B, 2, 1) and (gt[:, 1, 0] == 9.81).all()
        hd = sys.barriers(xd, p)
        assert torch.allclose(hd.coeffs[..., 0], sys.barriers(x, p))
        assert torch.equal(hd[..., 0].linear(), torch.tensor([1.0, -1.8], dtype=F64).expand(B, 2))
        Vd = sys.clf(xd, p)
        assert torch.allclose(Vd.const, sys.clf(x, p))
        assert torch.allclose(Vd.linear()[:, 1], 2 * (x[:, 1] - p["v_max"]))
        assert torch.equal(Vd.coefficient([0, 2]), torch.ones(B, dtype=F64))
        # the env's dynamics (tensor path) is unchanged
        u = torch.full((B, 1), 0.1, dtype=F64)
        v = x[:, 1]
        ref = torch.stack((p["v0"] - v, -(0.1 + 5 * v + 0.25 * v * v) / p["mass"] + 9.81 * 0.1), -1)
        assert torch.allclose(sys.dynamics(x, u, p), ref, rtol=1e-14)
        assert math.isclose(float(sys.drag(torch.tensor(2.0, dtype=F64))), 0.1 + 10 + 1.0)


def test_rsqrt_is_the_reciprocal_of_sqrt_to_every_order():
    """`ops.rsqrt` (one composition) against `1 / ops.sqrt` (two): the same Taylor
    polynomial to rounding, on a compact DA of order 5 in 3 variables."""
    g = torch.Generator().manual_seed(1)
    x = torch.rand(8, 3, generator=g, dtype=F64) + 0.5
    X = ops.expand_state(x, order=5, compact=True)
    s = X[..., 0] * X[..., 0] + X[..., 1] * X[..., 2] + 1.0
    torch.testing.assert_close(
        ops.rsqrt(s).coeffs, (1.0 / ops.sqrt(s)).coeffs, rtol=1e-12, atol=1e-14
    )
    torch.testing.assert_close(ops.rsqrt(x), 1.0 / torch.sqrt(x), rtol=1e-15, atol=0)
