"""The compiled DA product (`safe_metarl.maths.da_native`) against the PyTorch path."""

import os
import subprocess
import sys

import pytest
import torch

from safe_metarl.maths import da_native
from safe_metarl.maths.da import DA, DABasis, _mul_coeffs

pytestmark = pytest.mark.skipif(
    not da_native.available(), reason=f"no compiled DA kernel: {da_native.reason()}"
)


def _torch_path(a, b, basis, monkeypatch, **kw):
    with monkeypatch.context() as m:
        m.setattr(da_native, "usable", lambda *_: False)
        return _mul_coeffs(a, b, basis, **kw)


@pytest.mark.parametrize(
    "order,nvars,shape",
    [(5, 7, (13,)), (5, 5, (3, 7)), (4, 2, (33,)), (1, 1, (2,)), (3, 3, (1,))],
)
def test_native_product_equals_torch(order, nvars, shape, monkeypatch):
    basis = DABasis.get(order, nvars)
    g = torch.Generator().manual_seed(order * 10 + nvars)
    a = torch.randn(*shape, basis.size, generator=g, dtype=torch.float64)
    b = torch.randn(*shape, basis.size, generator=g, dtype=torch.float64)
    b[..., nvars + 1 :] = 0.0  # an affine factor: the block sparsity path
    a[0, ..., 3:] = 0.0  # one environment sparser than the others
    for x, y in ((a, b), (b, a), (a, a)):
        native = _mul_coeffs(x, y, basis)
        ref = _torch_path(x, y, basis, monkeypatch)
        assert native.shape == ref.shape
        assert torch.equal(native, ref)  # the same sums in the same order: to the last bit


def test_native_product_of_randomly_sparse_factors_equals_torch(monkeypatch):
    """The kernel visits only the monomials present in a block of rows: random patterns
    of zeros (per monomial, per row, and whole monomials absent from some blocks)."""
    g = torch.Generator().manual_seed(7)
    for order, nvars, rows in [(5, 7, 37), (4, 3, 20), (3, 6, 9)]:
        basis = DABasis.get(order, nvars)
        for density in (0.05, 0.3, 0.9):
            a = torch.randn(rows, basis.size, generator=g, dtype=torch.float64)
            b = torch.randn(rows, basis.size, generator=g, dtype=torch.float64)
            a *= torch.rand(rows, basis.size, generator=g) < density
            b *= torch.rand(1, basis.size, generator=g) < density  # whole monomials absent
            b[:8] *= torch.rand(8, basis.size, generator=g) < 0.5  # sparser first block
            for kw in ({}, {"min_left": 1, "min_right": 1}):
                if kw:
                    a[..., 0], b[..., 0] = 0.0, 0.0
                ref = _torch_path(a, b, basis, monkeypatch, **kw)
                assert torch.equal(_mul_coeffs(a, b, basis, **kw), ref)


def test_large_bases_take_the_pytorch_path(monkeypatch):
    """Above `LOOKUP_MAX` monomials no lookup is built and the PyTorch path runs."""
    basis = DABasis.get(4, 5)
    g = torch.Generator().manual_seed(3)
    a = torch.randn(11, basis.size, generator=g, dtype=torch.float64)
    b = torch.randn(11, basis.size, generator=g, dtype=torch.float64)
    b *= torch.rand(1, basis.size, generator=g) < 0.3
    ref = _torch_path(a, b, basis, monkeypatch)
    with_lookup = _mul_coeffs(a, b, basis)
    monkeypatch.setattr(da_native, "LOOKUP_MAX", 0)
    basis._native = False  # rebuilt under the patched limit
    try:
        assert basis._native_lookup() is None
        assert torch.equal(_mul_coeffs(a, b, basis), ref)
        a[..., 0], b[..., 0] = 0.0, 0.0
        kw = {"min_left": 1, "min_right": 1}
        assert torch.equal(
            _mul_coeffs(a, b, basis, **kw), _torch_path(a, b, basis, monkeypatch, **kw)
        )
    finally:
        basis._native = False
    assert torch.equal(with_lookup, ref)


def test_native_product_broadcasts_and_restricted_tables(monkeypatch):
    basis = DABasis.get(4, 3)
    g = torch.Generator().manual_seed(1)
    a = torch.randn(5, 3, basis.size, generator=g, dtype=torch.float64)
    b = torch.randn(5, 1, basis.size, generator=g, dtype=torch.float64)
    assert torch.equal(_mul_coeffs(a, b, basis), _torch_path(a, b, basis, monkeypatch))
    # a transposed (non-contiguous) factor and a negated view
    at = a.transpose(0, 1).contiguous().transpose(0, 1)
    assert torch.equal(_mul_coeffs(at, b, basis), _torch_path(a, b, basis, monkeypatch))
    assert torch.equal(
        _mul_coeffs(torch._neg_view(a), b, basis), _torch_path(-a, b, basis, monkeypatch)
    )
    # the nilpotent powers' restricted pair tables (min_left / min_right)
    a[..., 0] = 0.0
    b[..., 0] = 0.0
    kw = {"min_left": 1, "min_right": 1}
    assert torch.equal(_mul_coeffs(a, b, basis, **kw), _torch_path(a, b, basis, monkeypatch, **kw))


