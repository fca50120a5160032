"""Input sets: support function, infimum (exact and smooth), projection, containment, cones."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import ClassVar

import clarabel
import numpy as np
import pytest
import scipy.sparse as sp
import torch

from safe_metarl.maths import da
from safe_metarl.maths.sets import INPUT_SETS, Ball, Box, InputSet, input_set
from safe_metarl.systems import ops

F64 = torch.float64
# (set, m): the shapes the scenarios use (cruise, inspection's box; docking's ball) and more
CASES = [(Box(), 1), (Box(), 3), (Ball(), 2), (Ball(), 3)]
ids = [f"{s.name}-m{m}" for s, m in CASES]


def _bounds(U: InputSet, B: int, m: int, gen) -> torch.Tensor:
    return torch.rand(B, U.bound_size(m), generator=gen, dtype=F64) * 2.0 + 0.1


def _points(U: InputSet, u_max: torch.Tensor, m: int, n: int, gen) -> torch.Tensor:
    """`(B, n, m)` points of U: a box's corners (all of them), a ball's sphere (sampled)."""
    B = u_max.shape[0]
    if isinstance(U, Box):
        corners = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=m)), dtype=F64)
        return corners[None] * u_max[:, None, :]
    d = torch.randn(B, n, m, generator=gen, dtype=F64)
    return d / d.norm(dim=-1, keepdim=True) * u_max[:, None, :]


class TestSupport:
    @pytest.mark.parametrize("U,m", CASES, ids=ids)
    def test_support_is_the_max_over_the_set(self, U, m):
        gen = torch.Generator().manual_seed(0)
        B = 200
        a = torch.randn(B, m, generator=gen, dtype=F64) * 10.0 ** torch.randint(-3, 3, (B, 1))
        a[:5] = 0.0
        u_max = _bounds(U, B, m, gen)
        pts = _points(U, u_max, m, 20_000, gen)
        brute = (pts * a[:, None, :]).sum(-1).amax(-1)
        sigma = U.support(a, u_max)
        assert (brute <= sigma * (1 + 1e-12) + 1e-300).all()  # every point of U is below it
        if isinstance(U, Box):  # the corners are the extreme points: attained exactly
            torch.testing.assert_close(brute, sigma, rtol=1e-14, atol=0.0)
        else:  # dense samples of the sphere come close (a cap of 20 000 samples)
            assert ((sigma - brute) <= 0.1 * sigma).all()
        # the support point attains it and lies in U
        star = U.support_point(a, u_max)
        torch.testing.assert_close((star * a).sum(-1), sigma, rtol=1e-13, atol=1e-300)
        assert U.contains(star, u_max, slack=1e-12).all()
        # the infimum is minus the support (the ball's with the zero-safe norm: to rounding)
        torch.testing.assert_close(U.infimum(a, u_max), -sigma, rtol=1e-15, atol=0)

    @pytest.mark.parametrize("U,m", CASES, ids=ids)
    def test_rows_broadcast_over_the_bound(self, U, m):
        gen = torch.Generator().manual_seed(1)
        G = torch.randn(6, 4, m, generator=gen, dtype=F64)  # (B, r, m): QP rows
        u_max = _bounds(U, 6, m, gen)
        rows = U.support(G, u_max)
        assert rows.shape == (6, 4)
        for r in range(4):
            torch.testing.assert_close(rows[:, r], U.support(G[:, r], u_max), rtol=0, atol=0)

    def test_hand_cases(self):
        a = torch.tensor([[3.0, -4.0]], dtype=F64)
        assert Box().infimum(a, torch.tensor([[1.0, 2.0]], dtype=F64)).item() == -(3 + 8)
        assert Ball().infimum(a, torch.tensor([[2.0]], dtype=F64)).item() == -10.0
        Lg = torch.tensor([[0.5, -2.0, 0.0]], dtype=F64)
        u = torch.tensor([[1.0, 2.0, 3.0]], dtype=F64)
        assert Box().infimum(Lg, u).item() == pytest.approx(-4.5)
        assert Ball().infimum(Lg[:, :2], u[:, :1]).item() == pytest.approx(-(4.25**0.5))
        star = Box().support_point(a, torch.tensor([[1.0, 2.0]], dtype=F64))
        assert star.tolist() == [[1.0, -2.0]]

    @pytest.mark.parametrize("U,m", CASES, ids=ids)
    def test_da_infimum_matches_tensors(self, U, m):
        """On a DA the constant part is the tensor value, the linear part its gradient."""
        gen = torch.Generator().manual_seed(2)
        x0 = torch.randn(8, m, generator=gen, dtype=F64) + 2.0  # away from the kinks
        u_max = _bounds(U, 8, m, gen)
        X = ops.expand_state(x0, order=2)
        for eps in (None, 0.3):
            d = U.infimum(X, u_max, eps)
            torch.testing.assert_close(d.const, U.infimum(x0, u_max, eps), rtol=1e-14, atol=0)
            xg = x0.clone().requires_grad_(True)
            (grad,) = torch.autograd.grad(U.infimum(xg, u_max, eps).sum(), xg)
            torch.testing.assert_close(d.linear(), grad, rtol=1e-12, atol=1e-14)

    def test_ball_infimum_is_twice_differentiable_at_zero(self):
        """`L_g h = 0` of a relative-degree-2 barrier: the recursion differentiates again."""
        x = torch.zeros(3, 2, dtype=F64, requires_grad=True)
        (g,) = torch.autograd.grad(
            Ball().infimum(x, torch.ones(3, 1, dtype=F64)).sum(), x, create_graph=True
        )
        (h,) = torch.autograd.grad(g.sum(), x)
        assert torch.isfinite(g).all() and torch.isfinite(h).all()


class TestSmoothInfimum:
    @pytest.mark.parametrize("U,m", [(Box(), 3), (Ball(), 2), (Box(), 1)], ids=str)
    def test_lower_bound_of_exact_infimum(self, U, m):
        g = torch.Generator().manual_seed(0)
        B = 4000
        Lg = (
            torch.randn(B, m, generator=g, dtype=F64) * torch.logspace(-6, 1, B, dtype=F64)[:, None]
        )
        Lg[:200] = 0.0  # the kink itself
        u_max = torch.rand(B, U.bound_size(m), generator=g, dtype=F64) + 0.1
        eps = torch.rand(B, generator=g, dtype=F64) * 1e-3 + 1e-9
        eps = eps[:, None] if isinstance(U, Box) else eps
        exact = U.infimum(Lg, u_max)
        smooth = U.infimum(Lg, u_max, eps)
        assert (smooth <= exact + 1e-15).all()
        # at most the support of the smoothing below: u_max . eps (box), u_max eps (ball)
        gap = (u_max * eps).sum(-1) if isinstance(U, Box) else u_max[:, 0] * eps
        assert (exact - smooth <= gap * (1 + 1e-12)).all()
        assert ((exact - smooth)[:200] - gap[:200]).abs().max() < 1e-15  # tight at the kink

    @pytest.mark.parametrize("U,m", [(Box(), 3), (Ball(), 2)], ids=str)
    def test_derivatives_match_finite_differences(self, U, m):
        g = torch.Generator().manual_seed(1)
        Lg = torch.randn(64, m, generator=g, dtype=F64) * 0.01
        Lg[:8] = 0.0  # smooth at the kink too
        u_max = torch.full((64, U.bound_size(m)), 2.0, dtype=F64)
        eps = 1e-3
        x = Lg.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(U.infimum(x, u_max, eps).sum(), x)
        h = 1e-7
        for j in range(m):
            d = torch.zeros_like(Lg)
            d[:, j] = h
            fd = (U.infimum(Lg + d, u_max, eps) - U.infimum(Lg - d, u_max, eps)) / (2 * h)
            assert torch.allclose(grad[:, j], fd, rtol=1e-6, atol=1e-8)
        assert torch.isfinite(grad).all()

    def test_groups_and_smoothness_over_a_box(self):
        sq = torch.tensor([[1.0, 4.0]], dtype=F64)
        assert Box().smooth_groups(sq).tolist() == [[1.0, 4.0]]
        assert Ball().smooth_groups(sq).tolist() == [5.0]
        lo = torch.tensor([[0.5, -1.0], [-1.0, 0.0]], dtype=F64)
        hi = torch.tensor([[1.0, -0.5], [1.0, 0.0]], dtype=F64)
        zero = torch.tensor([[False, False], [False, True]])
        # box: each component keeps its sign (row 0) / one straddles zero (row 1)
        assert Box().infimum_is_smooth(lo, hi, zero).tolist() == [True, False]
        # ball: some component away from zero (row 0) / the vector can vanish (row 1)
        assert Ball().infimum_is_smooth(lo, hi, zero).tolist() == [True, False]
        assert Ball().infimum_is_smooth(lo[1:] * 0, hi[1:] * 0, torch.ones(1, 2, dtype=bool))


class TestProjection:
    @pytest.mark.parametrize("U,m", CASES, ids=ids)
    def test_projection_properties(self, U, m):
        gen = torch.Generator().manual_seed(3)
        B = 500
        u_max = _bounds(U, B, m, gen)
        u = torch.randn(B, m, generator=gen, dtype=F64) * 3.0
        p = U.project(u, u_max)
        assert U.contains(p, u_max, slack=1e-12).all()  # lands in U
        torch.testing.assert_close(U.project(p, u_max), p, rtol=1e-15, atol=0)  # idempotent
        inside = U.contains(u, u_max)
        assert torch.equal(p[inside], u[inside])  # points of U stay
        # the nearest point: no sampled point of U is closer
        v = U.project(torch.randn(B, 64, m, generator=gen, dtype=F64) * 3.0, u_max)
        d_p = (u - p).norm(dim=-1)
        d_v = (u[:, None, :] - v).norm(dim=-1).amin(-1)
        assert (d_p <= d_v + 1e-12).all()

    def test_contains_and_slack(self):
        um = torch.tensor([[1.0, 2.0]], dtype=F64)
        assert Box().contains(torch.tensor([[1.0, -2.0]], dtype=F64), um).item()
        assert not Box().contains(torch.tensor([[1.0 + 1e-9, 0.0]], dtype=F64), um).item()
        assert Box().contains(torch.tensor([[1.0 + 1e-9, 0.0]], dtype=F64), um, 1e-8).item()
        r = torch.tensor([[1.0]], dtype=F64)
        assert Ball().contains(torch.tensor([[0.6, 0.8]], dtype=F64), r).item()
        assert not Ball().contains(torch.tensor([[0.6, 0.81]], dtype=F64), r).item()
        assert Ball().contains(torch.tensor([[0.6, 0.81]], dtype=F64), r, 0.01).item()

    def test_systems_saturate_with_their_set(self):
        from safe_metarl.systems.docking import Docking

        sys = Docking()
        p = sys.nominal_params(1)
        u = torch.tensor([[300.0, 400.0]], dtype=F64)
        torch.testing.assert_close(sys.project_input(u, p), Ball().project(u, sys.u_max(p)))


def _clarabel_projection(U: InputSet, y: np.ndarray, u_max: np.ndarray) -> np.ndarray:
    """`argmin 1/2 ||u - y||^2` over U with U given by its Clarabel cone rows (one env)."""
    m = y.shape[0]
    A_lin, b_lin, A_soc, b_soc = U.clarabel_rows(u_max[None], m, m)
    A = sp.csc_matrix(np.concatenate([A_lin[0], A_soc[0]], 0))
    b = np.concatenate([b_lin[0], b_soc[0]])
    cones = [clarabel.NonnegativeConeT(A_lin.shape[1])]
    if A_soc.shape[1]:
        cones.append(clarabel.SecondOrderConeT(A_soc.shape[1]))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    sol = clarabel.DefaultSolver(sp.identity(m, format="csc"), -y, A, b, cones, settings).solve()
    assert sol.status == clarabel.SolverStatus.Solved
    return np.asarray(sol.x)


class TestClarabelCones:
    @pytest.mark.parametrize("U,m", CASES, ids=ids)
    def test_cones_describe_the_set(self, U, m):
        """Clarabel's projection onto the cone rows equals the set's own projection."""
        gen = torch.Generator().manual_seed(4)
        u_max = _bounds(U, 20, m, gen)
        y = torch.randn(20, m, generator=gen, dtype=F64) * 3.0
        want = U.project(y, u_max)
        for i in range(20):
            got = _clarabel_projection(U, y[i].numpy(), u_max[i].numpy())
            np.testing.assert_allclose(got, want[i].numpy(), atol=1e-7)

    def test_extra_variables_are_left_free(self):
        A_lin, _, A_soc, _ = Box().clarabel_rows(np.ones((2, 3)), 3, 4)
        assert A_lin.shape == (2, 6, 4) and not A_lin[..., 3].any() and A_soc.shape[1] == 0
        A_lin, _, A_soc, b_soc = Ball().clarabel_rows(np.full((2, 1), 2.0), 2, 3)
        assert A_lin.shape[1] == 0 and A_soc.shape == (2, 3, 3) and b_soc[:, 0].tolist() == [2, 2]


class _TestSet(InputSet):
    """A test set's scaffold: one-radius bound, and what a test does not need raises."""

    def bound_size(self, m):
        return 1

    def smooth_support(self, a, u_max, eps):
        raise NotImplementedError

    def project(self, u, u_max):
        raise NotImplementedError

    def clarabel_rows(self, u_max, m, nz):
        raise NotImplementedError

    def smooth_groups(self, sq):
        raise NotImplementedError

    def infimum_is_smooth(self, lo, hi, zero):
        raise NotImplementedError


