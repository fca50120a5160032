r"""The input-constrained CBF (ICCBF) recursion, batched and generic.

Starting from $b_0 = h$, each barrier's hierarchy is

$$
b_{i+1}(x) = \inf_{u \in U} \big[ L_f b_i(x) + L_g b_i(x)\, u \big] + \theta_i\, b_i(x),
\qquad i = 0, \dots, N - 1,
$$

with linear class-K functions $\alpha_i(s) = \theta_i s$ whose gains the policy
chooses. The infimum is the input set's own
([`InputSet.infimum`][safe_metarl.maths.sets.InputSet.infimum], minus its support function):

* box $|u_j| \le \bar u_j$: $\inf_u L_g b\, u = -\sum_j \bar u_j |(L_g b)_j|$;
* 2-norm ball $\|u\|_2 \le \bar u$: $\inf_u L_g b\, u = -\bar u \|L_g b\|_2$;

where it can vanish, its smooth lower bound ($\sqrt{a^2 + \varepsilon^2}$ in place of
$|a|$: an inner safe set inside the exact one, see `docs/concepts.md`, "The smooth
infimum").

The final condition the QP enforces is $L_f b_N + L_g b_N u + \theta_N b_N \ge \nu$.

One recursion (`_recursion`), two ways to differentiate, both over the system's own
`f`, `g` and `barriers` (written once, see [`safe_metarl.systems.base`][safe_metarl.systems.base]):

* [`iccbf_hierarchy`][safe_metarl.safety.iccbf.iccbf_hierarchy]: values at points, Lie derivatives by autograd (environments
  are independent, so the gradient of the batch sum is every environment's gradient);
* [`iccbf_hierarchy_da`][safe_metarl.safety.iccbf.iccbf_hierarchy_da]: Taylor polynomials over a box, on a DA state
  $x = x_k + r \odot \delta x$, derivatives by DA `deriv` times $1/r_i$. The
  infimum's $|L_g b|$ is the branch of the constant part's sign (DACE's `abs`) and
  the 2-norm is `sqrt` of the sum of squares: Taylor models only where $L_g b_i$
  keeps its sign (box) or stays non-zero (ball) over the box, which
  `safe_metarl.safety.margin` checks.

DA order. Each derivative costs one degree of exactness: with a DA of order $K$,
$b_i$ is exact to degree $K - i$, $L_f b_N$ and $L_g b_N$ to
$K - N - 1$, and their gradients to $K - N - 2$ (coefficients above that degree
are incomplete and must not be used). So the values of $b_N, L_f b_N, L_g b_N$ need
$K \ge N + 1$, their gradients at the centre $K \ge N + 2$, and a gradient
polynomial of degree $q$ over the box (what the margin bounds) $K = N + 2 + q$
([`da_order`][safe_metarl.safety.iccbf.da_order]).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from safe_metarl.maths.da import DA, DABasis, gradient_compact, truncate_compact
from safe_metarl.maths.sets import Box, InputSet
from safe_metarl.systems import ops
from safe_metarl.systems.base import ControlAffineSystem


@dataclass
class ICCBFResult:
    """Outputs of [`iccbf_hierarchy`][safe_metarl.safety.iccbf.iccbf_hierarchy] (float64; detached unless `differentiable`).

    Attributes:
        values: per barrier `j` a `(B, N_j + 1)` tensor of `b_0 .. b_{N_j}`.
        b_N: `(B, n_barriers)` last function of each hierarchy.
        Lf_bN: `(B, n_barriers)`.
        Lg_bN: `(B, n_barriers, m)`.
    """

    values: list[Tensor]
    b_N: Tensor
    Lf_bN: Tensor
    Lg_bN: Tensor

    def flat_values(self) -> Tensor:
        """All hierarchy values concatenated: `(B, sum_j (N_j + 1))`."""
        return torch.cat(self.values, dim=-1)


@dataclass
class ICCBFTaylor:
    """Outputs of [`iccbf_hierarchy_da`][safe_metarl.safety.iccbf.iccbf_hierarchy_da]: DA polynomials in the box variables `dx`.

    Attributes:
        values: per barrier `j` the DA `b_0 .. b_{N_j}`, each of batch `(B,)`.
        Lf_bN: per barrier a DA of batch `(B,)`.
        Lg_bN: per barrier a DA of batch `(B, m)`.
        Lg_levels: per barrier `[(i, L_g b_i, eps_i)]` for the levels `i < N_j` with an
            infimum (`i >= r_j - 1`; `L_g b_i` a DA `(B, m)`, `eps_i` its smoothing
            or `None`): the arguments of the infima, whose sign (box) or non-vanishing
            (ball) over the box keeps an exact infimum smooth.
        f: the drift on the expansion, `(B, n)` (DA, or a tensor if state-independent).
        g: the input matrix, `(B, n, m)` (DA or tensor).
        orders: `N_j` per barrier.
    """

    values: list[list[DA]]
    Lf_bN: list[DA]
    Lg_bN: list[DA]
    Lg_levels: list[list[tuple[int, DA, object]]]
    f: DA | Tensor
    g: DA | Tensor
    orders: list[int]

    @property
    def order(self) -> int:
        """The DA's truncation order `K`."""
        return self.values[0][0].order

    def exact_degree(self, derivatives: int) -> int:
        """Degree up to which a quantity built with `derivatives` derivatives is exact."""
        return self.order - derivatives


