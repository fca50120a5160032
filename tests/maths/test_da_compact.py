"""Compact DA coefficients (`DA.compact`, `ops.expand_state(compact=True)`) against the
dense ones: every operation the systems and the ICCBF use, to the last bit."""

import pytest
import torch

from safe_metarl.maths import da as dam
from safe_metarl.maths import da_native
from safe_metarl.maths.da import DA, DABasis, gradient_compact, support, truncate_compact
from safe_metarl.safety.iccbf import gradient_da, truncate_da
from safe_metarl.systems import ops


def _states(order: int, n: int, B: int = 9, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, n, generator=g, dtype=torch.float64) + 2.0
    scale = torch.rand(n, generator=g, dtype=torch.float64) + 0.5
    return (ops.expand_state(x, order, scale), ops.expand_state(x, order, scale, compact=True))


def _formula(X, p):
    """A system-like formula mixing every operation (both storages run it)."""
    n = X.shape[-1]
    xs = [X[..., i] for i in range(n)]
    r = ops.norm(ops.stack(xs[:3], dim=-1))
    a = xs[0] * xs[1] - 3.0 * xs[2] / r + p * xs[-1]
    b = ops.sqrt(r * r + 1.0) + ops.sin(xs[1]) * ops.cos(xs[-1]) - ops.exp(0.1 * xs[0])
    c = ops.atan2(xs[1], xs[0] + 3.0) + ops.log(r) - (2.0 - xs[2]) ** 3 + ops.atan(xs[0] / 4.0)
    d = 1.0 / (r + 0.5) - p / xs[0].abs()
    v = ops.stack((a, b, c, d, 1.5, p), dim=-1)  # numbers and tensors become constants
    M = ops.matrix([[a, 0.0], [p, b * c]], like=xs[0])
    return [v, ops.sum(v * v, -1), ops.dot(v, v), ops.sum(M, -1), M[..., 1, 1] - a, -b]


@pytest.mark.parametrize("order,n", [(5, 7), (4, 3), (3, 4), (2, 3), (1, 3)])
def test_compact_formula_equals_dense(order, n):
    dense, comp = _states(order, n, seed=order + n)
    assert comp.support is not None and comp.support.size == n + 1
    p = torch.linspace(0.5, 1.5, dense.shape[0], dtype=torch.float64)
    for ref, out in zip(_formula(dense, p), _formula(comp, p), strict=True):
        assert out.support is not None  # stays compact throughout
        assert out.shape == ref.shape
        assert out.values.shape[-1] <= ref.coeffs.shape[-1]
        assert torch.equal(out.coeffs, ref.coeffs)
        assert torch.equal(out.const, ref.const)


def test_compact_component_keeps_its_own_columns():
    _, comp = _states(4, 5)
    x2 = comp[..., 2]
    assert x2.support.key == (0, 3)  # the constant and dx_2
    y = x2 * x2 * comp[..., 4]
    # monomials of dx_2 and dx_4 only: (degree <= 2 in dx_2) x (degree <= 1 in dx_4)
    assert y.support.size == 6


def test_state_components_by_structure_under_tracing(monkeypatch):
    """`x[..., i]` of a compact state keeps the constant and dx_i by structure (a zero
    centre keeps its column), other indexing drops zero columns only in eager mode."""
    x = torch.tensor([[0.0, 2.0, 3.0], [0.0, -1.0, 4.0]], dtype=torch.float64)
    X = ops.expand_state(x, 3, compact=True)
    assert X[..., 0].support.key == (0, 1) and X[:, 2].support.key == (0, 3)
    y = X * 1.0  # no longer the state: its components are found by value
    assert y[..., 0].support.key == (1,)  # the zero constant dropped
    monkeypatch.setattr(dam.torch.compiler, "is_exporting", lambda: True)
    assert y[..., 0].support.key == (0, 1, 2, 3)  # traced: nothing read, nothing dropped
    dense = ops.expand_state(x, 3)
    f = ops.sin(X[..., 0]) * X[..., 2] + ops.norm(X)
    assert torch.equal(f.coeffs, (ops.sin(dense[..., 0]) * dense[..., 2] + ops.norm(dense)).coeffs)


def test_compact_product_torch_path_equals_native(monkeypatch):
    if not da_native.available():
        pytest.skip(f"no compiled DA kernel: {da_native.reason()}")
    _, comp = _states(5, 7, B=37)
    a = ops.norm(ops.stack([comp[..., i] for i in range(4)], -1)) + comp[..., 5]
    b = ops.sin(comp[..., 6]) * comp[..., 1] + comp[..., 0]
    for kw in ({}, {"min_left": 1, "min_right": 1}, {"min_left": 2, "min_right": 1}):
        native = dam._mul_compact(a, b, **kw)
        with monkeypatch.context() as m:
            m.setattr(da_native, "usable", lambda *_: False)
            ref = dam._mul_compact(a, b, **kw)
        assert native.support is ref.support
        assert torch.equal(native.values, ref.values)
        dense = dam._mul_coeffs(a.coeffs, b.coeffs, a.basis, **kw)
        assert torch.equal(native.coeffs, dense)


@pytest.mark.parametrize("order,n", [(5, 7), (3, 3)])
def test_compact_gradient_and_truncation_equal_dense(order, n):
    dense, comp = _states(order, n)
    fd = ops.norm(dense) * dense[..., 0]
    fc = ops.norm(comp) * comp[..., 0]
    inv = torch.linspace(1.0, 2.0, n, dtype=torch.float64)
    for d in range(1, order):
        gd, gc = gradient_da(fd, inv, d), gradient_da(fc, inv, d)
        assert gc.support is not None and gc.basis is gd.basis
        assert torch.equal(gc.coeffs, gd.coeffs)
        assert torch.equal(truncate_da(fc, d).coeffs, truncate_da(fd, d).coeffs)
    basis = DABasis.get(order - 1, n)
    assert torch.equal(truncate_compact(fc, basis).coeffs, fd.coeffs[..., : basis.size])
    g = gradient_compact(fc, basis.size, basis)
    assert torch.equal(g.coeffs, fd.gradient_coeffs(basis.size))


def test_compact_norm_of_zero_vector_and_constants():
    _, comp = _states(3, 3)
    zero = comp[..., :2] * 0.0
    n0 = ops.norm(zero)  # identically zero: the zero DA, as on dense coefficients
    assert torch.equal(n0.coeffs, torch.zeros_like(n0.coeffs))
    c = DA.compact(torch.full((4, 1), 2.0, dtype=torch.float64), comp.basis,
                   support(comp.basis, [0]))  # fmt: skip
    assert torch.equal((c.sqrt() * c).const, torch.full((4,), 2.0 * 2.0**0.5, dtype=torch.float64))


def test_support_validation_and_interning():
    basis = DABasis.get(3, 2)
    s = support(basis, [3, 0, 3, 1])
    assert s.key == (0, 1, 3) and s.has_const and s is support(basis, torch.tensor([1, 3, 0]))
    with pytest.raises(IndexError):
        support(basis, [basis.size])
    with pytest.raises(ValueError):
        DA.compact(torch.zeros(2, 4, dtype=torch.float64), basis, s)


def test_sequential_batch_sum():
    """`da.sum` adds the terms one after the other, whatever the storage."""
    dense, comp = _states(3, 4)
    for x in (dense, comp):
        v = x * x
        ref = v.values[..., 0, :] + v.values[..., 1, :] + v.values[..., 2, :] + v.values[..., 3, :]
        assert torch.equal(ops.sum(v, -1).values, ref)
