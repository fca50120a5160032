r"""The safety filter's quadratic program and its solver backends.

Per environment the paper's QP is

$$
\min_{u,\ \epsilon \ge 0}\ \tfrac12 \|u - u_{\mathrm{nom}}\|^2 + p\, \epsilon^2
\quad \text{s.t.} \quad
G_r u \ge l_r \ (\text{one row per barrier}),\quad
a^\top u - \epsilon \le c \ (\text{CLF, where one exists}),\quad
u \in U,
$$

with $G_r = L_g b_N$, $l_r = \nu - L_f b_N - \theta_N b_N$,
$a = L_g V$, $c = -L_f V - c_V V$, and $U$ the system's
[`InputSet`][safe_metarl.maths.sets.InputSet] (a box or a 2-norm ball) kept
*inside* the QP (the reference code clipped after the QP, which can break the barrier row).

This module holds the problem ([`QPProblem`][safe_metarl.safety.qp.QPProblem], the screens
every backend shares) and the Clarabel backend; `safe_metarl.safety.qp_backends` builds a
backend by name (`qp=batched|enumerate|clarabel`).

Backends take a [`QPProblem`][safe_metarl.safety.qp.QPProblem] (batched tensors) and return a [`QPSolution`][safe_metarl.safety.qp.QPSolution] with a
per-environment [`QPStatus`][safe_metarl.safety.qp.QPStatus]; a failure is recorded, never raised.

`batched` (`safe_metarl.safety.qp_active`, the default): a batched dual active-set
(Goldfarb--Idnani) method in torch for the whole batch at once, exact, with the
enumeration as its fallback and for small shapes and the 2-norm ball.

`enumerate` (`safe_metarl.safety.qp_batched`): exact active-set enumeration in torch
(every candidate active set in closed form; the default before `batched`).

`clarabel`: one stacked block-diagonal problem per call (one interior-point solve for the
whole batch), with $U$ from the set's own cone rows (`InputSet.clarabel_rows`: any set). Its stopping tolerance applies to the duality gap summed over the stack, so
individual environments can be off by up to ~1e-2 in `u` where the optimum sits on a
flat spot (measured against single-environment solves at tol 1e-10); use `batched` for
accuracy and speed, `clarabel` as the independent reference. Rows that are infeasible on their own (`max_{u in U} G_r u < l_r`, closed
form) are screened out first so one bad environment cannot poison the stack; if the stacked
solve still fails (joint infeasibility of several rows), the remaining environments are
solved one by one to attribute the failure.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp
import torch
from torch import Tensor

from safe_metarl.maths.sets import InputSet

FEAS_TOL = 1e-9


class QPStatus(enum.IntEnum):
    """Per-environment outcome of the safety QP."""

    SOLVED = 0
    INFEASIBLE = 1  # the constraints admit no u in U (the paper's P_fail)
    FAILED = 2  # numerical failure, or non-finite data (NaN state, ...)


@dataclass
class QPProblem:
    """A batch of safety QPs with a fixed shape.

    Attributes:
        G: `(B, r, m)` barrier rows `G u >= lb`.
        lb: `(B, r)`.
        u_max: `(B, k)` bounds of the input set (`k = input_set.bound_size(m)`: `m` for
            a box, 1 for a ball).
        input_set: the input set `U`.
        u_nom: `(B, m)` nominal control (zeros: minimum effort).
        clf_a: `(B, m)` CLF row `a u - eps <= c`, or `None` without a CLF.
        clf_c: `(B,)` or `None`.
        slack_weight: `p` in `p eps^2`.
    """

    G: Tensor
    lb: Tensor
    u_max: Tensor
    input_set: InputSet
    u_nom: Tensor
    clf_a: Tensor | None = None
    clf_c: Tensor | None = None
    slack_weight: float = 100.0

    def __post_init__(self):
        if not isinstance(self.input_set, InputSet):
            raise TypeError(
                f"input_set must be an InputSet (safe_metarl.maths.sets: Box(), Ball(), ...), "
                f"got {self.input_set!r}"
            )

    @property
    def batch(self) -> int:
        return self.G.shape[0]

    @property
    def m(self) -> int:
        return self.G.shape[-1]

    @property
    def has_clf(self) -> bool:
        return self.clf_a is not None

    def subset(self, idx: Tensor | slice) -> QPProblem:
        """The problems of the environments `idx` (a LongTensor, or a slice: views)."""
        return QPProblem(
            G=self.G[idx],
            lb=self.lb[idx],
            u_max=self.u_max[idx],
            input_set=self.input_set,
            u_nom=self.u_nom[idx],
            clf_a=None if self.clf_a is None else self.clf_a[idx],
            clf_c=None if self.clf_c is None else self.clf_c[idx],
            slack_weight=self.slack_weight,
        )


@dataclass
class QPSolution:
    """`u (B, m)` (a best-effort control where not solved), `eps (B,)`, `status (B,)`."""

    u: Tensor
    eps: Tensor
    status: Tensor


def best_effort_control(problem: QPProblem) -> Tensor:
    """The control that maximises the tightest barrier row: the fallback where no QP solves.

    Returns:
        `(B, m)`; zeros where the data are not finite.
    """
    slack = problem.input_set.support(problem.G, problem.u_max) - problem.lb
    worst = slack.argmin(dim=-1)  # (B,)
    row = problem.G.gather(-2, worst[:, None, None].expand(-1, 1, problem.m)).squeeze(-2)
    u = problem.input_set.support_point(row, problem.u_max)
    return torch.where(torch.isfinite(u), u, torch.zeros_like(u))


def screen(problem: QPProblem) -> Tensor:
    """Per-environment status decidable without solving: `(B,)` int64."""
    finite = torch.ones(problem.batch, dtype=torch.bool, device=problem.G.device)
    for t in (problem.G, problem.lb, problem.u_max, problem.u_nom, problem.clf_a, problem.clf_c):
        if t is not None:
            finite &= torch.isfinite(t).reshape(problem.batch, -1).all(-1) if t.numel() else finite
    reach = problem.input_set.support(problem.G, problem.u_max)  # max_{u in U} G_r u
    feasible = (reach >= problem.lb - FEAS_TOL * (1.0 + problem.lb.abs())).all(-1)
    status = torch.full_like(finite, QPStatus.SOLVED, dtype=torch.int64)
    status = torch.where(feasible, status, torch.full_like(status, QPStatus.INFEASIBLE))
    return torch.where(finite, status, torch.full_like(status, QPStatus.FAILED))


class ClarabelBackend:
    """Stacked block-diagonal Clarabel solve of a batch of safety QPs (see module doc)."""

    name = "clarabel"

    def __init__(self, tol: float = 1e-8):
        self.tol = tol
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.tol_gap_abs = tol
        self.settings.tol_gap_rel = tol
        self.settings.tol_feas = tol

    # -- building -------------------------------------------------------------------------
    @staticmethod
    def _blocks(pb: QPProblem):
        """Dense per-env blocks: (P diag, q, A_nonneg, b_nonneg, A_soc, b_soc) as numpy."""
        B, r, m = pb.G.shape
        G = pb.G.detach().cpu().numpy()
        lb = pb.lb.detach().cpu().numpy()
        umax = pb.u_max.detach().cpu().numpy()
        unom = pb.u_nom.detach().cpu().numpy()
        nz = m + int(pb.has_clf)
        P = np.ones((B, nz))
        q = np.zeros((B, nz))
        q[:, :m] = -unom
        A_rows, b_rows = [np.zeros((B, r, nz))], [-lb]
        A_rows[0][:, :, :m] = -G  # -G u <= -lb
        if pb.has_clf:
            P[:, m] = 2.0 * pb.slack_weight
            a = np.zeros((B, 2, nz))
            a[:, 0, :m] = pb.clf_a.detach().cpu().numpy()
            a[:, 0, m] = -1.0  # a u - eps <= c
            a[:, 1, m] = -1.0  # -eps <= 0
            A_rows.append(a)
            b_rows.append(np.stack([pb.clf_c.detach().cpu().numpy(), np.zeros(B)], -1))
        A_set, b_set, A_soc, b_soc = pb.input_set.clarabel_rows(umax, m, nz)
        A_rows.append(A_set)
        b_rows.append(b_set)
        return P, q, np.concatenate(A_rows, 1), np.concatenate(b_rows, 1), A_soc, b_soc

    def _solve_stack(self, pb: QPProblem):
        P, q, A_nn, b_nn, A_soc, b_soc = self._blocks(pb)
        B, nz = q.shape
        Rn, Rs = A_nn.shape[1], A_soc.shape[1]
        env = np.arange(B)[:, None, None]
        cols = env * nz + np.arange(nz)[None, None, :]
        rows_nn = env * Rn + np.arange(Rn)[None, :, None]
        rows_soc = B * Rn + env * Rs + np.arange(Rs)[None, :, None]
        rows = np.concatenate(
            [
                np.broadcast_to(rows_nn, A_nn.shape).ravel(),
                np.broadcast_to(rows_soc, A_soc.shape).ravel(),
            ]
        )
        cc = np.concatenate(
            [np.broadcast_to(cols, A_nn.shape).ravel(), np.broadcast_to(cols, A_soc.shape).ravel()]
        )
        data = np.concatenate([A_nn.ravel(), A_soc.ravel()])
        A = sp.csc_matrix((data, (rows, cc)), shape=(B * (Rn + Rs), B * nz))
        Pm = sp.diags(P.ravel(), format="csc")
        b = np.concatenate([b_nn.ravel(), b_soc.ravel()])
        cones = [clarabel.NonnegativeConeT(B * Rn)]
        cones += [clarabel.SecondOrderConeT(Rs) for _ in range(B)] if Rs else []
        sol = clarabel.DefaultSolver(Pm, q.ravel(), A, b, cones, self.settings).solve()
        ok = sol.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
        infeasible = sol.status in (
            clarabel.SolverStatus.PrimalInfeasible,
            clarabel.SolverStatus.AlmostPrimalInfeasible,
        )
        return ok, infeasible, np.asarray(sol.x).reshape(B, nz)

    # -- solving ----------------------------------------------------------------------------
    def solve(self, problem: QPProblem) -> QPSolution:
        """Solve every environment's QP; never raises on bad data."""
        dev, dt = problem.G.device, problem.G.dtype
        status = screen(problem)
        u = best_effort_control(problem)
        eps = torch.zeros(problem.batch, dtype=dt, device=dev)
        todo = torch.nonzero(status == QPStatus.SOLVED).squeeze(-1)
        if todo.numel():
            ok, _, z = self._solve_stack(problem.subset(todo))
            if ok:
                self._write(u, eps, todo, z, problem.m)
            else:  # attribute the failure environment by environment (rare)
                for i in todo.tolist():
                    idx = torch.tensor([i], device=dev)
                    ok_i, inf_i, z_i = self._solve_stack(problem.subset(idx))
                    if ok_i:
                        self._write(u, eps, idx, z_i, problem.m)
                    else:
                        status[i] = QPStatus.INFEASIBLE if inf_i else QPStatus.FAILED
        return QPSolution(u=u, eps=eps, status=status)

    @staticmethod
    def _write(u: Tensor, eps: Tensor, idx: Tensor, z: np.ndarray, m: int) -> None:
        zt = torch.as_tensor(z, dtype=u.dtype, device=u.device)
        u[idx] = zt[:, :m]
        if zt.shape[1] > m:
            eps[idx] = zt[:, m]
