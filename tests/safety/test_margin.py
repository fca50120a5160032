"""The DA time-sampled margin: soundness by dense sampling, the reachable box, the flags."""

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from safe_metarl.envs.cruise import CruiseEnv, default_settings
from safe_metarl.maths.sets import Box
from safe_metarl.safety.iccbf import iccbf_hierarchy
from safe_metarl.safety.margin import MarginStatus, TimeSampledMargin
from safe_metarl.safety.qp import QPStatus
from safe_metarl.systems import ops
from safe_metarl.systems.base import ControlAffineSystem, HiddenParam
from safe_metarl.systems.cruise import CruiseControl
from safe_metarl.transforms.safety_filter import SafetyFilter
from tests.safety.toy_systems import Wall

F64 = torch.float64


def random_cruise(B, N, seed):
    """Random Table-1 parameters, states and log-uniform gains in [0.05, 10]."""
    g = torch.Generator().manual_seed(seed)
    sys = CruiseControl()
    p = {
        k: hp.low + (hp.high - hp.low) * torch.rand(B, generator=g, dtype=F64)
        for k, hp in sys.params.items()
    }
    x = torch.stack(
        [
            20 + 100 * torch.rand(B, generator=g, dtype=F64),
            5 + 25 * torch.rand(B, generator=g, dtype=F64),
        ],
        -1,
    )
    gains = torch.exp(torch.empty(B, N + 1, dtype=F64).uniform_(-3.0, 2.3, generator=g))
    return sys, x, p, gains, g


def max_sampled_drop(sys, x, p, gains, radius, g, samples=1500, n_u=11):
    """max over dense samples x in x_k +- r (corners included) and u in U of c(x_k) - c(x).

    c(x) = Lf b_N(x) + Lg b_N(x) u + theta_N b_N(x), evaluated by the autograd recursion.
    """
    B, n = x.shape
    unit = torch.rand(B, samples, n, generator=g, dtype=F64) * 2 - 1
    corners = torch.cartesian_prod(*[torch.tensor([-1.0, 1.0], dtype=F64)] * n)
    unit[:, : corners.shape[0]] = corners
    pts = (x[:, None] + unit * radius[:, None]).reshape(-1, n)
    rep = {k: v.repeat_interleave(samples) for k, v in p.items()}
    th = gains.repeat_interleave(samples, 0)
    u_frac = torch.linspace(-1, 1, n_u, dtype=F64)

    def cond(r, theta_N, u_max):  # (P, n_u), box input with m = 1
        u = u_frac[None] * u_max[:, None]
        return (
            r.Lf_bN[:, 0, None] + r.Lg_bN[:, 0, 0, None] * u + theta_N[:, None] * r.b_N[:, 0, None]
        )

    ck = cond(iccbf_hierarchy(sys, x, p, [gains[:, :-1]]), gains[:, -1], p["u_max"])
    cs = cond(iccbf_hierarchy(sys, pts, rep, [th[:, :-1]]), th[:, -1], rep["u_max"])
    return (ck[:, None] - cs.reshape(B, samples, n_u)).amax((1, 2))


def rk4_paths(sys, x, p, u_of, T, substeps):
    """States along fine RK4 paths from ``x`` (``u_of(k)`` the control of substep k)."""
    h = T / substeps
    out = [x]
    for k in range(substeps):
        u = u_of(k)
        k1 = sys.dynamics(x, u, p)
        k2 = sys.dynamics(x + 0.5 * h * k1, u, p)
        k3 = sys.dynamics(x + 0.5 * h * k2, u, p)
        k4 = sys.dynamics(x + h * k3, u, p)
        x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x)
    return torch.stack(out, 1)  # (B, substeps + 1, n)


class WallX(Wall):
    """The same double integrator with the barrier ``h = 5 + x`` only."""

    barrier_names = ("left",)

    def barriers(self, x, p):
        return ops.stack((5.0 + x[..., 0],), dim=-1)


class TwoWalls(Wall):
    """Both barriers at once (as docking and inspection have several)."""

    barrier_names = ("wall", "left")

    def barriers(self, x, p):
        return ops.stack((10.0 - x[..., 0] - x[..., 1], 5.0 + x[..., 0]), dim=-1)


