r"""A batched dual active-set solver (Goldfarb--Idnani) for the safety QP: `qp: batched`.

Per environment the QP of `safe_metarl.safety.qp` is, with $z = (u, \epsilon)$,

$$
\min_{z}\ \tfrac12 (z - z_{\mathrm{nom}})^\top H (z - z_{\mathrm{nom}})
\quad \text{s.t.} \quad A z \ge b,\quad \ell \le z \le h,
$$

where $H = \mathrm{diag}(1, \dots, 1, 2p)$, $z_{\mathrm{nom}} = (u_{\mathrm{nom}}, 0)$, the
*rows* $A z \ge b$ are the $r$ barrier rows $G_j u \ge l_j$ (normalised to unit length) and,
where a CLF exists, $\epsilon - a^\top u \ge -c$ (normalised in the $H^{-1}$ norm), and the
*bounds* are the box $|u_i| \le \bar u_i$ and $\epsilon \ge 0$ (no upper bound). Without a
CLF, $z = u$ and $H = I$.

**The method** is the dual active-set method of Goldfarb and Idnani (Math. Prog. 27, 1983),
run for every environment at once with masks. It starts from the unconstrained minimum
$z_{\mathrm{nom}}$ with an empty working set $W$ and keeps the invariant "$z$ minimises the
objective subject to the constraints of $W$ as equalities, with multipliers $\lambda_W \ge
0$". Each iteration takes the most violated constraint $p$ and moves along the primal
direction $d = P H^{-1} n_p$ ($P$ the $H$-orthogonal projector onto the null space of $W$'s
normals) with dual direction $\rho = (N_W^\top H^{-1} N_W)^{-1} N_W^\top H^{-1} n_p$; the step
is the smaller of the full step $t_2 = -s_p / (n_p^\top d)$, which makes $p$ active (add $p$),
and the partial step $t_1 = \min_{j: \rho_j > 0} \lambda_j / \rho_j$, at which a multiplier
reaches 0 (drop that constraint, keep $p$ pending). The objective increases strictly at
every full step, so no working set repeats and the method ends in finitely many steps, in
practice after about as many as there are active constraints at the optimum: its cost
follows the active rows, not the number of candidate sets. If $d = 0$ ($n_p$ is a
combination of $W$'s normals) and no multiplier can fall ($\rho \le 0$), the problem is
infeasible, and $y = (-\rho, 1) \ge 0$ is a Farkas certificate.

**Structure.** A bound in $W$ fixes its coordinate; so $P$ and $\rho$ need only the Gram
matrix of the active *rows* over the free coordinates, $M = A_S D H^{-1} A_S^\top$ ($D$ the
free-coordinate mask), at most $(r + 1) \times (r + 1)$ and assembled from precomputed
outer products; it is factored by an unrolled Cholesky with the inactive rows replaced by
unit pivots. The bound multipliers follow from stationarity,
$\rho_i = \sigma_i (n_p - A_S^\top \rho_S)_i$ ($\sigma_i = \pm 1$ for a lower / upper bound).

**Exactness, never wrong numbers.** When an environment's method ends, its final working
set is solved once more from scratch (the equality-constrained minimum and its multipliers,
no accumulated steps), and the answer is accepted only if it passes the same relative
primal and dual tolerances as the enumeration of `safe_metarl.safety.qp_batched`; an
infeasibility verdict is accepted only if its certificate passes the exact test
$\sigma_Z(A^\top y) < b^\top y$ ($\sigma_Z$ the support function of the bounds, closed
form). Every environment that is not settled that way -- the iteration cap reached, a
near-singular working set, a borderline certificate -- is solved by the enumeration
(`EnumerationBackend`, `qp: enumerate`), which is exact for every shape. Non-finite data
are recorded as `QPStatus.FAILED` by `screen`, as before; nothing raises on data.

**Warm start.** `solve(problem, active=...)` (or `ActiveSetBackend(warm_start=True)`, which
reuses the previous call's final working sets when the batch shape repeats, as a filter's
does) starts each environment from a given working set when that set's own equality
solution has nonnegative multipliers -- exactly the method's invariant -- and cold
otherwise. The optimum is unique, so warm and cold starts return the same solution.

**Input sets.** The method is for the box (inspection, cruise); a 2-norm ball (docking) is
not a set of linear constraints, and its problems go to the enumeration, which needs only
8 candidates for docking's shape (one row, a CLF, a disk). So do box shapes with few
candidates (`enumerate_below`), shapes without rows, and a CLF with `slack_weight <= 0`
(a singular $H$). Other input sets have no closed form here (nor in the enumeration) and are
refused with a pointer to `qp: clarabel`, which takes any set through its cone rows.
"""

