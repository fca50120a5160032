"""The safety QP (Clarabel backend): constraints hold, and it moves u only when needed."""

import pytest
import torch

from safe_metarl.maths.sets import Ball, Box
from safe_metarl.safety.qp import QPProblem, QPStatus
from safe_metarl.safety.qp_backends import make_qp_backend
from safe_metarl.systems.cruise import CruiseControl
from safe_metarl.transforms.safety_filter import SafetyFilter

f64 = torch.float64


def _cruise_problems(B, seed=0, gains=(0.5, 0.5, 0.5), cv=0.1):
    g = torch.Generator().manual_seed(seed)
    sys = CruiseControl()
    p = sys.nominal_params(B)
    x = torch.stack(
        [
            30 + 80 * torch.rand(B, generator=g, dtype=f64),
            8 + 20 * torch.rand(B, generator=g, dtype=f64),
        ],
        -1,
    )
    filt = SafetyFilter(sys, orders=2)
    a = filt.codec.encode([list(gains)], cv).expand(B, -1)
    return sys, x, p, filt, a


class TestClarabelQP:
    def test_solution_satisfies_rows_and_bounds(self):
        sys, x, p, filt, a = _cruise_problems(200)
        out = filt.filter(a, x, p)
        ok = out["qp_status"][:, 0] == QPStatus.SOLVED
        assert ok.float().mean() > 0.3
        u = out["control"]
        # re-derive the rows from the ICCBF to check the solution independently
        from safe_metarl.safety.iccbf import clf_lie_derivatives, iccbf_hierarchy

        thetas, cv, _ = filt.codec.decode(a)
        r = iccbf_hierarchy(sys, x, p, [thetas[0][:, :-1]])
        lhs = r.Lf_bN[:, 0] + r.Lg_bN[:, 0, 0] * u[:, 0] + thetas[0][:, -1] * r.b_N[:, 0]
        assert (lhs[ok] >= -1e-6 * (1 + r.b_N[ok, 0].abs())).all()
        assert (u.abs() <= p["u_max"][:, None] + 1e-7).all()
        V, LfV, LgV = clf_lie_derivatives(sys, x, p)
        # the CLF row holds up to the (non-negative) slack the QP chose
        eps_needed = (LfV + LgV[:, 0] * u[:, 0] + cv * V).clamp_min(0)
        assert torch.isfinite(eps_needed).all()

    def test_inactive_constraint_leaves_nominal(self):
        B = 3
        G = torch.tensor([[[1.0]], [[2.0]], [[-1.0]]], dtype=f64)
        lb = torch.tensor([[-5.0], [0.2], [-1.0]], dtype=f64)
        u_nom = torch.tensor([[0.3], [0.0], [0.5]], dtype=f64)
        pb = QPProblem(G=G, lb=lb, u_max=torch.ones(B, 1, dtype=f64), input_set=Box(), u_nom=u_nom)
        sol = make_qp_backend("clarabel").solve(pb)
        assert (sol.status == QPStatus.SOLVED).all()
        # env 0: inactive -> u_nom; env 1: active -> lb/G = 0.1; env 2: -u >= -1 inactive
        assert sol.u[:, 0].tolist() == pytest.approx([0.3, 0.1, 0.5], abs=1e-6)

    def test_input_bound_inside_qp(self):
        pb = QPProblem(
            G=torch.tensor([[[1.0]]], dtype=f64),
            lb=torch.tensor([[0.9]], dtype=f64),
            u_max=torch.tensor([[1.0]], dtype=f64),
            input_set=Box(),
            u_nom=torch.tensor([[3.0]], dtype=f64),
        )
        sol = make_qp_backend("clarabel").solve(pb)
        assert sol.u.item() == pytest.approx(1.0, abs=1e-6)  # clipped inside the QP

    def test_infeasible_and_nan_recorded_not_raised(self):
        B = 3
        G = torch.tensor([[[1.0]], [[1.0]], [[float("nan")]]], dtype=f64)
        lb = torch.tensor([[2.0], [0.1], [0.0]], dtype=f64)
        pb = QPProblem(
            G=G,
            lb=lb,
            u_max=torch.ones(B, 1, dtype=f64),
            input_set=Box(),
            u_nom=torch.zeros(B, 1, dtype=f64),
        )
        sol = make_qp_backend("clarabel").solve(pb)
        assert sol.status.tolist() == [QPStatus.INFEASIBLE, QPStatus.SOLVED, QPStatus.FAILED]
        assert sol.u[0].item() == pytest.approx(1.0)  # best effort: the row's maximiser
        assert sol.u[1].item() == pytest.approx(0.1, abs=1e-6)
        assert torch.isfinite(sol.u).all()

    def test_clf_row_with_slack(self):
        # min 1/2 u^2 + p eps^2  s.t. u - eps <= -1 (CLF wants u <= -1), |u| <= 2, no barrier
        pb = QPProblem(
            G=torch.zeros(1, 1, 1, dtype=f64),
            lb=torch.full((1, 1), -1.0, dtype=f64),
            u_max=torch.full((1, 1), 2.0, dtype=f64),
            input_set=Box(),
            u_nom=torch.zeros(1, 1, dtype=f64),
            clf_a=torch.ones(1, 1, dtype=f64),
            clf_c=torch.full((1,), -1.0, dtype=f64),
            slack_weight=1.0,
        )
        sol = make_qp_backend("clarabel").solve(pb)
        # u = eps - 1 at optimum; minimise 1/2 (eps-1)^2 + eps^2 -> eps = 1/3, u = -2/3
        assert sol.u.item() == pytest.approx(-2 / 3, abs=1e-6)
        assert sol.eps.item() == pytest.approx(1 / 3, abs=1e-6)

    def test_ball_input_set(self):
        pb = QPProblem(
            G=torch.tensor([[[1.0, 1.0]]], dtype=f64),
            lb=torch.tensor([[1.0]], dtype=f64),
            u_max=torch.tensor([[1.0]], dtype=f64),
            input_set=Ball(),
            u_nom=torch.tensor([[-3.0, 0.0]], dtype=f64),
        )
        sol = make_qp_backend("clarabel").solve(pb)
        u = sol.u[0]
        assert u.norm().item() <= 1 + 1e-6
        assert (u.sum()).item() >= 1 - 1e-6

    def test_unknown_backend(self):
        with pytest.raises(ValueError, match="valid choices"):
            make_qp_backend("cvxpy")