@dataclass(frozen=True)
class Diamond(_TestSet):
    """A third set for the tests, the 1-norm ball `||u||_1 <= u_max`: one class, nothing else."""

    name: ClassVar[str] = "diamond"
    symmetric: ClassVar[bool] = True

    def support(self, a, u_max):
        return u_max[..., 0] * a.abs().amax(-1)

    def support_point(self, a, u_max):
        j = a.abs().argmax(-1, keepdim=True)
        return torch.zeros_like(a).scatter(-1, j, torch.sign(a.gather(-1, j))) * u_max

    def contains(self, u, u_max, slack=None):
        return u.abs().sum(-1) <= u_max[..., 0] + (0.0 if slack is None else slack)

    def clarabel_rows(self, u_max, m, nz):
        signs = np.array(list(itertools.product((-1.0, 1.0), repeat=m)))  # s . u <= u_max
        A = np.zeros((u_max.shape[0], len(signs), nz))
        A[:, :, :m] = signs
        return (
            A,
            np.repeat(u_max, len(signs), -1),
            np.zeros((len(u_max), 0, nz)),
            np.zeros((len(u_max), 0)),
        )


class TestAThirdSet:
    def test_clarabel_solves_it_and_the_batched_backends_refuse_it(self):
        from safe_metarl.safety.qp import QPProblem, QPStatus
        from safe_metarl.safety.qp_backends import make_qp_backend

        # min ||u - (2, 1)||^2 over ||u||_1 <= 1 with the row u_1 >= 0.25: u = (0.75, 0.25)
        t = lambda v: torch.tensor(v, dtype=F64)  # noqa: E731
        pb = QPProblem(
            G=t([[[0.0, 1.0]]]),
            lb=t([[0.25]]),
            u_max=t([[1.0]]),
            input_set=Diamond(),
            u_nom=t([[2.0, 1.0]]),
        )
        sol = make_qp_backend("clarabel", tol=1e-10).solve(pb)
        assert sol.status.tolist() == [QPStatus.SOLVED]
        torch.testing.assert_close(sol.u, t([[0.75, 0.25]]), rtol=0, atol=1e-7)
        for name in ("batched", "enumerate"):
            with pytest.raises(ValueError, match=r"filter\.qp=clarabel"):
                make_qp_backend(name).solve(pb)
        # its row screen and best effort come from its support function
        infeasible = QPProblem(pb.G, t([[1.5]]), pb.u_max, Diamond(), pb.u_nom)
        assert make_qp_backend("clarabel").solve(infeasible).status.tolist() == [
            QPStatus.INFEASIBLE
        ]

    def test_the_infimum_is_minus_its_support(self):
        a = torch.tensor([[3.0, -4.0]], dtype=F64)
        assert Diamond().infimum(a, torch.tensor([[2.0]], dtype=F64)).item() == -8.0


