"""Tests of the batched torch Differential Algebra against daceypy (DACE) as the oracle.

Every comparison maps our basis to DACE's exponent vectors and checks coefficient by
coefficient, per batch entry, to 1e-10 (relative, and absolute scaled by the polynomial's
largest coefficient). DACE's ``DA.init`` is global state, so each oracle test initialises it
for its own (order, nvars).
"""

from __future__ import annotations

import doctest
import math
import random
import time
from math import comb

import numpy as np
import pytest
import torch

import safe_metarl.maths.da as da
from safe_metarl.maths.da import DA, DABasis

F64 = torch.float64
CONFIGS = [(2, 2), (3, 3), (4, 2), (3, 5), (1, 3)]
RTOL = 1e-10


# ---------------------------------------------------------------------------------------------
# daceypy helpers
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def dace():
    """The daceypy module (skips the test when it is not installed)."""
    return pytest.importorskip("daceypy")


def dace_coeffs(d, basis: DABasis) -> np.ndarray:
    """Coefficients of a daceypy DA in our basis order (fails on a monomial outside it)."""
    out = np.zeros(basis.size)
    for mono in d.getMonomials():
        exps = list(mono.m_jj)[: basis.nvars]
        assert sum(exps) <= basis.order
        out[basis.index(exps)] = mono.m_coeff.value
    return out


