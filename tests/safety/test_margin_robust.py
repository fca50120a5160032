"""The noise-robust margin (`filter.robust=k`): it equals the paper's margin at k = 0, its
box holds every true trajectory from the inflated start set under the executed thrust,
its bound holds along those trajectories, and on the bank it leaves no true-state dip."""

import itertools
import math

import pytest
import torch
from omegaconf import OmegaConf
from torchrl.envs import TransformedEnv

from safe_metarl.algos.common import make_base_env
from safe_metarl.api import env_config
from safe_metarl.envs.cruise import CruiseEnv
from safe_metarl.envs.docking import DockingAdversarialEnv, DockingEnv
from safe_metarl.envs.inspection import InspectionAdversarialEnv, InspectionEnv
from safe_metarl.evaluation.dense import dense_violations
from safe_metarl.evaluation.rollout import FixedGainPolicy, fixed_policy, run_bank
from safe_metarl.safety.iccbf import iccbf_hierarchy, iccbf_hierarchy_da
from safe_metarl.safety.margin import TimeSampledMargin, Uncertainty
from safe_metarl.systems import ops
from safe_metarl.systems.docking import Docking
from safe_metarl.transforms.safety_filter import SafetyFilter
from safe_metarl.validate import ConfigError, check_env_config
from tests.safety.test_margin import random_cruise, rk4_paths

F64 = torch.float64
CRUISE_SIGMA = torch.tensor([2.0, 0.5], dtype=F64)  # the cruise env's state noise


def _docking_states(B, seed):
    g = torch.Generator().manual_seed(seed)
    sys = Docking()
    p = sys.nominal_params(B)
    r = 20.0 + 60.0 * torch.rand(B, generator=g, dtype=F64)
    ang = (torch.rand(B, generator=g, dtype=F64) - 0.5) * 0.2
    x = torch.stack(
        [r * torch.cos(ang), r * torch.sin(ang), -torch.rand(B, generator=g, dtype=F64),
         0.2 * torch.randn(B, generator=g, dtype=F64), torch.zeros(B, dtype=F64)], -1
    )  # fmt: skip
    gains = torch.exp(torch.empty(B, 3, dtype=F64).uniform_(-2.0, 1.0, generator=g))
    return sys, x, p, gains