class Kink(ControlAffineSystem):
    """``x' = 1 + x u``, ``h = 2 - x``: ``L_g h = -x`` changes sign at 0 (b_1 has a kink)."""

    name = "kink"
    state_names = ("x",)
    control_dim = 1
    input_set = Box()
    barrier_names = ("h",)
    params = {"u_max": HiddenParam(1.0)}

    def f(self, x, p):
        return ops.stack((ops.constant(1.0, like=x[..., 0]),), dim=-1)

    def g(self, x, p):
        return ops.matrix([[x[..., 0]]], like=x[..., 0])

    def barriers(self, x, p):
        return ops.stack((2.0 - x[..., 0],), dim=-1)

    def u_max(self, p):
        return p["u_max"].unsqueeze(-1)


class TestTimeSampledMargin:
    @pytest.mark.parametrize("N", [1, 2, 3])
    @pytest.mark.parametrize("T", [0.1, 0.5, 2.0])
    def test_margin_exceeds_sampled_drop(self, N, T):
        """nu_k >= max_{x in box, u in U} c(x_k) - c(x): the soundness claim, measured."""
        sys, x, p, gains, g = random_cruise(48, N, seed=100 * N + int(10 * T))
        res = TimeSampledMargin(sys, N)(x, p, [gains[:, :-1]], gains[:, -1:], T)
        assert (res.status == MarginStatus.OK).all()
        nu = res.nu[:, 0]
        drop = max_sampled_drop(sys, x, p, gains, res.radius, g)
        ratio = drop / nu
        print(f"N={N} T={T}: max sampled drop / margin = {ratio.max():.6f} (min {ratio.min():.4f})")
        assert (drop <= nu * (1 + 1e-12) + 1e-12).all(), ratio.max()
        # and the margin is not vacuous: the sampled drop reaches most of it
        assert ratio.min() > 0.5

    @pytest.mark.parametrize("T", [0.1, 0.5, 2.0])
    def test_box_contains_fine_trajectories(self, T):
        sys, x, p, gains, g = random_cruise(64, 2, seed=7)
        res = TimeSampledMargin(sys, 2)(x, p, [gains[:, :-1]], gains[:, -1:], T)
        assert res.ok.all()
        assert (T * res.speed <= res.radius).all()  # the a-priori bound closed
        umax = p["u_max"][:, None]
        const = (torch.rand(64, 1, generator=g, dtype=F64) * 2 - 1) * umax
        const[:2] = umax[:2] * torch.tensor([[1.0], [-1.0]], dtype=F64)
        switch = (torch.rand(64, 100, generator=g) < 0.5).to(F64) * 2 - 1  # bang-bang
        worst = 0.0
        for u_of in (lambda k: const, lambda k: switch[:, k : k + 1] * umax):
            path = rk4_paths(sys, x, p, u_of, T, substeps=100)
            excursion = ((path - x[:, None]).abs() / res.radius[:, None]).amax((1, 2))
            worst = max(worst, float(excursion.max()))
        print(f"T={T}: max |x(t) - x_k| / r = {worst:.4f}")
        assert worst <= 1.0

    def test_ball_input_closed_form(self):
        """Double integrator, ball input: every bound is exact and nu has a closed form."""
        sys = Wall()
        g = torch.Generator().manual_seed(4)
        x = torch.randn(16, 4, generator=g, dtype=F64)
        p = sys.nominal_params(16)
        th0, thN, T = 3.0, 1.5, 0.2
        res = TimeSampledMargin(sys, 1)(
            x, p, [torch.full((16, 1), th0, dtype=F64)], torch.full((16, 1), thN, dtype=F64), T
        )
        assert res.ok.all()
        r = res.radius
        # speeds: |v_i| + r_vi for positions, u_max * ||(1, 0)|| = u_max for velocities
        assert torch.allclose(res.speed[:, 2:], torch.full((16, 2), 2.0, dtype=F64))
        assert torch.allclose(res.speed[:, :2], x[:, 2:].abs() + r[:, 2:])
        # b1 = -vx - vy + th0 h: grad b1 = (-th0, -th0, -1, -1), grad Lf b1 = (0, 0, -th0, -th0)
        ref = th0 * (r[:, 2] + r[:, 3]) + thN * (th0 * (r[:, 0] + r[:, 1]) + r[:, 2] + r[:, 3])
        assert torch.allclose(res.nu[:, 0], ref, rtol=1e-13)
        assert torch.equal(res.lip_Lg, torch.zeros_like(res.lip_Lg))

    def test_several_barriers_with_their_own_orders(self):
        g = torch.Generator().manual_seed(5)
        x = torch.randn(12, 4, generator=g, dtype=F64)
        p = Wall().nominal_params(12)
        th1 = torch.rand(12, 1, generator=g, dtype=F64) + 0.5
        th2 = torch.rand(12, 2, generator=g, dtype=F64) + 0.5
        thN = torch.rand(12, 2, generator=g, dtype=F64) + 0.5
        both = TimeSampledMargin(TwoWalls(), [1, 2])(x, p, [th1, th2], thN, 0.3)
        one = TimeSampledMargin(Wall(), 1)(x, p, [th1], thN[:, :1], 0.3)
        two = TimeSampledMargin(WallX(), 2)(x, p, [th2], thN[:, 1:], 0.3)
        assert both.nu.shape == (12, 2) and both.ok.all()
        assert torch.allclose(both.nu[:, 0], one.nu[:, 0], rtol=1e-13)
        assert torch.allclose(both.nu[:, 1], two.nu[:, 0], rtol=1e-13)
        assert torch.equal(both.radius, one.radius)

    def test_step_too_long_is_flagged(self):
        sys, x, p, gains, _ = random_cruise(8, 2, seed=1)
        margin = TimeSampledMargin(sys, 2)
        for T in (30.0, 1e4):  # no self-consistent box: the bound cannot close
            res = margin(x, p, [gains[:, :-1]], gains[:, -1:], T)
            assert (res.status == MarginStatus.STEP_TOO_LONG).all()
            assert torch.isinf(res.nu).all() and (res.nu > 0).all()
            assert (res.iterations == margin.max_iter).all()
        mixed = torch.tensor([0.1, 30.0] * 4, dtype=F64)  # per-env sample times
        res = margin(x, p, [gains[:, :-1]], gains[:, -1:], mixed)
        assert res.status.tolist() == [0, 1] * 4

    def test_nonfinite_env_is_isolated(self):
        sys, x, p, gains, _ = random_cruise(6, 1, seed=2)
        margin = TimeSampledMargin(sys, 1)
        good = margin(x, p, [gains[:, :-1]], gains[:, -1:], 0.1)
        xb = x.clone()
        xb[2, 1] = float("nan")
        bad = margin(xb, p, [gains[:, :-1]], gains[:, -1:], 0.1)
        assert bad.status.tolist() == [0, 0, MarginStatus.NONFINITE, 0, 0, 0]
        keep = torch.tensor([0, 1, 3, 4, 5])
        assert torch.equal(bad.nu[keep], good.nu[keep])

    def test_kink_in_the_box_is_flagged(self):
        sys = Kink()
        x = torch.tensor([[0.01], [-1.5], [1.0]], dtype=F64)
        p = sys.nominal_params(3)
        res = TimeSampledMargin(sys, 1)(
            x, p, [torch.ones(3, 1, dtype=F64)], torch.ones(3, 1, dtype=F64), 0.1
        )
        # L_g h = -x straddles 0 only in the first env's box
        assert res.status.tolist() == [MarginStatus.NONSMOOTH, 0, 0]
        assert torch.isinf(res.nu[0]).all() and torch.isfinite(res.nu[1:]).all()

    def test_argument_checks(self):
        sys = CruiseControl()
        with pytest.raises(ValueError, match="gradient_degree"):
            TimeSampledMargin(sys, 1, gradient_degree=0)
        with pytest.raises(ValueError, match="orders"):
            TimeSampledMargin(sys, [1, 2])
        m = TimeSampledMargin(sys, 2)
        assert m.order == 5  # N + 2 + q
        x = torch.tensor([[100.0, 20.0]], dtype=F64)
        with pytest.raises(ValueError, match="orders"):
            m(x, sys.nominal_params(1), [torch.ones(1, 1)], torch.ones(1, 1), 0.1)