def assert_close(ours, ref, what: str = "") -> None:
    """|ours - ref| <= RTOL * (|ref| + max(1, max |ref|)), element-wise."""
    ours = np.asarray(ours, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    assert ours.shape == ref.shape, (what, ours.shape, ref.shape)
    scale = max(1.0, float(np.abs(ref).max(initial=0.0)))
    err = np.abs(ours - ref)
    tol = RTOL * (np.abs(ref) + scale)
    assert np.all(err <= tol), f"{what}: max err {err.max():.3e} (scale {scale:.3e})"


class OursNS:
    """Operations on our batched DA (the program interpreter's backend)."""

    sin, cos, exp, log = (staticmethod(f) for f in (da.sin, da.cos, da.exp, da.log))
    sqrt, atan, atan2, abs = (staticmethod(f) for f in (da.sqrt, da.atan, da.atan2, da.abs))

    def __init__(self, params: torch.Tensor):
        self.params = params  # (n_params, B)

    def param(self, k: int) -> torch.Tensor:
        return self.params[k]


class DaceNS:
    """The same operations on daceypy DA objects for batch entry ``b``."""

    @staticmethod
    def sin(u):
        return u.sin()

    @staticmethod
    def cos(u):
        return u.cos()

    @staticmethod
    def exp(u):
        return u.exp()

    @staticmethod
    def log(u):
        return u.log()

    @staticmethod
    def sqrt(u):
        return u.sqrt()

    @staticmethod
    def atan(u):
        return u.atan()

    @staticmethod
    def atan2(y, x):
        return y.atan2(x)

    @staticmethod
    def abs(u):
        # DACE's abs() is a norm; our abs is the sign flip by the constant part's sign.
        return u * (1.0 if u.cons() >= 0 else -1.0)

    def __init__(self, params: torch.Tensor, b: int):
        self.params = params
        self.b = b

    def param(self, k: int) -> float:
        return float(self.params[k, self.b])


# Every operation of the public API, in the safe-domain forms used by the random programs.
# Each takes the namespace F, two operands u, v (v unused by unary ops) and a param index k.
OPS = {
    "add": lambda F, u, v, k: u + v,
    "sub": lambda F, u, v, k: u - v,
    "mul": lambda F, u, v, k: u * v,
    "div": lambda F, u, v, k: u / (2.0 + F.cos(v)),
    "rdiv_float": lambda F, u, v, k: 1.5 / (2.0 + F.sin(u)),
    "rdiv_param": lambda F, u, v, k: F.param(k) / (2.5 + F.sin(u)),
    "div_param": lambda F, u, v, k: u / F.param(k),
    "div_float": lambda F, u, v, k: u / 1.7,
    "neg": lambda F, u, v, k: -u,
    "add_float": lambda F, u, v, k: 0.3 + u,
    "rsub_float": lambda F, u, v, k: 0.7 - u,
    "sub_param": lambda F, u, v, k: u - F.param(k),
    "rsub_param": lambda F, u, v, k: F.param(k) - u,
    "mul_param": lambda F, u, v, k: F.param(k) * u,
    "mul_float": lambda F, u, v, k: u * -0.8,
    "sq": lambda F, u, v, k: u**2,
    "cube": lambda F, u, v, k: u**3,
    "pow5": lambda F, u, v, k: (0.5 * u) ** 5,
    "pow0": lambda F, u, v, k: u**0 + u,
    "inv": lambda F, u, v, k: (2.0 + F.sin(u)) ** -1,
    "negpow": lambda F, u, v, k: (2.0 + F.cos(u)) ** -3,
    "realpow": lambda F, u, v, k: (2.0 + F.sin(u)) ** 1.7,
    "realpow_neg": lambda F, u, v, k: (1.5 + F.cos(u)) ** -0.5,
    "dapow": lambda F, u, v, k: (2.0 + F.sin(u)) ** F.cos(v),
    "rpow": lambda F, u, v, k: 1.3 ** F.sin(u),
    "sqrt": lambda F, u, v, k: F.sqrt(1.5 + F.sin(u)),
    "exp": lambda F, u, v, k: F.exp(F.sin(u)),
    "log": lambda F, u, v, k: F.log(2.5 + F.cos(u)),
    "sin": lambda F, u, v, k: F.sin(u),
    "cos": lambda F, u, v, k: F.cos(u),
    "atan": lambda F, u, v, k: F.atan(u),
    "atan2": lambda F, u, v, k: F.atan2(u, v),
    "abs": lambda F, u, v, k: F.abs(u),
}
N_PARAMS = 4


def make_program(seed: int, n_vars: int, n_steps: int):
    """A seeded random program: a list of (op name, operand u, operand v, param index)."""
    rng = random.Random(seed)
    names = sorted(OPS)
    prog = []
    pool = n_vars
    # Every op at least once over the programs of a seed family, then random ones.
    order = names[seed % len(names) :] + names[: seed % len(names)]
    for step in range(n_steps):
        name = order[step] if step < len(order) else rng.choice(names)
        u = rng.randrange(max(0, pool - 4), pool) if rng.random() < 0.7 else rng.randrange(pool)
        v = rng.randrange(pool)
        prog.append((name, u, v, rng.randrange(N_PARAMS)))
        pool += 1
    return prog


def run_program(F, xs: list, prog) -> list:
    pool = list(xs)
    for name, u, v, k in prog:
        pool.append(OPS[name](F, pool[u], pool[v], k))
    return pool


def random_points(gen: torch.Generator, batch: int, n: int):
    center = torch.rand(batch, n, generator=gen, dtype=F64) * 2.0 - 1.0
    scale = torch.rand(batch, n, generator=gen, dtype=F64) * 0.4 + 0.1
    params = torch.rand(N_PARAMS, batch, generator=gen, dtype=F64) + 0.5
    return center, scale, params


# ---------------------------------------------------------------------------------------------
# The basis
# ---------------------------------------------------------------------------------------------


class TestDABasis:
    @pytest.mark.parametrize("order,nvars", [*CONFIGS, (4, 7), (1, 1)])
    def test_size_and_graded_order(self, order, nvars):
        basis = DABasis.get(order, nvars)
        exps = basis.exponents.tolist()
        assert basis.size == comb(order + nvars, nvars) == len(exps) == len(set(map(tuple, exps)))
        keys = [(sum(e), tuple(-x for x in e)) for e in exps]
        assert keys == sorted(keys)  # degree, then decreasing lexicographic
        assert exps[0] == [0] * nvars
        for i in range(nvars):
            assert exps[1 + i] == [int(j == i) for j in range(nvars)]
            assert basis.index(exps[1 + i]) == 1 + i
        assert basis.degrees.tolist() == [sum(e) for e in exps]

    def test_documented_example_order(self):
        basis = DABasis.get(2, 3)
        assert basis.exponents.tolist() == [
            [0, 0, 0],
            [1, 0, 0],
            [0, 1, 0],
            [0, 0, 1],
            [2, 0, 0],
            [1, 1, 0],
            [1, 0, 1],
            [0, 2, 0],
            [0, 1, 1],
            [0, 0, 2],
        ]

    @pytest.mark.parametrize("order,nvars", [(3, 3), (4, 2)])
    def test_product_table_brute_force(self, order, nvars):
        basis = DABasis.get(order, nvars)
        exps = [tuple(e) for e in basis.exponents.tolist()]
        expected = set()
        for i, ei in enumerate(exps):
            for j, ej in enumerate(exps):
                s = tuple(a + b for a, b in zip(ei, ej))
                if sum(s) <= order:
                    expected.add((i, j, exps.index(s)))
        got = set(zip(basis.mul_left.tolist(), basis.mul_right.tolist(), basis.mul_out.tolist()))
        assert got == expected

    def test_cache(self):
        assert DABasis.get(3, 2) is DABasis.get(3, 2)
        assert DABasis.get(3, 2) is DABasis.get(3, 2, "cpu")
        assert DABasis.get(3, 2) is not DABasis.get(2, 3)
        assert DABasis.get(3, 2).to("cpu") is DABasis.get(3, 2)

    def test_index_errors(self):
        basis = DABasis.get(2, 2)
        with pytest.raises(KeyError):
            basis.index([2, 1])
        with pytest.raises(KeyError):
            basis.index([1])
        with pytest.raises(ValueError):
            DABasis(0, 2)


# ---------------------------------------------------------------------------------------------
# Oracle comparisons
# ---------------------------------------------------------------------------------------------


class TestAgainstDacepy:
    BATCH = 3
    N_STEPS = 40

    @pytest.mark.parametrize("order,nvars", CONFIGS)
    @pytest.mark.parametrize("seed", [0, 1])
    def test_random_programs(self, dace, order, nvars, seed):
        """Coefficients, bounds, derivatives and evaluation of every intermediate result."""
        dace.DA.init(order, nvars)
        basis = DABasis.get(order, nvars)
        gen = torch.Generator().manual_seed(1000 * order + 10 * nvars + seed)
        center, scale, params = random_points(gen, self.BATCH, nvars)
        prog = make_program(seed * 7 + order + nvars, nvars, self.N_STEPS)

        ours = run_program(OursNS(params), DA.variables(center, basis, scale=scale), prog)
        points = torch.rand(self.BATCH, nvars, generator=gen, dtype=F64) * 2.0 - 1.0
        for b in range(self.BATCH):
            xs = [float(center[b, i]) + float(scale[b, i]) * dace.DA(i + 1) for i in range(nvars)]
            ref = run_program(DaceNS(params, b), xs, prog)
            for step, (o, r) in enumerate(zip(ours, ref)):
                tag = f"b={b} step={step} op={prog[step - nvars][0] if step >= nvars else 'var'}"
                assert o.shape == (self.BATCH,)
                assert_close(o.coeffs[b], dace_coeffs(r, basis), tag)
                lo, hi = o.bound()
                rlo, rhi = r.bound()
                scale_b = max(1.0, float(o.coeffs[b].abs().sum()))
                assert abs(float(lo[b]) - rlo) <= RTOL * scale_b, tag
                assert abs(float(hi[b]) - rhi) <= RTOL * scale_b, tag
                assert_close(o.const[b], r.cons(), tag)
                for i in range(nvars):
                    assert_close(o.deriv(i).coeffs[b], dace_coeffs(r.deriv(i + 1), basis), tag)
                value = o.evaluate(points)[b]
                assert abs(float(value) - r.eval(points[b].numpy())) <= RTOL * scale_b, tag

    @pytest.mark.parametrize("order,nvars", [(3, 3), (4, 2)])
    def test_bound_semantics(self, dace, order, nvars):
        """Random dense polynomials: bound() equals DACE's, monomial by monomial rule."""
        dace.DA.init(order, nvars)
        basis = DABasis.get(order, nvars)
        gen = torch.Generator().manual_seed(5)
        coeffs = torch.randn(16, basis.size, generator=gen, dtype=F64)
        coeffs[coeffs.abs() < 0.3] = 0.0  # some structural zeros
        x = DA(coeffs, basis)
        lo, hi = x.bound()
        exps = basis.exponents.tolist()
        for b in range(coeffs.shape[0]):
            d = dace.DA(0.0)
            for k, e in enumerate(exps):
                d.setCoefficient(e, float(coeffs[b, k]))
            assert_close(dace_coeffs(d, basis), coeffs[b].numpy())
            rlo, rhi = d.bound()
            assert_close([float(lo[b]), float(hi[b])], [rlo, rhi], f"bound b={b}")

    def test_bound_hand_example(self, dace):
        """1 - 3 y^2 + 0.5 x^2 + 0.1 x y^2 - 2 x y: even terms one-sided, odd ones symmetric."""
        dace.DA.init(3, 2)
        basis = DABasis.get(3, 2)
        x, y = DA.variables([0.0, 0.0], basis)
        f = 1 - 3 * y**2 + 0.5 * x**2 + 0.1 * x * y**2 - 2 * x * y
        X, Y = dace.DA(1), dace.DA(2)
        g = 1 - 3 * Y**2 + 0.5 * X**2 + 0.1 * X * Y**2 - 2 * X * Y
        lo, hi = f.bound()
        assert g.bound() == pytest.approx((1 - 3 - 0.1 - 2, 1 + 0.5 + 0.1 + 2))
        assert (float(lo), float(hi)) == pytest.approx(g.bound())

    def test_deriv_keeps_top_degree(self, dace):
        """deriv of an order-N polynomial keeps its degree N-1 terms (as DACE's deriv)."""
        dace.DA.init(3, 2)
        basis = DABasis.get(3, 2)
        x, y = DA.variables([0.2, -0.4], basis)
        f = (x + y).exp()
        d = f.deriv(0)
        assert d.coefficient([2, 0]) != 0.0  # from the x^3 term of f
        assert float(d.coefficient([3, 0])) == 0.0
        X, Y = 0.2 + dace.DA(1), -0.4 + dace.DA(2)
        assert_close(d.coeffs, dace_coeffs((X + Y).exp().deriv(1), basis))

    def test_large_batch(self, dace):
        """Order 4 in 7 variables, batch 1024: spot-check entries against DACE, and speed."""
        order, nvars, batch = 4, 7, 1024
        dace.DA.init(order, nvars)
        basis = DABasis.get(order, nvars)
        gen = torch.Generator().manual_seed(11)
        center, scale, params = random_points(gen, batch, nvars)

        def program(F, xs):
            p, q, r = xs[0] * xs[1] - xs[2], F.sin(xs[3]) + xs[4] ** 2, F.exp(xs[5] * 0.3)
            s = F.atan2(p, 1.5 + F.cos(xs[6])) * F.sqrt(2.0 + F.sin(q)) / (1.5 + F.cos(r))
            return s + F.log(2.0 + F.sin(p * q)) * F.param(0) + (1.0 + xs[6] ** 2) ** -1.5

        t0 = time.perf_counter()
        f = program(OursNS(params), DA.variables(center, basis, scale=scale))
        lo, hi = f.bound()
        elapsed = time.perf_counter() - t0
        assert f.shape == (batch,) and lo.shape == (batch,)
        assert elapsed < 20.0  # vectorised; ~0.3 s on 2 idle cores
        for b in (0, 511, 1023):
            xs = [float(center[b, i]) + float(scale[b, i]) * dace.DA(i + 1) for i in range(nvars)]
            ref = program(DaceNS(params, b), xs)
            assert_close(f.coeffs[b], dace_coeffs(ref, basis), f"b={b}")
            assert_close([float(lo[b]), float(hi[b])], list(ref.bound()), f"bound b={b}")


# ---------------------------------------------------------------------------------------------
# Oracle-free checks: Taylor accuracy, batching, API
# ---------------------------------------------------------------------------------------------


def _taylor_cases():
    """(name, DA function, exact torch function, center) of one variable pair (x, y)."""
    return [
        ("div", lambda x, y: x / y, lambda x, y: x / y, (0.7, -1.3)),
        ("rdiv", lambda x, y: 2.0 / x, lambda x, y: 2.0 / x, (0.7, 0.2)),
        ("negpow", lambda x, y: x**-2, lambda x, y: x**-2, (0.8, 0.2)),
        ("realpow", lambda x, y: x**2.5, lambda x, y: x**2.5, (0.8, 0.2)),
        ("sqrt", lambda x, y: da.sqrt(x * y), lambda x, y: torch.sqrt(x * y), (0.8, 1.2)),
        ("exp", lambda x, y: da.exp(x * y), lambda x, y: torch.exp(x * y), (0.8, -1.2)),
        ("log", lambda x, y: da.log(x + y), lambda x, y: torch.log(x + y), (0.8, 0.4)),
        ("sin", lambda x, y: da.sin(x * y), lambda x, y: torch.sin(x * y), (0.8, 1.2)),
        ("cos", lambda x, y: da.cos(x - y), lambda x, y: torch.cos(x - y), (0.8, 1.2)),
        ("atan", lambda x, y: da.atan(x * y), lambda x, y: torch.atan(x * y), (1.8, 1.2)),
        ("abs", lambda x, y: da.abs(x * y), lambda x, y: torch.abs(x * y), (-0.8, 1.2)),
        ("dapow", lambda x, y: x**y, lambda x, y: x**y, (0.8, 1.7)),
    ] + [
        (f"atan2_q{q}", lambda x, y: da.atan2(y, x), lambda x, y: torch.atan2(y, x), c)
        for q, c in enumerate([(0.8, 0.5), (-0.8, 0.5), (-0.8, -0.5), (0.8, -0.5), (0.0, 1.0)])
    ]


class TestTaylorAccuracy:
    @pytest.mark.parametrize("order", [2, 3, 4])
    @pytest.mark.parametrize("case", _taylor_cases(), ids=lambda c: c[0])
    def test_truncation_error_order(self, order, case):
        """|f(x0 + h d) - P(h d)| = O(h^(order+1)): halving h divides the error by ~2^(order+1)."""
        _, fda, fexact, center = case
        basis = DABasis.get(order, 2)
        direction = torch.tensor([[0.6, -0.8], [-0.3, 0.9], [1.0, 0.4]], dtype=F64)
        c = torch.tensor(center, dtype=F64).expand(3, 2)
        x, y = DA.variables(c, basis)
        poly = fda(x, y)
        errors = []
        for h in (0.02, 0.01):
            p = h * direction
            exact = fexact(c[:, 0] + p[:, 0], c[:, 1] + p[:, 1])
            errors.append((poly.evaluate(p) - exact).abs())
        assert torch.all(errors[1] < 1e-3)
        big = errors[0] > 1e-13  # ratios of rounding noise mean nothing
        ratio = errors[0][big] / errors[1][big].clamp(min=1e-300)
        assert torch.all(ratio > 2 ** (order + 1) * 0.6), ratio

    def test_scale_maps_unit_box(self):
        basis = DABasis.get(3, 2)
        x, y = DA.variables(torch.tensor([1.0, 2.0], dtype=F64), basis, scale=[0.5, 0.25])
        f = x * x + y
        # dx = (1, -1) is x = 1.5, y = 1.75
        assert float(f.evaluate(torch.tensor([1.0, -1.0]))) == pytest.approx(1.5**2 + 1.75)
        lo, hi = f.bound()
        assert float(lo) <= 0.5**2 + 1.75 and float(hi) >= 1.5**2 + 2.25


class TestBatching:
    def test_variables_forms(self):
        basis = DABasis.get(2, 3)
        c = torch.randn(4, 5, 3, dtype=F64)
        xs = DA.variables(c, basis)
        assert len(xs) == 3 and all(x.shape == (4, 5) for x in xs)
        torch.testing.assert_close(torch.stack([x.const for x in xs], -1), c)
        torch.testing.assert_close(
            torch.stack([x.linear() for x in xs], -2), torch.eye(3, dtype=F64).expand(4, 5, 3, 3)
        )
        seq = DA.variables([c[..., 0], 1.0, 2.0], basis, scale=torch.tensor([0.1, 0.2, 0.3]))
        assert all(x.shape == (4, 5) for x in seq)
        assert float(seq[2].coefficient([0, 0, 1])[0, 0]) == pytest.approx(0.3)
        with pytest.raises(ValueError):
            DA.variables(torch.zeros(4, 2), basis)
        with pytest.raises(ValueError):
            DA.variables([0.0, 1.0], basis)

    def test_broadcasting_and_reflected_ops(self):
        basis = DABasis.get(3, 2)
        a, _ = DA.variables(torch.rand(3, 1, 2, dtype=F64) + 1, basis)
        _, b = DA.variables(torch.rand(1, 4, 2, dtype=F64) + 1, basis)
        t = torch.rand(4, dtype=F64) + 1
        for f in (
            a * b,
            a + b,
            a / b,
            da.atan2(a, b),
            t + a,
            t - a,
            t * a,
            t / a,
            a**t,
            t**a,
            a - t,
            a / t,
        ):
            assert f.shape == (3, 4)
        assert (np.float64(2.0) * a).shape == (3, 1)
        assert (np.ones(4) * a).shape == (3, 4)
        r = (t / a)[1, 2]
        torch.testing.assert_close(r.coeffs, (float(t[2]) / a[1, 0]).coeffs)
        torch.testing.assert_close((a * b)[2, 3].coeffs, (a[2, 0] * b[0, 3]).coeffs)

    def test_stack_and_index(self):
        basis = DABasis.get(2, 2)
        x, y = DA.variables(torch.rand(5, 2, dtype=F64), basis)
        s = da.stack([x, y * x, y], dim=-1)
        assert s.shape == (5, 3)
        torch.testing.assert_close(s[..., 1].coeffs, (y * x).coeffs)
        torch.testing.assert_close(s[2].coeffs, da.stack([x[2], (y * x)[2], y[2]]).coeffs)
        assert da.stack([x, y], dim=0).shape == (2, 5)

    def test_empty_batch(self):
        basis = DABasis.get(3, 2)
        x, y = DA.variables(torch.zeros(0, 2, dtype=F64), basis)
        f = da.exp(x * y) / (2.0 + y)
        assert f.shape == (0,) and f.bound()[0].shape == (0,)

    def test_mixed_algebras_raise(self):
        x = DA.variables([0.0, 0.0], DABasis.get(2, 2))[0]
        y = DA.variables([0.0, 0.0], DABasis.get(3, 2))[0]
        with pytest.raises(ValueError):
            _ = x + y

    def test_constant_and_functions_on_plain_values(self):
        basis = DABasis.get(2, 2)
        c = DA.constant(torch.tensor([1.0, 2.0], dtype=F64), basis)
        assert c.shape == (2,) and torch.all(c.coeffs[:, 1:] == 0)
        torch.testing.assert_close(da.exp(c).const, torch.exp(c.const))
        assert da.sqrt(4.0) == 2.0 and da.atan2(1.0, 1.0) == pytest.approx(math.pi / 4)
        torch.testing.assert_close(da.cos(torch.zeros(2)), torch.ones(2))
        assert da.abs(-2.0) == 2.0
        assert da.atan2(1.0, c).shape == (2,)

    def test_real_power_needs_positive_constant(self):
        x = DA.variables([-1.0, 0.0], DABasis.get(2, 2))[0]
        assert torch.isnan((x**0.5).coeffs).any()
        assert torch.isfinite((x**3).coeffs).all()

    def test_autograd(self):
        basis = DABasis.get(3, 2)
        center = torch.tensor([[0.3, 0.7]], dtype=F64, requires_grad=True)
        x, y = DA.variables(center, basis, scale=0.1)
        lo, hi = (da.sin(x) * da.exp(y)).bound()
        (hi - lo).sum().backward()
        assert center.grad is not None and torch.isfinite(center.grad).all()

    def test_docstring_examples(self):
        result = doctest.testmod(da, optionflags=doctest.ELLIPSIS)
        assert result.attempted > 0 and result.failed == 0

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    def test_cuda_matches_cpu(self):
        basis = DABasis.get(3, 3)
        c = torch.rand(8, 3, dtype=F64)
        f_cpu = [da.atan2(x, 1.0 + x.exp()) for x in DA.variables(c, basis)]
        f_gpu = [da.atan2(x, 1.0 + x.exp()) for x in DA.variables(c.cuda(), basis.to("cuda"))]
        for a, b in zip(f_cpu, f_gpu):
            torch.testing.assert_close(a.coeffs, b.coeffs.cpu())