class TestRobustMargin:
    def test_zero_k_is_the_papers_margin(self):
        """k = 0, no thrust error, no push, ball saturation of a ball input: the same
        margin to 1e-12 (the box, the bounds and the sum are the paper's)."""
        sys, x, p, gains, _ = random_cruise(32, 2, seed=3)
        m = TimeSampledMargin(sys, 2)
        a = m(x, p, [gains[:, :-1]], gains[:, -1:], 0.1)
        unc = Uncertainty(torch.zeros(2, dtype=F64), saturation_radius=p["u_max"])
        b = m(x, p, [gains[:, :-1]], gains[:, -1:], 0.1, uncertainty=unc)
        assert torch.allclose(a.nu, b.nu, rtol=1e-12, atol=1e-12)
        dsys, dx, dp, dg = _docking_states(16, seed=1)
        dm = TimeSampledMargin(dsys, 2, smoothing=1e-9)
        a = dm(dx, dp, [dg[:, :-1]], dg[:, -1:], 0.1)
        unc = Uncertainty(torch.zeros(5, dtype=F64), saturation_radius=dsys.u_max(dp)[:, 0])
        b = dm(dx, dp, [dg[:, :-1]], dg[:, -1:], 0.1, uncertainty=unc)
        assert a.ok.all() and b.ok.all()
        assert torch.allclose(a.nu, b.nu, rtol=1e-12, atol=1e-12)

    @pytest.mark.parametrize("k", [1.0, 3.0])
    def test_box_holds_trajectories_from_the_inflated_start(self, k):
        """From any true state within k sigma of the measurement, under any executed
        command (magnitude error within its bound, saturated), the path stays in
        x_meas +- (w + r) for the whole step."""
        sys, x, p, gains, g = random_cruise(48, 1, seed=11)
        w = k * CRUISE_SIGMA
        unc = Uncertainty(w, thrust_rel=k * 0.1, saturation_radius=p["u_max"])
        res = TimeSampledMargin(sys, 1)(x, p, [gains[:, :-1]], gains[:, -1:], 0.1, unc)
        assert res.ok.all()
        half = w + res.radius
        worst = 0.0
        for _ in range(8):
            x0 = x + (torch.rand(x.shape, generator=g, dtype=F64) * 2 - 1) * w
            x0[:2] = x[:2] + w * torch.tensor([[1.0, 1.0], [-1.0, -1.0]], dtype=F64)  # corners
            u = (torch.rand(48, 1, generator=g, dtype=F64) * 2 - 1) * p["u_max"][:, None]
            err = 1 + (torch.rand(48, 1, generator=g, dtype=F64) * 2 - 1) * k * 0.1
            ue = sys.project_input(u * err, p)
            path = rk4_paths(sys, x0, p, lambda i, ue=ue: ue, 0.1, substeps=50)
            worst = max(worst, float(((path - x[:, None]).abs() / half[:, None]).amax()))
        assert worst <= 1.0

    @pytest.mark.parametrize("k", [1.0, 3.0])
    def test_condition_holds_along_true_paths(self, k):
        """c_{u_exec}(x(t)) >= c_u(x_meas) - nu_robust along the true paths: the robust
        margin's claim, sampled (true start, command, thrust error, fine integration)."""
        sys, x, p, gains, g = random_cruise(32, 1, seed=5)
        w, rel = k * CRUISE_SIGMA, k * 0.1
        unc = Uncertainty(w, thrust_rel=rel, saturation_radius=p["u_max"])
        res = TimeSampledMargin(sys, 1)(x, p, [gains[:, :-1]], gains[:, -1:], 0.1, unc)
        nu = res.nu[:, 0]
        theta = gains[:, -1]

        def cond(r, u):
            return r.Lf_bN[:, 0] + r.Lg_bN[:, 0, 0] * u + theta * r.b_N[:, 0]

        ck = iccbf_hierarchy(sys, x, p, [gains[:, :-1]])
        worst, used = float("inf"), 0.0
        for _ in range(6):
            u = (torch.rand(32, generator=g, dtype=F64) * 2 - 1) * p["u_max"]
            err = 1 + (torch.rand(32, generator=g, dtype=F64) * 2 - 1) * rel
            ue = sys.project_input((u * err)[:, None], p)
            x0 = x + (torch.rand(x.shape, generator=g, dtype=F64) * 2 - 1) * w
            path = rk4_paths(sys, x0, p, lambda i, ue=ue: ue, 0.1, substeps=20)
            for t in range(path.shape[1]):
                r = iccbf_hierarchy(sys, path[:, t], p, [gains[:, :-1]])
                slack = cond(r, ue[:, 0]) - (cond(ck, u) - nu)
                worst = min(worst, float(slack.min()))
                used = max(used, float(((cond(ck, u) - cond(r, ue[:, 0])) / nu).max()))
        assert worst >= -1e-12
        assert used > 0.1  # not vacuous: the drops reach a sizeable part of the margin

    def test_robust_margin_grows_with_k(self):
        base = CruiseEnv(8, seed=0)
        nus = []
        for k in (None, 0.0, 1.0, 2.0, 3.0):
            filt = SafetyFilter(base.system, orders=1, margin="da", robust=k, sample_time=0.1)
            env = TransformedEnv(CruiseEnv(8, seed=0), filt)
            td = env.reset()
            td["action"] = torch.zeros(8, filt.codec.action_dim)
            nus.append(env.step(td)["next", "margin"][:, 0])
        assert torch.allclose(nus[0], nus[1], rtol=1e-12)  # k = 0: the paper's margin
        for lo, hi in itertools.pairwise(nus[1:]):
            assert (hi > lo).all()

    def test_uncertainty_from_the_env(self):
        env = TransformedEnv(
            DockingEnv(2, seed=0),
            SafetyFilter(Docking(), margin="da", smoothing=1e-9, robust=2.0),
        )
        filt, base = env.transform, env.base_env
        unc = filt._uncertainty(base.observed_params())
        sig = torch.tensor(base.settings.noise.sigma_state, dtype=F64)
        assert torch.equal(unc.state, 2.0 * sig)
        assert unc.thrust_rel == pytest.approx(2.0 * base.settings.noise.sigma_u)
        assert unc.force is None
        filt.state_source = "true"  # the filter at the true state: no state error to cover
        assert (filt._uncertainty(base.observed_params()).state == 0).all()
        assert InspectionEnv(2, seed=0).disturbance_bound() is None
        adv = InspectionAdversarialEnv(2, seed=0)
        adv.reset()
        force = adv.disturbance_bound()  # the push's force, its largest over a step
        push = adv.external_force(adv._x).norm(dim=-1)
        assert force.shape == (2,) and torch.allclose(force, push)

    def test_bad_robust_settings(self):
        with pytest.raises(ValueError, match="robust needs"):
            SafetyFilter(Docking(), margin="none", robust=1.0)
        with pytest.raises(ValueError, match="robust needs"):
            SafetyFilter(Docking(), margin="da", robust=-1.0)
        with pytest.raises(ConfigError, match=r"filter\.margin=da"):
            check_env_config(env_config("cruise", margin="none", robust=1.0))


SPIN = math.radians(0.02)  # the adversarial chief's largest rate change per step


