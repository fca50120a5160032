"""The torch-native batched safety-QP solver against Clarabel, closed forms and the KKT conditions.

About the Clarabel oracle. An interior-point stack stops on an *aggregate* duality gap, so a
stacked solve is only accurate to about ``sqrt(tol * total objective)`` per environment (we saw
``7e-3`` in ``u`` at the default ``tol = 1e-8`` with 500 environments per stack), and even a
lone solve leaves ``eps`` about ``1e-6`` off where its optimum is ``0``, and the second-order
cone solutions with a CLF up to ``1e-5`` off (while its objective is *higher* than ours). The
reference below therefore stacks at ``tol = 1e-14``, re-solves alone every environment where
the stack and the batched solver disagree by more than the tolerance (with fallback settings:
Clarabel sometimes cycles to ``MaxIterations`` on trivial instances), and polishes with SLSQP,
started from Clarabel's solution, the few (asserted <= 1 % at ``p = 100``) that still disagree
-- asserting that there our answer is at least as good as Clarabel's (an objective no higher,
or Clarabel's point infeasible). With ``p = 0.01`` Clarabel leaves ``eps ~ 1e-4`` where it is
``0``, so many more need the polish there."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import minimize, nnls

from safe_metarl.maths.sets import Ball, Box, input_set
from safe_metarl.safety.qp import (
    ClarabelBackend,
    QPProblem,
    QPStatus,
    best_effort_control,
    screen,
)
from safe_metarl.safety.qp_backends import make_qp_backend
from safe_metarl.safety.qp_batched import EnumerationBackend, benchmark

F64 = torch.float64
AGREE_TOL = 1e-6  # relative to max(1, ||u_max||, ||u_nom||, |eps|)

SHAPES = [("box", m, r, clf) for m in (1, 2, 3) for r in (1, 2, 3) for clf in (False, True)]
SHAPES += [("ball", m, 1, clf) for m in (2, 3) for clf in (False, True)]
CRUISE = ("box", 1, 1, True)


def n_instances(shape) -> int:
    return 10_000 if shape == CRUISE else 2_000


def t(values) -> torch.Tensor:
    return torch.tensor(values, dtype=F64)


# ------------------------------------------------------------------------------- instances
def make_instances(
    n: int, set_name: str, m: int, r: int, clf: bool, seed: int, slack_weight: float = 100.0
) -> QPProblem:
    """Random QPs with a spread of magnitudes (``|G|`` up to ``1e3``, ``|lb|`` up to ``1e4``).

    Each barrier row is "tight" with probability ``0.25 / r`` (its bound is a fraction in
    ``[-0.3, 1.03]`` of its maximum over ``U``: often active, sometimes infeasible alone, and
    jointly infeasible with another tight row), else loose; ``u_nom`` reaches outside ``U``
    (active bounds) and the CLF bound is on either side of ``a . u_nom`` (active CLF).
    """
    gen = torch.Generator().manual_seed(seed)

    def U(lo, hi, *size):
        return lo + (hi - lo) * torch.rand(*size, generator=gen, dtype=F64)

    U_set = input_set(set_name)
    size = 10.0 ** U(-0.5, 0.5, n, 1)  # control magnitudes ~ 0.3 .. 3
    if set_name == "box":
        u_max = size * U(0.5, 1.5, n, m)
        u_nom = u_max * U(-1.4, 1.4, n, m)
    else:
        u_max = size * U(0.5, 1.5, n, 1)
        direction = torch.randn(n, m, generator=gen, dtype=F64)
        u_nom = direction / direction.norm(dim=-1, keepdim=True) * u_max * U(0.0, 1.6, n, 1)
    G = torch.randn(n, r, m, generator=gen, dtype=F64)
    G = G / G.norm(dim=-1, keepdim=True) * 10.0 ** U(-1.0, 3.0, n, r, 1)
    tight = torch.rand(n, r, generator=gen, dtype=F64) < 0.25 / r
    frac = torch.where(tight, U(-0.3, 1.03, n, r), U(-1.0, -0.6, n, r))
    lb = frac * U_set.support(G, u_max)
    clf_a = clf_c = None
    if clf:
        clf_a = torch.randn(n, m, generator=gen, dtype=F64) * 10.0 ** U(-1.0, 2.0, n, 1)
        clf_c = (clf_a * u_nom).sum(-1) + clf_a.norm(dim=-1) * size[:, 0] * U(-0.7, 1.0, n)
    return QPProblem(G, lb, u_max, U_set, u_nom, clf_a, clf_c, slack_weight)


def env_scale(pb: QPProblem) -> torch.Tensor:
    """``max(1, ||u_max||, ||u_nom||)`` per environment: ``(B,)``."""
    return torch.stack(
        (torch.ones(pb.batch, dtype=F64), pb.u_max.norm(dim=-1), pb.u_nom.norm(dim=-1))
    ).amax(0)


def _clarabel(tol: float, reduced: float | None = None, **settings) -> ClarabelBackend:
    backend = ClarabelBackend(tol=tol)
    if reduced is not None:  # what "AlmostSolved" (accepted by the backend) still guarantees
        backend.settings.reduced_tol_gap_abs = reduced
        backend.settings.reduced_tol_gap_rel = reduced
        backend.settings.reduced_tol_feas = reduced
    for key, value in settings.items():
        setattr(backend.settings, key, value)
    return backend


def polish(pb: QPProblem, i: int, u0: np.ndarray, e0: float):
    """SLSQP on environment ``i`` started at Clarabel's solution: ``(u, eps)``.

    An active-set SQP method converges to the KKT point to near machine precision from a
    nearby start, where Clarabel's second-order-cone solutions stop at about ``1e-6``.
    """
    G, lb, un = pb.G[i].numpy(), pb.lb[i].numpy(), pb.u_nom[i].numpy()
    m, p, clf = un.shape[0], pb.slack_weight, pb.has_clf
    n = m + int(clf)
    gn = np.maximum(np.linalg.norm(G, axis=1), 1e-300)
    Gn, ln = G / gn[:, None], lb / gn

    def f(z):
        e = z[m] if clf else 0.0
        grad = np.concatenate([z[:m] - un, [2 * p * e] if clf else []])
        return 0.5 * np.sum((z[:m] - un) ** 2) + p * e * e, grad

    cons = [
        {
            "type": "ineq",
            "fun": lambda z: Gn @ z[:m] - ln,
            "jac": lambda z: np.hstack([Gn, np.zeros((len(ln), n - m))]),
        }
    ]
    bounds = None
    if clf:
        a, c = pb.clf_a[i].numpy(), float(pb.clf_c[i])
        an = max(np.linalg.norm(a), 1e-300)
        cons.append(
            {
                "type": "ineq",
                "fun": lambda z: np.array([(c - a @ z[:m] + z[m]) / an]),
                "jac": lambda z: np.concatenate([-a, [1.0]])[None] / an,
            }
        )
    umax = pb.u_max[i].numpy()
    if isinstance(pb.input_set, Box):
        bounds = [(-x, x) for x in umax] + ([(0.0, None)] if clf else [])
    else:
        R = float(umax[0])
        cons.append(
            {
                "type": "ineq",
                "fun": lambda z: np.array([(R * R - z[:m] @ z[:m]) / (2 * R)]),
                "jac": lambda z: np.concatenate([-z[:m] / R, np.zeros(n - m)])[None],
            }
        )
        if clf:
            bounds = [(None, None)] * m + [(0.0, None)]
    z0 = np.concatenate([u0, [e0] if clf else []])
    res = minimize(
        f,
        z0,
        jac=True,
        method="SLSQP",
        bounds=bounds,
        constraints=cons,
        options={"ftol": 1e-16, "maxiter": 500},
    )
    return res.x[:m], float(res.x[m]) if clf else 0.0


def clarabel_reference(pb: QPProblem, ours, agree_tol: float = AGREE_TOL):
    """Clarabel's ``(u, eps, status)`` for every environment (see the module doc).

    Stacks of 250 at a tight tolerance where the batched solver found a solution, one call
    (env by env inside) for the environments it calls infeasible or failed, then a lone
    re-solve of every environment whose stacked answer disagrees with ``ours`` by more than
    tolerance `agree_tol` (other settings where Clarabel reports a numerical failure: it
    occasionally cycles), and last an SLSQP polish of Clarabel's solution where that still
    disagrees.

    Returns:
        ``u, eps, status``, the number of lone re-solves, the number of polished solutions and
        the number of those where ours is not at least as good as Clarabel's answer.
    """
    stacked = _clarabel(1e-14, reduced=1e-9)
    lone = [
        _clarabel(1e-12, reduced=1e-9),
        _clarabel(1e-10, reduced=1e-8),
        _clarabel(1e-10, reduced=1e-8, equilibrate_enable=False),
        _clarabel(1e-10, reduced=1e-8, max_step_fraction=0.95),
    ]
    u = torch.zeros_like(pb.u_nom)
    eps = torch.zeros(pb.batch, dtype=F64)
    status = torch.zeros(pb.batch, dtype=torch.int64)

    def put(idx, sol):
        u[idx], eps[idx], status[idx] = sol.u, sol.eps, sol.status

    solved = torch.nonzero(ours.status == QPStatus.SOLVED).squeeze(-1)
    for chunk in solved.split(250):
        put(chunk, stacked.solve(pb.subset(chunk)))
    rest = torch.nonzero(ours.status != QPStatus.SOLVED).squeeze(-1)
    if rest.numel():
        put(rest, stacked.solve(pb.subset(rest)))
    again = (disagreement(pb, ours, u, eps, status) > agree_tol) | (status == QPStatus.FAILED)
    for i in torch.nonzero(again).squeeze(-1).tolist():
        idx = torch.tensor([i])
        for backend in lone:
            put(idx, backend.solve(pb.subset(idx)))
            if int(status[i]) != QPStatus.FAILED:
                break
    err = disagreement(pb, ours, u, eps, status)
    to_polish = (err > agree_tol) & torch.isfinite(err)  # both solved, answers differ
    # where Clarabel's own answer is off, ours must be at least as good as it: an objective no
    # higher, or Clarabel's point infeasible
    f_ours, f_cl = objective(pb, ours.u, ours.eps), objective(pb, u, eps)
    ours_as_good = (f_ours <= f_cl + 1e-9 * (1.0 + f_cl)) | (violation(pb, u, eps) > 1e-9)
    for i in torch.nonzero(to_polish).squeeze(-1).tolist():
        ui, ei = polish(pb, i, u[i].numpy(), float(eps[i]))
        u[i], eps[i] = torch.as_tensor(ui, dtype=F64), ei
    n_worse = int((to_polish & ~ours_as_good).sum())
    return u, eps, status, int(again.sum()), int(to_polish.sum()), n_worse


def objective(pb: QPProblem, u: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """``1/2 ||u - u_nom||^2 + p eps^2``: ``(B,)``."""
    return 0.5 * ((u - pb.u_nom) ** 2).sum(-1) + pb.slack_weight * eps**2


def violation(pb: QPProblem, u: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """Largest scaled constraint violation (rows and CLF normalised, over ``env_scale``)."""
    rows = (pb.lb - (pb.G * u[:, None, :]).sum(-1)) / pb.G.norm(dim=-1).clamp_min(1e-300)
    v = rows.clamp_min(0).amax(-1)
    if isinstance(pb.input_set, Box):
        v = torch.maximum(v, (u.abs() - pb.u_max).clamp_min(0).amax(-1))
    else:
        v = torch.maximum(v, (u.norm(dim=-1) - pb.u_max[:, 0]).clamp_min(0))
    v = torch.maximum(v, (-eps).clamp_min(0))
    if pb.has_clf:
        clf = ((pb.clf_a * u).sum(-1) - eps - pb.clf_c) / pb.clf_a.norm(dim=-1).clamp_min(1e-300)
        v = torch.maximum(v, clf.clamp_min(0))
    return v / env_scale(pb)


def disagreement(pb, ours, u, eps, status) -> torch.Tensor:
    """Scaled ``max(|du|, |deps|)`` where both solved; ``inf`` where the verdicts differ."""
    scale = torch.maximum(env_scale(pb), eps.abs())
    err = torch.maximum((ours.u - u).abs().amax(-1), (ours.eps - eps).abs()) / scale
    both = (ours.status == QPStatus.SOLVED) & (status == QPStatus.SOLVED)
    err = torch.where(both, err, torch.zeros_like(err))
    return torch.where(ours.status == status, err, torch.full_like(err, float("inf")))


def activity(pb: QPProblem, sol) -> dict[str, float]:
    """Fractions of the environments: solved, infeasible, with an active row / bound / CLF."""
    ok = sol.status == QPStatus.SOLVED
    sc = env_scale(pb)
    row_slack = ((pb.G * sol.u[:, None, :]).sum(-1) - pb.lb) / pb.G.norm(dim=-1)
    act_row = (row_slack <= 1e-7 * sc[:, None]).any(-1)
    if isinstance(pb.input_set, Box):
        act_u = ((pb.u_max - sol.u.abs()) <= 1e-7 * sc[:, None]).any(-1)
    else:
        act_u = pb.u_max[:, 0] - sol.u.norm(dim=-1) <= 1e-7 * sc
    act_clf = sol.eps > 1e-9

    def frac(x):
        return float((x & ok).double().mean())

    return {
        "solved": frac(ok),
        "infeasible": float((sol.status == QPStatus.INFEASIBLE).double().mean()),
        "active_row": frac(act_row),
        "active_bound": frac(act_u),
        "active_clf": frac(act_clf),
    }


# ----------------------------------------------------------------------------------- KKT
def kkt_residuals(pb: QPProblem, sol, idx: list[int]):
    """Worst scaled primal violation and stationarity residual over the environments ``idx``.

    The multipliers are recovered independently: nonnegative least squares of the objective's
    gradient on the (normalised) gradients of the constraints active at the solution.
    """
    p = pb.slack_weight
    worst_viol = worst_stat = 0.0
    scales = env_scale(pb)
    for i in idx:
        u = sol.u[i].numpy()
        e = float(sol.eps[i])
        m = u.shape[0]
        n = m + int(pb.has_clf)
        sc = float(scales[i])
        grad_f = np.concatenate([u - pb.u_nom[i].numpy(), [2 * p * e] if pb.has_clf else []])
        cons = []  # (value >= 0, gradient)
        for G_r, l_r in zip(pb.G[i].numpy(), pb.lb[i].numpy()):
            cons.append((G_r @ u - l_r, np.concatenate([G_r, np.zeros(n - m)])))
        if pb.has_clf:
            a, c = pb.clf_a[i].numpy(), float(pb.clf_c[i])
            cons.append((c - a @ u + e, np.concatenate([-a, [1.0]])))
            cons.append((e, np.concatenate([np.zeros(m), [1.0]])))
        umax = pb.u_max[i].numpy()
        if isinstance(pb.input_set, Box):
            for k in range(m):
                ek = np.zeros(n)
                ek[k] = 1.0
                cons.append((u[k] + umax[k], ek))
                cons.append((umax[k] - u[k], -ek))
        else:
            cons.append(
                (
                    (umax[0] ** 2 - u @ u) / (2 * umax[0]),
                    np.concatenate([-u / umax[0], np.zeros(n - m)]),
                )
            )
        active = []
        for value, grad in cons:
            gn = np.linalg.norm(grad)
            if gn == 0:
                continue
            worst_viol = max(worst_viol, -value / gn / sc)
            if value / gn <= 1e-8 * sc:
                active.append(grad / gn)
        if active:
            _, res = nnls(np.stack(active, 1), grad_f)
        else:
            res = np.linalg.norm(grad_f)
        worst_stat = max(worst_stat, res / (sc + np.linalg.norm(grad_f)))
    return worst_viol, worst_stat


# --------------------------------------------------------------------------------- tests
class TestBatchedQP:
    @pytest.mark.parametrize(
        "shape", SHAPES, ids=lambda s: f"{s[0]}-m{s[1]}-r{s[2]}-clf{int(s[3])}"
    )
    def test_agrees_with_clarabel(self, shape):
        set_name, m, r, clf = shape
        pb = make_instances(n_instances(shape), set_name, m, r, clf, seed=1 + SHAPES.index(shape))
        ours = EnumerationBackend().solve(pb)
        u, eps, status, n_lone, n_polished, n_worse = clarabel_reference(pb, ours)
        err = disagreement(pb, ours, u, eps, status)
        worst = int(err.argmax())
        assert float(err.max()) <= AGREE_TOL, (
            f"env {worst}: ours {ours.u[worst].tolist()} eps {float(ours.eps[worst])} "
            f"status {int(ours.status[worst])}; clarabel {u[worst].tolist()} "
            f"eps {float(eps[worst])} status {int(status[worst])}"
        )
        # the instances exercise every regime
        act = activity(pb, ours)
        assert 0.10 <= act["active_row"] <= 0.50, act
        assert act["infeasible"] >= 0.002, act
        assert act["active_bound"] >= 0.02, act
        if clf:
            assert act["active_clf"] >= 0.05, act
        if r > 1:  # joint infeasibility (not screened) occurs
            joint = (ours.status == QPStatus.INFEASIBLE) & (screen(pb) == QPStatus.SOLVED)
            assert int(joint.sum()) > 0
        assert n_polished <= 0.01 * pb.batch  # the comparison is with Clarabel's answers
        assert n_worse == 0
        print(
            f"{shape}: worst scaled disagreement {float(err.max()):.2e}, "
            f"{n_lone} lone re-solves, {n_polished} polished, {act}"
        )

    @pytest.mark.parametrize("p", [0.01, 1e4])
    @pytest.mark.parametrize("shape", [CRUISE, ("ball", 2, 1, True)], ids=["cruise", "docking"])
    def test_agrees_with_clarabel_other_slack_weights(self, shape, p):
        pb = make_instances(2_000, *shape, seed=77, slack_weight=p)
        ours = EnumerationBackend().solve(pb)
        u, eps, status, _, _, n_worse = clarabel_reference(pb, ours)
        assert float(disagreement(pb, ours, u, eps, status).max()) <= AGREE_TOL
        # with p = 0.01 Clarabel leaves eps ~1e-4 where it is 0 (a quarter of the docking
        # instances need the polish); ours always has the lower objective there
        assert n_worse == 0

    @pytest.mark.parametrize(
        "shape", SHAPES, ids=lambda s: f"{s[0]}-m{s[1]}-r{s[2]}-clf{int(s[3])}"
    )
    def test_kkt_conditions_hold(self, shape):
        set_name, m, r, clf = shape
        pb = make_instances(
            400,
            set_name,
            m,
            r,
            clf,
            seed=101 + SHAPES.index(shape),
            slack_weight=3.0 if clf and m == 2 else 100.0,
        )
        sol = EnumerationBackend().solve(pb)
        idx = torch.nonzero(sol.status == QPStatus.SOLVED).squeeze(-1)[:200].tolist()
        viol, stat = kkt_residuals(pb, sol, idx)
        assert viol <= 1e-9
        assert stat <= 1e-7
        assert torch.all(sol.eps >= 0)

    # -- closed forms -------------------------------------------------------------------
    def test_inactive_constraint_returns_nominal(self):
        pb = QPProblem(
            G=t([[[1.0, 2.0]]]),
            lb=t([[-100.0]]),
            u_max=t([[1.0, 1.0]]),
            input_set=Box(),
            u_nom=t([[0.3, -0.4]]),
            clf_a=t([[1.0, 0.0]]),
            clf_c=t([5.0]),
            slack_weight=10.0,
        )
        sol = EnumerationBackend().solve(pb)
        assert int(sol.status) == QPStatus.SOLVED
        torch.testing.assert_close(sol.u, pb.u_nom, rtol=0, atol=1e-14)
        assert float(sol.eps) == 0.0

    def test_single_active_row_1d(self):
        pb = QPProblem(
            G=t([[[2.0]], [[-4.0]]]),
            lb=t([[1.0], [1.0]]),
            u_max=t([[3.0], [3.0]]),
            input_set=Box(),
            u_nom=t([[0.0], [0.0]]),
        )
        sol = EnumerationBackend().solve(pb)
        torch.testing.assert_close(sol.u, t([[0.5], [-0.25]]), rtol=0, atol=1e-14)

    def test_box_clipping(self):
        pb = QPProblem(
            G=t([[[0.0, 1.0]]]),
            lb=t([[-10.0]]),
            u_max=t([[1.0, 2.0]]),
            input_set=Box(),
            u_nom=t([[3.0, -5.0]]),
        )
        sol = EnumerationBackend().solve(pb)
        torch.testing.assert_close(sol.u, t([[1.0, -2.0]]), rtol=0, atol=1e-14)

    @pytest.mark.parametrize("lo,R,y", [(0.6, 1.0, 2.0), (0.3, 2.0, 5.0), (-0.5, 1.5, 3.0)])
    def test_ball_with_active_row(self, lo, R, y):
        # min ||u - (0, y)||^2 s.t. u_1 >= lo, ||u|| <= R, with y > R > |lo|: when lo > 0 the
        # projection onto the disk, (0, R), violates the row, so the optimum is the corner
        # (lo, sqrt(R^2 - lo^2)); stationarity (lo, h - y) = lam (1, 0) - 2 nu (lo, h) gives
        # nu = (y - h) / (2 h) >= 0 and lam = lo (1 + 2 nu) >= 0. When lo < 0 the row is slack.
        pb = QPProblem(
            G=t([[[1.0, 0.0]]]), lb=t([[lo]]), u_max=t([[R]]), input_set=Ball(), u_nom=t([[0.0, y]])
        )
        sol = EnumerationBackend().solve(pb)
        expected = t([[lo, (R * R - lo * lo) ** 0.5]]) if lo > 0 else t([[0.0, R]])
        torch.testing.assert_close(sol.u, expected, rtol=0, atol=1e-12)

    def test_ball_row_and_clf_3d(self):
        # the row and the CLF pin u_1 = l and u_2 = eps + c/a (eps >= 0 costs p eps^2);
        # with u_nom = (l, 0, y) and y large the ball is active too
        sol = EnumerationBackend().solve(
            QPProblem(
                G=t([[[1.0, 0.0, 0.0]]]),
                lb=t([[0.5]]),
                u_max=t([[1.0]]),
                input_set=Ball(),
                u_nom=t([[0.5, 0.0, 3.0]]),
                clf_a=t([[0.0, -1.0, 0.0]]),
                clf_c=t([-0.4]),
                slack_weight=1e3,
            )
        )
        u, e = sol.u[0], float(sol.eps[0])
        assert abs(float(u[0]) - 0.5) < 1e-12
        assert abs(float(u.norm()) - 1.0) < 1e-12
        assert float(u[1]) >= 0.4 - e - 1e-12
        ref = ClarabelBackend(tol=1e-10).solve(
            QPProblem(
                G=t([[[1.0, 0.0, 0.0]]]),
                lb=t([[0.5]]),
                u_max=t([[1.0]]),
                input_set=Ball(),
                u_nom=t([[0.5, 0.0, 3.0]]),
                clf_a=t([[0.0, -1.0, 0.0]]),
                clf_c=t([-0.4]),
                slack_weight=1e3,
            )
        )
        torch.testing.assert_close(sol.u, ref.u, rtol=0, atol=1e-6)

    @pytest.mark.parametrize("p", [0.5, 100.0])
    def test_clf_slack_closed_form(self, p):
        # min u^2/2 + p eps^2 s.t. u - eps <= -1: eps = u + 1, u = -2p / (1 + 2p)
        pb = QPProblem(
            G=t([[[1.0]]]),
            lb=t([[-10.0]]),
            u_max=t([[5.0]]),
            input_set=Box(),
            u_nom=t([[0.0]]),
            clf_a=t([[1.0]]),
            clf_c=t([-1.0]),
            slack_weight=p,
        )
        sol = EnumerationBackend().solve(pb)
        assert abs(float(sol.u) + 2 * p / (1 + 2 * p)) < 1e-14
        assert abs(float(sol.eps) - 1 / (1 + 2 * p)) < 1e-14

    def test_degenerate_rows(self):
        # duplicated row, zero row with a slack bound, two opposite rows pinning u_0 = 0.3
        pb = QPProblem(
            G=t([[[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]], [[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]]]),
            lb=t([[1.0, 1.0, -1.0], [0.3, -0.3, 0.0]]),
            u_max=t([[2.0, 2.0], [1.0, 1.0]]),
            input_set=Box(),
            u_nom=t([[0.0, 0.0], [-1.0, 0.7]]),
        )
        sol = EnumerationBackend().solve(pb)
        assert sol.status.tolist() == [QPStatus.SOLVED, QPStatus.SOLVED]
        torch.testing.assert_close(sol.u, t([[0.5, 0.5], [0.3, 0.7]]), rtol=0, atol=1e-12)

    def test_joint_infeasibility(self):
        # u >= 0.5 and u <= 0.2: each row is feasible alone in |u| <= 1, not together
        pb = QPProblem(
            G=t([[[1.0], [-1.0]], [[1.0], [-1.0]]]),
            lb=t([[0.5, -0.2], [0.1, -0.2]]),
            u_max=t([[1.0], [1.0]]),
            input_set=Box(),
            u_nom=t([[0.0], [0.0]]),
        )
        sol = EnumerationBackend().solve(pb)
        assert sol.status.tolist() == [QPStatus.INFEASIBLE, QPStatus.SOLVED]
        torch.testing.assert_close(sol.u[0], best_effort_control(pb)[0])
        assert abs(float(sol.u[1, 0]) - 0.1) < 1e-14

    # -- robustness ---------------------------------------------------------------------
    @pytest.mark.parametrize("set_name", ["box", "ball"])
    def test_nan_fails_only_its_environment(self, set_name):
        pb = make_instances(64, set_name, 2, 1 if set_name == "ball" else 2, True, seed=3)
        clean = EnumerationBackend().solve(pb)
        G, lb, u_max = pb.G.clone(), pb.lb.clone(), pb.u_max.clone()
        u_nom, a, c = pb.u_nom.clone(), pb.clf_a.clone(), pb.clf_c.clone()
        G[3, 0, 1] = float("nan")
        lb[10, 0] = float("inf")
        u_nom[20, 0] = float("nan")
        c[30] = float("-inf")
        a[40, 1] = float("nan")
        u_max[50, 0] = float("nan")
        bad = [3, 10, 20, 30, 40, 50]
        sol = EnumerationBackend().solve(QPProblem(G, lb, u_max, pb.input_set, u_nom, a, c, 100.0))
        assert torch.all(sol.status[bad] == QPStatus.FAILED)
        keep = torch.ones(64, dtype=torch.bool)
        keep[bad] = False
        assert torch.equal(sol.status[keep], clean.status[keep])
        torch.testing.assert_close(sol.u[keep], clean.u[keep], rtol=0, atol=1e-13)
        torch.testing.assert_close(sol.eps[keep], clean.eps[keep], rtol=0, atol=1e-13)
        assert torch.isfinite(sol.u).all() and torch.isfinite(sol.eps).all()

    def test_chunking_matches_one_pass(self):
        pb = make_instances(120, "box", 3, 3, True, seed=11)
        one = EnumerationBackend(chunk_elements=1 << 24).solve(pb)  # a single chunk
        for backend in (
            EnumerationBackend(),
            EnumerationBackend(chunk_elements=1),
        ):  # ~25 / 1 per chunk
            sol = backend.solve(pb)
            assert torch.equal(one.status, sol.status)
            torch.testing.assert_close(one.u, sol.u, rtol=0, atol=1e-13)
            torch.testing.assert_close(one.eps, sol.eps, rtol=0, atol=1e-13)

    @pytest.mark.parametrize("set_name,m,r,clf", [("box", 3, 3, False), ("ball", 2, 1, True)])
    def test_early_exit_matches_the_enumeration(self, set_name, m, r, clf):
        """Where the nominal control is feasible it is returned; elsewhere nothing changes."""
        from safe_metarl.safety.qp_batched import nominal_is_optimal

        pb = make_instances(400, set_name, m, r, clf, seed=3)
        half = torch.arange(400) % 2 == 0  # make half the nominals feasible: u_nom = 0, rows slack
        pb.u_nom[half] = 0.0
        pb.lb[half] = -1.0 - pb.lb[half].abs()
        if clf:
            pb.clf_c[half] = pb.clf_c[half].abs() + 1.0
        trivial = nominal_is_optimal(pb)
        assert trivial[half].all() and 0 < int(trivial.sum()) < 400
        backend = EnumerationBackend()
        sol = backend.solve(pb)
        u_all, eps_all, found = backend._solve_clean(pb)  # the enumeration on every env
        ok = sol.status == QPStatus.SOLVED
        assert torch.equal(found & (screen(pb) == QPStatus.SOLVED), ok)
        torch.testing.assert_close(sol.u[ok], u_all[ok], rtol=0, atol=1e-12)
        torch.testing.assert_close(sol.eps[ok], eps_all[ok], rtol=0, atol=1e-12)
        assert torch.equal(sol.u[trivial], pb.u_nom[trivial])

    def test_float32_close_to_float64(self):
        pb = make_instances(500, "ball", 2, 1, True, seed=5)
        sol64 = EnumerationBackend().solve(pb)
        pb32 = QPProblem(
            *(x.float() for x in (pb.G, pb.lb, pb.u_max)),
            pb.input_set,
            pb.u_nom.float(),
            pb.clf_a.float(),
            pb.clf_c.float(),
            pb.slack_weight,
        )
        sol32 = EnumerationBackend().solve(pb32)
        both = (sol32.status == QPStatus.SOLVED) & (sol64.status == QPStatus.SOLVED)
        assert float(both.double().mean()) > 0.95
        err = (sol32.u.double() - sol64.u).abs().amax(-1) / env_scale(pb)
        assert float(err[both].max()) < 1e-3

    def test_empty_batch_and_registry(self):
        backend = make_qp_backend("enumerate", tol=1e-10)
        assert isinstance(backend, EnumerationBackend) and backend.name == "enumerate"
        pb = make_instances(4, "box", 2, 2, False, seed=0).subset(torch.zeros(0, dtype=torch.long))
        sol = backend.solve(pb)
        assert sol.u.shape == (0, 2) and sol.status.shape == (0,)

    def test_benchmark_smoke(self):
        out = benchmark(B=8, reps=1)
        assert {"batched_s", "clarabel_s", "speedup"} <= set(out)
        assert out["batched_s"] > 0 and out["clarabel_s"] > 0
        # (not compared: the stacked Clarabel default, tol = 1e-8, is itself ~1e-2 off in u)