def da_order(max_recursion: int, gradient_degree: int = 1) -> int:
    """DA order for gradients of `L_f b_N, L_g b_N` exact to `gradient_degree` (see module).

    Args:
        max_recursion: the largest `N_j`.
        gradient_degree: `q`; 0 gives the gradients at the centre only.

    Returns:
        `K = N + 2 + q`.
    """
    if max_recursion < 0 or gradient_degree < 0:
        raise ValueError(
            f"need max_recursion >= 0 and gradient_degree >= 0, got {max_recursion}, "
            f"{gradient_degree}"
        )
    return max_recursion + 2 + gradient_degree


#: ``lie(b, last, with_g) -> (L_f b, L_g b)``: one differentiation backend (`L_g b` is
#: `None` unless `with_g`).
LieFn = Callable[[object, bool, bool], tuple[object, object]]
#: ``eps_fn(level, L_g b_level) -> eps or None``: the smoothing of one level's infimum.
EpsFn = Callable[[int, object], object]


def _recursion(
    b0,
    theta: Tensor,
    lie: LieFn,
    u_max: Tensor,
    input_set: InputSet,
    first_input: int,
    eps_fn: EpsFn,
    disturbance: Callable[[int, object], object] | None = None,
):
    """One barrier's hierarchy with either backend.

    Args:
        b0: `h_j` (`(B,)` tensor or DA).
        theta: `(B, N)` recursion gains.
        lie: the differentiation backend.
        u_max, input_set: the input set.
        first_input: the first level whose `L_g b_i` is not identically zero
            (relative degree - 1); the infima of the levels below are exactly zero and
            skipped.
        eps_fn: the smoothing of each level's infimum (`None`: exact).
        disturbance: `disturbance(i, b_i)`, a lower bound of the worst case of a bounded
            model error of the state's derivative on `b_i` (added to `b_{i+1}` at every
            level, see `iccbf_hierarchy_da`'s `drift`); `None`: no model error.

    Returns:
        `([b_0 .. b_N], L_f b_N, L_g b_N, [(i, L_g b_i, eps_i) for the levels with an
        infimum])`.
    """
    order = theta.shape[-1]
    b, level, lg_levels = b0, [b0], []
    for i in range(order + 1):
        last = i == order
        # L_g b_i is read at the last level and by the levels with an infimum only
        Lf, Lg = lie(b, last, last or i >= first_input)
        if last:
            break
        worst = None if disturbance is None else disturbance(i, b)
        if isinstance(Lf, DA):  # the DA backend lowers the order by one per level
            b = truncate_da(b, Lf.order)
        b_next = Lf + theta[:, i] * b
        if i >= first_input:
            eps = eps_fn(i, Lg)
            lg_levels.append((i, Lg, eps))
            b_next = b_next + input_set.infimum(Lg, u_max, eps)
        if worst is not None:
            b_next = b_next + worst
        b = b_next
        level.append(b)
    return level, Lf, Lg, lg_levels


def _fixed_eps(eps, j: int, first_input: int) -> EpsFn:
    """The smoothing of barrier `j` from a per-barrier spec (`None`: exact everywhere).

    `eps[j]` is `None`/`0` (exact), a number or tensor (every level), or a list with
    one entry per level that has an infimum (levels `first_input, first_input + 1, ...`).
    """
    e = None if eps is None else eps[j]
    if isinstance(e, list | tuple):
        per_level = [_one_eps(v) for v in e]
        return lambda i, Lg: per_level[i - first_input]
    e = _one_eps(e)
    return lambda i, Lg: e


