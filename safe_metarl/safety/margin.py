r"""The time-sampled margin $\nu_k$ (Breeden, Garg & Panagou 2022), from DA bounds.

Under a zero-order hold the QP enforces, at the sample $x_k$ only,

$$
c_u(x_k) \ge \nu_k, \qquad
c_u(x) = L_f b_N(x) + L_g b_N(x)\, u + \theta_N\, b_N(x).
$$

This module computes, per environment and barrier, a $\nu_k$ such that
$c_{u_k}(x(t)) \ge 0$ for all $t \in [t_k, t_k + T]$, in three steps.

**1. The one-step reachable box** $R = x_k \pm r$. If
$S_i(r) \ge \sup_{x \in R,\, u \in U} |f_i(x) + g_i(x) u|$ and $T S_i(r) \le r_i$
for every component, then every solution from $x_k$ with $u(t) \in U$ stays in
$R$ for $T$ seconds (a first exit at $\tau < T$ would need
$|x_i(\tau) - x_{k,i}| = r_i$, but it is at most $\tau S_i < r_i$). We bound
$|f_i|$ and $|g_{ij}|$ over $R$ with DA bounds, take
$S_i = \sup|f_i| + \sum_j \bar u_j \sup|g_{ij}|$ (box) or
$\sup|f_i| + \bar u\, (\sum_j \sup|g_{ij}|^2)^{1/2}$ (ball), and iterate
$r \leftarrow \max(r, (1 + \gamma)\, T S(r))$ from the point bound
$r = (1 + \gamma) T S(0)$ until the bound closes. With
$S(r) \lesssim S(0) + L r$ (componentwise Lipschitz matrix $L$ of the speed
bound) the iteration converges iff $\rho((1 + \gamma) T L) < 1$: the componentwise
form of the self-consistency condition $1 - (l_f + l_g \|\bar u\|) T > 0$ of the
scalar bound $\Delta \le (\|f(x_k)\| + \|g(x_k)\| \|\bar u\|) / (1 - (l_f + l_g \|\bar u\|) T)$. When it does not close within `max_iter` iterations the step is too long
for the model: `MarginStatus.STEP_TOO_LONG`, never a made-up box.

**2. Gradient bounds over the box.** From one DA expansion of the ICCBF hierarchy
([`iccbf_hierarchy_da`][safe_metarl.safety.iccbf.iccbf_hierarchy_da]) we bound, componentwise over
$R$, $A_i = \sup|\partial_i L_f b_N|$, $G_{ij} = \sup|\partial_i (L_g b_N)_j|$ and $B_i = \sup|\partial_i b_N|$.

**3. The margin.**

$$
\nu_k = \sum_i \Big(A_i + \|G_{i\cdot}\|_{U^*} + \theta_N B_i\Big)\, r_i,
\qquad \|G_{i\cdot}\|_{U^*} = \sum_j \bar u_j G_{ij}\ \text{(box)},\quad
\bar u \|G_{i\cdot}\|_2\ \text{(ball)}.
$$

*Why it is sound.* For $t \in [t_k, t_k + T]$, $x(t) \in R$ and so is the segment
from $x_k$ to $x(t)$ (a box is convex). By the mean-value theorem on that segment,
$c_u(x(t)) \ge c_u(x_k) - \sum_i \sup_R |\partial_i c_u|\, |x_i(t) - x_{k,i}|$, and
$\sup_R|\partial_i c_u| \le A_i + \sum_j |u_j| G_{ij} + \theta_N B_i$, where
$\sum_j |u_j| G_{ij} \le \|G_{i\cdot}\|_{U^*}$ for every $u \in U$ (Hölder:
$\ell_\infty/\ell_1$ for a box, Cauchy-Schwarz for a ball). Hence
$c_{u_k}(x(t)) \ge c_{u_k}(x_k) - \nu_k \ge 0$ whenever the QP row holds, i.e.
$\dot b_N \ge -\theta_N b_N$ on the whole interval, so $b_N(x(t)) \ge e^{-\theta_N (t - t_k)} b_N(x_k) \ge 0$; and $b_{i+1} \ge 0$ gives $\dot b_i \ge -\theta_i b_i$ for *any* $u \in U$, down to $h$. This is Breeden-Garg-Panagou's
$(L_{L_f b} + L_{L_g b} \|\bar u\| + \theta L_b) \Delta T$ written component by
component: with the same componentwise gradient bounds, their $\infty$-norm form is
$(\sum_i A_i + \dots)\max_i r_i$, never smaller than ours.

What the DA bounds do and do not cover. DACE's bound (reproduced here, over the rescaled
box) bounds a *polynomial*: the Taylor polynomial to the degree the DA computes exactly
(each derivative costs one degree; see [`safe_metarl.safety.iccbf`][safe_metarl.safety.iccbf]). We drop the
incomplete higher coefficients and add, as an estimate of the truncated tail, the size of
the highest exact degree once more (tail <= last retained degree: valid when the box is
small against the Taylor series' radius of convergence). It is not a rigorous remainder
(that needs Taylor models); for polynomial systems such as cruise control a
`gradient_degree` of `N + 1` makes the polynomials exact. The abs and 2-norm of the
infima are Taylor models only where $L_g b_i$ keeps its sign (box) or stays away
from zero (ball) over $R$; otherwise $b_{i+1}$ has a kink in the box, no
Lipschitz gradient, and the step is flagged `MarginStatus.NONSMOOTH`.

The guarantee is for the state the filter sees and the control it commands: state noise
and thrust errors need their own robustness terms.

DA order: `K = max_j N_j + 2 + gradient_degree` (default `gradient_degree = 1`: the
gradients of `L_f b_N` and `L_g b_N` are affine over the box). One DA pass per step at
`x_k` with physical increments (`x = x_k + dx`) serves every box of the iteration:
the bound over $x_k \pm r$ is the bound over $[-1, 1]^n$ of the polynomial with
coefficients $c_\alpha r^\alpha$. Everything is batched over environments.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
from torch import Tensor

from safe_metarl.maths.da import DA, DABasis, gradient_compact, plan_tensor
from safe_metarl.maths.sets import Box, InputSet
from safe_metarl.safety.iccbf import (
    ICCBFResult,
    da_order,
    iccbf_hierarchy_da,
)
from safe_metarl.systems import ops
from safe_metarl.systems.base import ControlAffineSystem

_F64 = torch.float64


class MarginStatus(enum.IntEnum):
    """Per-environment outcome of the margin computation."""

    OK = 0
    STEP_TOO_LONG = 1  # the reachable-box bound did not close: T too long for the model
    NONSMOOTH = 2  # some L_g b_i changes sign (box) / can vanish (ball) inside the box
    NONFINITE = 3  # non-finite state, parameters, gains or bounds


@dataclass
class MarginResult:
    """Outputs of `TimeSampledMargin` (float64 unless stated).

    Attributes:
        nu: `(B, n_barriers)` margins; `+inf` where `status != OK` (no finite margin
            is certified there).
        status: `(B,)` int64 `MarginStatus`.
        radius: `(B, n)` half-widths `r` of the reachable box (the last iterate where
            the bound did not close).
        speed: `(B, n)` the speed bounds `S(r)` over the final box.
        iterations: `(B,)` int64 speed-bound evaluations until the box closed.
        lip_Lf: `(B, n_barriers, n)` bounds of `|d L_f b_N / dx_i|` over the box.
        lip_Lg: `(B, n_barriers, n)` the input-set dual norms of `d L_g b_N / dx_i`.
        lip_b: `(B, n_barriers, n)` bounds of `|d b_N / dx_i|`.
        hierarchy: the `ICCBFResult` at `x_k` (values, `b_N`, `L_f b_N`,
            `L_g b_N`) of the same hierarchy, from the DA's constant parts.
        smoothing: per barrier, per level with an infimum, the $\\varepsilon_k$ used
            (`None`: exact).
        drift_smoothing: with `Uncertainty.drift`, per barrier, per level, the
            $\\varepsilon$ `(B, |J|)` of the roots of its worst case (`None`: no drift).
        reused: `(B,)` bool from [`TimeSampledMargin.reuse`][safe_metarl.safety.margin.TimeSampledMargin.reuse]:
            where the earlier expansion's bounds served (the others were expanded
            afresh); `None` for a margin from its own expansion.
    """

    nu: Tensor
    status: Tensor
    radius: Tensor
    speed: Tensor
    iterations: Tensor
    lip_Lf: Tensor
    lip_Lg: Tensor
    lip_b: Tensor
    hierarchy: ICCBFResult | None = None
    smoothing: list | None = None
    drift_smoothing: list | None = None
    reused: Tensor | None = None

    @property
    def ok(self) -> Tensor:
        """`(B,)` bool: the margin is certified."""
        return self.status == MarginStatus.OK


@dataclass
class Uncertainty:
    r"""The bounded errors the noise-robust margin covers (`filter.robust=k`).

    With it, the margin certifies the *true* state: if at the sample the true state lies
    in `x_meas +- state`, the executed thrust is the command $u \in U$ with a relative
    magnitude error of at most `thrust_rel` and a direction error of at most
    `thrust_angle` (rad, summed over the angles), then saturated, and an external force
    of 2-norm at most `force` acts, then $\dot b_N \ge -\theta_N b_N$ along the true
    trajectory for the whole step (see `docs/robust.md`).

    Attributes:
        state: `(B, n)` or `(n,)` half-widths $w$ of the measurement error.
        thrust_rel: $\bar\epsilon$, bound of the relative magnitude error.
        thrust_angle: $\bar\alpha$, bound of the direction error (rad).
        saturation_radius: `(B,)` radius $\rho$ of the 2-norm ball the executed command
            is rescaled into (`EnvSettings.saturation="ball"`), or `None` where it is
            projected onto $U$ (no gap between the command and its saturation).
        force: `(B,)` bound $\bar d$ of an external force (N), or `None`.
        drift: `(B, n)` or `(n,)` bounds $\bar\delta$ of the model's error on the state's
            derivative, $|\dot x_i - (f_i(x) + g_i(x) u)| \le \bar\delta_i$ over the step
            (a parameter the filter is told late: the adversarial chief's spin rate), or
            `None`. The reachable box, every level of the hierarchy and the margin cover it.
    """

    state: Tensor
    thrust_rel: float = 0.0
    thrust_angle: float = 0.0
    saturation_radius: Tensor | None = None
    force: Tensor | None = None
    drift: Tensor | None = None

    def input_error(self, input_set: InputSet, u_max: Tensor, m: int) -> Tensor:
        r"""`(B,)` bound of $\|u_{exec} + d - u\|_2$ over $u \in U$.

        It is $M(\bar\epsilon + (1 + \bar\epsilon)\bar\alpha) + (M - \rho)^+ + \bar d$
        with $M = \sup_U \|u\|_2$: the magnitude and direction errors move $u$ by at most
        the first term, the ball's projection is 1-Lipschitz and moves $u$ itself by at
        most $(M - \rho)^+$.
        """
        M = input_set.max_norm(u_max, m)
        angle = self.thrust_angle if m > 1 else 0.0
        err = M * (self.thrust_rel + (1.0 + self.thrust_rel) * angle)
        if self.saturation_radius is not None:
            err = err + (M - self.saturation_radius.to(M)).clamp(min=0.0)
        if self.force is not None:
            err = err + self.force.to(M)
        return err


# ---------------------------------------------------------------------------- DA helpers
def monomial_weights(r: Tensor, basis: DABasis, size: int | None = None) -> Tensor:
    """`r^alpha` for every monomial: `(B, n) -> (B, M)` (`0^0 = 1`).

    `size`: only the first `size` monomials (a prefix of the graded basis: the monomials
    up to some degree), which is all a bound over low-degree polynomials reads.
    """
    size = basis.size if size is None else min(int(size), basis.size)
    exps = basis.exponents[:size]
    top = 0  # the degree of the prefix's last monomial, from the counts (no tensor read)
    while math.comb(top + basis.nvars, basis.nvars) < size:
        top += 1
    B = r.shape[0]
    powers = [torch.ones_like(r)]
    for _ in range(top):
        powers.append(powers[-1] * r)
    # (n * (top + 1), B), variable-major: the gather below copies whole rows of B (a
    # gather along a short last dimension costs several times more per element)
    pw = torch.stack(powers, 0).permute(2, 0, 1).reshape(basis.nvars * (top + 1), B)
    # one gather of every variable's power, then the product in variable order
    flat = _POWER_INDEX.get((id(basis), size))
    if flat is None:  # from the basis's host tables: a constant, also while exporting
        host = basis._host["exponents"][:size]
        var = np.arange(basis.nvars)[:, None]
        flat = plan_tensor((var * (top + 1) + host.T).reshape(-1), torch.long, exps.device)
        _POWER_INDEX[(id(basis), size)] = flat
    g = pw.index_select(0, flat).view(basis.nvars, size, B)
    w = g[0]
    for i in range(1, basis.nvars):
        w = w * g[i]
    return w.t().contiguous()


#: the smallest DA basis the margin expands on compact coefficients (`bench margin --dense`:
#: cruise control's 21 monomials ran 0.8x compact, docking's and inspection's hundreds 1.6-1.9x)
COMPACT_MIN_MONOMIALS = 64

# monomial_weights' gather indices per (basis, prefix size); bases are cached for the process
_POWER_INDEX: dict[tuple[int, int], Tensor] = {}


def prefix_size(basis: DABasis, degree: int) -> int:
    """Number of monomials of degree `<= degree` in `basis` (a prefix of it)."""
    return min(basis.size, math.comb(max(int(degree), 0) + basis.nvars, basis.nvars))


def _fit(c: Tensor, size: int) -> Tensor:
    """Coefficients `(..., M')` cut or zero-padded to the basis prefix of `size`."""
    if c.shape[-1] >= size:
        return c[..., :size]
    return torch.nn.functional.pad(c, (0, size - c.shape[-1]))


def _upto(v: DA, exact: int) -> Tensor:
    """`v`'s dense coefficients on the prefix `BoxBounds` reads for degree `exact`.

    The prefix up to `exact` (coefficients above it are dropped by the bound), cut on CPU
    to the highest degree any coefficient reaches, as `BoxBounds` cuts it: the bound of
    the cut tensor is the bound of the whole one, bit for bit. A compact DA is scattered
    on that prefix only (never on the whole basis).
    """
    basis = v.basis
    top = max(int(exact), 0)
    c = v.values
    cpu = c.device.type == "cpu" and not torch.compiler.is_exporting()
    if cpu and c.numel() > 0:
        used = (c.reshape(-1, c.shape[-1]) != 0).any(0)  # NaN counts as used
        idx = torch.arange(c.shape[-1]) if v.support is None else v.support.idx
        deg = basis.degrees[idx[used]]
        top = min(top, int(deg.max())) if deg.numel() else 0
    size = prefix_size(basis, top)
    if v.support is None:
        return _fit(c, size)
    k = int(torch.searchsorted(v.support.idx, torch.tensor(size)))
    return c.new_zeros(*c.shape[:-1], size).index_copy(-1, v.support.idx[:k], c[..., :k])


def _gradient_upto(v: DA, size: int) -> Tensor:
    """`v.gradient_coeffs(size)` (dense `(*batch, n, size)`), from a compact DA's support."""
    if v.support is None:
        return v.gradient_coeffs(size)
    g = gradient_compact(v, size, v.basis)
    out = g.values.new_zeros(*g.shape, size)
    return out.index_copy(-1, g.support.idx, g.values)


def _coeffs(v: DA | Tensor, basis: DABasis) -> Tensor:
    """Coefficients `(..., M)` of a DA, or of a tensor as a constant polynomial."""
    if isinstance(v, DA):
        return v.coeffs
    return v.to(_F64).unsqueeze(-1) * basis._e0


class BoxBounds:
    """DACE-style bounds over boxes `x_k +- r` of polynomials in physical increments.

    The bound of `sum_a c_a dx^a` over `|dx_i| <= r_i` is DACE's bound over
    `[-1, 1]^n` of the polynomial with coefficients `c_a r^a`: the constant, plus
    `+-|c_a| r^a` for monomials with an odd exponent, plus `[min(c_a, 0), max(c_a, 0)]
    r^a` for the other non-constant ones. Coefficients above degree `exact` are dropped
    (incomplete after derivatives) and the degree-`exact` part is added once more as the
    estimate of the truncated tail. Built once per step; each box then costs two batched
    products with the monomial weights (the bound's midpoint and radius).

    Args:
        coeffs: `(B, P, M)` Taylor coefficients at `x_k` of `P` polynomials.
        basis: the DA basis.
        exact: the degree up to which `coeffs` are exact: one for all, or `P` of them.
    """

    def __init__(self, coeffs: Tensor, basis: DABasis, exact: int | Sequence[int]):
        deg = basis.degrees[: coeffs.shape[-1]]
        P = coeffs.shape[1]
        e = torch.as_tensor(exact, dtype=deg.dtype, device=deg.device).expand(P)
        # the graded basis up to degree d is a prefix: keep only the monomials up to the
        # highest degree any polynomial is exact to (gradients of b_N: degree 1 or 2 of a
        # DA of order 5) and, on CPU, that any coefficient actually reaches
        top = (max(exact) if isinstance(exact, Sequence) else int(exact)) if P > 0 else 0
        if coeffs.device.type == "cpu" and coeffs.numel() > 0 and not torch.compiler.is_exporting():
            used = (coeffs.reshape(-1, coeffs.shape[-1]) != 0).any(0)  # NaN counts as used
            top = min(top, int(deg[used].max()) if bool(used.any()) else 0)
        # the prefix (a shorter coefficient tensor holds zeros beyond its end)
        self.size = min(basis.size, coeffs.shape[-1], math.comb(top + basis.nvars, basis.nvars))
        deg = deg[: self.size]
        coeffs = coeffs[..., : self.size]
        even = basis.even_mask[: self.size]
        odd = basis.odd_mask[: self.size]
        # an interval [min(c, 0), max(c, 0)] r^a is its midpoint c r^a / 2 plus or minus
        # |c| r^a / 2, and +-|c| r^a (odd monomials, the tail) has midpoint 0: the bound is
        # mid +- rad, two batched products with the weights (no (B, M, 2P) slope tensor)
        if isinstance(exact, Sequence) and len({int(v) for v in exact}) > 1:
            e = e[:, None]  # one exact degree per polynomial: (P, M) masks
            c = coeffs * (deg <= e).to(_F64)
            tail = ((deg == e) & (deg > 0)).to(_F64)
            self._abs = c.abs() * (0.5 * even + odd + tail)
            self._rad_w = None
        else:  # one exact degree for all: the masks are (M,) and go into the weights
            e0 = int(exact[0] if isinstance(exact, Sequence) else exact) if P > 0 else 0
            c = coeffs  # the prefix ends at degree top <= e0: nothing above it to drop
            self._abs = c.abs()
            self._rad_w = 0.5 * even + odd + ((deg == e0) & (deg > 0)).to(_F64)
        self._mid_w = 0.5 * even
        self._c = c
        self.const = c[..., 0]  # (B, P)

    def _mid_rad(self, w: Tensor) -> tuple[Tensor, Tensor]:
        w = w[:, : self.size]
        mid = torch.bmm(self._c, (w * self._mid_w).unsqueeze(-1)).squeeze(-1)
        rw = w if self._rad_w is None else w * self._rad_w
        rad = torch.bmm(self._abs, rw.unsqueeze(-1)).squeeze(-1)
        return self.const + mid, rad

    def __call__(self, w: Tensor) -> tuple[Tensor, Tensor]:
        """`(lower, upper)`, each `(B, P)`, over the box with weights `w (B, M)`."""
        mid, rad = self._mid_rad(w)
        return mid - rad, mid + rad

    def abs(self, w: Tensor) -> Tensor:
        """Upper bound of `|p|` over the box: `(B, P)`."""
        mid, rad = self._mid_rad(w)
        return mid.abs() + rad


# ---------------------------------------------------------------------------- the margin
class TimeSampledMargin:
    r"""The time-sampled margin of a system's ICCBF (see the module doc), batched.

    Args:
        system: the control-affine system (written with `safe_metarl.systems.ops`).
        orders: ICCBF recursion depth `N_j` per barrier (an int for all).
        gradient_degree: degree `q >= 1` of the gradient polynomials that are bounded
            over the box; the DA order is `max N_j + 2 + q`.
        max_iter: speed-bound evaluations allowed for the reachable box to close.
        growth: `γ > 0`, the inflation of each box iterate.
        smoothing: per barrier the floor $\varepsilon_{\min}$ of the smooth infimum
            (`None` or `0`: the exact infimum, whose kinks are flagged
            `MarginStatus.NONSMOOTH`); a number applies to every barrier. With a floor,
            each step uses $\varepsilon_k = \max(\varepsilon_{\min}, \varepsilon_{req})$,
            where $\varepsilon_{req}$ is the least value for which the Taylor model of
            the smoothed infimum converges over the reachable box with ratio
            `convergence` (see "The smooth infimum" in `docs/concepts.md`).
        convergence: $\rho \in (0, 1)$: the variation of $\|L_g b_i\|^2$ over the box is
            at most $\rho (\|L_g b_i(x_k)\|^2 + \varepsilon^2)$.
        compact: expand on compact DA coefficients (`DA.compact`: only the monomials each
            quantity can have; the same margins to the last bit, several times faster);
            `False`: every monomial of the basis (the reference the tests compare with).

    Examples:
        >>> import torch
        >>> from safe_metarl.systems.cruise import CruiseControl
        >>> sys = CruiseControl()
        >>> margin = TimeSampledMargin(sys, orders=1)
        >>> x = torch.tensor([[100.0, 20.0]], dtype=torch.float64)
        >>> th = [torch.tensor([[1.0]], dtype=torch.float64)]
        >>> res = margin(x, sys.nominal_params(1), th, torch.tensor([[0.5]]), sample_time=0.1)
        >>> res.status.tolist(), bool(res.nu[0, 0] > 0)
        ([0], True)
        >>> margin(x, sys.nominal_params(1), th, torch.tensor([[0.5]]), 30.0).status.tolist()
        [1]
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        orders: int | Sequence[int],
        gradient_degree: int = 1,
        max_iter: int = 10,
        growth: float = 0.1,
        smoothing: float | Sequence[float | None] | None = None,
        convergence: float = 0.5,
        compact: bool = True,
    ):
        nb = system.n_barriers
        self.orders = [int(orders)] * nb if isinstance(orders, int) else [int(o) for o in orders]
        if len(self.orders) != nb or min(self.orders, default=0) < 0:
            raise ValueError(
                f"{system.name}: orders must be an int >= 0 or {nb} such ints, got {orders}"
            )
        if int(gradient_degree) < 1:
            raise ValueError(
                f"gradient_degree must be >= 1 (0 bounds the gradients at x_k only, which is "
                f"not a bound over the box), got {gradient_degree}"
            )
        if int(max_iter) < 1 or not growth > 0:
            raise ValueError(f"need max_iter >= 1 and growth > 0, got {max_iter}, {growth}")
        if not 0.0 < float(convergence) < 1.0:
            raise ValueError(f"convergence must lie in (0, 1), got {convergence}")
        self.system = system
        self.gradient_degree = int(gradient_degree)
        self.max_iter = int(max_iter)
        self.growth = float(growth)
        self.smoothing = smoothing_floors(system, smoothing)
        self.convergence = float(convergence)
        self.compact = bool(compact)
        self.order = da_order(max(self.orders, default=0), self.gradient_degree)

    def _compact_on(self, x: Tensor, order: int | None = None) -> bool:
        """Compact coefficients where they pay: a basis of at least `COMPACT_MIN_MONOMIALS`
        monomials (below it the bookkeeping costs more than the columns it saves: cruise
        control's 21), on CPU. A traced graph (`export`) gets them too: their plans are
        built from structure only, and the columns dropped by reading values in eager mode
        stay (zeros) there."""
        order = self.order if order is None else int(order)
        return (
            self.compact
            and math.comb(order + x.shape[-1], x.shape[-1]) >= COMPACT_MIN_MONOMIALS
            and x.device.type == "cpu"
        )

    def __call__(
        self,
        x: Tensor,
        params: Mapping[str, Tensor],
        thetas: Sequence[Tensor],
        theta_N: Tensor,
        sample_time: float | Tensor,
        uncertainty: Uncertainty | None = None,
    ) -> MarginResult:
        """Margins for a batch.

        Args:
            x: `(B, n)` float64 state at the sample.
            params: `(B,)` float64 physical parameters.
            thetas: per barrier the `(B, N_j)` recursion gains.
            theta_N: `(B, n_barriers)` gains of the final condition.
            sample_time: `T` (s), a number or a `(B,)` tensor.
            uncertainty: the bounded errors to cover (`filter.robust`); `None`: the
                margin of the measured state and the command (the paper's).

        Returns:
            A `MarginResult`; its `hierarchy` holds the values and Lie derivatives at
            `x_k` with this step's smoothing (the QP row must use these).
        """
        sys = self.system
        if [int(t.shape[-1]) for t in thetas] != self.orders:
            raise ValueError(
                f"gain shapes {[tuple(t.shape) for t in thetas]} do not match orders {self.orders}"
            )
        B, n = x.shape
        x = x.to(_F64)
        dev = x.device
        T = torch.as_tensor(sample_time, dtype=_F64, device=dev).expand(B).unsqueeze(-1)
        u_max = sys.u_max(params).to(_F64)
        finite_in = torch.isfinite(x).all(-1) & torch.isfinite(u_max).all(-1)
        for v in params.values():
            finite_in &= torch.isfinite(v)
        for t in (*thetas, theta_N):
            finite_in &= torch.isfinite(t).reshape(B, -1).all(-1)
        finite_in &= torch.isfinite(T[:, 0]) & (T[:, 0] > 0)
        # one DA pass at x_k in physical increments; NaN rows stay confined to their env
        xs = torch.where(finite_in[:, None], x, torch.zeros_like(x))
        basis = DABasis.get(self.order, n, dev)
        K = self.order
        m = sys.control_dim
        X = ops.expand_state(xs, K, compact=self._compact_on(xs))
        f_dyn, g_dyn = sys.f(X, params), sys.g(X, params)
        # |f_i| and |g_ij| over boxes; a state-independent f or g (a tensor) is its own bound
        f_da, g_da = isinstance(f_dyn, DA), isinstance(g_dyn, DA)
        state_dep = [_upto(f_dyn, K)] if f_da else []
        if g_da:
            gc = _upto(g_dyn, K)
            state_dep.append(gc.expand(B, n, m, -1).reshape(B, n * m, -1))
        width = max((c.shape[-1] for c in state_dep), default=0)
        state_dep = [_fit(c, width) for c in state_dep]
        fg = BoxBounds(torch.cat(state_dep, 1), basis, K) if state_dep else None  # exact to K
        f_abs = None if f_da else f_dyn.abs().expand(B, n)
        g_abs = None if g_da else g_dyn.abs().expand(B, n, m)

        # the robust margin: the true state starts anywhere in x_k +- w0, and the box of
        # every bound below is x_k +- (w0 + r)
        rob = uncertainty
        w0 = torch.zeros_like(xs) if rob is None else rob.state.to(xs).expand(B, n)
        sat = None if rob is None else rob.saturation_radius
        push = None if rob is None else rob.force
        drift = None if rob is None or rob.drift is None else rob.drift.to(xs).expand(B, n)
        if drift is not None and bool((drift < 0).any() | ~torch.isfinite(drift).all()):
            raise ValueError("Uncertainty.drift must be finite and >= 0")
        if drift is not None and not bool((drift > 0).any()):
            drift = None  # no model error anywhere: the paper's hierarchy and margin
        if drift is not None and None in self.smoothing:
            raise ValueError(
                "Uncertainty.drift needs a smoothing floor for every barrier (its worst case "
                "is a smoothed |d b_i / dx|): set smoothing, e.g. task.infimum_smoothing=1e-9"
            )

        def input_speed(ga: Tensor) -> Tensor:  # sup |g_i u| over the input set (+ errors)
            out = sys.input_set.dual_norm(ga, u_max)
            if sat is not None:  # the executed command lies in the ball of radius rho
                out = torch.maximum(out, ga.norm(dim=-1) * sat.to(out)[:, None])
            if push is not None:
                out = out + ga.norm(dim=-1) * push.to(out)[:, None]
            return out

        # a state-independent g (docking, inspection: a constant pattern over the mass)
        # gives the same input term for every box: once, not per iteration
        g_speed = None if g_da else input_speed(g_abs)

        def speed(r: Tensor) -> Tensor:
            a = fg.abs(monomial_weights(w0 + r, basis, fg.size)) if fg is not None else None
            fa = a[:, :n] if f_da else f_abs
            out = input_speed(a[:, -n * m :].reshape(B, n, m)) if g_da else g_speed
            return fa + out if drift is None else fa + out + drift

        # ---- 1. the reachable box, closed self-consistently
        r = (1.0 + self.growth) * T * speed(torch.zeros_like(xs))  # point bound at x_k
        closed = torch.zeros(B, dtype=torch.bool, device=dev)
        iters = torch.zeros(B, dtype=torch.int64, device=dev)
        s = torch.zeros_like(r)
        for _ in range(self.max_iter):  # a few iterations, never a loop over envs
            s_new = speed(r)
            reach = T * s_new
            now = (reach <= r).all(-1) & torch.isfinite(reach).all(-1) & ~closed
            s = torch.where(now[:, None], s_new, s)
            iters = iters + (~closed).to(torch.int64)
            closed = closed | now
            r = torch.where(closed[:, None], r, torch.maximum(r, (1.0 + self.growth) * reach))
            # on CPU the check is free; on accelerators run all iterations without a sync
            if dev.type == "cpu" and not torch.compiler.is_exporting() and bool(closed.all()):
                break
        s = torch.where(closed[:, None], s, speed(r))  # where not closed: at the last iterate
        half = w0 + torch.where(torch.isfinite(r), r, torch.zeros_like(r))
        # every bound below reads monomials up to degree K - 1 at most (an infimum's
        # argument at the lowest level): the weights of that prefix serve them all
        w = monomial_weights(half, basis, prefix_size(basis, K - 1))

        # ---- the hierarchy over the box, each smoothed infimum sized from the box
        def eps_rule(j: int):
            floor = self.smoothing[j]
            if floor is None:
                return lambda i, Lg: None

            def rule(i: int, Lg: DA) -> Tensor:
                lo, hi = BoxBounds(_upto(Lg, K - i - 1), basis, K - i - 1)(w)  # (B, m)
                return _smoothing_for_box(Lg.const, lo, hi, floor, self.convergence, sys.input_set)

            return rule

        drift_eps: list[list[Tensor]] = [[] for _ in range(sys.n_barriers)]

        def drift_rule(j: int):
            floor = self.smoothing[j]

            def rule(i: int, grad: DA) -> Tensor:  # the roots of |d b_i / dx_J|, per component
                lo, hi = BoxBounds(_upto(grad, K - i - 1), basis, K - i - 1)(w)
                eps = _smoothing_for_box(grad.const, lo, hi, floor, self.convergence, Box())
                drift_eps[j].append(eps)
                return eps

            return rule

        tay = iccbf_hierarchy_da(
            sys, X, params, thetas, eps=eps_rule, fg=(f_dyn, g_dyn), drift=drift,
            drift_eps=None if drift is None else drift_rule,
        )  # fmt: skip

        # ---- 2. gradient bounds over the box and the smoothness of the exact infima:
        # [grad L_f b_N, grad L_g b_N, grad b_N, L_g b_i of each exact infimum] per barrier
        # (then sup |L_g b_N| for the robust margin), each to the degree it is exact to
        nb = sys.n_barriers
        # (role, polynomial count, the degree it is exact to, the DAs): "grad" and "b" are
        # bounded through their gradients, "inf" (an exact infimum's L_g b_i: its zeros
        # are checked too) and "rob" as they are
        parts = []
        for j, N in enumerate(tay.orders):
            parts.append(("grad", (1 + m) * n, K - N - 2, (tay.Lf_bN[j], tay.Lg_bN[j])))
            parts.append(("b", n, K - N - 1, (tay.values[j][-1],)))
            parts += [("inf", m, K - i - 1, (Lg,)) for i, Lg, e in tay.Lg_levels[j] if e is None]
        if rob is not None:  # |L_g b_N| over the box, for the input error's term
            parts += [("rob", m, K - N - 1, (tay.Lg_bN[j],)) for j, N in enumerate(tay.orders)]
        # each polynomial is used up to the degree it is exact to, and the graded basis up
        # to a degree is a prefix: the polynomials of one exact degree are bounded together
        # on that prefix (a few dozen monomials, not the DA's hundreds), and the gradients
        # are computed on it only
        mag, smooth = [None] * len(parts), torch.ones(B, dtype=torch.bool, device=dev)
        common = prefix_size(basis, max(p[2] for p in parts))
        for e in sorted({p[2] for p in parts}):
            group = [i for i, p in enumerate(parts) if p[2] == e]
            size = prefix_size(basis, e)
            coeffs = []
            for i in group:
                role, _, _, das = parts[i]
                for v in das:
                    c = _gradient_upto(v, size) if role in ("grad", "b") else _upto(v, e)
                    coeffs.append(_fit(c, size).reshape(B, -1, size))
            bounds = BoxBounds(torch.cat(coeffs, 1), basis, e)
            glo, ghi = bounds(w)
            k = 0
            for i in group:
                role, cnt, _, das = parts[i]
                lo, hi = glo[:, k : k + cnt], ghi[:, k : k + cnt]
                mag[i] = torch.maximum(lo.abs(), hi.abs())
                if role == "inf":  # an identically zero L_g b_i is smooth; a non-finite
                    # coefficient up to the largest exact degree is not zero
                    c = _fit(_upto(das[0], e), common).reshape(B, cnt, common)
                    zero = (c * (basis.degrees[:common] <= e).to(_F64) == 0).all(-1)
                    smooth &= sys.input_set.infimum_is_smooth(lo, hi, zero)
                k += cnt
        of = {role: [mag[i] for i, p in enumerate(parts) if p[0] == role] for role in
              ("grad", "b", "rob")}  # fmt: skip
        lip_f = torch.stack([g[:, :n] for g in of["grad"]], 1)  # (B, nb, n)
        lip_g = torch.stack(
            [
                sys.input_set.dual_norm(g[:, n:].reshape(B, m, n).transpose(1, 2), u_max)
                for g in of["grad"]
            ],
            1,
        )  # (B, nb, n): the input set's dual norm of each row of (B, n, m)
        lip_b = torch.stack(of["b"], 1)

        # ---- 3. the margin
        theta_N = theta_N.to(_F64).reshape(B, nb)
        rate = lip_f + lip_g + theta_N.unsqueeze(-1) * lip_b  # (B, nb, n)
        if rob is None:
            nu = (rate * r.unsqueeze(1)).sum(-1)
        else:
            nu = (rate * (w0 + r).unsqueeze(1)).sum(-1)
            Lg_sup = torch.stack(of["rob"], 1).norm(dim=-1)  # (B, nb): sup ||L_g b_N||_2
            nu = nu + Lg_sup * rob.input_error(sys.input_set, u_max, m).unsqueeze(-1)
            if drift is not None:  # the model error's push on b_N: sup |d b_N / dx_i| drift_i
                nu = nu + (lip_b * drift.unsqueeze(1)).sum(-1)

        status = torch.full((B,), int(MarginStatus.OK), dtype=torch.int64, device=dev)
        # the most telling cause wins: a non-smooth infimum shows as NaN coefficients too
        status = torch.where(torch.isfinite(nu).all(-1), status, int(MarginStatus.NONFINITE))
        status = torch.where(smooth, status, int(MarginStatus.NONSMOOTH))
        status = torch.where(closed, status, int(MarginStatus.STEP_TOO_LONG))
        status = torch.where(finite_in, status, int(MarginStatus.NONFINITE))
        ok = status == MarginStatus.OK
        nu = torch.where(ok[:, None], nu, torch.full_like(nu, float("inf")))
        return MarginResult(
            nu=nu,
            status=status,
            radius=r,
            speed=s,
            iterations=iters,
            lip_Lf=lip_f,
            lip_Lg=lip_g,
            lip_b=lip_b,
            hierarchy=_hierarchy_at_centre(tay, finite_in),
            smoothing=[[e for _, _, e in lv] for lv in tay.Lg_levels],
            drift_smoothing=None if drift is None else drift_eps,
        )

    def within(self, prev: MarginResult, theta_N: Tensor, sample_time: float | Tensor,
               uncertainty: Uncertainty | None = None) -> MarginResult:  # fmt: skip
        """The margin at `prev`'s own state for a shorter period `sample_time`, from
        `prev`'s bounds (an expansion for a window of several periods, its first period).

        The sub-box `x_k +- rho`, `rho = (1 + γ) T S`, with `S` the speed bound over
        `prev`'s box, lies inside that box wherever `T` is at most `prev`'s period, so
        `prev`'s gradient bounds hold over it; `nu = sum_i rate_i rho_i`. Values,
        smoothing and status are `prev`'s.
        """
        if uncertainty is not None:
            raise ValueError("a reused expansion covers the paper's margin only (robust=None)")
        B = prev.nu.shape[0]
        nu, rho = self._nu_in(prev, theta_N, sample_time, B)
        return replace(prev, nu=torch.where(prev.ok[:, None], nu, torch.full_like(nu, float("inf"))),
                       radius=rho, reused=prev.ok.clone())  # fmt: skip

    def _nu_in(self, prev: MarginResult, theta_N: Tensor, sample_time, B: int):
        """`(nu, rho)`: the margin over the sub-box of one period inside `prev`'s box."""
        T = torch.as_tensor(sample_time, dtype=_F64, device=prev.speed.device)
        T = T.expand(B).unsqueeze(-1)
        rho = (1.0 + self.growth) * T * prev.speed  # (B, n)
        theta_N = theta_N.to(_F64).reshape(B, -1)
        rate = prev.lip_Lf + prev.lip_Lg + theta_N.unsqueeze(-1) * prev.lip_b
        return (rate * rho.unsqueeze(1)).sum(-1), rho

    def reuse(
        self,
        prev: MarginResult,
        x_prev: Tensor,
        x: Tensor,
        params: Mapping[str, Tensor],
        thetas: Sequence[Tensor],
        theta_N: Tensor,
        sample_time: float | Tensor,
        params_prev: Mapping[str, Tensor] | None = None,
    ) -> MarginResult:
        r"""The margin at a later state `x` for one period, from the expansion `prev` made
        at `x_prev` for a window of several periods (`filter.margin_reuse`).

        *Why it is sound.* `prev` bounds, over its box $R = x_{prev} \pm r$, the speed
        ($S$) and the gradients of $L_f b_N$, $L_g b_N$ and $b_N$ (the rates). Where the
        sub-box $R' = x \pm \rho$, $\rho = (1 + \gamma) T S$, lies inside $R$, every
        solution from $x$ with $u \in U$ stays in $R'$ for $T$ (the speed over $R'$ is
        at most $S$, so the first-exit argument of the module doc applies), and the
        rates bound the gradients over $R'$ (a supremum over a larger set): the module
        doc's margin with $R'$'s radius, $\nu = \sum_i \mathrm{rate}_i \rho_i$, is
        sound. The QP row's values are the hierarchy at $x$ with `prev`'s smoothing
        (the same function whose gradients `prev` bounded), from a DA expansion of the
        lowest order that gives them (`N + 1`, no bounds): much cheaper than a margin's.
        Environments where $R'$ leaves $R$ (a fresh noisy measurement, the window's
        end), or where `prev` was not certified, get a margin of their own at `x`
        (`reused` is `False` there).

        Args:
            prev: the window's expansion (this object's `__call__` at `x_prev`, for a
                period at least `sample_time`), for the same batch.
            x_prev: `(B, n)` the state `prev` was expanded at.
            x: `(B, n)` the state now.
            params, thetas, theta_N: as in `__call__`, the same gains as `prev`'s (held
                over the window).
            sample_time: `T` of this period (s).
            params_prev: the parameters `prev` was expanded with, where they may have
                changed since (a parameter the filter is told late): environments whose
                parameters differ get a margin of their own. `None`: unchanged.

        Returns:
            A `MarginResult` (`iterations` 0 where reused).
        """
        sys = self.system
        B, n = x.shape
        x = x.to(_F64)
        if prev.nu.shape[0] != B or tuple(x_prev.shape) != (B, n):
            raise ValueError(
                f"reuse: the expansion is for {prev.nu.shape[0]} envs at a state of shape "
                f"{tuple(x_prev.shape)}, got a state of shape {(B, n)}"
            )
        nu, rho = self._nu_in(prev, theta_N, sample_time, B)
        inside = prev.ok & torch.isfinite(x).all(-1) & torch.isfinite(rho).all(-1)
        inside &= ((x - x_prev.to(_F64)).abs() + rho <= prev.radius).all(-1)
        for k, v in (params_prev or {}).items():  # the expansion's model must still hold
            inside &= (params[k] == v).reshape(B, -1).all(-1)
        # the values at x with the window's smoothing: a DA of the order they need
        xs = torch.where(inside[:, None], x, torch.zeros_like(x))
        low = max(self.orders, default=0) + 1  # the order the values need
        X = ops.expand_state(xs, low, compact=self._compact_on(xs, low))
        tay = iccbf_hierarchy_da(sys, X, params, thetas, eps=prev.smoothing)
        out = MarginResult(
            nu=torch.where(inside[:, None], nu, torch.full_like(nu, float("inf"))),
            status=torch.where(inside, prev.status, int(MarginStatus.NONFINITE)),
            radius=rho,
            speed=prev.speed,
            iterations=torch.zeros(B, dtype=torch.int64, device=x.device),
            lip_Lf=prev.lip_Lf,
            lip_Lg=prev.lip_Lg,
            lip_b=prev.lip_b,
            hierarchy=_hierarchy_at_centre(tay, inside),
            smoothing=prev.smoothing,
            reused=inside,
        )
        if bool(inside.all()):
            return out
        idx = torch.nonzero(~inside).flatten()
        own = self(
            x[idx],
            {k: v[idx] for k, v in params.items()},
            [t[idx] for t in thetas],
            theta_N.reshape(B, -1)[idx],
            torch.as_tensor(sample_time, dtype=_F64, device=x.device).expand(B)[idx],
        )
        return _scatter(out, own, idx, B)


def _scatter(dst, src, idx: Tensor, B: int):
    """`dst` with the environments `idx` replaced by `src`'s (tensors, lists and
    dataclasses of them; a batch-free entry or `None` is kept)."""
    if isinstance(dst, Tensor):
        if dst.ndim == 0 or dst.shape[0] != B or not isinstance(src, Tensor):
            return dst
        out = dst.clone()
        out[idx] = src.to(out.dtype)
        return out
    if isinstance(dst, list):
        return [_scatter(d, s, idx, B) for d, s in zip(dst, src, strict=True)]
    if isinstance(dst, MarginResult | ICCBFResult):
        return replace(dst, **{f.name: _scatter(getattr(dst, f.name), getattr(src, f.name),
                                                idx, B) for f in fields(dst)})  # fmt: skip
    return dst


def _hierarchy_at_centre(tay, finite: Tensor) -> ICCBFResult:
    """The DA's constant parts as an `ICCBFResult`; NaN for environments with non-finite
    inputs (their state was replaced by zeros for the expansion)."""

    def c(v: DA, lead: Tensor) -> Tensor:
        val = v.const
        mask = lead.reshape(-1, *([1] * (val.ndim - 1)))
        return torch.where(mask, val, torch.full_like(val, float("nan")))

    return ICCBFResult(
        values=[torch.stack([c(v, finite) for v in lv], -1) for lv in tay.values],
        b_N=torch.stack([c(lv[-1], finite) for lv in tay.values], -1),
        Lf_bN=torch.stack([c(v, finite) for v in tay.Lf_bN], -1),
        Lg_bN=torch.stack([c(v, finite) for v in tay.Lg_bN], -2),
    )


def smoothing_floors(
    system: ControlAffineSystem, smoothing: float | Sequence[float | None] | None
) -> list[float | None]:
    """Per-barrier floors of the smooth infimum from a number, a list or `None`.

    `None` or `0` selects the exact infimum for that barrier.
    """
    nb = system.n_barriers
    if smoothing is None or isinstance(smoothing, int | float):
        vals = [smoothing] * nb
    else:
        vals = list(smoothing)
    if len(vals) != nb:
        raise ValueError(
            f"{system.name}: smoothing needs one value per barrier {system.barrier_names} "
            f"(or one number for all), got {smoothing}"
        )
    out = []
    for v in vals:
        if v is None or float(v) == 0.0:
            out.append(None)
        elif not float(v) > 0 or not torch.isfinite(torch.tensor(float(v))):
            raise ValueError(f"smoothing must be >= 0 and finite, got {v}")
        else:
            out.append(float(v))
    return out


def _smoothing_for_box(
    v0: Tensor, lo: Tensor, hi: Tensor, floor: float, rho: float, input_set: InputSet
) -> Tensor:
    r"""$\varepsilon_k$ of one smoothed infimum: `(B, m)` (box) or `(B,)` (ball).

    With $s$ each square under the smooth infimum's roots (`InputSet.smooth_groups`:
    $\|L_g b_i\|^2$ for a ball, $(L_g b_i)_j^2$ for a box), $s_0$ its value at $x_k$ and
    $[s_{lo}, s_{hi}]$ its range over the box (from the bounds `lo, hi` of $L_g b_i$),
    the Taylor series of $\sqrt{s + \varepsilon^2}$ at $s_0 + \varepsilon^2$ converges over
    the box with ratio $\rho$ when $\max(s_{hi} - s_0, s_0 - s_{lo}) \le
    \rho (s_0 + \varepsilon^2)$: $\varepsilon^2 \ge \delta / \rho - s_0$.
    """
    straddle = (lo <= 0) & (hi >= 0)
    sq_lo = torch.where(straddle, torch.zeros_like(lo), torch.minimum(lo * lo, hi * hi))
    sq_hi = torch.maximum(lo * lo, hi * hi)
    s0 = v0 * v0
    group = input_set.smooth_groups  # one root per component (box), of the sum (ball)
    sq_lo, sq_hi, s0 = group(sq_lo), group(sq_hi), group(s0)
    delta = torch.maximum(sq_hi - s0, s0 - sq_lo).clamp(min=0.0)
    need = (delta / rho - s0).clamp(min=0.0)
    eps = torch.sqrt(torch.clamp(need, min=floor * floor))
    return torch.where(torch.isfinite(eps), eps, torch.full_like(eps, floor))