@dataclass(frozen=True)
class Ray(_TestSet):
    """`0 <= u <= u_max` in one dimension: not symmetric, so the infimum is `-support(-a)`."""

    name: ClassVar[str] = "ray"

    def support(self, a, u_max):
        return (a * u_max).clamp_min(0.0)[..., 0]

    def support_point(self, a, u_max):
        return torch.where(a > 0, u_max, torch.zeros_like(a))

    def project(self, u, u_max):
        return torch.minimum(u.clamp_min(0.0), u_max)

    def contains(self, u, u_max, slack=None):
        return ((u >= 0) & (u <= u_max)).all(-1)


class TestSymmetry:
    def test_an_asymmetric_set_takes_the_infimum_on_the_other_side(self):
        a, um = torch.tensor([[-2.0], [3.0]], dtype=F64), torch.ones(2, 1, dtype=F64)
        assert Ray().infimum(a, um).tolist() == [-2.0, 0.0]  # u = 1 and u = 0
        assert Ray().support(a, um).tolist() == [0.0, 3.0]
        with pytest.raises(NotImplementedError, match="dual_norm"):
            Ray().dual_norm(a.abs(), um)

    @pytest.mark.parametrize("U,m", CASES, ids=ids)
    def test_dual_norm_is_the_hoelder_bound(self, U, m):
        """`sup_U sum_j a_j |u_j|` for `a >= 0`: the support (sign-symmetric sets)."""
        gen = torch.Generator().manual_seed(5)
        a = torch.rand(50, m, generator=gen, dtype=F64)
        u_max = _bounds(U, 50, m, gen)
        pts = _points(U, u_max, m, 20_000, gen)
        brute = (pts.abs() * a[:, None, :]).sum(-1).amax(-1)
        dual = U.dual_norm(a, u_max)
        assert (brute <= dual * (1 + 1e-12)).all() and ((dual - brute) <= 0.1 * dual).all()


class TestNames:
    def test_config_names_map_to_objects(self):
        assert input_set("box") == Box() and input_set("ball") == Ball()
        assert sorted(INPUT_SETS) == ["ball", "box"]
        assert Box() != Ball() and len({Box(), Box(), Ball()}) == 2  # cache keys
        with pytest.raises(ValueError, match=r"'simplex'.*valid choices: \['ball', 'box'\]"):
            input_set("simplex")

    def test_reductions_of_the_algebra(self):
        x = torch.tensor([[3.0, 4.0], [0.0, 0.0]], dtype=F64)
        assert da.norm(x).tolist() == [5.0, 0.0] and da.sum(x).tolist() == [7.0, 0.0]
