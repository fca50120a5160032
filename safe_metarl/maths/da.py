r"""Batched Differential Algebra: truncated multivariate Taylor polynomials in PyTorch.

A DA number of order $N$ in $n$ variables is a polynomial

$$
a(\delta) = \sum_{|\alpha| \le N} a_\alpha \, \delta^\alpha,
\qquad \delta^\alpha = \delta_0^{\alpha_0} \cdots \delta_{n-1}^{\alpha_{n-1}},
$$

stored as the vector of its coefficients $a_\alpha$ over a fixed monomial basis
([`DABasis`][safe_metarl.maths.da.DABasis]). Arithmetic is polynomial arithmetic truncated at total degree
$N$: the product keeps only the pairs of monomials whose degrees add up to at most
$N$. Every DA here carries a batch of such polynomials, `coeffs` of shape
`(*batch, n_monomials)` in float64, and every operation is vectorised over the batch.

Elementary functions use the standard DA construction. Write $a = a_0 + \bar a$ with
$a_0$ the constant part and $\bar a$ the rest; $\bar a$ is nilpotent in the
truncated algebra ($\bar a^{N+1} = 0$), so

$$
f(a) = \sum_{k=0}^{N} \frac{f^{(k)}(a_0)}{k!} \, \bar a^k
$$

exactly (to truncation order). The powers $\bar a^k$ come from `N - 1` truncated
products, each over only the monomial pairs that can be non-zero ($\bar a^{k-1}$ has
no terms below degree $k - 1$). `atan` and `atan2` reduce to the odd series of $\arctan$ at zero through
$\arctan a = \arctan a_0 + \arctan\frac{a - a_0}{1 + a_0 a}$ and
$\operatorname{atan2}(y, x) = \operatorname{atan2}(y_0, x_0) + \arctan\frac{x_0 y - y_0 x}{x_0 x + y_0 y}$, valid in every quadrant.

The DA variables are $\delta_i \in [-1, 1]$: [`DA.variables`][safe_metarl.maths.da.DA.variables] builds
$x_i = c_i + s_i \delta_i$, so a polynomial over $[-1, 1]^n$ is a polynomial over
the box $c \pm s$. [`bound`][safe_metarl.maths.da.bound] reproduces DACE's `DA::bound()` exactly: the constant
term, plus $\pm|a_\alpha|$ for each monomial with an odd exponent, plus
$[\min(a_\alpha, 0), \max(a_\alpha, 0)]$ for each non-constant monomial whose exponents
are all even. It bounds the *polynomial* only; there is no remainder for the truncated terms.

Public API: [`DABasis`][safe_metarl.maths.da.DABasis] (`DABasis.get(order, nvars, device)`), [`DA`][safe_metarl.maths.da.DA]
(`DA.constant`, `DA.variables`, arithmetic `+ - * / **` with DA, tensors and numbers
on either side, methods `sqrt exp log sin cos atan atan2 abs reciprocal deriv evaluate
bound linear coefficient`), and module functions of the same names (`sqrt exp log sin
cos atan atan2 abs` also accept tensors and numbers), the reductions [`sum`][safe_metarl.maths.da.sum]
and [`norm`][safe_metarl.maths.da.norm] (DA or tensor) and [`stack`][safe_metarl.maths.da.stack].

**Compact coefficients.** A DA of order 5 in 7 variables has 792 coefficients, but the
quantities of a system's formulas have far fewer: a state component `x_i` has two (the
constant and $\delta_i$), a barrier of the position alone none in the velocities, a product
of such factors only the monomials of the variables it involves. [`DA.compact`][safe_metarl.maths.da.DA.compact]
stores only the columns of a [`Support`][safe_metarl.maths.da.Support] (a sorted set of
monomial indices, interned per basis); [`ops.expand_state(..., compact=True)`][safe_metarl.systems.ops.expand_state]
builds a compact state, and every operation on compact operands stays compact: sums on
the union of the supports, products on the pairs of the two supports (their output
support and kernel plan computed once and cached), the elementary functions through the
same series, batch indexing dropping the columns that are zero in its result, and the
gradient, truncation and reductions on the support. The arithmetic is the dense one with
the absent (exactly zero) terms left out: products visit the non-zero pairs in the same
order (`da_native.mul_compact`), and [`sum`][safe_metarl.maths.da.sum] adds batch terms one
after the other on either storage, so compact and dense coefficients agree to the last
bit (`tests/maths/test_da_compact.py`). `coeffs` always returns the dense coefficients (a
compact DA scatters them: a copy), `values` what is stored. Any operation without a
compact path (`deriv`, `evaluate`, `bound`, mixing with a dense DA) runs on the dense
coefficients, so compactness is a speed property only. Supports and plans are built from
structure with NumPy (never by reading tensor values, except that eager batch indexing
drops all-zero columns), so a traced graph (`torch.export`) runs compact coefficients
too. The time-sampled margin expands on compact coefficients on CPU
(`TimeSampledMargin(compact=True)`, the default, from 64 monomials).

Conventions follow DACE (the C library behind `daceypy`, used as the test oracle), except
that variables are numbered from 0 (DACE numbers them from 1) and [`abs`][safe_metarl.maths.da.DA.abs] is the
sign-flip $a \operatorname{sign}(a_0)$ (DACE's `abs` is a norm).
"""

from __future__ import annotations

import builtins
import math
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from safe_metarl.maths import da_native

__all__ = [
    "DA",
    "DABasis",
    "Support",
    "abs",
    "atan",
    "atan2",
    "bound",
    "cos",
    "deriv",
    "evaluate",
    "exp",
    "log",
    "norm",
    "plan_tensor",
    "sin",
    "sqrt",
    "stack",
    "sum",
    "support",
]

_DTYPE = torch.float64

# DABasis.get cache: (order, nvars, device) -> DABasis
_BASES: dict[tuple[int, int, torch.device], DABasis] = {}

# Largest (pairs x batch) temporary of one truncated product on CPU, in elements (8 MB).
_CPU_CHUNK_ELEMS = 1 << 20


def _untraced(fn):
    """`fn()` outside any graph being traced: the tensors it makes are real."""
    from torch._subclasses.fake_tensor import unset_fake_temporarily
    from torch.fx.experimental.proxy_tensor import disable_proxy_modes_tracing

    with unset_fake_temporarily(), disable_proxy_modes_tracing():
        return fn()


def plan_tensor(data, dtype: torch.dtype, device) -> torch.Tensor:
    """A real tensor of cached plan data, also while a graph is traced.

    Index tables are built once and cached (on the basis): one first needed inside
    `torch.export` must not be the tracer's fake tensor, which a later call (eager, or
    another export) could not use. The tracer sees it as a constant of the graph.
    """

    def make():
        if isinstance(data, np.ndarray):
            return torch.as_tensor(np.ascontiguousarray(data), dtype=dtype, device=device).clone()
        return torch.tensor(data, dtype=dtype, device=device)

    return _untraced(make)


def _graded_exponents(order: int, nvars: int) -> list[tuple[int, ...]]:
    """All exponent tuples of total degree <= order, in the basis order of [`DABasis`][safe_metarl.maths.da.DABasis]."""

    def compositions(total: int, nparts: int):
        if nparts == 1:
            yield (total,)
            return
        for first in range(total, -1, -1):
            for rest in compositions(total - first, nparts - 1):
                yield (first, *rest)

    out: list[tuple[int, ...]] = []
    for degree in range(order + 1):
        out.extend(compositions(degree, nvars))
    return out