class TestMarginReuse:
    """One expansion for a window of periods, its bounds reused at later states."""

    def _window(self, B=48, N=2, T=0.5, span=4, seed=3):
        sys, x0, p, gains, g = random_cruise(B, N, seed=seed)
        margin = TimeSampledMargin(sys, N)
        th, thN = [gains[:, :-1]], gains[:, -1:]
        big = margin(x0, p, th, thN, span * T)
        assert big.ok.all()
        return sys, margin, x0, p, gains, th, thN, big, g

    def test_reused_margin_exceeds_the_sampled_drop_over_its_sub_box(self):
        sys, margin, x0, p, gains, th, thN, big, g = self._window()
        T = 0.5
        # later states inside the window's box: up to 3/4 of the way to its edge
        frac = (torch.rand(x0.shape, generator=g, dtype=F64) * 2 - 1) * 0.75
        x = x0 + frac * (big.radius - 1.1 * T * big.speed).clamp(min=0.0)
        res = margin.reuse(big, x0, x, p, th, thN, T)
        assert res.reused.all() and res.ok.all() and (res.iterations == 0).all()
        # the sub-box lies in the window's box, the drop over it is within the margin
        assert ((x - x0).abs() + res.radius <= big.radius).all()
        drop = max_sampled_drop(sys, x, p, gains, res.radius, g)
        assert (drop <= res.nu[:, 0] * (1 + 1e-12) + 1e-12).all(), (drop / res.nu[:, 0]).max()
        # and the reachable set of one period from x stays in the sub-box
        umax = p["u_max"][:, None]
        path = rk4_paths(sys, x, p, lambda k: umax * (1 - 2 * (k % 2)), T, substeps=50)
        assert ((path - x[:, None]).abs() <= res.radius[:, None]).all()
        # a larger box's bounds cost margin: never below the state's own expansion's
        own = margin(x, p, th, thN, T)
        assert (res.nu >= own.nu * (1 - 1e-9)).all()

    def test_values_are_the_hierarchy_at_the_new_state(self):
        sys, margin, x0, p, _gains, th, thN, big, _g = self._window()
        x = x0 + 0.1 * (big.radius - 0.55 * big.speed)
        res = margin.reuse(big, x0, x, p, th, thN, 0.5)
        ref = iccbf_hierarchy(sys, x, p, th)
        for a, b in ((res.hierarchy.b_N, ref.b_N), (res.hierarchy.Lf_bN, ref.Lf_bN),
                     (res.hierarchy.Lg_bN, ref.Lg_bN)):  # fmt: skip
            assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)

    def test_a_state_outside_the_box_gets_its_own_margin(self):
        _sys, margin, x0, p, _gains, th, thN, big, _g = self._window(B=8)
        x = x0.clone()
        x[2:5] = x0[2:5] + 2.0 * big.radius[2:5]  # left the window's box
        x[6, 0] = float("nan")  # a non-finite state: its own (flagged) margin
        res = margin.reuse(big, x0, x, p, th, thN, 0.5)
        assert res.reused.tolist() == [True, True, False, False, False, True, False, True]
        own = margin(x[[2, 3, 4, 6]], {k: v[[2, 3, 4, 6]] for k, v in p.items()},
                     [th[0][[2, 3, 4, 6]]], thN[[2, 3, 4, 6]], 0.5)  # fmt: skip
        assert torch.equal(res.nu[[2, 3, 4, 6]], own.nu)
        assert torch.equal(res.status[[2, 3, 4, 6]], own.status)
        assert res.status[6] == MarginStatus.NONFINITE and torch.isinf(res.nu[6]).all()
        assert torch.equal(res.hierarchy.b_N[[2, 3, 4]], own.hierarchy.b_N[:3])
        assert (res.iterations[[2, 3, 4]] > 0).all()

    def test_a_parameter_told_since_gets_its_own_margin(self):
        _sys, margin, x0, p, _gains, th, thN, big, _g = self._window(B=6)
        p_now = {k: v.clone() for k, v in p.items()}
        key = next(iter(p_now))
        p_now[key][[1, 4]] *= 1.01
        res = margin.reuse(big, x0, x0, p_now, th, thN, 0.5, params_prev=p)
        assert res.reused.tolist() == [True, False, True, True, False, True]
        own = margin(x0[[1, 4]], {k: v[[1, 4]] for k, v in p_now.items()}, [th[0][[1, 4]]],
                     thN[[1, 4]], 0.5)  # fmt: skip
        assert torch.equal(res.nu[[1, 4]], own.nu)

    def test_within_is_reuse_at_the_window_state(self):
        _sys, margin, x0, p, _gains, th, thN, big, _g = self._window()
        first = margin.within(big, thN, 0.5)
        again = margin.reuse(big, x0, x0, p, th, thN, 0.5)
        assert torch.equal(first.nu, again.nu) and first.reused.all()
        assert (first.nu < big.nu).all()  # one period's sub-box, not the window's box
        assert torch.allclose(first.hierarchy.b_N, again.hierarchy.b_N, rtol=1e-14, atol=0)
        with pytest.raises(ValueError, match="covers the paper's margin only"):
            margin.within(big, thN, 0.5, uncertainty=object())
        with pytest.raises(ValueError, match="expansion is for 48 envs"):
            margin.reuse(big, x0[:4], x0[:4], p, th, thN, 0.5)


