r"""Polymorphic maths for system definitions: one formula, two number types.

A system's `f`, `g`, barriers and CLF are written once with these functions and Python
operators. Called with a plain `torch.Tensor` state they are ordinary (fast, autograd-able)
torch code; called with a [`DA`][safe_metarl.maths.da.DA] state they return truncated
Taylor polynomials of the same quantities, which the DA ICCBF recursion and the time-sampled
margin (`safe_metarl.safety.margin`) differentiate and bound.

The two state types share one interface:

* `x[..., i]` is component `i`: a `(B,)` tensor, or a DA of batch shape `(B,)`
  (a DA state is a DA of batch shape `(B, n)`; `expand_state` builds one);
* `+ - * /`, `**` with an `int` or `float` exponent, and mixing either with numbers
  and `(B,)` parameter tensors;
* the functions below (`sqrt sin cos exp log atan atan2 asin acos norm dot sum stack
  matrix`), which dispatch on their argument's type.

Rules for system code (anything else breaks the DA path or is not smooth):

* no `torch.*` call on a state-dependent quantity (use this module), no in-place writes,
  no `torch.where`/`clamp`/`abs`/`max` on the state (the ICCBF needs smooth
  functions; DA numbers have no branches);
* assemble outputs with [`stack`][safe_metarl.maths.da.stack] (vectors) and `matrix` (`g`); their entries
  may be numbers, `(B,)` tensors or DA, and a result is a DA only when some entry is,
  so a state-independent `g` stays a cheap tensor even on the DA path;
* parameters `p[name]` are `(B,)` tensors on both paths.

Examples:
    >>> import torch
    >>> from safe_metarl.systems import ops
    >>> x = torch.tensor([[3.0, 4.0]], dtype=torch.float64)
    >>> ops.norm(x)
    tensor([5.], dtype=torch.float64)
    >>> xd = ops.expand_state(x, order=2)            # x + dx, a DA of batch shape (1, 2)
    >>> r = ops.norm(xd)
    >>> r.const, r.linear()                          # value and gradient x / ||x||
    (tensor([5.], dtype=torch.float64), tensor([[0.6000, 0.8000]], dtype=torch.float64))
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from safe_metarl.maths.da import DA, DABasis, norm, sum
from safe_metarl.maths.da import stack as da_stack
from safe_metarl.maths.da import support as da_support

__all__ = [
    "DA",
    "abs",
    "acos",
    "asin",
    "atan",
    "atan2",
    "constant",
    "cos",
    "dot",
    "exp",
    "expand_state",
    "is_da",
    "log",
    "matrix",
    "norm",
    "sin",
    "sqrt",
    "stack",
    "sum",
    "zeros_like",
]

_F64 = torch.float64

# constant matrices of ``matrix`` (e.g. a state-independent ``g``), built once per device
_CONSTANTS: dict[tuple, Tensor] = {}


def is_da(x: Any) -> bool:
    """Whether `x` is a DA number (else a tensor or a Python number)."""
    return isinstance(x, DA)


def expand_state(
    center: Tensor, order: int, scale: Tensor | float | None = None, compact: bool = False
) -> DA:
    """The DA state `x = center + scale * dx` of batch shape `(B, n)`.

    Args:
        center: `(B, n)` expansion point.
        order: truncation order of the DA.
        scale: `(B, n)`, `(n,)` or a number (default 1: `dx` in physical units).
        compact: store only the coefficients each quantity can have (`DA.compact`: the
            same numbers, bit for bit, with far fewer columns; the time-sampled margin's
            path). Default: all `basis.size` of them.

    Returns:
        A DA with `n` variables whose `[..., i]` is `center_i + scale_i dx_i`.
    """
    n = center.shape[-1]
    basis = DABasis.get(order, n, center.device)
    center = center.to(_F64)
    if compact:  # the constant and the n linear monomials (indices 0 .. n)
        s = torch.ones(n, dtype=_F64, device=center.device) if scale is None else scale
        s = torch.as_tensor(s, dtype=_F64, device=center.device).expand(center.shape)
        idx = torch.arange(n, device=center.device)
        vals = torch.zeros(*center.shape, n + 1, dtype=_F64, device=center.device)
        vals[..., 0] = center
        vals[..., idx, 1 + idx] = s
        return DA.compact(vals, basis, da_support(basis, range(n + 1)), state=True)
    coeffs = torch.zeros(*center.shape, basis.size, dtype=_F64, device=center.device)
    coeffs[..., 0] = center
    s = torch.ones(n, dtype=_F64, device=center.device) if scale is None else scale
    s = torch.as_tensor(s, dtype=_F64, device=center.device).expand(center.shape)
    idx = torch.arange(n, device=center.device)
    coeffs[..., idx, 1 + idx] = s
    return DA(coeffs, basis)


# ------------------------------------------------------------------------ elementary functions
def sqrt(x):
    """Square root (DA: constant part > 0)."""
    return x.sqrt() if isinstance(x, DA) else torch.sqrt(x)


def rsqrt(x):
    """`1 / sqrt(x)` (DA: constant part > 0), one composition on a DA (`sqrt` then a
    reciprocal would be two)."""
    return x**-0.5 if isinstance(x, DA) else torch.rsqrt(x)


def exp(x):
    """Exponential."""
    return x.exp() if isinstance(x, DA) else torch.exp(x)


def log(x):
    """Natural logarithm (DA: constant part > 0)."""
    return x.log() if isinstance(x, DA) else torch.log(x)


def sin(x):
    """Sine."""
    return x.sin() if isinstance(x, DA) else torch.sin(x)


def cos(x):
    """Cosine."""
    return x.cos() if isinstance(x, DA) else torch.cos(x)


def atan(x):
    """Arctangent."""
    return x.atan() if isinstance(x, DA) else torch.atan(x)


def atan2(y, x):
    """Four-quadrant `atan2(y, x)`; a DA if either argument is one."""
    if isinstance(y, DA):
        return y.atan2(x)
    if isinstance(x, DA):
        return _promote(y, x).atan2(x)
    return torch.atan2(torch.as_tensor(y, dtype=_F64), torch.as_tensor(x, dtype=_F64))


def asin(x):
    """Arcsine, as `atan2(x, sqrt(1 - x^2))` on DA (`|x0| < 1`)."""
    if isinstance(x, DA):
        return x.atan2(sqrt(1.0 - x * x))
    return torch.asin(x)


def acos(x):
    """Arccosine, as `atan2(sqrt(1 - x^2), x)` on DA (`|x0| < 1`)."""
    if isinstance(x, DA):
        return sqrt(1.0 - x * x).atan2(x)
    return torch.acos(x)


def abs(x):
    """`|x|`; on DA the branch of the constant part's sign (as DACE's `abs`).

    Only valid as a Taylor model where `x` keeps its sign; the ICCBF's infimum over a box
    uses it, and the margin checks the sign over the box (see `safe_metarl.safety.margin`).
    Not for system code (non-smooth).
    """
    return x.abs() if isinstance(x, DA) else torch.abs(x)


# ------------------------------------------------------------------------ reductions
# `sum` and `norm` (DA or tensor) live with the algebra, which the input sets use too


def dot(a, b, dim: int = -1):
    """`sum(a * b, dim)`."""
    return sum(a * b, dim)


# ------------------------------------------------------------------------ assembling outputs
def _batch_of(entries) -> tuple[DA | None, torch.Size | None, torch.device | None]:
    """The first DA among `entries` and the broadcast batch shape of DA and tensor entries."""
    first = None
    shapes = []
    device = None
    for e in entries:
        if isinstance(e, DA):
            first = e if first is None else first
            shapes.append(e.shape)
            device = e.basis.device
        elif isinstance(e, Tensor):
            shapes.append(e.shape)
            device = e.device if device is None else device
    shape = torch.broadcast_shapes(*shapes) if shapes else None
    return first, shape, device


def _promote(value, like: DA, shape: torch.Size | None = None) -> DA:
    """`value` (number, tensor or DA) as a DA of `like`'s algebra and batch `shape`."""
    shape = like.shape if shape is None else shape
    if isinstance(value, DA):
        if value.shape != shape:
            return value._like(value.values.expand(*shape, value.values.shape[-1]))
        return value
    t = torch.as_tensor(value, dtype=_F64, device=like.basis.device).expand(shape)
    if like.support is not None:  # a compact constant: the constant's column only
        return DA.compact(t.unsqueeze(-1) * 1.0, like.basis, da_support(like.basis, (0,)))
    return DA.constant(t, like.basis)