from __future__ import annotations

import torch
from torch import Tensor

from safe_metarl.maths.sets import Box
from safe_metarl.safety.qp import QPProblem, QPSolution, QPStatus, best_effort_control, screen
from safe_metarl.safety.qp_batched import (
    EnumerationBackend,
    _candidate_tables,
    _geometry,
    _sanitise,
    nominal_is_optimal,
)

__all__ = ["ActiveSet", "ActiveSetBackend"]


class ActiveSet:
    """Working sets of a batch: which rows and bounds are held as equalities.

    Attributes:
        rows: `(B, k)` bool, the barrier rows then the CLF row (`k = r + 1` with a CLF).
        lower: `(B, n)` bool, coordinate `i` of $z = (u, \\epsilon)$ held at its lower bound.
        upper: `(B, n)` bool, held at its upper bound (never both).
    """

    def __init__(self, rows: Tensor, lower: Tensor, upper: Tensor):
        self.rows, self.lower, self.upper = rows, lower, upper

    @classmethod
    def empty(cls, B: int, k: int, n: int, device=None) -> ActiveSet:
        """The empty working set of `B` environments."""
        z = dict(dtype=torch.bool, device=device)
        return cls(torch.zeros(B, k, **z), torch.zeros(B, n, **z), torch.zeros(B, n, **z))

    def subset(self, idx: Tensor) -> ActiveSet:
        return ActiveSet(self.rows[idx], self.lower[idx], self.upper[idx])

    def put(self, idx: Tensor, other: ActiveSet) -> None:
        """Write `other` into the environments `idx` (in place)."""
        self.rows[idx], self.lower[idx], self.upper[idx] = other.rows, other.lower, other.upper

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.rows.shape[0], self.rows.shape[1], self.lower.shape[1])


def _cholesky(M: list[list[Tensor]], tiny: float):
    """Cholesky factor of a symmetric `k x k` matrix given entry by entry (`M[i][j]`, `j <= i`).

    Keeps the reciprocals of the diagonal (multiplications instead of divisions, fewer
    ops: at these sizes each op's dispatch costs more than its arithmetic). Returns the
    strict lower triangle, the reciprocal diagonal and the smallest pivot.
    """
    k = len(M)
    L: list[list[Tensor | None]] = [[None] * k for _ in range(k)]
    inv: list[Tensor] = []
    min_pivot = None
    for j in range(k):
        piv = M[j][j]
        for q in range(j):
            piv = piv - L[j][q] * L[j][q]
        min_pivot = piv if min_pivot is None else torch.minimum(min_pivot, piv)
        inv.append(piv.clamp_min(tiny).rsqrt())
        for i in range(j + 1, k):
            e = M[i][j]
            for q in range(j):
                e = e - L[i][q] * L[j][q]
            L[i][j] = e * inv[j]
    return (L, inv), min_pivot


def _cholesky_solve(factor, b: list[Tensor]) -> list[Tensor]:
    """Solve `L L^T x = b` for the factor of `_cholesky`."""
    L, inv = factor
    k = len(inv)
    y: list[Tensor] = []
    for i in range(k):
        e = b[i]
        for q in range(i):
            e = e - L[i][q] * y[q]
        y.append(e * inv[i])
    x: list[Tensor | None] = [None] * k
    for i in reversed(range(k)):
        e = y[i]
        for q in range(i + 1, k):
            e = e - L[q][i] * x[q]
        x[i] = e * inv[i]
    return x


def _norm0(x: Tensor) -> Tensor:
    """Euclidean norm over the leading dimension (`(n, B) -> (B,)`)."""
    return (x * x).sum(0).sqrt()


_CONSTANTS: dict = {}