class TestSafetyFilterMargin:
    def _filters(self, **kw):
        base = CruiseEnv(4, seed=0)
        td = base.reset()
        none = SafetyFilter(base.system, orders=2, **kw)
        da = SafetyFilter(base.system, orders=2, margin="da", sample_time=0.1, **kw)
        a = none.codec.encode([[1.0, 1.0, 0.1]], 0.03).expand(4, -1).clone()
        params = {k: v for k, v in td["params"].items()}
        return base, td, none, da, a, params

    def test_da_margin_in_the_filter(self):
        _, td, none, da, a, params = self._filters()
        x = td["state_measured"]
        out_n = none.filter(a, x, params)
        out_d = da.filter(a, x, params)
        assert torch.equal(out_n["margin"], torch.zeros(4, 1, dtype=F64))
        thetas, _, _ = da.codec.decode(a)
        ref = da.margin_fn(x, params, [thetas[0][:, :-1]], thetas[0][:, -1:], 0.1)
        assert torch.equal(out_d["margin"], ref.nu) and (ref.nu > 0).all()
        assert (out_d["qp_status"] == 0).all()
        # same hierarchy, same gains; only the barrier row's bound moved by nu
        assert torch.equal(out_d["iccbf"], out_n["iccbf"])
        assert torch.equal(out_d["gains"], out_n["gains"])

    def test_specs_and_sample_time_from_the_env(self):
        base = CruiseEnv(3, seed=0)
        env = TransformedEnv(base, SafetyFilter(base.system, orders=2, margin="da"))
        check_env_specs(env)
        assert env.transform._sample_time() == pytest.approx(0.1)
        lone = SafetyFilter(base.system, orders=1, margin="da")
        a = torch.zeros(3, lone.codec.action_dim)
        td = base.reset()
        with pytest.raises(ValueError, match="sample_time"):
            lone.filter(a, td["state_measured"], td["params"])
        with pytest.raises(ValueError, match="sample_time"):
            SafetyFilter(base.system, margin="da", sample_time=-1.0)

    def test_step_too_long_records_a_failure(self):
        """A dt no box can close over: a recorded FAILED step and +inf margin, no exception."""
        base = CruiseEnv(4, default_settings(dt=25.0), seed=0)
        filt = SafetyFilter(base.system, orders=2, margin="da")
        env = TransformedEnv(base, filt)
        td = env.reset()
        td["action"] = filt.codec.encode([[1.0, 1.0, 0.1]], 0.03).expand(4, -1).clone()
        nxt = env.step(td)["next"]
        assert (nxt["qp_status"] == QPStatus.FAILED).all()
        assert torch.isinf(nxt["margin"]).all()
        assert nxt["terminated"].all()
        assert torch.isfinite(nxt["control"]).all()


