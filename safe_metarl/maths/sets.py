r"""Input sets as objects: the set $U$ a control must lie in, with the maths every layer needs.

A set is a stateless object; its bound $\bar u$ is a batched tensor passed to every method
(the hidden parameters randomise it per environment). Conventions, for a batch of `B`
environments and `m` controls:

* `u_max` is `(B, k)` with `k = bound_size(m)` (`m` per-axis bounds for a `Box`, one
  radius for a `Ball`);
* vectors `a` (and controls `u`) are `(B, ..., m)`: any number of middle axes, which
  `u_max` is broadcast over;
* the methods that the ICCBF recursion calls (`support`, `infimum`) accept a DA as `a`
  (a [`DA`][safe_metarl.maths.da.DA] of batch shape `(B, ..., m)`) as well as a tensor.

What a set provides:

| method | maths |
|---|---|
| `support(a, u_max)` | $\sigma_U(a) = \sup_{u \in U} a^\top u$ |
| `infimum(a, u_max, eps)` | $\inf_{u \in U} a^\top u = -\sigma_U(-a)$, or its smooth lower bound |
| `dual_norm(a, u_max)` | $\sup_{u \in U} \sum_j a_j \lvert u_j \rvert$ for $a \ge 0$ (the margin's Hölder bound) |
| `support_point(a, u_max)` | a maximiser of $a^\top u$ over $U$ ($-a$: a minimiser) |
| `project(u, u_max)` | the Euclidean projection onto $U$ (saturation) |
| `max_norm(u_max, m)` | the largest 2-norm in $U$ (the robust margin's command bound) |
| `contains(u, u_max, slack)` | $u \in U$, up to an absolute slack |
| `clarabel_rows(u_max, m, nz)` | $U$ as Clarabel cone constraints $A z + s = b$ |
| `smooth_groups(sq)`, `infimum_is_smooth(lo, hi, zero)` | what the time-sampled margin needs to size and check the infimum over a box of states |

A third set (an ellipsoid, a thrust cone) is one more subclass: the ICCBF recursion, the
margin, the Clarabel backend and the saturation then work on it; the batched QP backends
hold closed forms of `Box` and `Ball` only and say so.

Config files name sets by string (`"box"`, `"ball"`); [`input_set`][safe_metarl.maths.sets.input_set]
maps a name to its object, the only place where that happens.

Examples:
    >>> import torch
    >>> from safe_metarl.maths.sets import Ball, Box
    >>> a = torch.tensor([[3.0, -4.0]], dtype=torch.float64)
    >>> Box().support(a, torch.tensor([[1.0, 2.0]], dtype=torch.float64))
    tensor([11.], dtype=torch.float64)
    >>> Ball().support(a, torch.tensor([[2.0]], dtype=torch.float64))
    tensor([10.], dtype=torch.float64)
    >>> Ball().project(a, torch.tensor([[1.0]], dtype=torch.float64))
    tensor([[ 0.6000, -0.8000]], dtype=torch.float64)
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch
from torch import Tensor

from safe_metarl.maths import da

__all__ = ["INPUT_SETS", "Ball", "Box", "InputSet", "input_set"]


def _over(u_max: Tensor, a: Any) -> Tensor:
    """`u_max (B, k)` reshaped to broadcast over `a (B, ..., m)`'s middle axes."""
    nd = len(a.shape)
    if u_max.ndim == nd:
        return u_max
    return u_max.reshape(u_max.shape[0], *([1] * (nd - 2)), u_max.shape[-1])


