r"""A torch-native, loop-free solver for a whole batch of safety QPs: exact active-set enumeration.

This is `qp: enumerate`. The default `qp: batched` (`safe_metarl.safety.qp_active`, a dual
active-set method whose cost follows the active constraints) falls back to it, and hands it
the shapes where it is cheaper (cruise's 8 candidates, docking's ball).

Per environment the QP of [`safe_metarl.safety.qp`][safe_metarl.safety.qp] is

$$
\min_{u,\ \epsilon \ge 0}\ \tfrac12 \|u - u_{\mathrm{nom}}\|^2 + p\, \epsilon^2
\quad \text{s.t.} \quad G u \ge l,\quad a^\top u - \epsilon \le c,\quad u \in U,
$$

with $U$ a box $|u_i| \le \bar u_i$ or a ball $\|u\|_2 \le \bar u$. The
shapes are tiny (`m <= 3` controls, `r <= 3` barrier rows) and the batch is large, so
instead of iterating an interior-point method per environment we enumerate, for every
environment at once, *all* the candidate active sets and solve each one in closed form.

**Eliminating the slack.** For fixed $u$ the best slack is
$\epsilon = \max(0, a^\top u - c)$, so the problem is
$\min_u \tfrac12\|u - u_{\mathrm{nom}}\|^2 + p \max(0, a^\top u - c)^2$ over
$\{G u \ge l\} \cap U$ -- strictly convex with a $C^1$ objective. A *CLF state*
picks one of its two quadratic pieces: "off" ($\epsilon = 0$, objective
$\tfrac12\|u-u_{\mathrm{nom}}\|^2$, feasibility requires $a^\top u \le c$) or
"on" ($\epsilon = a^\top u - c \ge 0$, Hessian $Q = I + 2p\,a a^\top$). At the
optimum the gradients of both pieces agree wherever they meet, so the optimum is the KKT point
of (at least) one piece.

**Candidates.** The linear rows are the `r` barrier rows plus, for a box, the `2m` bound
rows $\pm u_i \ge -\bar u_i$. A candidate is a set $S$ of at most `m` of them
(never both bounds of one coordinate) taken as equalities, a CLF state, and for a ball a
ball state ("off", or "on": $\|u\| = \bar u$, then $|S| \le m - 1$). With rows
normalised to unit length, $u_0 = G_S^\top (G_S G_S^\top)^{-1} l_S$ is the
minimum-norm point of the affine set and $\Pi = I - G_S^\top (G_S G_S^\top)^{-1} G_S$
projects onto its direction space; writing $u = u_0 + w$ with $w = \Pi w$, the
stationarity condition with ball multiplier $\nu$ ($s = 1 + 2\nu$) reads

$$
(s I + \kappa\, \hat a \hat a^\top \|\Pi a\|^2)\, w = g, \qquad
g = \Pi u_{\mathrm{nom}} + \kappa (c - a^\top u_0)\, \Pi a,
$$

with $\kappa = 2p$ for the CLF "on" state (0 for "off") and
$\hat a = \Pi a / \|\Pi a\|$: the identity plus a rank-one term, solved in closed form,
$w = (g - \beta \hat a)/s + \beta \hat a / (s + d)$ with $\beta = g^\top \hat a$,
$d = \kappa \|\Pi a\|^2$. Ball "off" is $s = 1$. Ball "on" needs
$\|w\|^2 = \bar u^2 - \|u_0\|^2 =: \rho^2$ ($u_0 \perp w$), the trust-region
*secular equation* $A/s^2 + \beta^2/(s+d)^2 = \rho^2$ with
$A = \|g - \beta \hat a\|^2$ (computed from $\Pi u_{\mathrm{nom}}$'s component
orthogonal to $\hat a$, never as a difference of squares: $|g|$ can be
$10^4$ times $|w|$). $1/\sqrt{\cdot}$ of its left side is concave and
increasing in $s$ (Moré--Sorensen), so Newton's method started from a lower bound of
the root increases monotonically to it, never overshooting; a few batched iterations reach
machine precision, and $s$ is clamped to $\ge 1$ ($\nu \ge 0$).

**Selection, and why it is exact.** The multipliers of the active rows follow from the
stationarity condition, $\lambda_S = (G_S G_S^\top)^{-1} G_S (\nabla f + (s-1) u) = s\,x_l - x_u + 2p\epsilon\, x_a$ with $x_{l,u,a} = (G_S G_S^\top)^{-1} [l_S, G_S u_{\mathrm{nom}}, G_S a]$ (already solved for $u_0$ and $\Pi$).
A candidate is *primal feasible* if it satisfies every row, the box or ball and its CLF
state's sign condition (relative tolerance), and a *KKT point* if moreover
$\lambda_S \ge 0$. The problem is strictly convex, so its optimum $u^*$ is its
unique KKT point; its active rows carry nonnegative multipliers, and by Carathéodory's theorem
for cones a linearly independent subset of them does too, which is one of the enumerated
sets; for that set (with the CLF state of $u^*$ and its ball state) the closed form above
returns exactly $u^*$. Every primal-feasible candidate is a feasible point, whose
objective is $\ge$ the optimum. So the solver returns the primal-feasible KKT candidate
of least objective (all such candidates are approximate KKT points of a strictly convex
problem, hence within solver tolerance of $u^*$), falling back to the least-objective
primal-feasible candidate if rounding spoiled every multiplier check; an environment with no
primal-feasible candidate has no feasible point at all (joint infeasibility of several rows
within $U$) and is reported `INFEASIBLE`.
Candidates whose rows are (numerically) linearly dependent are discarded; the theorem above
says an independent set always suffices.

Everything is vectorised over `(environment, candidate)`: the only Python loops run over the
`<= m` rows of the tiny Gram matrices (an unrolled Cholesky factorisation), over the Newton
iterations (stopped once converged) and over chunks of environments (see `chunk_elements`:
on CPU each chunk's tensors stay below ATen's intra-op grain). Candidate counts
(sets x CLF/ball states): 8 for the cruise shape (box, `m = r = 1`, CLF), 40 for a box with
`m = r = 2` and a CLF, 212 for `m = r = 3` and a CLF, 8 for a ball with `r = 1` and a
CLF. Any `m` and `r` work, but the count grows combinatorially. Rows are normalised to
unit length and every tolerance is relative (`G ~ 1e3`, `lb ~ 1e4` are fine).
"""