def test_native_product_values_through_da_functions(monkeypatch):
    """A composite (sqrt, atan2, division) agrees with the PyTorch path to rounding."""
    basis = DABasis.get(5, 4)
    x = DA.variables(torch.tensor([[1.3, -0.4, 2.0, 0.7]] * 6, dtype=torch.float64), basis)

    def fn(v):
        return (v[0] * v[1] + v[2] ** 2).sqrt() / v[3].exp() + v[1].atan2(v[0])

    native = fn(x).coeffs
    with monkeypatch.context() as m:
        m.setattr(da_native, "usable", lambda *_: False)
        ref = fn(x).coeffs
    torch.testing.assert_close(native, ref, rtol=1e-13, atol=1e-13)


def test_not_used_under_autodiff_tracing_or_float32():
    a = torch.randn(2, 10, dtype=torch.float64, requires_grad=True)
    x = a.detach()
    assert not da_native.usable(a, x)
    assert not da_native.usable(x.float(), x.float())
    assert da_native.usable(x, x)
    with torch.autograd.forward_ad.dual_level():
        dual = torch.autograd.forward_ad.make_dual(x, torch.ones_like(x))
        assert not da_native.usable(dual, x)
        assert not da_native.usable(x, x)  # any forward-mode level: the PyTorch path
    seen = []
    torch.func.vmap(lambda t: seen.append(da_native.usable(t, t)) or t)(x)
    assert seen == [False]
    # a traced function must not bake the kernel's result in as a constant
    basis = DABasis.get(2, 2)
    y = torch.randn(3, basis.size, dtype=torch.float64)
    traced = torch.jit.trace(lambda t: _mul_coeffs(t, t, basis), y)
    z = torch.randn(3, basis.size, dtype=torch.float64)
    torch.testing.assert_close(traced(z), _mul_coeffs(z, z, basis), rtol=1e-14, atol=1e-14)


def test_disabled_by_environment_variable():
    code = (
        "from safe_metarl.maths import da_native; print(da_native.available(), da_native.reason())"
    )
    env = dict(os.environ, SAFE_METARL_NATIVE="0")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "False disabled by SAFE_METARL_NATIVE=0"


def test_gradient_coeffs_equals_deriv():
    for order, nvars in [(5, 7), (3, 2), (1, 1)]:
        basis = DABasis.get(order, nvars)
        x = DA(torch.randn(4, 2, basis.size, dtype=torch.float64), basis)
        ref = torch.stack([x.deriv(i).coeffs for i in range(nvars)], -2)
        assert torch.equal(x.gradient_coeffs(), ref)


def test_gradient_on_a_prefix_is_the_whole_gradient_cut():
    """A prefix of the graded basis (the monomials up to some degree) computes exactly the
    entries of the whole gradient it keeps; `gradient_da(order=d)` is the truncation."""
    from safe_metarl.safety.iccbf import gradient_da, truncate_da

    for order, nvars in [(5, 6), (4, 3), (2, 2)]:
        basis = DABasis.get(order, nvars)
        x = DA(torch.randn(3, 2, basis.size, dtype=torch.float64), basis)
        whole = x.gradient_coeffs()
        for size in (1, nvars + 1, basis.size // 2, basis.size, basis.size + 5):
            part = x.gradient_coeffs(size)
            assert part.shape == (3, 2, nvars, min(size, basis.size))
            assert torch.equal(part, whole[..., : min(size, basis.size)])
        inv = torch.rand(nvars, dtype=torch.float64) + 0.5
        for d in range(1, order + 1):
            ref = truncate_da(gradient_da(x, inv), d)
            got = gradient_da(x, inv, d)
            assert got.order == min(d, order) and torch.equal(got.coeffs, ref.coeffs)


@pytest.mark.parametrize("fn", ["cos", "sin", "sqrt", "exp", "reciprocal", "atan"])
def test_function_of_one_variable_native_equals_torch(fn, monkeypatch):
    """An argument that moves along one DA variable only (cos of an angle state): its
    powers are products of one-monomial factors, which the kernel visits alone; the
    values are the PyTorch path's bit for bit, signed zeros included."""
    for order, nvars, var in [(5, 7, 6), (4, 3, 0), (2, 2, 1)]:
        basis = DABasis.get(order, nvars)
        c = torch.zeros(5, basis.size, dtype=torch.float64)
        c[:, 0] = torch.rand(5, dtype=torch.float64) + 0.5  # positive: sqrt, reciprocal
        if fn in ("sin", "cos"):
            c[:, 0] = torch.tensor([-2.0, -0.5, 0.7, 2.5, 4.0], dtype=torch.float64)
        c[:, 1 + var] = torch.randn(5, dtype=torch.float64)
        c[2, 1 + var] = 0.0  # an env where the argument does not move
        native = getattr(DA(c, basis), fn)().coeffs
        with monkeypatch.context() as m:
            m.setattr(da_native, "usable", lambda *_: False)
            ref = getattr(DA(c, basis), fn)().coeffs
        assert torch.equal(native.view(torch.int64), ref.view(torch.int64))