class InputSet(abc.ABC):
    r"""An input set $U \subset \mathbb{R}^m$ scaled by a batched bound (see the module doc).

    Subclasses are frozen dataclasses (equal when of one class and fields, hashable: they
    key caches) and implement every abstract method; `name` is the config string.

    Attributes:
        symmetric: `U` is unchanged by flipping the sign of any coordinate (a box, a ball).
            Then $\inf_U a^\top u = -\sigma_U(a)$ and the margin's dual norm
            $\sup_U \sum_j a_j |u_j|$ is $\sigma_U(a)$ for $a \ge 0$; otherwise the
            infimum is $-\sigma_U(-a)$ and `dual_norm` must be overridden.
    """

    name: ClassVar[str]
    symmetric: ClassVar[bool] = False

    @abc.abstractmethod
    def bound_size(self, m: int) -> int:
        """Entries `k` of `u_max` for `m` controls."""

    @abc.abstractmethod
    def support(self, a: Any, u_max: Tensor) -> Any:
        """$\\sup_{u \\in U} a^\\top u$ over the last axis: `(B, ..., m) -> (B, ...)`.

        A DA `a` gives a DA (valid as a Taylor model where the set's kinks are not
        reached, see `infimum_is_smooth`).
        """

    @abc.abstractmethod
    def smooth_support(self, a: Any, u_max: Tensor, eps: Any) -> Any:
        """An analytic upper bound of `support`, by at most `support(eps)` (see `infimum`)."""

    def dual_norm(self, a: Tensor, u_max: Tensor) -> Tensor:
        r"""$\sup_{u \in U} \sum_j a_j |u_j|$ for `a (B, ..., m) >= 0`: `(B, ...)`.

        The Hölder bound of the time-sampled margin ($\ell_\infty/\ell_1$ for a box,
        Cauchy-Schwarz for a ball): the support function when `symmetric`.
        """
        if not self.symmetric:
            raise NotImplementedError(
                f"{self!r} is not sign-symmetric: it must define dual_norm (the margin needs it)"
            )
        return self.support(a, u_max)

    def max_norm(self, u_max: Tensor, m: int) -> Tensor:
        r"""$\sup_{u \in U} \|u\|_2$: `(B,)` (the robust margin's bound of the command)."""
        raise NotImplementedError(f"{self!r} must define max_norm for filter.robust")

    def infimum(self, a: Any, u_max: Tensor, eps: Any = None) -> Any:
        r"""$\inf_{u \in U} a^\top u = -\sigma_U(a)$, or its smooth lower bound: `(B, ..., m) -> (B, ...)`.

        Args:
            a: `(B, ..., m)` tensor, or DA of that batch shape.
            u_max: `(B, k)`.
            eps: `None` (exact), or $\varepsilon > 0$ in the units of `a`: a number or a
                tensor broadcastable to what `smooth_groups` returns (`(B, m)` for a box,
                `(B,)` for a ball). The smooth form is analytic everywhere and below the
                exact infimum (see the subclasses).
        """
        b = a if self.symmetric else -a  # inf_U a.u = -sup_U (-a).u
        if eps is None:
            return -self.support(b, u_max)
        return -self.smooth_support(b, u_max, eps)

    @abc.abstractmethod
    def support_point(self, a: Tensor, u_max: Tensor) -> Tensor:
        """A maximiser of $a^\\top u$ over $U$: `(B, ..., m)` (tensors only)."""

    @abc.abstractmethod
    def project(self, u: Tensor, u_max: Tensor) -> Tensor:
        """The Euclidean projection of `u (B, ..., m)` onto $U$."""

    @abc.abstractmethod
    def contains(self, u: Tensor, u_max: Tensor, slack: Tensor | float | None = None) -> Tensor:
        """`(B, ...)` bool: $u \\in U$ (`slack`: an absolute allowance, see the subclasses)."""

    @abc.abstractmethod
    def clarabel_rows(self, u_max: np.ndarray, m: int, nz: int):
        """$U$ as cone rows over `nz >= m` variables (`u` first) of each environment.

        Args:
            u_max: `(B, k)` numpy bounds.
            m: the number of controls.
            nz: the number of QP variables per environment.

        Returns:
            `(A_lin, b_lin, A_soc, b_soc)`: `A_lin (B, R_lin, nz)`, `b_lin (B, R_lin)`
            rows of Clarabel's nonnegative cone (`b - A z >= 0`) and
            `A_soc (B, R_soc, nz)`, `b_soc (B, R_soc)` one second-order cone of
            dimension `R_soc` per environment (`R_soc = 0`: none).
        """

    @abc.abstractmethod
    def smooth_groups(self, sq: Tensor) -> Tensor:
        """The squares under the smooth infimum's roots from the squared components `sq (B, m)`.

        `(B, m)` for a box (one root per component), `(B,)` for a ball (one root of the sum).
        """

    @abc.abstractmethod
    def infimum_is_smooth(self, lo: Tensor, hi: Tensor, zero: Tensor) -> Tensor:
        """`(B,)` bool: the exact infimum is smooth while `a` ranges over `[lo, hi]`.

        Args:
            lo, hi: `(B, m)` bounds of `a` over a box of states.
            zero: `(B, m)` whether each component is identically zero.
        """