class DABasis:
    r"""The monomial basis of total degree <= `order` in `nvars` variables, with index tables.

    Basis order: monomials sorted by increasing total degree; within one degree, exponent
    tuples $(\alpha_0, \dots, \alpha_{n-1})$ in *decreasing* lexicographic order.
    Index 0 is the constant, indices `1 .. nvars` are $\delta_0, \dots, \delta_{n-1}$, and e.g. for `nvars = 3` degree 2 reads
    $\delta_0^2, \delta_0\delta_1, \delta_0\delta_2, \delta_1^2, \delta_1\delta_2, \delta_2^2$. The number of monomials is $\binom{N + n}{n}$.

    Build bases with [`DABasis.get`][safe_metarl.maths.da.DABasis.get], which caches one per `(order, nvars, device)`.

    Attributes:
        order: truncation order `N` (maximum total degree).
        nvars: number of DA variables `n`.
        device: device of every index table.
        size: number of monomials `M`.
        exponents: LongTensor `(M, nvars)`, the exponents of each monomial.
        degrees: LongTensor `(M,)`, the total degree of each monomial.
        mul_left, mul_right, mul_out: LongTensors `(P,)`: for every pair of monomials
            `(i, j)` with `deg_i + deg_j <= order`, `mul_out` is the index of the product
            monomial. The truncated product is `c[mul_out] += a[mul_left] * b[mul_right]`.
        odd_mask: float64 `(M,)`, 1 for monomials with at least one odd exponent.
        even_mask: float64 `(M,)`, 1 for non-constant monomials with all exponents even.
    """

    def __init__(self, order: int, nvars: int, device: torch.device | str | None = None):
        if order < 1 or nvars < 1:
            raise ValueError(f"need order >= 1 and nvars >= 1, got order={order}, nvars={nvars}")
        self.order = int(order)
        self.nvars = int(nvars)
        self.device = torch.device("cpu") if device is None else torch.device(device)
        exps = _graded_exponents(self.order, self.nvars)
        self._lookup = {e: k for k, e in enumerate(exps)}
        self.size = len(exps)
        exponents = torch.tensor(exps, dtype=torch.long).reshape(self.size, self.nvars)
        degrees = exponents.sum(-1)

        # Product table, built once: all pairs (i, j) whose degrees add up to <= order.
        pairs = torch.nonzero(degrees[:, None] + degrees[None, :] <= self.order)
        left, right = pairs[:, 0].contiguous(), pairs[:, 1].contiguous()
        sums = (exponents[left] + exponents[right]).tolist()
        out = torch.tensor([self._lookup[tuple(s)] for s in sums], dtype=torch.long)

        # Derivative tables: monomial src = dst + e_i, with factor alpha_i.
        deriv_src, deriv_dst, deriv_fac = [], [], []
        for i in range(self.nvars):
            src = torch.nonzero(exponents[:, i] > 0).flatten()
            shifted = exponents[src].clone()
            shifted[:, i] -= 1
            dst = torch.tensor([self._lookup[tuple(s)] for s in shifted.tolist()], dtype=torch.long)
            deriv_src.append(src)
            deriv_dst.append(dst.reshape(-1))
            deriv_fac.append(exponents[src, i].to(_DTYPE))

        # Gradient table: d/dx_i of monomial src = dst + e_i lands on dst with factor
        # alpha_i(src) = alpha_i(dst) + 1; dst monomials of top degree have no source
        # (index `size`, a zero column appended by `gradient_coeffs`).
        grad_src = torch.full((self.nvars, self.size), self.size, dtype=torch.long)
        grad_fac = torch.zeros(self.nvars, self.size, dtype=_DTYPE)
        for i in range(self.nvars):
            grad_src[i, deriv_dst[i]] = deriv_src[i]
            grad_fac[i, deriv_dst[i]] = deriv_fac[i]

        odd = (exponents % 2 == 1).any(-1)
        even = (~odd) & (degrees > 0)
        e0 = torch.zeros(self.size, dtype=_DTYPE)
        e0[0] = 1.0

        # host copies for the compact plans (`Support`, products, gradients): built from
        # these with NumPy only, so a plan first needed while a graph is traced (torch.export)
        # is a constant of the graph, never a traced, data-dependent computation
        self._host = {
            "exponents": exponents.numpy().copy(),
            "degrees": degrees.numpy().copy(),
            "pairs": (left.numpy().copy(), right.numpy().copy(), out.numpy().copy()),
            "grad_src": grad_src.numpy().copy(),
            "grad_fac": grad_fac.numpy().copy(),
        }
        dev = self.device
        self.exponents = exponents.to(dev)
        self.degrees = degrees.to(dev)
        self.mul_left = left.to(dev)
        self.mul_right = right.to(dev)
        self.mul_out = out.to(dev)
        self.odd_mask = odd.to(_DTYPE).to(dev)
        self.even_mask = even.to(_DTYPE).to(dev)
        self._e0 = e0.to(dev)
        self._nonconst = (1.0 - e0).to(dev)
        self._deriv_src = [t.to(dev) for t in deriv_src]
        self._deriv_dst = [t.to(dev) for t in deriv_dst]
        self._deriv_fac = [t.to(dev) for t in deriv_fac]
        self._var_index = torch.arange(self.nvars, device=dev)
        self._grad_src = grad_src.reshape(-1).to(dev)
        self._grad_fac = grad_fac.to(dev)
        self._grad_tables = {self.size: (self._grad_src, self._grad_fac)}
        self._mul_tables = {(0, 0): (self.mul_left, self.mul_right, self.mul_out)}
        self._native = False  # the compiled kernel's lookup, built on first use
        self._pairs = None  # (M, M) product monomial or -1, for compact product plans
        self._supports: dict[tuple[int, ...], Support] = {}  # interned compact supports
        self._plans: dict[tuple, Any] = {}  # compact unions, products, gradients

    def _mul_table(
        self, min_left: int = 0, min_right: int = 0
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Product pairs restricted to `deg_left >= min_left` and `deg_right >= min_right`."""
        key = (min_left, min_right)
        table = self._mul_tables.get(key)
        if table is None:
            # built from Python lists, not tensor ops: a table first needed while a graph
            # is traced (torch.export) must be a constant, not a data-dependent mask
            deg = self._host["degrees"]
            lefts, rights, _ = self._host["pairs"]
            keep = np.nonzero((deg[lefts] >= min_left) & (deg[rights] >= min_right))[0]
            left, right, out = (v[keep] for v in self._host["pairs"])
            table = tuple(plan_tensor(v, torch.long, self.device) for v in (left, right, out))
            self._mul_tables[key] = table
        return table

    def _native_lookup(self):
        """The full pair table in the compiled kernel's form (built on first use and kept
        with the cached basis for the process: `M**2` int32, 2.5 MB at 792 monomials;
        `None` above `da_native.LOOKUP_MAX` monomials, which take the PyTorch path)."""
        if self._native is False:
            self._native = da_native.pair_lookup(
                self.mul_left, self.mul_right, self.mul_out, self.degrees
            )
        return self._native

    def grad_table(self, size: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The gradient's gather indices `(nvars * size,)` and factors `(nvars, size)`
        for the first `size` output monomials of every partial derivative (cached)."""
        table = self._grad_tables.get(size)
        if table is None:
            src = self._grad_src.reshape(self.nvars, self.size)[:, :size].reshape(-1)
            table = (src.contiguous(), self._grad_fac[:, :size].contiguous())
            self._grad_tables[size] = table
        return table

    @classmethod
    def get(cls, order: int, nvars: int, device: torch.device | str | None = None) -> DABasis:
        """Return the cached basis for `(order, nvars, device)`, building it on first use.

        Args:
            order: truncation order (maximum total degree), >= 1.
            nvars: number of DA variables, >= 1.
            device: device of the index tables (default CPU).

        Returns:
            The shared [`DABasis`][safe_metarl.maths.da.DABasis].
        """
        dev = torch.device("cpu") if device is None else torch.device(device)
        if dev.type == "cuda" and dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
        key = (int(order), int(nvars), dev)
        basis = _BASES.get(key)
        if basis is None:
            basis = _untraced(lambda: cls(order, nvars, dev))  # real tables, also in export
            _BASES[key] = basis
        return basis

    def to(self, device: torch.device | str) -> DABasis:
        """The cached basis with the same `(order, nvars)` on `device`."""
        return DABasis.get(self.order, self.nvars, device)

    def index(self, exponents: Sequence[int]) -> int:
        """Position in the basis of the monomial with the given exponents (length `nvars`)."""
        key = tuple(int(e) for e in exponents)
        if len(key) != self.nvars or key not in self._lookup:
            raise KeyError(f"no monomial with exponents {key} in {self!r}")
        return self._lookup[key]

    def same_algebra(self, other: DABasis) -> bool:
        """Whether `other` has the same `(order, nvars)`."""
        return self.order == other.order and self.nvars == other.nvars

    def __repr__(self) -> str:
        return (
            f"DABasis(order={self.order}, nvars={self.nvars}, size={self.size}, "
            f"device={self.device})"
        )