def test_monomial_weights_prefix_and_prefix_size():
    from safe_metarl.maths.da import DABasis
    from safe_metarl.safety.margin import monomial_weights, prefix_size

    basis = DABasis.get(5, 4)
    r = torch.rand(3, 4, dtype=torch.float64) + 0.1
    full = monomial_weights(r, basis)
    for d in range(6):
        size = prefix_size(basis, d)
        assert int(basis.degrees[:size].max()) == d and (
            size == basis.size or basis.degrees[size] == d + 1
        )
        assert torch.equal(monomial_weights(r, basis, size), full[:, :size])
    # the values: r^alpha, monomial by monomial (0^0 = 1)
    r[1, 2] = 0.0
    ref = torch.prod(r[:, None, :] ** basis.exponents[None].to(r), -1)
    torch.testing.assert_close(monomial_weights(r, basis), ref, rtol=1e-14, atol=0)


def test_bounds_grouped_by_exact_degree_equal_one_padded_block():
    """The margin bounds its polynomials in one group per exact degree, each on its own
    basis prefix; the bounds are those of one block padded to the largest prefix (the
    padding only adds zero monomials)."""
    from safe_metarl.maths.da import DABasis
    from safe_metarl.safety.margin import BoxBounds, monomial_weights, prefix_size

    basis = DABasis.get(5, 7)
    g = torch.Generator().manual_seed(0)
    B = 9
    exact = [1] * 5 + [2] * 4 + [3] * 2
    coeffs = torch.randn(B, len(exact), basis.size, generator=g, dtype=torch.float64)
    w = monomial_weights(torch.rand(B, 7, generator=g, dtype=torch.float64), basis)
    big = prefix_size(basis, max(exact))
    lo_one, hi_one = BoxBounds(coeffs[..., :big], basis, exact)(w)
    k = 0
    for e in sorted(set(exact)):
        cnt = exact.count(e)
        lo, hi = BoxBounds(coeffs[:, k : k + cnt, : prefix_size(basis, e)], basis, e)(w)
        torch.testing.assert_close(lo, lo_one[:, k : k + cnt], rtol=1e-13, atol=0)
        torch.testing.assert_close(hi, hi_one[:, k : k + cnt], rtol=1e-13, atol=0)
        k += cnt