@dataclass(frozen=True)
class Box(InputSet):
    r"""The box $|u_j| \le \bar u_j$ (`u_max (B, m)`: per-axis bounds).

    $\sigma_U(a) = \sum_j \bar u_j |a_j|$; the smooth bound replaces $|a_j|$ by
    $\sqrt{a_j^2 + \varepsilon_j^2} \ge |a_j|$ (at most $\sum_j \bar u_j \varepsilon_j$
    above). The exact infimum has a kink where a component of $a$ vanishes.
    """

    name: ClassVar[str] = "box"
    symmetric: ClassVar[bool] = True

    def bound_size(self, m: int) -> int:
        return m

    def support(self, a: Any, u_max: Tensor) -> Any:
        return da.sum(da.abs(a) * _over(u_max, a), -1)

    def smooth_support(self, a: Any, u_max: Tensor, eps: Any) -> Any:
        return da.sum(da.sqrt(a * a + eps * eps) * _over(u_max, a), -1)

    def support_point(self, a: Tensor, u_max: Tensor) -> Tensor:
        return _over(u_max, a) * torch.sign(a)

    def max_norm(self, u_max: Tensor, m: int) -> Tensor:
        return u_max.expand(*u_max.shape[:-1], m).norm(dim=-1)

    def project(self, u: Tensor, u_max: Tensor) -> Tensor:
        um = _over(u_max, u)
        return torch.maximum(torch.minimum(u, um), -um)

    def contains(self, u: Tensor, u_max: Tensor, slack: Tensor | float | None = None) -> Tensor:
        """Per axis `|u_j| <= u_max_j + slack_j` (`slack` broadcast to `u`'s shape)."""
        um = _over(u_max, u)
        return (u.abs() <= (um if slack is None else um + slack)).all(-1)

    def clarabel_rows(self, u_max: np.ndarray, m: int, nz: int):
        B = u_max.shape[0]
        eye = np.zeros((B, 2 * m, nz))
        eye[:, :m, :m] = np.eye(m)  # u <= u_max
        eye[:, m:, :m] = -np.eye(m)  # -u <= u_max
        return eye, np.concatenate([u_max, u_max], -1), np.zeros((B, 0, nz)), np.zeros((B, 0))

    def smooth_groups(self, sq: Tensor) -> Tensor:
        return sq

    def infimum_is_smooth(self, lo: Tensor, hi: Tensor, zero: Tensor) -> Tensor:
        """Every component keeps one sign over the box or is identically zero."""
        return (((lo > 0) | (hi < 0)) | zero).all(-1)


@dataclass(frozen=True)
class Ball(InputSet):
    r"""The 2-norm ball $\|u\|_2 \le \bar u$ (`u_max (B, 1)`: the radius).

    $\sigma_U(a) = \bar u \|a\|_2$; the smooth bound is $\bar u \sqrt{\|a\|_2^2 +
    \varepsilon^2}$ (at most $\bar u \varepsilon$ above). The exact infimum has a kink
    where $a$ vanishes.
    """

    name: ClassVar[str] = "ball"
    symmetric: ClassVar[bool] = True

    def bound_size(self, m: int) -> int:
        return 1

    def support(self, a: Any, u_max: Tensor) -> Any:
        # numbers (QP rows, margin bounds): torch's norm; a DA: the algebra's
        norm = da.norm(a, -1) if isinstance(a, da.DA) else a.norm(dim=-1)
        return _over(u_max, a)[..., 0] * norm

    def infimum(self, a: Any, u_max: Tensor, eps: Any = None) -> Any:
        if eps is not None:
            return -self.smooth_support(a, u_max, eps)
        # the zero-safe norm: the ICCBF differentiates this (torch's norm has a NaN second
        # derivative at a = 0, where L_g h of a relative-degree-2 barrier sits)
        return -_over(u_max, a)[..., 0] * da.norm(a, -1)

    def smooth_support(self, a: Any, u_max: Tensor, eps: Any) -> Any:
        return _over(u_max, a)[..., 0] * da.sqrt(da.sum(a * a, -1) + eps * eps)

    def support_point(self, a: Tensor, u_max: Tensor) -> Tensor:
        return _over(u_max, a) * a / a.norm(dim=-1, keepdim=True).clamp_min(1e-300)

    def max_norm(self, u_max: Tensor, m: int) -> Tensor:
        return u_max[..., 0]

    def project(self, u: Tensor, u_max: Tensor) -> Tensor:
        um = _over(u_max, u)
        return u * (um / torch.maximum(u.norm(dim=-1, keepdim=True), um))

    def contains(self, u: Tensor, u_max: Tensor, slack: Tensor | float | None = None) -> Tensor:
        """`||u||_2 <= u_max + slack`; without a slack the exact test `||u||^2 <= u_max^2`."""
        R = _over(u_max, u)[..., 0]
        if slack is None:
            return (u * u).sum(-1) <= R**2
        return u.norm(dim=-1) <= R + slack

    def clarabel_rows(self, u_max: np.ndarray, m: int, nz: int):
        B = u_max.shape[0]
        A_soc = np.zeros((B, m + 1, nz))
        A_soc[:, 1:, :m] = -np.eye(m)  # s = (u_max, u) in the second-order cone
        b_soc = np.concatenate([u_max[:, :1], np.zeros((B, m))], -1)
        return np.zeros((B, 0, nz)), np.zeros((B, 0)), A_soc, b_soc

    def smooth_groups(self, sq: Tensor) -> Tensor:
        return sq.sum(-1)

    def infimum_is_smooth(self, lo: Tensor, hi: Tensor, zero: Tensor) -> Tensor:
        """Some component stays away from zero over the box, or the vector is identically zero."""
        return ((lo > 0) | (hi < 0)).any(-1) | zero.all(-1)


#: config name -> input set class
INPUT_SETS: dict[str, type[InputSet]] = {cls.name: cls for cls in (Box, Ball)}


def input_set(name: str) -> InputSet:
    """The input set a config string names (`"box"`, `"ball"`)."""
    if name not in INPUT_SETS:
        raise ValueError(f"unknown input set {name!r}; valid choices: {sorted(INPUT_SETS)}")
    return INPUT_SETS[name]()