def _drift_margin(B, seed, T=0.1, big=1.0):
    """Docking states, the margin with the spin told late (drift `big * SPIN` on phi)."""
    sys, x, p, gains = _docking_states(B, seed)
    drift = torch.zeros(5, dtype=F64)
    drift[4] = big * SPIN
    unc = Uncertainty(torch.zeros(5, dtype=F64), saturation_radius=sys.u_max(p)[:, 0],
                      drift=drift)  # fmt: skip
    m = TimeSampledMargin(sys, 2, smoothing=1e-9)
    res = m(x, p, [gains[:, :-1]], gains[:, -1:], T, uncertainty=unc)
    return sys, x, p, gains, drift, m, res


def _hierarchy_like(res, sys, x, p, gains, drift):
    """The margin's hierarchy (its smoothing of this step) expanded at other states `x`."""
    eps = [[e for e in lv] for lv in res.smoothing]
    rules = lambda j: lambda i, a: res.drift_smoothing[j][i]  # noqa: E731
    return iccbf_hierarchy_da(sys, ops.expand_state(x, 3), p, [gains[:, :-1]], eps=eps,
                              drift=drift, drift_eps=rules)  # fmt: skip


class TestModelError:
    """`Uncertainty.drift`: a parameter told late (the adversarial chief's spin rate)."""

    def test_zero_drift_changes_nothing(self):
        sys, x, p, gains = _docking_states(16, seed=2)
        m = TimeSampledMargin(sys, 2, smoothing=1e-9)
        sat = sys.u_max(p)[:, 0]
        a = m(
            x,
            p,
            [gains[:, :-1]],
            gains[:, -1:],
            0.1,
            Uncertainty(torch.zeros(5), saturation_radius=sat),
        )
        b = m(x, p, [gains[:, :-1]], gains[:, -1:], 0.1,
              Uncertainty(torch.zeros(5), saturation_radius=sat, drift=torch.zeros(5)))  # fmt: skip
        assert torch.equal(a.nu, b.nu) and b.drift_smoothing is None
        assert torch.equal(a.hierarchy.b_N, b.hierarchy.b_N)

    def test_every_level_holds_under_the_error(self):
        """b_{i+1} >= 0 must give db_i/dt >= -theta_i b_i for every u in U and every
        rate error within the bound: db_i/dt - (b_{i+1} - theta_i b_i) >= 0, sampled; the
        first level is below the error-free one (higher levels differentiate the lower
        ones' error terms and need not be)."""
        sys, x, p, gains, drift, m, res = _drift_margin(64, seed=3)
        assert res.ok.all()
        free = m(x, p, [gains[:, :-1]], gains[:, -1:], 0.1,
                 Uncertainty(torch.zeros(5), saturation_radius=sys.u_max(p)[:, 0]))  # fmt: skip
        assert (res.hierarchy.values[0][:, 1] < free.hierarchy.values[0][:, 1]).all()
        tay = _hierarchy_like(res, sys, x, p, gains, drift)
        f, gm = sys.f(x, p), sys.g(x, p)
        u_max = sys.u_max(p)[:, 0]
        for i in range(2):
            b_i, b_next = tay.values[0][i], tay.values[0][i + 1]
            grad = b_i.linear()  # d b_i / dx at x_k
            # the worst input of the ball and the worst rate error: the least d b_i / dt
            least = (grad * f).sum(-1) - u_max * (grad.unsqueeze(1) @ gm).squeeze(1).norm(dim=-1)
            least = least - drift[4] * grad[:, 4].abs()
            assert (least - (b_next.const - gains[:, i] * b_i.const) >= -1e-12).all()
        # not vacuous: the error-free hierarchy fails the same check under the worst error
        tay0 = iccbf_hierarchy_da(sys, ops.expand_state(x, 3), p, [gains[:, :-1]],
                                  eps=[[e for e in lv] for lv in free.smoothing])  # fmt: skip
        b0, b1 = tay0.values[0][0], tay0.values[0][1]
        grad = b0.linear()
        least = (grad * f).sum(-1) - drift[4] * grad[:, 4].abs()
        assert (least - (b1.const - gains[:, 0] * b0.const) < 0).any()

    def test_condition_holds_along_paths_with_the_true_spin(self):
        """The filter is told omega, the chief spins at omega +- delta: the box holds the
        paths and c_{u}(x(t)) (with the true rate) >= c_u(x_k) - nu along them. The error
        is 100 times the adversary's over 1 s, so that its own term of the margin
        (sup |d b_N / d phi| times the bound) is needed: without it this test fails."""
        B = 32
        sys, x, p, gains, drift, _, res = _drift_margin(B, seed=4, T=1.0, big=100.0)
        assert res.ok.all()
        nu, theta = res.nu[:, 0], gains[:, -1]
        g = torch.Generator().manual_seed(1)
        ck = res.hierarchy
        worst, used = float("inf"), 0.0
        for _ in range(4):
            u = torch.randn(B, 2, generator=g, dtype=F64)
            u = u / u.norm(dim=-1, keepdim=True) * sys.u_max(p)
            delta = torch.where(torch.rand(B, generator=g, dtype=F64) < 0.5, -1.0, 1.0) * drift[4]
            p_true = {**p, "omega": p["omega"] + delta}
            path = rk4_paths(sys, x, p_true, lambda i, u=u: u, 1.0, substeps=10)
            assert ((path - x[:, None]).abs() <= res.radius[:, None] * (1 + 1e-9)).all()
            c0 = ck.Lf_bN[:, 0] + (ck.Lg_bN[:, 0] * u).sum(-1) + theta * ck.b_N[:, 0]
            for t in range(1, path.shape[1]):
                r = _hierarchy_like(res, sys, path[:, t], p, gains, drift)
                bN, Lf, Lg = r.values[0][-1], r.Lf_bN[0], r.Lg_bN[0]
                c = Lf.const + (Lg.const * u).sum(-1) + theta * bN.const
                c = c + bN.linear()[:, 4] * delta  # the true rate's share of db_N/dt
                slack = c - (c0 - nu)
                worst = min(worst, float(slack.min()))
                used = max(used, float(((c0 - c) / nu).max()))
        assert worst >= -1e-12
        assert used > 0.05  # not vacuous

    def test_the_adversarial_env_states_its_error(self):
        adv = DockingAdversarialEnv(2, seed=0)
        bound = adv.model_error_bound()
        assert bound.shape == (5,) and bound[4] == adv.settings.omega_step
        assert (bound[:4] == 0).all() and DockingEnv(2, seed=0).model_error_bound() is None
        filt = SafetyFilter(Docking(), margin="da", smoothing=1e-9, robust=1.0)
        env = TransformedEnv(adv, filt)
        assert torch.equal(env.transform._uncertainty(adv.observed_params()).drift, bound)
        # and the told rate is at most one step away from the true one, over a rollout
        zero = torch.zeros(2, filt.codec.action_dim)
        td = env.rollout(30, policy=FixedGainPolicy(zero), break_when_any_done=False)
        seen = td["next", "params", "omega"]
        assert seen.shape == (2, 30)
        assert (seen[:, 1:] - seen[:, :-1]).abs().max() <= bound[4] * (1 + 1e-12)
        # the last step's true rate is the one told at the next step
        assert ((adv._params["omega"] - seen[:, -1]).abs() <= bound[4] * (1 + 1e-12)).all()

    def test_the_ablation_leaves_the_error_out(self):
        """`filter.robust_model_error=false` (the config's key reaches the filter): no drift."""
        from safe_metarl.algos.common import base_env_of, make_filter

        cfg = env_config("docking_adversarial", noise=True, margin="da", robust=1.0)
        adv = DockingAdversarialEnv(2, seed=0)
        drifts = []
        for cover in (True, False):
            cfg.filter.robust_model_error = cover
            env = TransformedEnv(adv, make_filter(adv.system, cfg.task, cfg.filter))
            base = base_env_of(env)
            drifts.append(env.transform._uncertainty(base.observed_params()).drift)
        assert torch.equal(drifts[0], adv.model_error_bound()) and drifts[1] is None

    def test_needs_smoothing(self):
        sys, x, p, gains = _docking_states(4, seed=0)
        unc = Uncertainty(torch.zeros(5), drift=torch.tensor([0.0, 0, 0, 0, 1e-4]))
        with pytest.raises(ValueError, match="smoothing floor"):
            TimeSampledMargin(sys, 2)(x, p, [gains[:, :-1]], gains[:, -1:], 0.1, unc)
        m = TimeSampledMargin(sys, 2, smoothing=1e-9)
        for bad in (-1e-4, float("nan")):
            unc = Uncertainty(torch.zeros(5), drift=torch.tensor([0.0, 0, 0, 0, bad]))
            with pytest.raises(ValueError, match="drift must be finite"):
                m(x, p, [gains[:, :-1]], gains[:, -1:], 0.1, unc)


@pytest.mark.parametrize("task", ["cruise", "docking"])
def test_no_true_state_dip_with_robust_3(task):
    """The issue's claim on a small bank: fixed gains, noise on, `filter.robust=3`: the
    recorded true trajectories, re-integrated at 64 stages a step, never leave the set."""
    cfg = env_config(task, noise=True, margin="da", robust=3.0)
    cfg.eval = OmegaConf.create({"episodes": 12, "bank_seed": 4242, "bank_file": None})
    summary, _, rollout = run_bank(cfg, fixed_policy(cfg), progress=False)
    steps, h_min = dense_violations(make_base_env(cfg.task, 12, 0), rollout)
    assert steps.sum().item() == 0, h_min
    assert summary["violation_steps_total"] == 0