@pytest.mark.parametrize("exact", [2, 3, [1, 2, 3, 3]], ids=["deg2", "deg3", "mixed"])
def test_box_bounds_match_the_definition_monomial_by_monomial(exact):
    """`BoxBounds` against DACE's bound written out term by term: the constant, `+-|c| r^a`
    for a monomial with an odd exponent, `[min(c, 0), max(c, 0)] r^a` for the other
    non-constant ones, nothing above the exact degree, and the exact degree's terms once
    more as `+-|c| r^a` (the tail); `abs` is the larger magnitude of the two ends."""
    from safe_metarl.maths.da import DABasis
    from safe_metarl.safety.margin import BoxBounds, monomial_weights

    basis = DABasis.get(4, 3)
    g = torch.Generator().manual_seed(3)
    B, P = 5, 4
    coeffs = torch.randn(B, P, basis.size, generator=g, dtype=F64)
    coeffs[0, 1, 4:9] = 0.0  # some exact zeros
    r = torch.rand(B, 3, generator=g, dtype=F64) * 2.0
    r[1, 2] = 0.0  # a flat direction
    w = monomial_weights(r, basis)
    ex = [exact] * P if isinstance(exact, int) else exact
    lo_ref = torch.empty(B, P, dtype=F64)
    hi_ref = torch.empty(B, P, dtype=F64)
    for b in range(B):
        for p in range(P):
            lo = hi = float(coeffs[b, p, 0])
            for a in range(1, basis.size):
                d = int(basis.degrees[a])
                if d > ex[p]:
                    continue
                c, wa = float(coeffs[b, p, a]), float(w[b, a])
                if bool(basis.odd_mask[a]):
                    lo, hi = lo - abs(c) * wa, hi + abs(c) * wa
                else:
                    lo, hi = lo + min(c, 0.0) * wa, hi + max(c, 0.0) * wa
                if d == ex[p]:  # the tail estimate
                    lo, hi = lo - abs(c) * wa, hi + abs(c) * wa
            lo_ref[b, p], hi_ref[b, p] = lo, hi
    bounds = BoxBounds(coeffs, basis, exact)
    lo, hi = bounds(w)
    torch.testing.assert_close(lo, lo_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(hi, hi_ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(
        bounds.abs(w), torch.maximum(lo_ref.abs(), hi_ref.abs()), rtol=1e-12, atol=1e-12
    )
