"""The batched dual active-set QP solver (`qp: batched`) against Clarabel and the enumeration.

The Clarabel reference (stacked at a tight tolerance, lone re-solves and an SLSQP polish
where the stack is off) is the one of `tests/safety/test_qp_batched.py`."""

from __future__ import annotations

import pytest
import torch

from safe_metarl.maths.sets import Box
from safe_metarl.safety.qp import QPProblem, QPSolution, QPStatus, screen
from safe_metarl.safety.qp_active import ActiveSet, ActiveSetBackend
from safe_metarl.safety.qp_backends import make_qp_backend
from safe_metarl.safety.qp_batched import EnumerationBackend
from tests.safety.test_qp_batched import (
    activity,
    clarabel_reference,
    disagreement,
    env_scale,
    make_instances,
)

F64 = torch.float64
TOL = 1e-7  # scaled max(|du|, |deps|) against Clarabel
BOX = [("box", m, r, clf) for m in (1, 2, 3) for r in (1, 2, 3) for clf in (False, True)]
BALL = [("ball", m, 1, clf) for m in (2, 3) for clf in (False, True)]
INSPECTION = ("box", 3, 3, False)


def ids(shape) -> str:
    return f"{shape[0]}-m{shape[1]}-r{shape[2]}-clf{int(shape[3])}"


def method() -> ActiveSetBackend:
    """The active-set method on every box shape (no dispatch of small shapes)."""
    return ActiveSetBackend(enumerate_below=0)


def scaled_diff(pb, a, b) -> torch.Tensor:
    both = (a.status == QPStatus.SOLVED) & (b.status == QPStatus.SOLVED)
    err = torch.maximum((a.u - b.u).abs().amax(-1), (a.eps - b.eps).abs()) / env_scale(pb)
    return torch.where(both, err, torch.zeros_like(err))