from __future__ import annotations

import itertools
import time

import torch
from torch import Tensor

from safe_metarl.maths.sets import Ball, Box, InputSet
from safe_metarl.safety.qp import (
    ClarabelBackend,
    QPProblem,
    QPSolution,
    QPStatus,
    best_effort_control,
    screen,
)

__all__ = ["EnumerationBackend", "benchmark", "random_problem"]


# ------------------------------------------------------------------------------ candidates
def _geometry(input_set: InputSet) -> tuple[bool, bool]:
    """`(bound_rows, sphere)`: how the enumeration treats `U` (its closed forms know two sets).

    A `Box` enters as `2 m` linear bound rows, a `Ball` as a sphere state of each candidate
    (the secular equation); any other set is refused with the backend that solves it.
    """
    if isinstance(input_set, Box):
        return True, False
    if isinstance(input_set, Ball):
        return False, True
    raise ValueError(
        f"the batched QP backends have closed forms for Box and Ball input sets only, got "
        f"{input_set!r}; use filter.qp=clarabel (any set with `clarabel_rows`)"
    )


def _candidate_tables(input_set: InputSet, m: int, r: int, has_clf: bool):
    """Enumerate the active sets of a problem shape.

    Row numbering: `0..r-1` barrier rows; for a box, `r + 2 i` is `u_i >= -u_max_i` and
    `r + 2 i + 1` is `-u_i >= -u_max_i`; `K` (the number of rows) is the all-zero padding
    row.

    Returns:
        `idx (C, m)` int64 row indices (padded with `K`), `real (C, m)` bool (not
        padding), `size (C,)` int64 set sizes, `variants` a list of
        `(clf_on, ball_on)` pairs, and `K`.
    """
    bound_rows, sphere = _geometry(input_set)
    n_box = m if bound_rows else 0
    K = r + 2 * n_box
    sets = []
    for box_state in itertools.product((None, 0, 1), repeat=n_box):
        box_rows = [r + 2 * i + side for i, side in enumerate(box_state) if side is not None]
        for k in range(0, m - len(box_rows) + 1):
            for rows in itertools.combinations(range(r), k):
                sets.append(list(rows) + box_rows)
    idx = torch.full((len(sets), m), K, dtype=torch.int64)
    for c, s in enumerate(sets):
        idx[c, : len(s)] = torch.tensor(s, dtype=torch.int64)
    real = idx < K
    variants = [
        (clf_on, ball_on)
        for clf_on in ((False, True) if has_clf else (False,))
        for ball_on in ((False, True) if sphere else (False,))
    ]
    return idx, real, real.sum(-1), variants, K