def _stacked(entries: Sequence[DA], dim: int) -> DA:
    """`torch.stack` of DA entries of one batch shape (compact when all are)."""
    basis = entries[0].basis
    if all(e.support is not None for e in entries):
        return da_stack(list(entries), dim)
    return DA(torch.stack([e.coeffs for e in entries], dim if dim >= 0 else dim - 1), basis)


def stack(xs: Sequence[Any], dim: int = -1):
    """Stack entries (numbers, tensors, DA) along a new batch axis `dim`.

    A DA if any entry is one (the others become constants), else a float64 tensor; numbers
    are broadcast to the tensors' batch shape.
    """
    if all(type(e) is Tensor for e in xs):  # the env's hot path: plain torch.stack
        return torch.stack(tuple(xs), dim)
    first, shape, device = _batch_of(xs)
    if first is None:
        if shape is None:
            raise ValueError("stack needs at least one tensor or DA entry to fix the batch shape")
        ts = [torch.as_tensor(e, dtype=_F64, device=device).expand(shape) for e in xs]
        return torch.stack(ts, dim)
    nbatch = len(shape)
    if not -(nbatch + 1) <= dim <= nbatch:
        raise IndexError(f"dim {dim} out of range for batch ndim {nbatch}")
    return _stacked([_promote(e, first, shape) for e in xs], dim)