def _one_eps(e):
    if e is None or isinstance(e, Tensor):
        return e
    return None if float(e) == 0.0 else float(e)


def _check_gains(system: ControlAffineSystem, thetas: Sequence[Tensor]) -> None:
    if len(thetas) != system.n_barriers:
        raise ValueError(
            f"{system.name}: got gains for {len(thetas)} barriers, expected {system.n_barriers}"
        )


def iccbf_hierarchy(
    system: ControlAffineSystem,
    x: Tensor,
    params: Mapping[str, Tensor],
    thetas: Sequence[Tensor],
    differentiable: bool = False,
    eps: Sequence[float | Tensor | None] | None = None,
) -> ICCBFResult:
    """Build `b_0 .. b_N` for every barrier and the Lie derivatives of `b_N` (autograd).

    Args:
        system: the control-affine system.
        x: `(B, n)` float64 state (the measured state in the filter).
        params: physical parameters, each `(B,)`.
        thetas: per barrier `j` a `(B, N_j)` tensor of the gains `θ_0 .. θ_{N_j - 1}`
            used inside the recursion (`N_j = 0` gives a plain CBF).
        differentiable: keep the graph to `x` (which must require grad) so that the
            outputs can be differentiated again (tests, sensitivity studies).
        eps: per barrier the smoothing $\\varepsilon$ of its infima
            ([`InputSet.infimum`][safe_metarl.maths.sets.InputSet.infimum]): `None`
            or `0` for the exact infimum, a number, or a tensor; `None`: all exact.

    Returns:
        An [`ICCBFResult`][safe_metarl.safety.iccbf.ICCBFResult].

    Examples:
        >>> import torch
        >>> from safe_metarl.systems.cruise import CruiseControl
        >>> sys = CruiseControl()
        >>> x = torch.tensor([[100.0, 20.0]], dtype=torch.float64)
        >>> r = iccbf_hierarchy(sys, x, sys.nominal_params(1), [torch.tensor([[4.0, 7.0]])])
        >>> r.values[0].shape, r.Lg_bN.shape
        (torch.Size([1, 3]), torch.Size([1, 1, 1]))
    """
    _check_gains(system, thetas)
    rd = system.barrier_relative_degrees()
    u_max = system.u_max(params)
    out = (lambda t: t) if differentiable else (lambda t: t.detach())
    with torch.enable_grad():
        xg = x if differentiable else x.detach().requires_grad_(True)
        f = system.f(xg, params)  # (B, n)
        g = system.g(xg, params)  # (B, n, m)
        h = system.barriers(xg, params)  # (B, n_barriers)

        def lie(b, last, with_g):
            # create_graph below the top level: b_{i+1} is differentiated again
            # retain_graph: f, g and h are shared by every barrier of the system
            (grad,) = torch.autograd.grad(
                b.sum(), xg, create_graph=differentiable or not last, retain_graph=True
            )
            Lg = (grad.unsqueeze(-1) * g).sum(-2) if with_g else None
            return (grad * f).sum(-1), Lg

        values, b_N, Lf_N, Lg_N = [], [], [], []
        for j, theta in enumerate(thetas):
            level, Lf, Lg, _ = _recursion(
                h[:, j],
                theta.to(x.dtype),
                lie,
                u_max,
                system.input_set,
                rd[j] - 1,
                _fixed_eps(eps, j, rd[j] - 1),
            )
            values.append(torch.stack([out(v) for v in level], dim=-1))
            b_N.append(out(level[-1]))
            Lf_N.append(out(Lf))
            Lg_N.append(out(Lg))
    return ICCBFResult(
        values=values,
        b_N=torch.stack(b_N, dim=-1),
        Lf_bN=torch.stack(Lf_N, dim=-1),
        Lg_bN=torch.stack(Lg_N, dim=-2),
    )