# ---------------------------------------------------------- unrolled tiny SPD linear algebra
def _sqrt(x: Tensor) -> Tensor:
    """`sqrt` of a tensor `>= 0` as `x * rsqrt(x)` (0 at 0).

    On CPU `torch.sqrt` of float64 goes through MKL's vector library, which opens a
    thread-parallel region from a few hundred elements on; on an oversubscribed machine every
    such region can stall for a scheduler time slice (we measured 10 ms per call on 2 busy
    cores), while `rsqrt` and the arithmetic used elsewhere stay below the intra-op grain.
    """
    return torch.where(x > 0, x * torch.rsqrt(x), torch.zeros_like(x))


def _cholesky(M: list[list[Tensor]], tiny: float):
    """Cholesky factor of a symmetric `k x k` matrix given entry by entry.

    Args:
        M: `M[i][j]` (`j <= i`) tensors of a common shape `(...)`.
        tiny: floor of the pivots (a singular matrix yields finite garbage, flagged below).

    Returns:
        `L` (lower triangle, entry by entry) and the smallest pivot `(...)` before the
        square root (`<= 0` or tiny: numerically singular).
    """
    k = len(M)
    L: list[list[Tensor | None]] = [[None] * k for _ in range(k)]
    min_pivot = None
    for j in range(k):
        piv = M[j][j] - sum(L[j][p] ** 2 for p in range(j))
        min_pivot = piv if min_pivot is None else torch.minimum(min_pivot, piv)
        d = _sqrt(piv.clamp_min(tiny))
        L[j][j] = d
        for i in range(j + 1, k):
            L[i][j] = (M[i][j] - sum(L[i][p] * L[j][p] for p in range(j))) / d
    return L, min_pivot


def _cholesky_solve(L: list[list[Tensor]], b: list[Tensor]) -> list[Tensor]:
    """Solve `L L^T x = b` with `b` given row by row (entries broadcast against `L`)."""
    k = len(L)
    y: list[Tensor] = []
    for i in range(k):
        y.append((b[i] - sum(L[i][p] * y[p] for p in range(i))) / L[i][i])
    x: list[Tensor | None] = [None] * k
    for i in reversed(range(k)):
        x[i] = (y[i] - sum(L[p][i] * x[p] for p in range(i + 1, k))) / L[i][i]
    return x


def _secular_root(A: Tensor, Bc: Tensor, d: Tensor, rho2: Tensor, iters: int) -> Tensor:
    r"""Root `s >= 1` of `A / s^2 + Bc / (s + d)^2 = rho2` (`s = 1` if the root is below 1).

    `phi(s) = f(s)^{-1/2}` is concave and increasing for `s > 0` (`A, Bc, d >= 0`), so
    Newton's method on `phi = 1/sqrt(rho2)` from a lower bound of the root is monotone.

    Args:
        A, Bc, d, rho2: broadcastable `(...)` tensors, `rho2 > 0` and `A + Bc > 0`.
        iters: maximal number of Newton steps (it stops earlier once converged).

    Returns:
        `s (...)`.
    """
    lo1 = _sqrt(A / rho2)
    lo2 = _sqrt((A + Bc) / rho2) - d
    s = torch.maximum(torch.maximum(lo1, lo2), torch.ones_like(lo1))
    for _ in range(iters):
        sd = s + d
        f = A / s**2 + Bc / sd**2
        df = -2.0 * (A / s**3 + Bc / sd**3)  # < 0
        # Newton step on 1/sqrt(f) = 1/sqrt(rho2): 2 f (sqrt(f / rho2) - 1) / (-f')
        step = (2.0 * f * (_sqrt(f / rho2) - 1.0) / (-df)).clamp_min(0.0)
        step = torch.where(torch.isfinite(step), step, torch.zeros_like(step))
        s = s + step
        # (an exported graph runs every iteration: no data-dependent exit)
        if not torch.compiler.is_exporting() and not bool(
            (step > 4.0 * torch.finfo(s.dtype).eps * s).any()
        ):
            break
    return s