def _constants(k: int, hinv: tuple, dt, dev):
    """`H^{-1}` as `(n, 1)` and the Gram matrix's lower-triangle index pairs (cached)."""
    key = (k, hinv, dt, str(dev))
    if key not in _CONSTANTS:
        pairs = [(i, j) for i in range(k) for j in range(i + 1)]
        _CONSTANTS[key] = (
            torch.tensor(hinv, dtype=dt, device=dev)[:, None],
            torch.tensor([i for i, _ in pairs], device=dev),
            torch.tensor([j for _, j in pairs], device=dev),
        )
    return _CONSTANTS[key]


class _Data:
    """The problem in the method's form (see the module doc), batch dimension *last*.

    Shapes: `A (k, n, B)`, `b (k, B)`, `lo, hi, z_nom (n, B)`, constraint-wise tensors
    `(K, B)` with `K = k + 2 n` ordered rows, lower bounds, upper bounds. The batch goes
    last because torch reduces over a small *leading* dimension with vectorised adds, and
    over a small trailing one with a slow per-row loop (about 10x slower at these sizes).
    """

    def __init__(self, pb: QPProblem, tol: float):
        B, r, m = pb.G.shape
        dt, dev = pb.G.dtype, pb.G.device
        tiny = torch.finfo(dt).tiny
        p = float(pb.slack_weight)
        G = pb.G.permute(1, 2, 0)  # (r, m, B)
        gn2 = (G * G).sum(1)
        ginv = torch.where(gn2 > 0, gn2.clamp_min(tiny).rsqrt(), torch.zeros_like(gn2))
        A, b = G * ginv[:, None], pb.lb.T * ginv  # (r, m, B), (r, B)
        lo, hi, z_nom = -pb.u_max.T, pb.u_max.T, pb.u_nom.T  # (m, B)
        self.scale = _norm0(hi) + _norm0(z_nom) + tiny  # (B,)
        hinv = [1.0] * m
        if pb.has_clf:  # eps - a.u >= -c, of unit H^{-1} norm; z = (u, eps), eps >= 0
            a = pb.clf_a.T  # (m, B)
            inv_cn = ((a * a).sum(0) + 1.0 / (2.0 * p)).rsqrt()
            zeros = torch.zeros(1, B, dtype=dt, device=dev)
            clf_row = torch.cat((-a, torch.ones_like(zeros)), 0) * inv_cn  # (n, B)
            A = torch.cat((torch.cat((A, zeros[None].expand(r, 1, B)), 1), clf_row[None]), 0)
            b = torch.cat((b, (-pb.clf_c * inv_cn)[None]), 0)
            lo = torch.cat((lo, zeros), 0)
            hi = torch.cat((hi, torch.full_like(zeros, float("inf"))), 0)
            z_nom = torch.cat((z_nom, zeros), 0)
            hinv.append(1.0 / (2.0 * p))
        self.k, self.n = A.shape[0], A.shape[1]
        self.A, self.b = A.contiguous(), b.contiguous()  # (k, n, B), (k, B)
        self.lo, self.hi, self.z_nom = lo.contiguous(), hi.contiguous(), z_nom.contiguous()
        self.hinv, pi, pj = _constants(self.k, tuple(hinv), dt, dev)  # (n, 1), (pairs,) x 2
        # the Gram matrix M_ij = sum_c D_c hinv_c A_ic A_jc from its per-coordinate terms
        self.pairs = [(i, j) for i in range(self.k) for j in range(i + 1)]
        self.pair_i, self.pair_j = pi, pj
        self.O = self.hinv[:, None, :] * self.A[pi].transpose(0, 1) * self.A[pj].transpose(0, 1)
        # "no direction" (and the smallest usable pivot): 1e-12, or rounding in float32
        self.dir_tol = max(1e-12, 1e3 * torch.finfo(dt).eps)
        self.rhs = torch.cat((self.b, self.lo, -self.hi), 0)  # (K, B); -inf: eps has no top
        self.tol = tol * (self.scale + torch.where(torch.isfinite(self.rhs), self.rhs.abs(), 0.0))

    def slacks(self, z: Tensor) -> Tensor:
        """`(K, B)` slack of every constraint at `z (n, B)` (`+inf` for eps's absent top)."""
        rows = (self.A * z[None]).sum(1) - self.b
        return torch.cat((rows, z - self.lo, self.hi - z), 0)

    def gram(self, rows: Tensor, free: Tensor, tiny: float):
        """Cholesky factor of the active rows' Gram matrix over the free coordinates.

        Args:
            rows: `(k, B)` bool, the active rows; inactive ones get a unit pivot and no
                coupling, so one `k x k` factorisation serves every working set.
            free: `(n, B)` bool.

        Returns:
            The factor (entry by entry, `(B,)` tensors) and the smallest pivot relative to
            the rows' unit norm (tiny: numerically dependent rows).
        """
        M = (free.to(self.O.dtype)[:, None, :] * self.O).sum(0)  # (pairs, B)
        act = rows.to(M.dtype)
        M = M * act[self.pair_i] * act[self.pair_j]
        entries = [[None] * (i + 1) for i in range(self.k)]
        for q, (i, j) in enumerate(self.pairs):
            entries[i][j] = M[q] + (1.0 - act[i]) if i == j else M[q]
        return _cholesky(entries, tiny)

    def row_solve(self, L, rows: Tensor, rhs: Tensor) -> Tensor:
        """`(k, B)`: the Gram system's solution on the active rows, 0 on the others."""
        act = rows.to(rhs.dtype)
        return torch.stack(_cholesky_solve(L, list(rhs * act)), 0) * act