class TestActiveSetQP:
    @pytest.mark.parametrize("shape", BOX + BALL, ids=ids)
    def test_agrees_with_clarabel(self, shape):
        pb = make_instances(300, *shape, seed=500 + (BOX + BALL).index(shape))
        backend = method()
        ours = backend.solve(pb)
        u, eps, status, _, _, n_worse = clarabel_reference(pb, ours, agree_tol=TOL)
        assert torch.equal(status, ours.status)
        err = disagreement(pb, ours, u, eps, status)
        assert float(err.max()) <= TOL, f"env {int(err.argmax())}: {float(err.max()):.2e}"
        assert n_worse == 0
        act = activity(pb, ours)
        assert act["active_row"] >= 0.1 and act["active_bound"] >= 0.02, act
        if shape[0] == "box":  # the method itself settled (nearly) every non-trivial env
            assert backend.last_stats["fallback"] <= 0.03 * pb.batch, backend.last_stats
            assert backend.last_stats["active_set"] >= 0.3 * pb.batch, backend.last_stats

    @pytest.mark.parametrize("p", [0.01, 1e4])
    @pytest.mark.parametrize("shape", [("box", 1, 1, True), ("box", 3, 3, True)], ids=ids)
    def test_agrees_with_clarabel_other_slack_weights(self, shape, p):
        pb = make_instances(300, *shape, seed=77, slack_weight=p)
        ours = method().solve(pb)
        u, eps, status, _, _, n_worse = clarabel_reference(pb, ours, agree_tol=TOL)
        assert torch.equal(status, ours.status)
        assert float(disagreement(pb, ours, u, eps, status).max()) <= TOL
        assert n_worse == 0

    @pytest.mark.parametrize("shape", [INSPECTION, ("box", 2, 3, True)], ids=ids)
    def test_infeasible_statuses_match_clarabel(self, shape):
        """Jointly infeasible rows (not caught by the per-row screen) are certified."""
        pb = make_instances(600, *shape, seed=41)
        backend = method()
        ours = backend.solve(pb)
        _, _, status, *_ = clarabel_reference(pb, ours, agree_tol=TOL)
        assert torch.equal(status, ours.status)
        joint = (ours.status == QPStatus.INFEASIBLE) & (screen(pb) == QPStatus.SOLVED)
        assert int(joint.sum()) >= 3
        assert backend.last_stats["infeasible"] >= int(joint.sum()) - backend.last_stats["fallback"]

    @pytest.mark.parametrize("shape", BOX, ids=ids)
    def test_equals_the_enumeration(self, shape):
        pb = make_instances(1500, *shape, seed=7)
        ours, ref = method().solve(pb), EnumerationBackend().solve(pb)
        assert torch.equal(ours.status, ref.status)
        assert float(scaled_diff(pb, ours, ref).max()) <= 1e-10

    def test_iteration_cap_falls_back_to_the_enumeration(self):
        pb = make_instances(400, *INSPECTION, seed=9)
        capped = ActiveSetBackend(max_iter=1, enumerate_below=0)
        ours, ref = capped.solve(pb), EnumerationBackend().solve(pb)
        assert capped.last_stats["fallback"] > 50
        assert torch.equal(ours.status, ref.status)
        assert float(scaled_diff(pb, ours, ref).max()) <= 1e-10

    @pytest.mark.parametrize("shape", [INSPECTION, ("box", 3, 2, True)], ids=ids)
    def test_warm_start_equals_cold(self, shape):
        pb = make_instances(500, *shape, seed=13)
        cold_backend = method()
        cold = cold_backend.solve(pb)
        # the solved problems from their own optimal working sets: settled at once
        solved = torch.nonzero(cold.status == QPStatus.SOLVED).squeeze(-1)
        sub = pb.subset(solved)
        again = cold_backend.solve(sub, active=cold_backend.last_active.subset(solved))
        assert cold_backend.last_stats["iterations"] == 0
        assert cold_backend.last_stats["active_set"] > 0.5 * solved.numel()
        assert torch.equal(again.status, cold.status[solved])
        cold_sub = QPSolution(cold.u[solved], cold.eps[solved], cold.status[solved])
        assert float(scaled_diff(sub, again, cold_sub).max()) <= 1e-12
        # perturbed problems from the previous working sets (as a filter's next step)
        gen = torch.Generator().manual_seed(0)
        pb2 = QPProblem(
            pb.G * (1 + 0.05 * torch.randn(pb.G.shape, generator=gen, dtype=F64)),
            pb.lb,
            pb.u_max,
            pb.input_set,
            pb.u_nom + 0.1 * torch.randn(pb.u_nom.shape, generator=gen, dtype=F64),
            pb.clf_a,
            pb.clf_c,
            pb.slack_weight,
        )
        warm_backend = ActiveSetBackend(warm_start=True, enumerate_below=0)
        warm_backend.solve(pb)
        warm = warm_backend.solve(pb2)
        cold2 = method().solve(pb2)
        assert torch.equal(warm.status, cold2.status)
        assert float(scaled_diff(pb2, warm, cold2).max()) <= 1e-10
        # a start that breaks the invariant (every row "active") is ignored, not trusted
        B, k, n = pb.batch, pb.G.shape[1] + int(pb.has_clf), pb.m + int(pb.has_clf)
        bad = ActiveSet(
            torch.ones(B, k, dtype=torch.bool),
            torch.zeros(B, n, dtype=torch.bool),
            torch.zeros(B, n, dtype=torch.bool),
        )
        forced = method().solve(pb, active=bad)
        assert torch.equal(forced.status, cold.status)
        assert float(scaled_diff(pb, forced, cold).max()) <= 1e-10

    @pytest.mark.parametrize("shape", [INSPECTION, ("box", 2, 2, True)], ids=ids)
    def test_nan_fails_only_its_environment(self, shape):
        pb = make_instances(64, *shape, seed=3)
        clean = method().solve(pb)
        G, lb, u_max, u_nom = pb.G.clone(), pb.lb.clone(), pb.u_max.clone(), pb.u_nom.clone()
        G[3, 0, 1] = float("nan")
        lb[10, -1] = float("inf")
        u_nom[20, 0] = float("nan")
        u_max[50, 0] = float("nan")
        bad = [3, 10, 20, 50]
        a, c = pb.clf_a, pb.clf_c
        if pb.has_clf:
            a, c = a.clone(), c.clone()
            a[40, 1], c[30] = float("nan"), float("-inf")
            bad += [30, 40]
        sol = method().solve(QPProblem(G, lb, u_max, pb.input_set, u_nom, a, c, pb.slack_weight))
        assert torch.all(sol.status[bad] == QPStatus.FAILED)
        keep = torch.ones(64, dtype=torch.bool)
        keep[bad] = False
        assert torch.equal(sol.status[keep], clean.status[keep])
        torch.testing.assert_close(sol.u[keep], clean.u[keep], rtol=0, atol=1e-13)
        torch.testing.assert_close(sol.eps[keep], clean.eps[keep], rtol=0, atol=1e-13)
        assert torch.isfinite(sol.u).all() and torch.isfinite(sol.eps).all()

    def test_float32_close_to_float64(self):
        pb = make_instances(500, *INSPECTION, seed=5)
        sol64 = method().solve(pb)
        pb32 = QPProblem(
            pb.G.float(), pb.lb.float(), pb.u_max.float(), pb.input_set, pb.u_nom.float()
        )
        backend = method()
        sol32 = backend.solve(pb32)
        assert sol32.u.dtype == torch.float32
        both = (sol32.status == QPStatus.SOLVED) & (sol64.status == QPStatus.SOLVED)
        assert float(both.double().mean()) > 0.95
        err = (sol32.u.double() - sol64.u).abs().amax(-1) / env_scale(pb)
        assert float(err[both].max()) < 1e-4
        assert backend.last_stats["active_set"] > 0.5 * pb.batch

    def test_closed_form_vertex(self):
        # min ||u||^2 s.t. u_0 + u_1 >= 1.5, |u_0| <= 0.6: the row and the bound are active
        pb = QPProblem(
            G=torch.tensor([[[1.0, 1.0]]], dtype=F64),
            lb=torch.tensor([[1.5]], dtype=F64),
            u_max=torch.tensor([[0.6, 2.0]], dtype=F64),
            input_set=Box(),
            u_nom=torch.zeros(1, 2, dtype=F64),
        )
        backend = method()
        sol = backend.solve(pb)
        torch.testing.assert_close(sol.u, torch.tensor([[0.6, 0.9]], dtype=F64), rtol=0, atol=1e-15)
        w = backend.last_active
        assert w.rows.tolist() == [[True]] and w.upper.tolist() == [[True, False]]

    def test_degenerate_rows(self):
        # duplicated row, zero row with a slack bound, two opposite rows pinning u_0 = 0.3
        t = lambda v: torch.tensor(v, dtype=F64)  # noqa: E731
        pb = QPProblem(
            G=t([[[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]], [[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]]]),
            lb=t([[1.0, 1.0, -1.0], [0.3, -0.3, 0.0]]),
            u_max=t([[2.0, 2.0], [1.0, 1.0]]),
            input_set=Box(),
            u_nom=t([[0.0, 0.0], [-1.0, 0.7]]),
        )
        backend = method()
        sol = backend.solve(pb)
        assert sol.status.tolist() == [QPStatus.SOLVED, QPStatus.SOLVED]
        assert backend.last_stats["active_set"] == 2
        torch.testing.assert_close(sol.u, t([[0.5, 0.5], [0.3, 0.7]]), rtol=0, atol=1e-14)

    def test_joint_infeasibility_is_certified(self):
        # u >= 0.5 and u <= 0.2: each row is feasible alone in |u| <= 1, not together
        t = lambda v: torch.tensor(v, dtype=F64)  # noqa: E731
        pb = QPProblem(
            G=t([[[1.0], [-1.0]], [[1.0], [-1.0]]]),
            lb=t([[0.5, -0.2], [0.1, -0.2]]),
            u_max=t([[1.0], [1.0]]),
            input_set=Box(),
            u_nom=t([[0.0], [0.0]]),
        )
        backend = method()
        sol = backend.solve(pb)
        assert sol.status.tolist() == [QPStatus.INFEASIBLE, QPStatus.SOLVED]
        assert backend.last_stats["infeasible"] == 1 and backend.last_stats["fallback"] == 0
        assert abs(float(sol.u[1, 0]) - 0.1) < 1e-15

    def test_registry_and_dispatch(self):
        backend = make_qp_backend("batched")
        assert isinstance(backend, ActiveSetBackend) and backend.name == "batched"
        assert isinstance(make_qp_backend("enumerate"), EnumerationBackend)
        # cruise's shape (8 candidates) and the ball go to the enumeration whole
        for shape in [("box", 1, 1, True), ("ball", 2, 1, True)]:
            pb = make_instances(50, *shape, seed=1)
            sol, ref = backend.solve(pb), EnumerationBackend().solve(pb)
            assert backend.last_stats == {"enumerated": 50}
            assert torch.equal(sol.u, ref.u) and torch.equal(sol.status, ref.status)
        backend.solve(make_instances(50, *INSPECTION, seed=1))
        assert backend.last_stats["active_set"] > 0
        empty = make_instances(4, *INSPECTION, seed=0).subset(torch.zeros(0, dtype=torch.long))
        assert backend.solve(empty).u.shape == (0, 3)


def test_config_accepts_every_registered_backend():
    from safe_metarl.bench.common import compose_cfg
    from safe_metarl.safety.qp_backends import BACKENDS
    from safe_metarl.validate import check_config

    for name in BACKENDS:
        check_config(compose_cfg("inspection", qp=name))  # raises on an invalid config
    with pytest.raises(ValueError, match="valid choices: batched, clarabel, enumerate"):
        check_config(compose_cfg("inspection", qp="osqp"))