# ---------------------------------------------------------------------------------- backend
class EnumerationBackend:
    """Exact active-set enumeration of a batch of safety QPs in torch (see the module doc).

    `qp: enumerate`; the default `qp: batched` (`safe_metarl.safety.qp_active`) uses it as
    its fallback and for the 2-norm ball.

    Args:
        tol: relative primal feasibility tolerance (default `1e-9` in float64, `1e-5` in
            float32), scaled by `||u_max|| + ||u_nom||` and the row's own right-hand side.
        dual_tol: relative tolerance of the multiplier signs (default `1e-7` / `1e-4`).
        pivot_tol: candidates whose normalised Gram matrix has a pivot below this are
            treated as linearly dependent and discarded.
        newton_iters: maximal Newton steps of the ball's secular equation.
        chunk_elements: environments are processed in chunks whose largest intermediate
            tensor has at most about this many elements. The default (`None`) is
            `24576` on CPU -- below ATen's intra-op grain (32768), so every op runs on one
            thread from cache: on a busy machine a thread-parallel region can stall for a
            scheduler time slice (we measured 100x slowdowns on 2 shared cores), while the
            loss of intra-op parallelism costs at most the core count -- and `1 << 24`
            elsewhere (one chunk: a GPU wants the whole batch at once).

    Examples:
        >>> import torch
        >>> from safe_metarl.maths.sets import Box
        >>> from safe_metarl.safety.qp import QPProblem
        >>> from safe_metarl.safety.qp_batched import EnumerationBackend
        >>> f64 = dict(dtype=torch.float64)
        >>> pb = QPProblem(G=torch.tensor([[[2.0]]], **f64), lb=torch.tensor([[1.0]], **f64),
        ...                u_max=torch.tensor([[3.0]], **f64), input_set=Box(),
        ...                u_nom=torch.zeros(1, 1, **f64))
        >>> EnumerationBackend().solve(pb).u
        tensor([[0.5000]], dtype=torch.float64)
    """

    name = "enumerate"

    def __init__(
        self,
        tol: float | None = None,
        dual_tol: float | None = None,
        pivot_tol: float = 1e-12,
        newton_iters: int = 60,
        chunk_elements: int | None = None,
    ):
        self.tol = tol
        self.dual_tol = dual_tol
        self.pivot_tol = pivot_tol
        self.newton_iters = newton_iters
        self.chunk_elements = chunk_elements
        self._tables: dict = {}

    def _get_tables(self, input_set: InputSet, m: int, r: int, has_clf: bool, device):
        key = (input_set, m, r, has_clf, str(device))
        if key not in self._tables:
            idx, real, size, variants, K = _candidate_tables(input_set, m, r, has_clf)
            self._tables[key] = (idx.to(device), real.to(device), size.to(device), variants, K)
        return self._tables[key]

    # -- public ------------------------------------------------------------------------------
    def solve(self, problem: QPProblem) -> QPSolution:
        """Solve every environment's QP at once; never raises on bad data.

        Args:
            problem: a batch of `B` QPs (see [`QPProblem`][safe_metarl.safety.qp.QPProblem]).

        Returns:
            `u (B, m)` (the best-effort control where not solved), `eps (B,)` (0 where not
            solved or without a CLF) and `status (B,)` int64 [`QPStatus`][safe_metarl.safety.qp.QPStatus] codes.
        """
        _geometry(problem.input_set)  # refuses a set without a closed form here
        B, m = problem.batch, problem.m
        dev, dt = problem.G.device, problem.G.dtype
        if B == 0:
            empty = torch.zeros(0, dtype=dt, device=dev)
            return QPSolution(
                u=empty.view(0, m), eps=empty, status=torch.zeros(0, dtype=torch.int64, device=dev)
            )
        with torch.no_grad():
            status = screen(problem)
            u = torch.zeros(B, m, dtype=dt, device=dev)
            eps = torch.zeros(B, dtype=dt, device=dev)
            found = torch.zeros(B, dtype=torch.bool, device=dev)
            clean = _sanitise(problem, status != QPStatus.FAILED)
            idx, _, _, variants, _ = self._get_tables(
                problem.input_set, m, problem.G.shape[1], problem.has_clf, dev
            )
            limit = self.chunk_elements
            if limit is None:
                limit = 24576 if dev.type == "cpu" else 1 << 24
            per_env = idx.shape[0] * max(len(variants), 3) * max(m, problem.G.shape[1])
            chunk = max(1, limit // per_env)
            # exact early exit: where (u_nom, eps = 0) is feasible it is the optimum (the
            # objective is 0 there and strictly positive elsewhere); only the rest enumerate
            trivial = nominal_is_optimal(clean) & (status == QPStatus.SOLVED)
            if torch.compiler.is_exporting():  # one static graph: every env enumerates
                u, eps, found = self._solve_clean(clean)
                u = torch.where(trivial[:, None], clean.u_nom, u)
                eps = torch.where(trivial, torch.zeros_like(eps), eps)
                found = found | trivial
                return self._finish(problem, status, u, eps, found)
            u[trivial] = clean.u_nom[trivial]
            found |= trivial
            rest = torch.nonzero(~trivial).squeeze(-1)
            todo = clean if rest.numel() == B else clean.subset(rest)
            for start in range(0, rest.numel(), chunk):  # a loop over chunks of envs, not envs
                sl = slice(start, min(rest.numel(), start + chunk))
                ids = rest[sl]
                u[ids], eps[ids], found[ids] = self._solve_clean(todo.subset(sl))
        return self._finish(problem, status, u, eps, found)

    @staticmethod
    def _finish(problem: QPProblem, status, u, eps, found) -> QPSolution:
        """Status from the screen and the enumeration; the best effort where it failed."""
        with torch.no_grad():
            solved = status == QPStatus.SOLVED
            status = torch.where(
                solved & ~found, torch.full_like(status, QPStatus.INFEASIBLE), status
            )
            ok = status == QPStatus.SOLVED
            u = torch.where(ok[:, None], u, best_effort_control(problem))
            eps = torch.where(ok, eps, torch.zeros_like(eps))
        return QPSolution(u=u, eps=eps, status=status)

    # -- the enumeration -------------------------------------------------------------------------
    def _solve_clean(self, pb: QPProblem):
        """Enumerate and select on finite data.

        Args:
            pb: `B` environments with finite data.

        Returns:
            `u (B, m)`, `eps (B,)` of the selected candidates and `found (B,)`: whether
            any candidate is primal feasible.
        """
        B, r, m = pb.G.shape
        dt, dev = pb.G.dtype, pb.G.device
        f64 = dt == torch.float64
        tol = self.tol if self.tol is not None else (1e-9 if f64 else 1e-5)
        dual_tol = self.dual_tol if self.dual_tol is not None else (1e-7 if f64 else 1e-4)
        tiny = torch.finfo(dt).tiny
        idx, real, size, variants, K = self._get_tables(pb.input_set, m, r, pb.has_clf, dev)
        p = float(pb.slack_weight)
        bound_rows, ball = _geometry(pb.input_set)
        u_nom = pb.u_nom
        a = pb.clf_a if pb.has_clf else torch.zeros(B, m, dtype=dt, device=dev)
        c = pb.clf_c if pb.has_clf else torch.zeros(B, dtype=dt, device=dev)
        scale = pb.u_max.norm(dim=-1) + u_nom.norm(dim=-1) + tiny  # (B,)

        # ---- all linear rows "row . u >= rhs", normalised, plus the zero padding row K -------
        bnorm = pb.G.norm(dim=-1)
        binv = torch.where(bnorm > 0, 1.0 / bnorm.clamp_min(tiny), torch.zeros_like(bnorm))
        Gn, ln = pb.G * binv[..., None], pb.lb * binv  # (B, r, m), (B, r); zero rows stay 0
        rows, rhs = [Gn], [ln]
        if bound_rows:
            eye = torch.eye(m, dtype=dt, device=dev)
            rows.append(torch.stack((eye, -eye), 1).reshape(2 * m, m).expand(B, 2 * m, m))
            rhs.append(-pb.u_max.repeat_interleave(2, dim=-1))
        rows.append(torch.zeros(B, 1, m, dtype=dt, device=dev))
        rhs.append(torch.zeros(B, 1, dtype=dt, device=dev))
        Rx, lx = torch.cat(rows, 1), torch.cat(rhs, 1)  # (B, K + 1, m), (B, K + 1)
        # (tiny contractions as broadcast products: no BLAS call, whose own threads stall on a
        # busy machine)
        Mx = (Rx[:, :, None, :] * Rx[:, None, :, :]).sum(-1)  # (B, K + 1, K + 1): all rows' Gram
        Ru = (Rx * u_nom[:, None, :]).sum(-1)  # (B, K + 1)
        Ra = (Rx * a[:, None, :]).sum(-1)

        # ---- per active set S: Gram factor, u0, Pi u_nom, Pi a (shapes (B, C, ...)) ---------
        cols = [idx[:, i] for i in range(m)]

        def pick(t: Tensor, rows: Tensor) -> Tensor:  # t[:, rows] (index_select: see _sqrt)
            return t.index_select(1, rows)

        pad = (~real).to(dt)  # (C, m): unit diagonal on the padding slots
        M = [
            [
                pick(Mx.reshape(B, -1), cols[i] * (K + 1) + cols[j])
                + (pad[:, i] if i == j else 0.0)
                for j in range(i + 1)
            ]
            for i in range(m)
        ]
        L, min_pivot = _cholesky(M, tiny)
        L1 = [[None if e is None else e[..., None] for e in row] for row in L]
        rhs3 = [pick(torch.stack((lx, Ru, Ra), -1), cols[i]) for i in range(m)]  # (B, C, 3)
        x = _cholesky_solve(L1, rhs3)  # x[i] (B, C, 3): (G_S G_S^T)^{-1} [l_S, G_S u_nom, G_S a]
        back = sum(pick(Rx, cols[i])[..., None] * x[i][..., None, :] for i in range(m))  # (B,C,m,3)
        u0 = back[..., 0]  # (B, C, m)
        Pu = u_nom[:, None, :] - back[..., 1]
        Pa = a[:, None, :] - back[..., 2]
        indep = min_pivot > self.pivot_tol  # (B, C)
        pa2 = (Pa * Pa).sum(-1)  # (B, C)
        has_dir = pa2 > (1e-24 * (a * a).sum(-1))[:, None]
        pa_n = torch.where(has_dir, _sqrt(pa2.clamp_min(tiny)), torch.ones_like(pa2))
        ahat = torch.where(has_dir[..., None], Pa / pa_n[..., None], torch.zeros_like(Pa))
        # g = Pi u_nom + kappa (c - a.u0) Pi a = g_perp + beta ahat, split without cancellation
        pu_par = (Pu * ahat).sum(-1)  # (B, C)
        g_perp = Pu - pu_par[..., None] * ahat  # (B, C, m): the same for every variant
        au0 = (a[:, None, :] * u0).sum(-1)  # (B, C)

        # ---- per variant (CLF state, ball state): shapes (B, C, V, ...) -----------------------
        clf_on = torch.tensor([v[0] for v in variants], device=dev)
        ball_on = torch.tensor([v[1] for v in variants], device=dev)
        kappa = 2.0 * p * clf_on.to(dt)  # (V,)
        beta = pu_par[..., None] + kappa * ((c[:, None] - au0) * pa_n * has_dir)[..., None]
        d = kappa * pa2[..., None]  # (B, C, V)
        usable = indep[..., None] & ~(ball_on & ~(size < m)[:, None])[None]
        if ball:
            R = pb.u_max[:, 0]
            rho2 = (R * R)[:, None] - (u0 * u0).sum(-1)  # (B, C): ||w||^2 on the sphere
            A = (g_perp * g_perp).sum(-1)[..., None].expand_as(beta)
            Bc = beta * beta
            on_ok = (rho2[..., None] > 0) & (A + Bc > 0) & ball_on
            s = _secular_root(
                torch.where(on_ok, A, torch.ones_like(A)),
                torch.where(on_ok, Bc, 0.0 * Bc),
                d,
                torch.where(rho2 > 0, rho2, torch.ones_like(rho2))[..., None],
                self.newton_iters,
            )
            s = torch.where(on_ok, s, torch.ones_like(s))
            usable = usable & (~ball_on | on_ok)
        else:
            s = torch.ones_like(beta)
        # u = u0 + g_perp / s + beta / (s + d) ahat
        u_c = (
            u0[:, :, None, :]
            + g_perp[:, :, None, :] / s[..., None]
            + (beta / (s + d))[..., None] * ahat[:, :, None, :]
        )  # (B, C, V, m)
        au = (u_c * a[:, None, None, :]).sum(-1)  # (B, C, V)
        e_c = torch.where(clf_on, au - c[:, None, None], torch.zeros_like(au))

        # ---- primal feasibility (relative tolerances) ----------------------------------------
        slack = sum(u_c[..., j, None] * Gn[:, None, None, :, j] for j in range(m))
        slack = slack - ln[:, None, None, :]  # (B, C, V, r)
        row_tol = tol * (scale[:, None] + ln.abs())  # (B, r)
        primal = (slack >= -row_tol[:, None, None, :]).all(-1)
        clf_tol = (tol * (c.abs() + a.norm(dim=-1) * scale))[:, None, None]
        primal &= torch.where(clf_on, e_c >= -clf_tol, au - c[:, None, None] <= clf_tol)
        if ball:
            primal &= u_c.norm(dim=-1) <= (R + tol * scale)[:, None, None]
        else:
            lim = pb.u_max + tol * (scale[:, None] + pb.u_max)
            primal &= (u_c.abs() <= lim[:, None, None, :]).all(-1)
        primal &= usable & torch.isfinite(u_c).all(-1) & torch.isfinite(e_c)

        # ---- dual feasibility: G_S^T lam = grad f + (s - 1) u = s u - u_nom + 2 p eps a, and
        # G_S u = l_S, so lam = s x_l - x_u + 2 p eps x_a (zero on the padding slots) --------
        two_p_eps = 2.0 * p * e_c  # (B, C, V)
        grad_n = (
            s[..., None] * u_c
            - u_nom[:, None, None, :]
            + two_p_eps[..., None] * a[:, None, None, :]
        ).norm(dim=-1)
        lam_tol = -dual_tol * (scale[:, None, None] + grad_n)
        dual = torch.ones_like(primal)
        for i in range(m):
            xi = x[i][:, :, None, :]  # (B, C, 1, 3)
            lam = s * xi[..., 0] - xi[..., 1] + two_p_eps * xi[..., 2]
            dual &= lam >= lam_tol
        kkt = primal & dual

        # ---- selection -------------------------------------------------------------------------
        J = 0.5 * ((u_c - u_nom[:, None, None, :]) ** 2).sum(-1) + p * e_c**2
        J, kkt, primal = J.reshape(B, -1), kkt.reshape(B, -1), primal.reshape(B, -1)
        inf = torch.full_like(J, float("inf"))
        best_kkt = torch.where(kkt, J, inf).argmin(-1)
        best_primal = torch.where(primal, J, inf).argmin(-1)
        pick = torch.where(kkt.any(-1), best_kkt, best_primal)
        u_out = u_c.reshape(B, -1, m).gather(1, pick[:, None, None].expand(B, 1, m)).squeeze(1)
        eps_out = e_c.reshape(B, -1).gather(1, pick[:, None]).squeeze(1).clamp_min(0.0)
        return u_out, eps_out, primal.any(-1)


def nominal_is_optimal(pb: QPProblem) -> Tensor:
    """`(B,)` bool: `u_nom` lies in U and meets every row with `eps = 0`.

    There `(u_nom, 0)` is the QP's unique optimum: the objective
    `||u - u_nom||^2 + p eps^2` is 0 at it and positive at every other point. The checks
    are exact (no tolerance), so the early exit never changes a solution.
    """
    u0 = pb.u_nom
    inside = pb.input_set.contains(u0, pb.u_max)
    Gu = pb.G[..., 0] * u0[:, None, 0]  # (unrolled: einsum's dispatch costs ~0.1 ms here)
    for i in range(1, pb.m):
        Gu = Gu + pb.G[..., i] * u0[:, None, i]
    rows = (Gu >= pb.lb).all(-1)
    ok = inside & rows
    if pb.clf_a is not None:
        ok = ok & ((pb.clf_a * u0).sum(-1) <= pb.clf_c)
    return ok


def _sanitise(pb: QPProblem, finite: Tensor) -> QPProblem:
    """A copy of `pb` whose non-finite environments are replaced by a harmless problem."""

    def fix(t: Tensor | None, fill: float) -> Tensor | None:
        if t is None:
            return None
        keep = finite.view(-1, *([1] * (t.dim() - 1)))
        return torch.where(keep & torch.isfinite(t), t, torch.full_like(t, fill))

    return QPProblem(
        G=fix(pb.G, 0.0),
        lb=fix(pb.lb, -1.0),
        u_max=fix(pb.u_max, 1.0),
        input_set=pb.input_set,
        u_nom=fix(pb.u_nom, 0.0),
        clf_a=fix(pb.clf_a, 0.0),
        clf_c=fix(pb.clf_c, 1.0),
        slack_weight=pb.slack_weight,
    )


# ------------------------------------------------------------------------------ benchmarking
def random_problem(
    B: int, shape: str = "cruise", seed: int = 0, dtype: torch.dtype = torch.float64
) -> QPProblem:
    """A random batch of QPs shaped like a task's safety filter (for `benchmark`).

    Args:
        B: batch size.
        shape: `"cruise"` (box, `m = r = 1`, CLF: magnitudes of the cruise-control
            filter) or `"docking"` (2-norm ball, `m = 2`, `r = 1`, CLF).
        seed: RNG seed.
        dtype: floating dtype.

    Returns:
        A [`QPProblem`][safe_metarl.safety.qp.QPProblem] with `B` environments.
    """
    gen = torch.Generator().manual_seed(seed)

    def U(lo, hi, *size):
        return lo + (hi - lo) * torch.rand(*size, generator=gen, dtype=dtype)

    if shape == "cruise":
        u_max = U(0.2, 0.3, B, 1)
        G = -U(5.0, 30.0, B, 1, 1)  # L_g b of the headway barrier (braking keeps it)
        lb = G[:, :, 0] * U(-1.5, 1.5, B, 1) * u_max
        u_nom = U(-1.0, 1.0, B, 1) * u_max
        clf_a = U(-300.0, 300.0, B, 1)
        clf_c = U(-50.0, 50.0, B)
        return QPProblem(G, lb, u_max, Box(), u_nom, clf_a, clf_c, 100.0)
    if shape == "docking":
        m = 2
        u_max = U(0.5, 1.5, B, 1)
        G = torch.randn(B, 1, m, generator=gen, dtype=dtype) * 10.0
        lb = G.norm(dim=-1) * u_max * U(-1.2, 0.9, B, 1)
        u_nom = torch.randn(B, m, generator=gen, dtype=dtype) * u_max
        clf_a = torch.randn(B, m, generator=gen, dtype=dtype) * 5.0
        clf_c = U(-5.0, 5.0, B)
        return QPProblem(G, lb, u_max, Ball(), u_nom, clf_a, clf_c, 100.0)
    raise ValueError(f"unknown benchmark shape {shape!r}; valid: 'cruise', 'docking'")


def benchmark(B: int = 1024, reps: int = 20, shape: str = "cruise", seed: int = 0) -> dict:
    """Time one solve of a batch by `EnumerationBackend` and by the Clarabel backend.

    Args:
        B: batch size.
        reps: repetitions (the median is reported; Clarabel gets at most `reps` too).
        shape: `"cruise"` or `"docking"` (see `random_problem`).
        seed: RNG seed of the problem.

    Returns:
        `{"B", "shape", "batched_s", "clarabel_s", "speedup", "max_abs_diff_u"}`: median
        seconds per solve of the whole batch, their ratio, and the largest `|u|`
        disagreement between the two on environments both solved.
    """
    pb = random_problem(B, shape, seed)
    batched, clar = EnumerationBackend(), ClarabelBackend()

    def timed(backend):
        times, sol = [], None
        for _ in range(max(1, reps)):
            t0 = time.perf_counter()
            sol = backend.solve(pb)
            times.append(time.perf_counter() - t0)
        return sorted(times)[len(times) // 2], sol

    batched.solve(pb)  # warm-up (candidate tables)
    t_b, sol_b = timed(batched)
    t_c, sol_c = timed(clar)
    both = (sol_b.status == QPStatus.SOLVED) & (sol_c.status == QPStatus.SOLVED)
    diff = (sol_b.u - sol_c.u).abs()[both]
    return {
        "B": B,
        "shape": shape,
        "batched_s": t_b,
        "clarabel_s": t_c,
        "speedup": t_c / t_b,
        "max_abs_diff_u": float(diff.max()) if diff.numel() else 0.0,
    }
