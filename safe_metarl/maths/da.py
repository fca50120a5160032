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

import torch

from safe_metarl.maths import da_native

__all__ = [
    "DA",
    "DABasis",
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
    "sin",
    "sqrt",
    "stack",
    "sum",
]

_DTYPE = torch.float64

# DABasis.get cache: (order, nvars, device) -> DABasis
_BASES: dict[tuple[int, int, torch.device], DABasis] = {}

# Largest (pairs x batch) temporary of one truncated product on CPU, in elements (8 MB).
_CPU_CHUNK_ELEMS = 1 << 20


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

    def _mul_table(
        self, min_left: int = 0, min_right: int = 0
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Product pairs restricted to `deg_left >= min_left` and `deg_right >= min_right`."""
        key = (min_left, min_right)
        table = self._mul_tables.get(key)
        if table is None:
            keep = (self.degrees[self.mul_left] >= min_left) & (
                self.degrees[self.mul_right] >= min_right
            )
            table = (self.mul_left[keep], self.mul_right[keep], self.mul_out[keep])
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
            basis = cls(order, nvars, dev)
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

    __slots__ = ("basis", "coeffs")
    # Let numpy scalars/arrays defer to our reflected operators.
    __array_ufunc__ = None

    def __init__(self, coeffs: torch.Tensor, basis: DABasis):
        coeffs = torch.as_tensor(coeffs, dtype=_DTYPE, device=basis.device)
        if coeffs.ndim == 0 or coeffs.shape[-1] != basis.size:
            raise ValueError(
                f"coeffs must have shape (*batch, {basis.size}), got {tuple(coeffs.shape)}"
            )
        self.coeffs = coeffs
        self.basis = basis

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
        return self.coeffs[..., 0]

    def linear(self) -> torch.Tensor:
        """Coefficients of `dx_0 .. dx_{n-1}` (the gradient at `dx = 0`), `(*batch, nvars)`."""
        return self.coeffs[..., 1 : 1 + self.basis.nvars]

    def coefficient(self, exponents: Sequence[int]) -> torch.Tensor:
        """Coefficient of the monomial with the given exponents, shape `(*batch,)`."""
        return self.coeffs[..., self.basis.index(exponents)]

    @property
    def shape(self) -> torch.Size:
        """Batch shape (`coeffs.shape[:-1]`)."""
        return self.coeffs.shape[:-1]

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
        return DA(self.coeffs.detach(), self.basis)

    def __getitem__(self, index: Any) -> DA:
        """Index the batch dimensions (`x[0]`, `x[..., 1]`, `x[mask]`)."""
        if not isinstance(index, tuple):
            index = (index,)
        return DA(self.coeffs[(*index, slice(None))], self.basis)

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
        return DA(-self.coeffs, self.basis)

    def __pos__(self) -> DA:
        return self

    def __add__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        if isinstance(o, DA):
            return DA(self.coeffs + o.coeffs, self.basis)
        return DA(_add_const(self.coeffs, o, self.basis), self.basis)

    __radd__ = __add__

    def __sub__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        if isinstance(o, DA):
            return DA(self.coeffs - o.coeffs, self.basis)
        return DA(_add_const(self.coeffs, -o, self.basis), self.basis)

    def __rsub__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        return DA(_add_const(-self.coeffs, o, self.basis), self.basis)

    def __mul__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        if isinstance(o, DA):
            return DA(_mul_coeffs(self.coeffs, o.coeffs, self.basis), self.basis)
        if isinstance(o, torch.Tensor):
            return DA(self.coeffs * o.unsqueeze(-1), self.basis)
        return DA(self.coeffs * o, self.basis)

    __rmul__ = __mul__

    def __truediv__(self, other: Any) -> DA:
        o = self._coerce(other)
        if o is None:
            return NotImplemented
        if isinstance(o, DA):
            return self * o.reciprocal()
        if isinstance(o, torch.Tensor):
            return DA(self.coeffs / o.unsqueeze(-1), self.basis)
        return DA(self.coeffs / o, self.basis)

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
        return DA(self.coeffs * sign.unsqueeze(-1), self.basis)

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
    """Sum over batch dimension `dim` of a DA or a tensor (as `torch.sum`; shadows the builtin)."""
    if isinstance(x, DA):
        return DA(x.coeffs.sum(dim if dim >= 0 else dim - 1), x.basis)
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
    nbatch = xs[0].coeffs.ndim - 1
    if not -(nbatch + 1) <= dim <= nbatch:
        raise IndexError(f"dim {dim} out of range for batch ndim {nbatch}")
    coeff_dim = dim if dim >= 0 else dim - 1
    return DA(torch.stack([x.coeffs for x in xs], coeff_dim), basis)