# ---------------------------------------------------------------------------------------------
# Coefficient-level kernels (tensors of shape (*batch, M))
# ---------------------------------------------------------------------------------------------


def _mul_coeffs(
    a: torch.Tensor, b: torch.Tensor, basis: DABasis, min_left: int = 0, min_right: int = 0
) -> torch.Tensor:
    """Truncated product of two coefficient tensors (broadcast over the batch).

    `min_left` / `min_right` promise that `a` / `b` have no terms below that degree,
    so that a smaller pair table serves (used for the powers of a nilpotent argument).
    """
    a, b = torch.broadcast_tensors(a, b)
    shape = a.shape
    m = basis.size
    # the restricted table is built (and cached) here in eager mode even when the kernel
    # runs: an export traces this function later and cannot build it (a boolean mask)
    left, right, out_index = basis._mul_table(min_left, min_right)
    lookup = basis._native_lookup() if da_native.usable(a, b) else None
    if lookup is not None:  # one pass of compiled code, same sums (da_native)
        return da_native.mul(a, b, lookup, min_left, min_right)
    if a.device.type == "cpu" and a.numel() > 0 and not torch.compiler.is_exporting():
        # Only the pairs of monomials present in both factors somewhere in the batch: most
        # products in a system's formulas involve few variables (cos of one angle, a drift
        # that is affine in the state), so this cuts the work several-fold at high orders.
        # (Skipped on accelerators, where the data-dependent shape would force a sync, and
        # in an exported graph, whose shapes are static.)
        used_a = (a.reshape(-1, m) != 0).any(0)
        used_b = (b.reshape(-1, m) != 0).any(0)
        keep = used_a[left] & used_b[right]
        left, right, out_index = left[keep], right[keep], out_index[keep]
    # Batch-last layout: one gather per factor and one row-wise index_add (fastest on CPU;
    # advanced indexing on dim 0 is also several times faster there than index_select).
    a_t = a.reshape(-1, m).t().contiguous()
    b_t = b.reshape(-1, m).t().contiguous()
    n = a_t.shape[1]
    # On CPU, cut the batch so that the (pairs, chunk) temporaries stay cache-sized; one
    # large temporary per product is slower (allocation and page faults) on big bases.
    chunk = n if a.device.type != "cpu" else max(64, _CPU_CHUNK_ELEMS // max(1, left.numel()))
    if n == 0:
        return torch.zeros(shape, dtype=_DTYPE, device=a.device)
    outs = []
    for start in range(0, n, chunk):
        a_c, b_c = a_t[:, start : start + chunk], b_t[:, start : start + chunk]
        terms = a_c[left] * b_c[right]
        zeros = torch.zeros(m, a_c.shape[1], dtype=_DTYPE, device=a.device)
        outs.append(zeros.index_add(0, out_index, terms))
    out = outs[0] if len(outs) == 1 else torch.cat(outs, 1)
    return out.t().reshape(shape)


def _add_const(coeffs: torch.Tensor, value: torch.Tensor | float, basis: DABasis) -> torch.Tensor:
    """Add `value` (shape broadcastable to the batch) to the constant part."""
    if isinstance(value, torch.Tensor):
        return coeffs + value.unsqueeze(-1) * basis._e0
    return coeffs + value * basis._e0


def _compose(x: DA, series: torch.Tensor) -> DA:
    """`sum_k series[..., k] * xbar**k` with `xbar = x - x.const`.

    `xbar**k` has no terms below degree `k`, so each power is one product over the pairs
    with `deg_left >= k - 1` and `deg_right >= 1` only (about half the work of Horner's
    rule over full products at order 4).

    Args:
        x: the DA argument.
        series: Taylor coefficients `f^(k)(x0) / k!`, shape `(*batch, order + 1)`
            broadcastable with `x`'s batch (or `(order + 1,)`).
    """
    if x.support is not None:
        return _compose_compact(x, series)
    basis = x.basis
    xbar = x.coeffs * basis._nonconst
    out = series[..., 0].unsqueeze(-1) * basis._e0
    power = xbar
    for k in range(1, basis.order + 1):
        if k > 1:
            power = _mul_coeffs(power, xbar, basis, k - 1, 1)
        out = out + series[..., k].unsqueeze(-1) * power
    return DA(out, basis)


def _factorials(order: int, device: torch.device) -> torch.Tensor:
    return torch.tensor([math.factorial(k) for k in range(order + 1)], dtype=_DTYPE, device=device)


def _geometric(r: torch.Tensor, order: int) -> torch.Tensor:
    """`[1, r, r**2, ..., r**order]` stacked on a new last axis."""
    powers = [torch.ones_like(r)]
    for _ in range(order):
        powers.append(powers[-1] * r)
    return torch.stack(powers, -1)


def _atan_nilpotent(z: DA) -> DA:
    """`atan(z)` for a DA whose constant part is zero (the odd series at 0)."""
    order = z.basis.order
    series = [0.0 if k % 2 == 0 else (-1.0) ** ((k - 1) // 2) / k for k in range(order + 1)]
    return _compose(z, torch.tensor(series, dtype=_DTYPE, device=z.coeffs.device))


# ---------------------------------------------------------------------------------------------
# Compact coefficients
# ---------------------------------------------------------------------------------------------


class Support:
    """A sorted set of monomial indices of one basis: the columns a compact DA stores.

    Interned per basis ([`support`][safe_metarl.maths.da.support]), so plans can be cached
    by identity.

    Attributes:
        idx: LongTensor `(S,)`, increasing monomial indices (on the basis's device).
        size: `S`.
        has_const: whether the constant monomial (index 0) is among them.
        deg32: int32 `(S,)` on CPU, their degrees (non-decreasing), for the kernel.
        e0: float64 `(S,)` on the basis's device: 1 at the constant's column (if any),
            0 elsewhere (adding a constant, the norm's stand-in for a zero vector).
    """

    __slots__ = ("deg", "deg32", "e0", "has_const", "idx", "key", "size")

    def __init__(self, key: tuple[int, ...], basis: DABasis):
        self.key = key
        self.idx = plan_tensor(list(key), torch.long, basis.device)
        self.size = len(key)
        self.has_const = bool(key) and key[0] == 0
        self.deg = basis._host["degrees"][list(key)]  # NumPy int64
        self.deg32 = plan_tensor(self.deg.astype(np.int32), torch.int32, "cpu")
        e0 = np.zeros(self.size)
        e0[: int(self.has_const)] = 1.0
        self.e0 = plan_tensor(e0, _DTYPE, basis.device)

    def __repr__(self) -> str:
        return f"Support(size={self.size})"


def support(basis: DABasis, indices: torch.Tensor | Sequence[int]) -> Support:
    """The interned [`Support`][safe_metarl.maths.da.Support] of `basis` holding `indices`
    (any order, repeats allowed)."""
    if isinstance(indices, torch.Tensor):
        indices = indices.reshape(-1).tolist()
    elif isinstance(indices, np.ndarray):
        indices = indices.reshape(-1).tolist()
    key = tuple(sorted({int(i) for i in indices}))
    if key and not (0 <= key[0] and key[-1] < basis.size):
        raise IndexError(f"monomial indices must lie in [0, {basis.size}), got {key[0]}..{key[-1]}")
    out = basis._supports.get(key)
    if out is None:
        out = Support(key, basis)
        basis._supports[key] = out
    return out


def _tracing() -> bool:
    """A graph is being traced or compiled: no decision may read tensor values."""
    return torch.compiler.is_exporting() or torch.compiler.is_compiling() or torch.jit.is_tracing()


def _pruned(values: torch.Tensor, basis: DABasis, supp: Support) -> DA:
    """A compact DA without the columns that are zero throughout `values` (in eager mode;
    a traced graph keeps them all: its shapes cannot depend on the data)."""
    if values.numel() == 0 or _tracing():
        return DA.compact(values, basis, supp)
    used = (values.reshape(-1, supp.size) != 0).any(0).tolist()
    if all(used):
        return DA.compact(values, basis, supp)
    keep = [k for k, u in enumerate(used) if u]
    out = support(basis, [supp.key[k] for k in keep])
    index = torch.tensor(keep, dtype=torch.long, device=values.device)
    return DA.compact(values.index_select(-1, index), basis, out)


def _state_component(x: DA, index: tuple) -> DA | None:
    """`x[..., i]` (or `x[:, i]` of a `(B, n)` state) of a compact state from
    `ops.expand_state`: component `i` stores the constant and `dx_i` only (a structural
    support, the same in eager mode and in a traced graph); `None` for other indexing."""
    n = x.basis.nvars
    if not x._state or x.support.key != tuple(range(n + 1)) or x.shape[-1:] != (n,):
        return None
    if len(index) == 2 and index[0] is Ellipsis and isinstance(index[1], int):
        i = index[1]
    elif (
        len(x.shape) == 2
        and len(index) == 2
        and index[0] == slice(None)
        and isinstance(index[1], int)
    ):
        i = index[1]
    else:
        return None
    if not -n <= i < n:
        return None
    i %= n
    basis = x.basis
    key = ("component", i)
    plan = basis._plans.get(key)
    if plan is None:
        cols = plan_tensor([0, 1 + i], torch.long, basis.device)
        plan = (support(basis, (0, 1 + i)), cols)
        basis._plans[key] = plan
    out, cols = plan
    # a component of a state is zero in every other variable's column (expand_state)
    return DA.compact(x._c[..., i, :].index_select(-1, cols), basis, out)


def _union(basis: DABasis, a: Support, b: Support) -> tuple[Support, Tensor | None, Tensor | None]:
    """`(a | b, positions of a's columns in it, positions of b's)`; `None`: the same set."""
    key = ("union", id(a), id(b))
    plan = basis._plans.get(key)
    if plan is None:
        u = a if a is b else support(basis, a.key + b.key)
        pos = {m: k for k, m in enumerate(u.key)}
        dev = basis.device

        def where(s: Support):
            if s is u:
                return None
            return plan_tensor([pos[m] for m in s.key], torch.long, dev)

        plan = (u, where(a), where(b))
        basis._plans[key] = plan
    return plan


def _embed(values: Tensor, size: int, pos: Tensor | None) -> Tensor:
    """`values` in the columns `pos` of `size` columns (zeros elsewhere)."""
    if pos is None:
        return values
    return values.new_zeros(*values.shape[:-1], size).index_copy(-1, pos, values)


def _add_compact(a: DA, b: DA, sign: float) -> DA:
    """`a + sign * b` on the union of the supports (the dense sums, column by column)."""
    u, pa, pb = _union(a.basis, a.support, b.support)
    if a._c.shape[:-1] == b._c.shape[:-1] and pb is not None:
        # b's columns added into a's embedding: the same one addition per column as the
        # dense sum (a column b lacks keeps a's value, which `+ 0` would not change)
        out = a._c.clone() if pa is None else _embed(a._c, u.size, pa)
        return DA.compact(out.index_add_(-1, pb, b._c, alpha=sign), a.basis, u)
    ca, cb = _embed(a._c, u.size, pa), _embed(b._c, u.size, pb)
    return DA.compact(ca + cb if sign > 0 else ca - cb, a.basis, u)


def _with_const(x: DA) -> DA:
    """A compact `x` whose support holds the constant monomial."""
    if x.support.has_const:
        return x
    u, px, _ = _union(x.basis, x.support, support(x.basis, (0,)))
    return DA.compact(_embed(x._c, u.size, px), x.basis, u)


def _add_const_compact(x: DA, value: Tensor | float) -> DA:
    """`x + value` (a number or a batch tensor) on a compact `x`, as `_add_const`."""
    x = _with_const(x)
    e0 = x.support.e0
    if isinstance(value, torch.Tensor):
        return DA.compact(x._c + value.unsqueeze(-1) * e0, x.basis, x.support)
    return DA.compact(x._c + value * e0, x.basis, x.support)


def _common_support(xs: Sequence[DA]) -> tuple[list[Tensor], Support]:
    """The stored values of compact `xs` on the union of their supports."""
    basis, u = xs[0].basis, xs[0].support
    for x in xs[1:]:
        u = _union(basis, u, x.support)[0]
    return [_embed(x._c, u.size, _union(basis, x.support, u)[1]) for x in xs], u


def _pair_table(basis: DABasis) -> np.ndarray:
    """`(M, M)` int64 (NumPy): the product monomial of each pair of monomials, `-1` outside."""
    if basis._pairs is None:
        m = basis.size
        left, right, out = basis._host["pairs"]
        tab = np.full(m * m, -1, dtype=np.int64)
        tab[left * m + right] = out
        basis._pairs = tab.reshape(m, m)
    return basis._pairs


def _mul_plan(basis: DABasis, a: Support, b: Support, min_left: int, min_right: int):
    """The product of supports `a`, `b`: `(out support, kernel plan, (left, right, out))`.

    The kernel plan is `da_native.mul_compact`'s; the triple lists the pairs in the dense
    table's order (increasing left monomial, then right) for the PyTorch path.
    """
    key = ("mul", id(a), id(b), min_left, min_right)
    plan = basis._plans.get(key)
    if plan is None:
        sub = _pair_table(basis)[np.ix_(list(a.key), list(b.key))]  # (Sa, Sb)
        valid = (sub >= 0) & (a.deg[:, None] >= min_left) & (b.deg[None, :] >= min_right)
        out = support(basis, sub[valid])
        pos = np.searchsorted(np.asarray(out.key, dtype=np.int64), np.maximum(sub, 0))
        tab = np.where(valid, pos, -1)
        left, right = np.nonzero(valid)  # row-major: increasing left, then right
        dev = basis.device

        def const(v):
            return plan_tensor(v, torch.long, dev)

        kernel = (plan_tensor(tab.astype(np.int32), torch.int32, "cpu"), a.deg32, b.deg32,
                  out.size, basis.order)  # fmt: skip
        plan = (out, kernel, (const(left), const(right), const(tab[left, right])))
        basis._plans[key] = plan
    return plan


def _mul_compact(a: DA, b: DA, min_left: int = 0, min_right: int = 0) -> DA:
    """The truncated product of compact DAs: `_mul_coeffs`'s sums on the supports only."""
    basis = a.basis
    out, kernel, (left, right, index) = _mul_plan(basis, a.support, b.support, min_left, min_right)
    sa, sb = a._c.shape[:-1], b._c.shape[:-1]
    shape = sa if sa == sb else torch.broadcast_shapes(sa, sb)
    ca = a._c if sa == shape else a._c.expand(*shape, a.support.size)
    cb = b._c if sb == shape else b._c.expand(*shape, b.support.size)
    if out.size == 0 or ca.numel() == 0 or cb.numel() == 0:  # a factor with no columns
        return DA.compact(ca.new_zeros(*shape, out.size), basis, out)
    if da_native.usable(ca, cb):
        return DA.compact(da_native.mul_compact(ca, cb, kernel, min_left, min_right), basis, out)
    a_t = ca.reshape(-1, a.support.size).t()
    b_t = cb.reshape(-1, b.support.size).t()
    n = a_t.shape[1]
    chunk = n if ca.device.type != "cpu" else max(64, _CPU_CHUNK_ELEMS // max(1, left.numel()))
    outs = []
    for start in range(0, max(n, 1), chunk):
        a_c, b_c = a_t[:, start : start + chunk], b_t[:, start : start + chunk]
        zeros = torch.zeros(out.size, a_c.shape[1], dtype=_DTYPE, device=ca.device)
        outs.append(zeros.index_add(0, index, a_c[left] * b_c[right]))
    res = outs[0] if len(outs) == 1 else torch.cat(outs, 1)
    return DA.compact(res.t().reshape(*shape, out.size), basis, out)


def _int_pow_compact(x: DA, p: int) -> DA:
    """`x ** p` for `p >= 1`, the dense path's sequence of products."""
    base, result = x, None
    while True:
        if p & 1:
            result = base if result is None else _mul_compact(result, base)
        p >>= 1
        if not p:
            break
        base = _mul_compact(base, base)
    return result


def _compose_compact(x: DA, series: Tensor) -> DA:
    """`_compose` on a compact DA (the same products and sums, on supports)."""
    basis = x.basis
    if x.support.has_const:  # xbar: x without its constant
        xbar = DA.compact(x._c[..., 1:], basis, support(basis, x.support.key[1:]))
    else:
        xbar = x
    const = support(basis, (0,))
    out = DA.compact(series[..., 0].unsqueeze(-1) * torch.ones(1, dtype=_DTYPE, device=x._c.device),
                     basis, const)  # fmt: skip
    power = xbar
    for k in range(1, basis.order + 1):
        if k > 1:
            power = _mul_compact(power, xbar, k - 1, 1)
        out = out + power * series[..., k]
    return out


def gradient_compact(b: DA, size: int, basis: DABasis, inv_scale: Tensor | None = None) -> DA:
    """`∇ b` of a compact DA as a compact DA of batch `(*batch, nvars)` in `basis` (a
    prefix of `b`'s, `size` its monomial count): `gradient_coeffs` on the support only."""
    src_b = b.basis
    key = ("grad", id(b.support), size)
    plan = src_b._plans.get(key)
    if plan is None:
        S = b.support.size
        pos = np.full(src_b.size + 1, S, dtype=np.int64)
        pos[list(b.support.key)] = np.arange(S)
        src = src_b._host["grad_src"][:, :size]  # (n, size), M = no source
        gather = pos[src]  # (n, size): column of b, or S (a zero column)
        cols = np.nonzero((gather < S).any(0))[0]
        out = support(basis, cols)
        dev = src_b.device
        gather = plan_tensor(gather[:, cols].reshape(-1), torch.long, dev)
        fac = plan_tensor(src_b._host["grad_fac"][:, :size][:, cols], _DTYPE, dev)
        plan = (out, gather, fac)
        src_b._plans[key] = plan
    out, gather, fac = plan
    c = torch.nn.functional.pad(b._c, (0, 1))
    g = c.index_select(-1, gather).unflatten(-1, (src_b.nvars, out.size)) * fac
    if inv_scale is not None:
        g = g * inv_scale.unsqueeze(-1)
    return DA.compact(g, basis, out)


def truncate_compact(v: DA, basis: DABasis) -> DA:
    """A compact `v` in the lower-order `basis` (a prefix): its columns below `basis.size`."""
    key = ("trunc", id(v.support), basis.size)
    plan = v.basis._plans.get(key)
    if plan is None:
        keep = [k for k, m in enumerate(v.support.key) if m < basis.size]
        plan = (support(basis, [v.support.key[k] for k in keep]), len(keep))
        v.basis._plans[key] = plan
    out, k = plan
    return DA.compact(v._c[..., :k], basis, out)


# ---------------------------------------------------------------------------------------------
# The DA class
# ---------------------------------------------------------------------------------------------


class DA:
    """A batch of truncated multivariate Taylor polynomials (DA numbers).

    `coeffs` has shape `(*batch, basis.size)` (float64) with monomials in
    [`DABasis`][safe_metarl.maths.da.DABasis] order. Arithmetic with another DA (same order and nvars), a tensor of
    shape broadcastable to `batch`, or a Python number broadcasts like torch. All the
    operations are differentiable with autograd.

    Examples:
        >>> import torch
        >>> from safe_metarl.maths.da import DA, DABasis
        >>> basis = DABasis.get(order=3, nvars=2)
        >>> center = torch.tensor([[1.0, 0.5], [2.0, -0.5]], dtype=torch.float64)  # 2 points
        >>> x, y = DA.variables(center, basis, scale=0.1)          # x = 1 + 0.1 dx, ...
        >>> f = x * y.sin() + 1.0 / x
        >>> f.shape
        torch.Size([2])
        >>> torch.allclose(f.const, center[:, 0] * center[:, 1].sin() + 1 / center[:, 0])
        True
        >>> lo, hi = f.bound()                                     # over the box center +- 0.1
        >>> bool((lo <= f.const).all() and (f.const <= hi).all())
        True
        >>> f.deriv(0).shape, f.evaluate(torch.zeros(2, 2)).shape
        (torch.Size([2]), torch.Size([2]))

    Args:
        coeffs: coefficient tensor `(*batch, basis.size)`; converted to float64 on
            `basis.device`.
        basis: the monomial basis.
    """

    __slots__ = ("_c", "_state", "basis", "support")
    # Let numpy scalars/arrays defer to our reflected operators.
    __array_ufunc__ = None

    def __init__(self, coeffs: torch.Tensor, basis: DABasis):
        coeffs = torch.as_tensor(coeffs, dtype=_DTYPE, device=basis.device)
        if coeffs.ndim == 0 or coeffs.shape[-1] != basis.size:
            raise ValueError(
                f"coeffs must have shape (*batch, {basis.size}), got {tuple(coeffs.shape)}"
            )
        self._c = coeffs
        self.basis = basis
        self.support = None
        self._state = False

    @classmethod
    def compact(
        cls, values: torch.Tensor, basis: DABasis, support: Support, state: bool = False
    ) -> DA:
        """A DA that stores only the columns `support` of its coefficients (see
        "Compact coefficients" in the module doc): `values (*batch, support.size)`.

        `state`: `values` is a state `x_i = c_i + s_i dx_i` of batch `(*B, nvars)` on the
        support of the constant and the linear monomials (`ops.expand_state`), so that
        `x[..., i]` can keep the constant and `dx_i` by structure, not by reading values.
        """
        if values.shape[-1] != support.size:
            raise ValueError(f"values (*batch, {support.size}) needed, got {tuple(values.shape)}")
        obj = cls.__new__(cls)
        obj._c, obj.basis, obj.support, obj._state = values, basis, support, bool(state)
        return obj

    @property
    def coeffs(self) -> torch.Tensor:
        """The coefficients `(*batch, basis.size)` (a compact DA's, scattered: a copy)."""
        if self.support is None:
            return self._c
        out = self._c.new_zeros(*self._c.shape[:-1], self.basis.size)
        return out.index_copy(-1, self.support.idx, self._c)

    @property
    def values(self) -> torch.Tensor:
        """The stored coefficients: `coeffs`, or a compact DA's `(*batch, support.size)`."""
        return self._c

    def dense(self) -> DA:
        """The same polynomial with all `basis.size` coefficients stored."""
        return self if self.support is None else DA(self.coeffs, self.basis)

    # -- constructors ---------------------------------------------------------------------------

    @staticmethod
    def constant(value: torch.Tensor | float, basis: DABasis) -> DA:
        """A constant DA.

        Args:
            value: tensor of shape `(*batch,)` or a number.
            basis: the monomial basis.

        Returns:
            DA of batch shape `value.shape` whose only non-zero coefficient is the constant.
        """
        value = torch.as_tensor(value, dtype=_DTYPE, device=basis.device)
        return DA(value.unsqueeze(-1) * basis._e0, basis)

    @staticmethod
    def variables(
        center: torch.Tensor | Sequence[Any] | float,
        basis: DABasis,
        scale: torch.Tensor | Sequence[Any] | float | None = None,
    ) -> list[DA]:
        """The `nvars` expansion variables `x_i = center_i + scale_i * dx_i`.

        With `dx` ranging over `[-1, 1]^nvars` (the domain of [`bound`][safe_metarl.maths.da.DA.bound]), `x` ranges
        over the box `center +- scale`.

        Args:
            center: tensor `(*batch, nvars)`, or a sequence of `nvars` tensors `(*batch,)`
                or numbers, or one number for every variable.
            basis: the monomial basis (`basis.nvars` variables).
            scale: same forms as `center` (default 1). Batch shapes broadcast.

        Returns:
            List of `nvars` DA objects sharing one broadcast batch shape.
        """
        centers = _split_vars(center, basis, "center")
        scales = _split_vars(1.0 if scale is None else scale, basis, "scale")
        tensors = torch.broadcast_tensors(*centers, *scales)
        n = basis.nvars
        out = []
        for i in range(n):
            c, s = tensors[i], tensors[n + i]
            coeffs = c.unsqueeze(-1) * basis._e0
            onehot = torch.zeros(basis.size, dtype=_DTYPE, device=basis.device)
            onehot[1 + i] = 1.0
            out.append(DA(coeffs + s.unsqueeze(-1) * onehot, basis))
        return out

    # -- basic properties -----------------------------------------------------------------------

    @property
    def const(self) -> torch.Tensor:
        """Constant part, shape `(*batch,)` (the value at `dx = 0`)."""
        if self.support is not None and not self.support.has_const:
            return self._c.new_zeros(self._c.shape[:-1])
        return self._c[..., 0]

    def linear(self) -> torch.Tensor:
        """Coefficients of `dx_0 .. dx_{n-1}` (the gradient at `dx = 0`), `(*batch, nvars)`."""
        return self.coeffs[..., 1 : 1 + self.basis.nvars]

    def coefficient(self, exponents: Sequence[int]) -> torch.Tensor:
        """Coefficient of the monomial with the given exponents, shape `(*batch,)`."""
        return self.coeffs[..., self.basis.index(exponents)]

    @property
    def shape(self) -> torch.Size:
        """Batch shape (`coeffs.shape[:-1]`)."""
        return self._c.shape[:-1]

    @property
    def order(self) -> int:
        """Truncation order."""
        return self.basis.order

    @property
    def nvars(self) -> int:
        """Number of DA variables."""
        return self.basis.nvars

    def to(self, device: torch.device | str) -> DA:
        """Copy to `device` (with the cached basis there)."""
        basis = self.basis.to(device)
        return DA(self.coeffs.to(basis.device), basis)

    def detach(self) -> DA:
        """The same polynomial, detached from the autograd graph."""
        return self._like(self._c.detach())

    def __getitem__(self, index: Any) -> DA:
        """Index the batch dimensions (`x[0]`, `x[..., 1]`, `x[mask]`).

        On a compact DA the columns that are zero in the whole result are dropped (a
        state's component `x[..., i]` keeps its constant and `dx_i` only)."""
        if not isinstance(index, tuple):
            index = (index,)
        if self.support is None:
            return DA(self._c[(*index, slice(None))], self.basis)
        one = _state_component(self, index)
        if one is not None:  # x[..., i] of a compact state: its constant and dx_i
            return one
        return _pruned(self._c[(*index, slice(None))], self.basis, self.support)

    def _like(self, values: torch.Tensor) -> DA:
        """A DA of this one's basis and storage (compact or not) from `values`."""
        if self.support is None:
            return DA(values, self.basis)
        return DA.compact(values, self.basis, self.support)

    def __repr__(self) -> str:
        return f"DA(batch={tuple(self.shape)}, order={self.order}, nvars={self.nvars})"

    # -- operand handling -----------------------------------------------------------------------

    def _coerce(self, other: Any) -> DA | torch.Tensor | float | None:
        if isinstance(other, DA):
            if not self.basis.same_algebra(other.basis):
                raise ValueError(f"DA algebras differ: {self.basis!r} vs {other.basis!r}")
            return other
        if isinstance(other, torch.Tensor):
            return other.to(dtype=_DTYPE, device=self.basis.device)
        if isinstance(other, numbers.Real):
            return float(other)
        if hasattr(other, "__array__"):
            return torch.as_tensor(other, dtype=_DTYPE, device=self.basis.device)
        return None

    # -- arithmetic -----------------------------------------------------------------------------

    def __neg__(self) -> DA:
        return self._like(-self._c)

    def __pos__(self) -> DA:
        return self

    def __add__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        if isinstance(o, DA):
            if self.support is not None and o.support is not None:
                return _add_compact(self, o, 1.0)
            return DA(self.coeffs + o.coeffs, self.basis)
        if self.support is not None:
            return _add_const_compact(self, o)
        return DA(_add_const(self.coeffs, o, self.basis), self.basis)

    __radd__ = __add__

    def __sub__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        if isinstance(o, DA):
            if self.support is not None and o.support is not None:
                return _add_compact(self, o, -1.0)
            return DA(self.coeffs - o.coeffs, self.basis)
        if self.support is not None:
            return _add_const_compact(self, -o)
        return DA(_add_const(self.coeffs, -o, self.basis), self.basis)

    def __rsub__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        if self.support is not None:
            return _add_const_compact(-self, o)
        return DA(_add_const(-self.coeffs, o, self.basis), self.basis)

    def __mul__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        if isinstance(o, DA):
            if self.support is not None and o.support is not None:
                return _mul_compact(self, o)
            return DA(_mul_coeffs(self.coeffs, o.coeffs, self.basis), self.basis)
        if isinstance(o, torch.Tensor):
            return self._like(self._c * o.unsqueeze(-1))
        return self._like(self._c * o)

    __rmul__ = __mul__

    def __truediv__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        if isinstance(o, DA):
            return self * o.reciprocal()
        if isinstance(o, torch.Tensor):
            return self._like(self._c / o.unsqueeze(-1))
        return self._like(self._c / o)

    def __rtruediv__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        return self.reciprocal() * o

    def reciprocal(self) -> DA:
        """`1 / x` via the series of `1/t` at the constant part (which must be non-zero)."""
        inv = 1.0 / self.const
        return _compose(self, inv.unsqueeze(-1) * _geometric(-inv, self.order))

    def __pow__(self, p: Any) -> DA:
        """`x ** p`.

        * `int` `p`: exact repeated truncated products (`p < 0`: of `1 / x`); `p = 0`
          gives 1.
        * `float` or tensor `p` (shape broadcastable to the batch): the binomial series at
          the constant part, which must be > 0 (else NaN), as DACE's `pow(double)`.
        * DA `p`: `exp(p * log(x))`.
        """
        if isinstance(p, DA):
            return (p * self.log()).exp()
        if isinstance(p, numbers.Integral):
            return self._int_pow(int(p))
        if isinstance(p, numbers.Real | torch.Tensor) or hasattr(p, "__array__"):
            return self._real_pow(p)
        return NotImplemented

    def __rpow__(self, base: Any) -> DA:
        """`base ** x = exp(x * log(base))` for a number or tensor `base > 0`."""
        b = self._coerce(base)
        if b is None:
            return NotImplemented
        log_b = torch.log(b) if isinstance(b, torch.Tensor) else math.log(b)
        return (self * log_b).exp()

    def _int_pow(self, p: int) -> DA:
        if self.support is not None:
            return self.dense()._int_pow(p) if p <= 0 else _int_pow_compact(self, p)
        if p == 0:
            return DA(torch.ones_like(self.coeffs) * self.basis._e0, self.basis)
        base = self.coeffs if p > 0 else self.reciprocal().coeffs
        p = builtins.abs(p)
        result = None
        while True:
            if p & 1:
                result = base if result is None else _mul_coeffs(result, base, self.basis)
            p >>= 1
            if not p:
                break
            base = _mul_coeffs(base, base, self.basis)
        return DA(result, self.basis)

    def _real_pow(self, p: Any) -> DA:
        if isinstance(p, numbers.Real):
            p = float(p)
        else:
            p = torch.as_tensor(p, dtype=_DTYPE, device=self.basis.device)
        a0 = self.const
        # binom(p, k) * a0**(p - k), built as a0**p * prod_{j<k} (p - j) / ((j + 1) * a0)
        terms = [torch.pow(a0, p)]
        for j in range(self.order):
            terms.append(terms[-1] * ((p - j) / ((j + 1) * a0)))
        return _compose(self, torch.stack(torch.broadcast_tensors(*terms), -1))

    # -- elementary functions (methods) ---------------------------------------------------------

    def sqrt(self) -> DA:
        """Square root (constant part > 0)."""
        return self._real_pow(0.5)

    def exp(self) -> DA:
        """Exponential."""
        a0 = self.const
        series = torch.exp(a0).unsqueeze(-1) / _factorials(self.order, a0.device)
        return _compose(self, series)

    def log(self) -> DA:
        """Natural logarithm (constant part > 0)."""
        a0 = self.const
        k = torch.arange(self.order + 1, dtype=_DTYPE, device=a0.device)
        series = -_geometric(-1.0 / a0, self.order) / k.clamp(min=1.0)
        series = torch.cat([torch.log(a0).unsqueeze(-1), series[..., 1:]], -1)
        return _compose(self, series)

    def _sincos_series(self, phase: int) -> torch.Tensor:
        """Taylor coefficients of `sin(t + phase * pi / 2)` at the constant part."""
        a0 = self.const
        cycle = [torch.sin(a0), torch.cos(a0), -torch.sin(a0), -torch.cos(a0)]
        terms = [cycle[(k + phase) % 4] for k in range(self.order + 1)]
        return torch.stack(terms, -1) / _factorials(self.order, a0.device)

    def sin(self) -> DA:
        """Sine."""
        return _compose(self, self._sincos_series(0))

    def cos(self) -> DA:
        """Cosine."""
        return _compose(self, self._sincos_series(1))

    def atan(self) -> DA:
        """Arctangent, via `atan(x0) + atan((x - x0) / (1 + x0 x))`."""
        a0 = self.const
        z = (self - a0) / (self * a0 + 1.0)
        return _atan_nilpotent(z) + torch.atan(a0)

    def atan2(self, x: Any) -> DA:
        """Four-quadrant arctangent `atan2(self, x)` (`self` is `y`, as in DACE).

        The constant part is `torch.atan2(y0, x0)` in `(-pi, pi]`; `(x0, y0)` must not be
        `(0, 0)` (else NaN).
        """
        o = self._coerce(x)
        if o is None:
            raise TypeError(f"atan2 of a DA with {type(x).__name__}")
        if not isinstance(o, DA):
            o = DA.constant(o, self.basis)
        y0, x0 = self.const, o.const
        z = (self * x0 - o * y0) / (o * x0 + self * y0)
        return _atan_nilpotent(z) + torch.atan2(y0, x0)

    def abs(self) -> DA:
        """`x * sign(x0)`, with `sign(0) = +1` (a DA of `|x|` away from `x0 = 0`)."""
        sign = torch.where(self.const >= 0, 1.0, -1.0).to(_DTYPE)
        return self._like(self._c * sign.unsqueeze(-1))

    __abs__ = abs

    # -- calculus, evaluation, bounds -----------------------------------------------------------

    def deriv(self, i: int) -> DA:
        """Partial derivative with respect to DA variable `dx_i` (0-based).

        As DACE's `deriv` (1-based there): each monomial `c dx^a` with `a_i > 0` becomes
        `c a_i dx^(a - e_i)`; the result has degree <= `order - 1` and keeps all of it (its
        top-degree terms come from the top-degree terms of `self`).
        """
        if not 0 <= i < self.nvars:
            raise IndexError(f"variable index {i} out of range for nvars={self.nvars}")
        b = self.basis
        vals = self.coeffs.index_select(-1, b._deriv_src[i]) * b._deriv_fac[i]
        out = torch.zeros_like(self.coeffs).index_copy(-1, b._deriv_dst[i], vals)
        return DA(out, b)

    def gradient_coeffs(self, size: int | None = None) -> torch.Tensor:
        """Coefficients of every partial derivative at once: `(*batch, nvars, size)`.

        Row `i` equals `self.deriv(i).coeffs` (its first `size` entries: the monomials of
        a prefix of the graded basis, e.g. those up to some degree; default all `M`); one
        gather serves all `nvars` of them. A prefix computes exactly the entries of the
        whole gradient it keeps, so it is the whole one cut, bit for bit.
        """
        b = self.basis
        size = b.size if size is None else max(0, min(int(size), b.size))
        src, fac = b.grad_table(size)
        c = torch.nn.functional.pad(self.coeffs, (0, 1))  # the zero column at index M
        g = c.index_select(-1, src).unflatten(-1, (b.nvars, size))
        return g * fac

    def evaluate(self, point: torch.Tensor | Sequence[float]) -> torch.Tensor:
        """Value of the polynomial at `dx = point`.

        Args:
            point: tensor `(*batch, nvars)` in DA variables (`x_i = c_i + s_i point_i`);
                its batch shape broadcasts with the DA's.

        Returns:
            Tensor of shape `(*broadcast batch,)`.
        """
        b = self.basis
        point = torch.as_tensor(point, dtype=_DTYPE, device=b.device)
        if point.shape[-1:] != (b.nvars,):
            raise ValueError(f"point must have shape (*batch, {b.nvars}), got {tuple(point.shape)}")
        powers = _geometric(point, b.order)  # (*batch, nvars, order + 1)
        monomials = powers[..., b._var_index, b.exponents].prod(-1)  # (*batch, M)
        return (self.coeffs * monomials).sum(-1)

    def bound(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Lower and upper bounds of the polynomial over `dx in [-1, 1]^nvars`, as DACE.

        Constant, plus `+-|c|` for every monomial with an odd exponent, plus
        `[min(c, 0), max(c, 0)]` for every non-constant all-even monomial. No remainder for
        the truncation error is added.

        Returns:
            `(lower, upper)`, each of shape `(*batch,)`.
        """
        b = self.basis
        c = self.coeffs
        odd = c.abs() * b.odd_mask
        lower = self.const + (c.clamp(max=0.0) * b.even_mask - odd).sum(-1)
        upper = self.const + (c.clamp(min=0.0) * b.even_mask + odd).sum(-1)
        return lower, upper


def _split_vars(value: Any, basis: DABasis, name: str) -> list[torch.Tensor]:
    """Per-variable tensors `(*batch,)` from a `(*batch, nvars)` tensor, a sequence or a number."""
    n = basis.nvars
    if isinstance(value, Sequence) and not isinstance(value, str):
        if len(value) != n:
            raise ValueError(f"{name}: expected {n} entries, got {len(value)}")
        return [torch.as_tensor(v, dtype=_DTYPE, device=basis.device) for v in value]
    t = torch.as_tensor(value, dtype=_DTYPE, device=basis.device)
    if t.ndim == 0:
        return [t] * n
    if t.shape[-1] != n:
        raise ValueError(f"{name}: expected shape (*batch, {n}), got {tuple(t.shape)}")
    return list(t.unbind(-1))


# ---------------------------------------------------------------------------------------------
# Module-level functions: DA in, DA out; tensors and numbers fall through to torch / math.
# ---------------------------------------------------------------------------------------------


def _unary(name: str, torch_fn, math_fn):
    def fn(x):
        if isinstance(x, DA):
            return getattr(x, name)()
        if isinstance(x, torch.Tensor):
            return torch_fn(x)
        return math_fn(x)

    fn.__name__ = name
    fn.__qualname__ = name
    fn.__doc__ = (
        f"`{name}` of a DA (see `DA.{name}`); tensors use `torch.{name}` and numbers "
        f"`math.{name}`, so one function serves both DA and plain evaluation."
    )
    return fn


sqrt = _unary("sqrt", torch.sqrt, math.sqrt)
exp = _unary("exp", torch.exp, math.exp)
log = _unary("log", torch.log, math.log)
sin = _unary("sin", torch.sin, math.sin)
cos = _unary("cos", torch.cos, math.cos)
atan = _unary("atan", torch.atan, math.atan)
abs = _unary("abs", torch.abs, builtins.abs)


def atan2(y: Any, x: Any) -> Any:
    """Four-quadrant arctangent of `y / x`; a DA if either argument is a DA.

    See [`DA.atan2`][safe_metarl.maths.da.DA.atan2]. Tensors use `torch.atan2`, numbers `math.atan2`.
    """
    if isinstance(y, DA):
        return y.atan2(x)
    if isinstance(x, DA):
        return DA.constant(torch.as_tensor(y, dtype=_DTYPE), x.basis).atan2(x)
    if isinstance(y, torch.Tensor) or isinstance(x, torch.Tensor):
        return torch.atan2(torch.as_tensor(y), torch.as_tensor(x))
    return math.atan2(y, x)


def deriv(x: DA, i: int) -> DA:
    """Partial derivative of `x` with respect to DA variable `dx_i` (0-based); see
    [`DA.deriv`][safe_metarl.maths.da.DA.deriv]."""
    return x.deriv(i)


def evaluate(x: DA, point: torch.Tensor | Sequence[float]) -> torch.Tensor:
    """Value of `x` at `dx = point` (`(*batch, nvars)`); see [`DA.evaluate`][safe_metarl.maths.da.DA.evaluate]."""
    return x.evaluate(point)


def bound(x: DA) -> tuple[torch.Tensor, torch.Tensor]:
    """DACE-style `(lower, upper)` bounds of `x` over `[-1, 1]^nvars`; see [`DA.bound`][safe_metarl.maths.da.DA.bound]."""
    return x.bound()


def sum(x: Any, dim: int = -1) -> Any:
    """Sum over batch dimension `dim` of a DA or a tensor (as `torch.sum`; shadows the builtin).

    On a DA the terms are added in index order, one after the other (`torch.sum`'s order
    depends on the tensor's shape, and a compact DA's coefficients must sum to the same
    bits as the dense ones).
    """
    if isinstance(x, DA):
        v = x._c
        cd = dim if dim >= 0 else dim - 1
        if v.shape[cd] == 0:
            return x._like(v.sum(cd))
        out = v.select(cd, 0)
        for i in range(1, v.shape[cd]):
            out = out + v.select(cd, i)
        return x._like(out)
    return x.sum(dim)


def norm(x: Any, dim: int = -1) -> Any:
    """Euclidean norm over batch dimension `dim` of a DA or a tensor.

    On tensors the zero vector gets the value 0 and zero derivatives of every order (torch's
    `vector_norm` has a NaN second derivative there, which poisons the ICCBF recursion of a
    relative-degree-2 barrier under a ball input, where `L_g h = 0` but depends on `x`).
    On DA: `sqrt` of the sum of squares. The norm of a vector that is identically zero (all
    coefficients zero, e.g. `L_g h` of a relative-degree-2 barrier) is the zero DA; where the
    sum of squares has a zero constant part but is not zero, the norm is not analytic and
    the result is NaN (reported, not hidden).
    """
    if not isinstance(x, DA):
        sq = (x * x).sum(dim)
        pos = sq > 0
        root = torch.sqrt(torch.where(pos, sq, torch.ones_like(sq)))
        return torch.where(pos, root, torch.zeros_like(sq))
    s = sum(x * x, dim)
    if s.support is not None:
        s = _with_const(s)  # the constant's column, for the zero vector's stand-in below
        zero = (s._c == 0).all(-1, keepdim=True)
        root = DA.compact(torch.where(zero, s.support.e0, s._c), s.basis, s.support).sqrt()
        return root._like(torch.where(zero, torch.zeros_like(root._c), root._c))
    zero = (s.coeffs == 0).all(-1, keepdim=True)
    safe = torch.where(zero, s.basis._e0, s.coeffs)
    root = DA(safe, s.basis).sqrt().coeffs
    return DA(torch.where(zero, torch.zeros_like(root), root), s.basis)


def stack(xs: Sequence[DA], dim: int = 0) -> DA:
    """Stack DA objects of equal batch shape along a new batch dimension `dim`.

    Args:
        xs: DA objects of one algebra and one batch shape `(*batch,)`.
        dim: position of the new batch axis, in `[-(len(batch) + 1), len(batch)]`.

    Returns:
        DA of batch shape with `len(xs)` inserted at `dim`.
    """
    if not xs:
        raise ValueError("stack needs at least one DA")
    basis = xs[0].basis
    for x in xs[1:]:
        if not basis.same_algebra(x.basis):
            raise ValueError(f"DA algebras differ: {basis!r} vs {x.basis!r}")
    nbatch = len(xs[0].shape)
    if not -(nbatch + 1) <= dim <= nbatch:
        raise IndexError(f"dim {dim} out of range for batch ndim {nbatch}")
    coeff_dim = dim if dim >= 0 else dim - 1
    if all(x.support is not None for x in xs):
        values, support = _common_support(xs)
        return DA.compact(torch.stack(values, coeff_dim), basis, support)
    return DA(torch.stack([x.coeffs for x in xs], coeff_dim), basis)