def gradient_da(b: DA, inv_scale: Tensor | None = None, order: int | None = None) -> DA:
    """`∇_x b` of a DA `b` (batch `S`) as a DA of batch `(*S, n)`.

    Args:
        b: a DA in the box variables `dx`.
        inv_scale: `1 / r` broadcastable to `(*S, n)` for `x = x_k + r dx`;
            `None` when `dx` is in physical units (`r = 1`).
        order: the gradient in the basis of this truncation order (`< b.order`: the
            graded basis of a lower order is a prefix, and only that prefix is computed;
            equal to `truncate_da(gradient_da(b), order)` bit for bit). Default: `b`'s.
    """
    basis = b.basis
    if order is not None and order < basis.order:
        basis = DABasis.get(order, b.nvars, b.basis.device)
    if b.support is not None:
        return gradient_compact(b, basis.size, basis, inv_scale)
    coeffs = b.gradient_coeffs(basis.size)
    if inv_scale is not None:
        coeffs = coeffs * inv_scale.unsqueeze(-1)
    return DA(coeffs, basis)


def truncate_da(v, order: int):
    """`v` in the basis of truncation order `order` (`<=` its own; a tensor passes).

    The graded basis of a lower order is a prefix of the higher one, so this is a slice.
    """
    if not isinstance(v, DA) or v.order <= order:
        return v
    basis = DABasis.get(order, v.nvars, v.basis.device)
    if v.support is not None:
        return truncate_compact(v, basis)
    return DA(v.coeffs[..., : basis.size], basis)


def iccbf_hierarchy_da(
    system: ControlAffineSystem,
    x: DA,
    params: Mapping[str, Tensor],
    thetas: Sequence[Tensor],
    scale: Tensor | None = None,
    eps: Sequence[float | Tensor | None] | Callable[[int], EpsFn] | None = None,
    fg: tuple | None = None,
    drift: Tensor | None = None,
    drift_eps: Callable[[int], EpsFn] | None = None,
) -> ICCBFTaylor:
    """The ICCBF hierarchy as Taylor polynomials over a box (see the module doc).

    Args:
        system: the control-affine system.
        x: DA state of batch `(B, n)`, `x = x_k + scale * dx`
            (`safe_metarl.systems.ops.expand_state`), of order `K >= N + 1`.
        params: physical parameters, each `(B,)`.
        thetas: per barrier a `(B, N_j)` tensor of recursion gains.
        scale: `(B, n)` or `(n,)` half-widths `r` of the expansion (`None`: 1). Only
            used to turn `d/d(dx_i)` into `d/dx_i`; must be non-zero.
        eps: the smoothing of the infima: per barrier as in `iccbf_hierarchy`, or a
            callable `eps(j) -> eps_fn` giving barrier `j` a rule
            `eps_fn(level, L_g b_level) -> eps` that may look at the DA of `L_g b_i`
            (the time-sampled margin sizes $\\varepsilon$ from the reachable box this way).
        fg: `(f, g)` already evaluated on `x` (saves recomputing them).
        drift: `(B, n)` bounds $\\bar\\delta_i \\ge 0$ of a model error of the state's
            derivative, $|\\dot x_i - (f_i + g_i u)| \\le \\bar\\delta_i$ (the robust
            margin's `Uncertainty.drift`: a parameter the filter is told late). Every level
            then subtracts its worst case, smoothed,
            $b_{i+1} \\mathrel{-}= \\sum_{i': \\bar\\delta_{i'} > 0} \\bar\\delta_{i'}
            \\sqrt{(\\partial_{i'} b_i)^2 + \\varepsilon_{i'}^2}$, so that
            $b_{i+1} \\ge 0$ gives $\\dot b_i \\ge -\\theta_i b_i$ under the error too.
            `None`: no model error (the hierarchy is unchanged).
        drift_eps: per barrier a rule `rule(level, d b_level / dx_J) -> eps` for those
            roots (the margin sizes them from the box); required with `drift`.

    Returns:
        An [`ICCBFTaylor`][safe_metarl.safety.iccbf.ICCBFTaylor]; its constant parts equal [`iccbf_hierarchy`][safe_metarl.safety.iccbf.iccbf_hierarchy] at `x_k`
        and its linear parts the gradients times `scale`.

    Examples:
        >>> import torch
        >>> from safe_metarl.systems import ops
        >>> from safe_metarl.systems.cruise import CruiseControl
        >>> sys = CruiseControl()
        >>> xk = torch.tensor([[100.0, 20.0]], dtype=torch.float64)
        >>> th = [torch.tensor([[4.0, 7.0]], dtype=torch.float64)]
        >>> t = iccbf_hierarchy_da(sys, ops.expand_state(xk, order=3), sys.nominal_params(1), th)
        >>> r = iccbf_hierarchy(sys, xk, sys.nominal_params(1), th)
        >>> first_barrier = t.values[0]
        >>> last = first_barrier[-1]
        >>> bool(torch.allclose(last.const, r.b_N[:, 0]))
        True
    """
    _check_gains(system, thetas)
    if not isinstance(x, DA):
        raise TypeError(f"x must be a DA state (ops.expand_state), got {type(x).__name__}")
    need = max((int(t.shape[-1]) for t in thetas), default=0) + 1
    if x.order < need:
        raise ValueError(
            f"DA order {x.order} too low for ICCBF order {need - 1}: L_f b_N needs >= {need}"
        )
    rd = system.barrier_relative_degrees()
    u_max = system.u_max(params)
    inv_scale = None if scale is None else 1.0 / torch.as_tensor(scale, dtype=torch.float64)
    f, g = (system.f(x, params), system.g(x, params)) if fg is None else fg
    h = system.barriers(x, params)
    eps_rule = eps if callable(eps) else (lambda j: _fixed_eps(eps, j, rd[j] - 1))

    def lie(b, last, with_g):
        # b is exact to its own order; its derivatives to one less: compute them in the
        # smaller basis (a prefix of the larger one), which is most of the DA's saving
        d = max(1, b.order - 1)
        grad = gradient_da(b, inv_scale, d)  # (B, n), computed in the smaller basis only
        Lf = ops.sum(grad * truncate_da(f, d), -1)
        return Lf, ops.sum(grad[..., None] * truncate_da(g, d), -2) if with_g else None

    disturbances = [None] * len(thetas)
    if drift is not None:
        if drift_eps is None:
            raise ValueError("drift needs drift_eps: the smoothing rule of its roots")
        drift = torch.as_tensor(drift, dtype=torch.float64).expand(*x.shape)
        # the components with an error somewhere in the batch (a data-dependent set)
        comps = [i for i in range(x.shape[-1]) if bool((drift[..., i] > 0).any())]
        if comps:
            bound = drift[..., comps]
            disturbances = [_drift_term(comps, bound, inv_scale, drift_eps(j)) for j in
                            range(len(thetas))]  # fmt: skip

    values, Lf_N, Lg_N, lg_levels = [], [], [], []
    for j, theta in enumerate(thetas):
        level, Lf, Lg, lgs = _recursion(
            h[..., j],
            theta.to(torch.float64),
            lie,
            u_max,
            system.input_set,
            rd[j] - 1,
            eps_rule(j),
            disturbances[j],
        )
        values.append(level)
        Lf_N.append(Lf)
        Lg_N.append(Lg)
        lg_levels.append(lgs)
    return ICCBFTaylor(
        values=values,
        Lf_bN=Lf_N,
        Lg_bN=Lg_N,
        Lg_levels=lg_levels,
        f=f,
        g=g,
        orders=[int(t.shape[-1]) for t in thetas],
    )