class ActiveSetBackend:
    """Batched Goldfarb--Idnani dual active-set solver of the safety QP (see the module doc).

    Args:
        tol: relative primal tolerance (default `1e-9` in float64, `1e-5` in float32),
            scaled like the enumeration's.
        dual_tol: relative tolerance of the multiplier signs (`1e-7` / `1e-4`).
        pivot_tol: smallest accepted pivot of a working set's Gram matrix (rows have unit
            norm); below it the environment goes to the enumeration.
        max_iter: iteration cap (each adds or drops one constraint); environments not
            finished by then go to the enumeration.
        warm_start: reuse the previous call's final working sets when the batch shape is
            the same (see the module doc).
        enumerate_below: shapes whose enumeration has at most this many candidates (8 for
            cruise's box, `m = r = 1` with a CLF; 106 for inspection's) go to the
            enumeration whole: with so few candidates it takes fewer torch ops than the
            method's iterations (measured: 2x faster on cruise). `0`: the method always.
        fallback: keyword arguments of the `EnumerationBackend` used as the fallback.

    Examples:
        >>> import torch
        >>> from safe_metarl.maths.sets import Box
        >>> from safe_metarl.safety.qp import QPProblem
        >>> from safe_metarl.safety.qp_active import ActiveSetBackend
        >>> f64 = dict(dtype=torch.float64)
        >>> pb = QPProblem(G=torch.tensor([[[1.0, 1.0]]], **f64), lb=torch.tensor([[1.5]], **f64),
        ...                u_max=torch.tensor([[0.6, 2.0]], **f64), input_set=Box(),
        ...                u_nom=torch.zeros(1, 2, **f64))
        >>> ActiveSetBackend().solve(pb).u  # the row and the bound u_0 <= 0.6 are active
        tensor([[0.6000, 0.9000]], dtype=torch.float64)
    """

    name = "batched"

    def __init__(
        self,
        tol: float | None = None,
        dual_tol: float | None = None,
        pivot_tol: float = 1e-10,
        max_iter: int = 24,
        warm_start: bool = False,
        enumerate_below: int = 24,
        fallback: dict | None = None,
    ):
        self.tol = tol
        self.dual_tol = dual_tol
        self.pivot_tol = pivot_tol
        self.max_iter = int(max_iter)
        self.warm_start = bool(warm_start)
        self.enumerate_below = int(enumerate_below)
        self._counts: dict = {}
        # the loop adds constraints violated by more than this fraction of the acceptance
        # tolerance: a constraint left violated within the tolerance would still move u
        # by up to the tolerance times the CLF's scale
        self.select_tol = 1e-3
        self.enumeration = EnumerationBackend(tol=tol, dual_tol=dual_tol, **(fallback or {}))
        self._last: tuple | None = None  # what `last_active` and `last_stats` are built from

    @property
    def last_active(self) -> ActiveSet | None:
        """The last call's final working sets, full batch (built on access).

        Empty where the nominal control was optimal or the method did not settle the
        environment; `None` after a call that went to the enumeration whole.
        """
        if self._last is None or self._last[0] is None:
            return None
        B, k, n, dev, rest, w, _ = self._last[0]
        final = ActiveSet.empty(B, k, n, dev)
        if rest is not None:
            final.put(rest, w)
        return final

    @property
    def last_stats(self) -> dict[str, int]:
        """Counts of the last call (built on access).

        Environments `trivial` (the nominal control is optimal), `active_set` (settled by
        the method), `infeasible` (certified by it), `fallback` (settled by the
        enumeration), and the `iterations` of the batched loop; or `enumerated` (the whole
        batch went to the enumeration).
        """
        if self._last is None:
            return {}
        info, stats = self._last
        if info is None:
            return dict(stats)
        *_, verdict = info
        out = {k: int(v) if isinstance(v, Tensor) else v for k, v in stats.items()}
        if verdict is not None:
            out.update(
                active_set=int((verdict == 0).sum()),
                infeasible=int((verdict == 1).sum()),
                fallback=int((verdict == 2).sum()),
            )
        return out

    # -- public ------------------------------------------------------------------------------
    def solve(self, problem: QPProblem, active: ActiveSet | None = None) -> QPSolution:
        """Solve every environment's QP at once; never raises on bad data.

        Args:
            problem: a batch of `B` QPs (see `QPProblem`).
            active: optional working sets to start from (`ActiveSet` of shape
                `(B, k, n)`); by default the previous call's with `warm_start=True`.

        Returns:
            `u (B, m)` (the best-effort control where not solved), `eps (B,)` (0 where not
            solved or without a CLF) and `status (B,)` int64 `QPStatus` codes.
        """
        bound_rows, _ = _geometry(problem.input_set)  # refuses a set without a closed form
        B, m, r = problem.batch, problem.m, problem.G.shape[1]
        dev, dt = problem.G.device, problem.G.dtype
        if (
            not bound_rows  # a ball: not linear constraints, the enumeration's sphere state
            or self._candidates(m, r, problem.has_clf) <= self.enumerate_below
            or r + int(problem.has_clf) == 0  # no rows: nothing to be active
            or (problem.has_clf and not float(problem.slack_weight) > 0)  # H singular
        ):
            self._last = (None, {"enumerated": B})
            return self.enumeration.solve(problem)
        k, n = r + int(problem.has_clf), m + int(problem.has_clf)
        if active is None and self.warm_start:
            last = self.last_active
            if last is not None and last.shape == (B, k, n) and last.rows.device == dev:
                active = last
        with torch.no_grad():
            status = screen(problem)
            failed = status == QPStatus.FAILED
            clean = _sanitise(problem, ~failed) if bool(failed.any()) else problem
            todo = status == QPStatus.SOLVED
            trivial = nominal_is_optimal(clean) & todo
            u = torch.where(trivial[:, None], clean.u_nom, torch.zeros_like(clean.u_nom))
            eps = torch.zeros(B, dtype=dt, device=dev)
            rest = torch.nonzero(todo & ~trivial).squeeze(-1)
            stats = {"trivial": trivial.sum(), "active_set": 0, "infeasible": 0, "fallback": 0}
            stats["iterations"] = 0
            info = (B, k, n, dev, None, None, None)
            if rest.numel():
                sub = clean.subset(rest)
                start = None if active is None else active.subset(rest)
                z, verdict, w, iters = self._solve_clean(sub, start)
                stats["iterations"] = iters
                info = (B, k, n, dev, rest, w, verdict)
                u[rest] = z[:, :m]
                if n > m:
                    eps[rest] = z[:, m]
                status[rest[verdict == 1]] = QPStatus.INFEASIBLE
                back = rest[verdict == 2]
                if back.numel():  # the exact enumeration settles what the method did not
                    u_b, e_b, found = self.enumeration._solve_clean(clean.subset(back))
                    u[back], eps[back] = u_b, e_b
                    status[back[~found]] = QPStatus.INFEASIBLE
            ok = status == QPStatus.SOLVED
            if not bool(ok.all()):
                u = torch.where(ok[:, None], u, best_effort_control(problem))
                eps = torch.where(ok, eps, torch.zeros_like(eps))
            eps = eps.clamp_min(0.0)
            self._last = (info, stats)
        return QPSolution(u=u, eps=eps, status=status)

    def _candidates(self, m: int, r: int, has_clf: bool) -> int:
        """The enumeration's candidate count for a box shape (sets times CLF states)."""
        key = (m, r, has_clf)
        if key not in self._counts:
            idx, _, _, variants, _ = _candidate_tables(Box(), m, r, has_clf)
            self._counts[key] = idx.shape[0] * len(variants)
        return self._counts[key]

    # -- the method ------------------------------------------------------------------------------
    def _tolerances(self, dt: torch.dtype) -> tuple[float, float]:
        f64 = dt == torch.float64
        tol = self.tol if self.tol is not None else (1e-9 if f64 else 1e-5)
        dual_tol = self.dual_tol if self.dual_tol is not None else (1e-7 if f64 else 1e-4)
        return tol, dual_tol

    def _equality_solution(self, d: _Data, rows: Tensor, lower: Tensor, upper: Tensor, tiny):
        """The minimum over a working set held as equalities, solved from scratch.

        Args:
            rows: `(k, B)`, lower, upper: `(n, B)` bool, the working set.

        Returns:
            `z (n, B)`, row multipliers `(k, B)`, bound multipliers `(n, B)` (signed so
            that `>= 0` is dual feasible) and `indep (B,)` (pivots above `pivot_tol`).
        """
        fixed = lower | upper
        z0 = torch.where(lower, d.lo, torch.where(upper, d.hi, d.z_nom))
        L, min_pivot = d.gram(rows, ~fixed, tiny)
        mu = torch.zeros_like(d.b)
        z = z0
        # a solve and one step of iterative refinement, accumulated in z: where a CLF row is
        # nearly parallel to a barrier row the multipliers reach 1e7 (the slack carries the
        # difference), and z recomputed from them would lose 9 digits to cancellation
        for _ in range(2):
            dmu = d.row_solve(L, rows, d.b - (d.A * z[None]).sum(1))
            mu = mu + dmu
            z = torch.where(fixed, z0, z + d.hinv * (d.A * dmu[:, None, :]).sum(0))
        At_mu = (d.A * mu[:, None, :]).sum(0)  # (n, B)
        sigma = torch.where(upper, -1.0, 1.0).to(z.dtype)
        nu = torch.where(fixed, sigma * ((z - d.z_nom) / d.hinv - At_mu), torch.zeros_like(z))
        return z, mu, nu, min_pivot > max(self.pivot_tol, d.dir_tol)

    def _solve_clean(self, pb: QPProblem, start: ActiveSet | None):
        """The dual active-set method on finite, non-trivial box problems.

        Returns:
            `z (B, n)`, `verdict (B,)` int64 (0 solved, 1 certified infeasible, 2 for the
            enumeration), the final working sets and the number of iterations run.
        """
        B = pb.batch
        dt, dev = pb.G.dtype, pb.G.device
        tiny = torch.finfo(dt).tiny
        tol, dual_tol = self._tolerances(dt)
        d = _Data(pb, tol)
        k, n = d.k, d.n
        rows = torch.zeros(k, B, dtype=torch.bool, device=dev)
        lower = torch.zeros(n, B, dtype=torch.bool, device=dev)
        upper = torch.zeros_like(lower)
        z = d.z_nom.clone()
        lam_r = torch.zeros(k, B, dtype=dt, device=dev)
        lam_b = torch.zeros(n, B, dtype=dt, device=dev)
        if start is not None:  # accept a start where it satisfies the method's invariant
            s_r, s_l, s_u = start.rows.T, start.lower.T, start.upper.T
            z_w, mu, nu, indep = self._equality_solution(d, s_r, s_l, s_u, tiny)
            # (multipliers of weakly active constraints may round below 0: accepted as 0)
            floor = -dual_tol * (d.scale + _norm0((z_w - d.z_nom) / d.hinv))
            good = indep & (mu >= floor).all(0) & (nu >= floor).all(0) & ~(s_l & s_u).any(0)
            rows, lower, upper = s_r & good, s_l & good, s_u & good
            z = torch.where(good, z_w, z)
            lam_r = torch.where(good & rows, mu.clamp_min(0.0), lam_r)
            lam_b = torch.where(good & (lower | upper), nu.clamp_min(0.0), lam_b)
        pend = torch.full((B,), -1, dtype=torch.int64, device=dev)
        lam_p = torch.zeros(B, dtype=dt, device=dev)
        done = torch.zeros(B, dtype=torch.bool, device=dev)
        infeasible = torch.zeros(B, dtype=torch.bool, device=dev)
        cert = torch.zeros(k, B, dtype=dt, device=dev)  # Farkas multipliers of the rows
        inf = torch.tensor(float("inf"), dtype=dt, device=dev)
        ar_k = torch.arange(k, device=dev)[:, None]
        ar_n = torch.arange(n, device=dev)[:, None]
        sel_tol = self.select_tol * d.tol
        iters = 0
        for _ in range(self.max_iter):
            running = ~(done | infeasible)
            # ---- choose the most violated constraint where none is pending ---------------------
            s = d.slacks(z)
            viol = s < -sel_tol
            worst = torch.where(viol, s / (d.tol + d.scale), inf).min(0).indices
            choose = running & (pend < 0)
            finished = choose & ~viol.any(0)
            done = done | finished
            pend = torch.where(choose & ~finished, worst, pend)
            lam_p = torch.where(choose, torch.zeros_like(lam_p), lam_p)
            work = running & ~finished
            if not bool(work.any()):
                break
            iters += 1
            # ---- primal and dual directions for the pending constraint -------------------------
            p = pend.clamp_min(0)
            is_row = p < k
            a_p = d.A.gather(0, p.clamp_max(k - 1)[None, None].expand(1, n, B)).squeeze(0)
            coord = torch.where(p < k + n, p - k, p - k - n)
            e_p = (ar_n == coord).to(dt) * torch.where(p < k + n, 1.0, -1.0).to(dt)
            n_p = torch.where(is_row, a_p, e_p)  # (n, B)
            s_p = s.gather(0, p[None]).squeeze(0)
            add_row = work & (ar_k == pend)
            add_bnd = work & ~is_row & (ar_n == coord)
            add_lo = add_bnd & (p < k + n)
            if iters == 1 and start is None:
                # a cold start's first step, with every working set empty: d = H^{-1} n_p,
                # no multiplier to fall, always a full step (the general step, shortened)
                dz = d.hinv * n_p
                t = torch.where(work, (-s_p).clamp_min(0.0) / (n_p * dz).sum(0), 0.0)
                z = z + t * dz
                rows, lower, upper = add_row, add_lo, add_bnd & ~add_lo
                lam_r = torch.where(add_row, t, lam_r)
                lam_b = torch.where(add_bnd, t, lam_b)
                pend = torch.where(work, torch.full_like(pend, -1), pend)
                continue
            fixed = lower | upper
            free = ~fixed
            y = torch.where(free, d.hinv * n_p, torch.zeros_like(n_p))
            L, _ = d.gram(rows, free, tiny)
            rho = d.row_solve(L, rows, (d.A * y[None]).sum(1))  # (k, B)
            At_rho = (d.A * rho[:, None, :]).sum(0)  # (n, B)
            dz = torch.where(free, y - d.hinv * At_rho, torch.zeros_like(y))
            sigma = torch.where(upper, -1.0, 1.0).to(dt)
            rho_b = torch.where(fixed, sigma * (n_p - At_rho), torch.zeros_like(n_p))
            ndz = (n_p * dz).sum(0)
            no_dir = ndz <= d.dir_tol * (d.hinv * n_p * n_p).sum(0)
            t2 = torch.where(no_dir, inf, (-s_p).clamp_min(0.0) / torch.where(no_dir, 1.0, ndz))
            ratio = torch.cat(
                (
                    torch.where(rows & (rho > 0), lam_r / rho, inf),
                    torch.where(fixed & (rho_b > 0), lam_b / rho_b, inf),
                ),
                0,
            )  # (k + n, B)
            t1, drop = ratio.min(0)
            # ---- infeasible: no direction and no multiplier can fall (Farkas: y = (-rho, 1)) --
            now_inf = work & no_dir & ~torch.isfinite(t1)
            cert = torch.where(now_inf, -rho + (is_row & (ar_k == p)).to(dt), cert)
            infeasible = infeasible | now_inf
            step = work & ~now_inf
            t = torch.where(step, torch.minimum(t1, t2), torch.zeros_like(t1))
            add = step & (t2 <= t1)
            # ---- the step: primal (if there is a direction), multipliers, working set ---------
            z = z + torch.where(step & ~no_dir, t * dz, torch.zeros_like(dz))
            lam_r = torch.where(rows, (lam_r - t * rho).clamp_min(0.0), lam_r)
            lam_b = torch.where(fixed, (lam_b - t * rho_b).clamp_min(0.0), lam_b)
            lam_p = lam_p + t
            # drop (a partial step): the constraint whose multiplier reached 0
            dropping = step & ~add
            drop_row = dropping & (ar_k == drop)
            drop_bnd = dropping & (ar_n == drop - k)
            rows, lower, upper = rows & ~drop_row, lower & ~drop_bnd, upper & ~drop_bnd
            lam_r = torch.where(drop_row, torch.zeros_like(lam_r), lam_r)
            lam_b = torch.where(drop_bnd, torch.zeros_like(lam_b), lam_b)
            # add (a full step): the pending constraint joins the working set
            add_row, add_bnd, add_lo = add_row & add, add_bnd & add, add_lo & add
            add_up = add_bnd & ~add_lo
            rows, lower, upper = rows | add_row, lower | add_lo, upper | add_up
            lam_r = torch.where(add_row, lam_p, lam_r)
            lam_b = torch.where(add_bnd, lam_p, lam_b)
            pend = torch.where(add, torch.full_like(pend, -1), pend)
        # ---- settle: re-solve the final working set from scratch and check it ------------------
        z_f, mu, nu, indep = self._equality_solution(d, rows, lower, upper, tiny)
        s = d.slacks(z_f)
        grad = _norm0((z_f - d.z_nom) / d.hinv)
        lam_tol = -dual_tol * (d.scale + grad)
        kkt = (
            (s >= -d.tol).all(0)
            & (torch.where(rows, mu, 0.0) >= lam_tol).all(0)
            & (torch.where(lower | upper, nu, 0.0) >= lam_tol).all(0)
            & indep
            & torch.isfinite(z_f).all(0)
        )
        solved = done & kkt
        certified = infeasible
        if bool(infeasible.any()):
            certified = infeasible & self._certified(d, cert, tol)
        verdict = torch.full((B,), 2, dtype=torch.int64, device=dev)
        verdict = torch.where(solved, torch.zeros_like(verdict), verdict)
        verdict = torch.where(certified, torch.ones_like(verdict), verdict)
        w = ActiveSet((rows & solved).T, (lower & solved).T, (upper & solved).T)
        return torch.where(solved, z_f, torch.zeros_like(z_f)).T, verdict, w, iters

    @staticmethod
    def _certified(d: _Data, y: Tensor, tol: float) -> Tensor:
        r"""`(B,)` bool: the row multipliers `y (k, B)` prove the rows infeasible in the bounds.

        For every $z$ in the bounds $Z$ and every $y \ge 0$, $y^\top A z \le \sigma_Z(A^\top
        y)$; if that support value is below $y^\top b$ (by more than the tolerance), no $z$
        in $Z$ meets the rows.
        """
        yr = y.clamp_min(0.0)
        w = (d.A * yr[:, None, :]).sum(0)  # (n, B)
        top = torch.where(torch.isfinite(d.hi), w * d.hi, torch.where(w > 0, float("inf"), 0.0))
        bound = torch.maximum(top, w * d.lo).sum(0)
        margin = (yr * d.b).sum(0) - bound
        size = (yr * (d.scale + d.b.abs())).sum(0)
        return (margin > tol * size) & (yr.sum(0) > 0)