def matrix(rows: Sequence[Sequence[Any]], like) -> Tensor | DA:
    """An `(B, r, c)` matrix from nested entries (numbers, `(B,)` tensors or DA).

    Args:
        rows: `r` rows of `c` entries.
        like: a `(B,)` quantity (tensor or DA) that fixes the batch shape and device; a
            DA `like` does not make the result a DA by itself.

    Returns:
        A DA of batch shape `(B, r, c)` if any entry is a DA, else a float64 tensor (for
        all-number entries a broadcast view: read-only).
    """
    flat = [e for row in rows for e in row]
    ncols = len(rows[0]) if rows else 0
    if any(len(row) != ncols for row in rows):
        raise ValueError(f"matrix rows differ in length: {[len(r) for r in rows]}")
    if all(isinstance(e, numbers.Real) for e in flat):  # a constant matrix: one broadcast view
        device = like.basis.device if isinstance(like, DA) else like.device
        key = (tuple(float(e) for e in flat), len(rows), device)
        const = _CONSTANTS.get(key)
        if const is None:
            const = torch.tensor(key[0], dtype=_F64, device=device).reshape(len(rows), ncols)
            _CONSTANTS[key] = const
        return const.expand(*like.shape, len(rows), ncols)
    first, shape, _ = _batch_of(flat)
    if first is None:
        device = like.basis.device if isinstance(like, DA) else like.device
        shape = like.shape if shape is None else torch.broadcast_shapes(shape, like.shape)
        ts = [torch.as_tensor(e, dtype=_F64, device=device).expand(shape) for e in flat]
        return torch.stack(ts, -1).reshape(*shape, len(rows), ncols)
    shape = torch.broadcast_shapes(shape, like.shape)
    out = _stacked([_promote(e, first, shape) for e in flat], -1)
    vals = out.values.reshape(*shape, len(rows), ncols, out.values.shape[-1])
    return out._like(vals)


def zeros_like(x) -> Tensor:
    """A float64 zero tensor of `x`'s batch shape (a DA `x` gives a tensor too)."""
    if isinstance(x, DA):
        return torch.zeros(x.shape, dtype=_F64, device=x.basis.device)
    return torch.zeros_like(x)


def constant(value: float | Tensor, like) -> Tensor:
    """`value` broadcast to `like`'s batch shape as a float64 tensor."""
    device = like.basis.device if isinstance(like, DA) else like.device
    return torch.as_tensor(value, dtype=_F64, device=device).expand(like.shape)