def _drift_term(comps: list[int], bound: Tensor, inv_scale: Tensor | None, rule: EpsFn):
    """`term(i, b_i)`: the smoothed worst case $-\\sum_{i'} \\bar\\delta_{i'}
    \\sqrt{(\\partial_{i'} b_i)^2 + \\varepsilon_{i'}^2}$ over the components `comps`."""
    box = Box()

    def term(i: int, b):
        d = max(1, b.order - 1)  # the gradient is exact to one degree less, like L_f b_i
        a = gradient_da(b, inv_scale, d)[..., comps]  # (B, |J|), on the smaller basis only
        return box.infimum(a, bound, rule(i, a))

    return term


def clf_lie_derivatives(
    system: ControlAffineSystem, x: Tensor, params: Mapping[str, Tensor]
) -> tuple[Tensor, Tensor, Tensor]:
    """`V`, `Lf V` and `Lg V` of the system's CLF: `(B,)`, `(B,)`, `(B, m)`."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        V = system.clf(xg, params)
        (grad,) = torch.autograd.grad(V.sum(), xg)
        f = system.f(xg, params).detach()
        g = system.g(xg, params).detach()
    LfV = (grad * f).sum(-1)
    LgV = (grad.unsqueeze(-1) * g).sum(-2)
    return V.detach(), LfV, LgV
