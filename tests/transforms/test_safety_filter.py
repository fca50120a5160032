"""SafetyFilter: per-barrier orders, substeps, the paper's saturation, dense re-integration."""

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from safe_metarl import keys
from safe_metarl.envs.cruise import CruiseEnv
from safe_metarl.envs.docking import DockingEnv
from safe_metarl.envs.docking import default_settings as docking_settings
from safe_metarl.envs.inspection import InspectionEnv
from safe_metarl.envs.inspection import default_settings as inspection_settings
from safe_metarl.transforms.safety_filter import SafetyFilter

F64 = torch.float64


def _inspection(num_envs=4, **filter_kw):
    s = inspection_settings()
    s.noise.enabled = False
    base = InspectionEnv(num_envs, s, seed=0)
    filt = SafetyFilter(
        base.system, theta_range=(1e-4, 1.0), nominal_control=True, qp="batched", **filter_kw
    )
    return TransformedEnv(base, filt), base, filt


class TestOrders:
    def test_default_orders_are_the_relative_degrees(self):
        _, _, filt = _inspection()
        assert filt.codec.orders == [2, 2, 2]
        assert filt.codec.action_dim == 12  # 3 gains per barrier, then 3 nominal thrusts
        d = DockingEnv(1, docking_settings())
        assert SafetyFilter(d.system).codec.action_dim == 4  # 3 gains and c_V

    def test_per_barrier_list_builds_and_steps(self):
        env, _, filt = _inspection(orders=[2, 2, 1], smoothing=1e-9)
        assert filt.codec.action_dim == 3 + 3 + 2 + 3
        check_env_specs(env)
        td = env.reset()
        gains = filt.codec.encode([[0.01, 0.3, 0.3], [0.01, 0.3, 0.3], [0.01, 0.3]])
        td["action"] = gains.expand(4, -1).clone()
        out = env.step(td)["next"]
        assert out["iccbf"].shape == (4, 3 + 3 + 2)
        assert (out["qp_status"] == 0).all()


class TestSaturation:
    def test_paper_equation(self):
        base = InspectionEnv(3, inspection_settings())
        p = base.sample_params(3)
        u = torch.tensor([[1.0, 1.0, 1.0], [0.3, -0.2, 0.1], [-2.0, 0.0, 0.0]], dtype=F64)
        umax = p["u_max"][:, None]
        expect = umax / torch.maximum(umax, u.norm(dim=-1, keepdim=True)) * u
        assert torch.allclose(base.saturate(u, p), expect, rtol=0, atol=1e-15)
        assert (base.saturate(u, p).norm(dim=-1) <= p["u_max"] * (1 + 1e-15)).all()
        base.settings.saturation = "input_set"  # the QP's own box, per-axis clip
        assert torch.allclose(base.saturate(u, p)[0], torch.minimum(u[0], umax[0]))

    def test_ball_equals_projection_for_ball_and_scalar_inputs(self):
        for env in (DockingEnv(5, docking_settings()), CruiseEnv(5, seed=0)):
            p = env.sample_params(5)
            u = torch.randn(5, env.system.control_dim, dtype=F64) * 1e3
            assert torch.allclose(env.saturate(u, p), env.system.project_input(u, p))


class TestSubsteps:
    def test_k_substeps_resolve_between_samples(self):
        env, base, filt = _inspection(num_envs=2, margin="none", smoothing=1e-9, substeps=5)
        calls = []
        orig = filt.filter

        def counting(*a, **kw):
            calls.append(kw.get("sample_time", a[3] if len(a) > 3 else None))
            return orig(*a, **kw)

        filt.filter = counting
        td = env.reset()
        gains = filt.codec.encode([[0.01, 0.3, 0.3]] * 3)
        a = gains.expand(2, -1).clone()
        a[:, -3:] = torch.tensor([0.5, -0.3, 0.2])  # a nominal thrust the filter passes
        td["action"] = a
        x0 = base._x.clone()
        out = env.step(td)["next"]
        # the transform's own call, then 4 calls back from the env at dt / 5 = 2 s
        assert len(calls) == 5 and calls[1:] == [2.0] * 4
        # re-do the step by hand: 5 zero-order holds of 2 s with the filter's answers
        x = x0
        thrusts = []
        for _ in range(5):
            u = orig(a, x, base.observed_params(), 2.0)["control"]
            thr = base.saturate(u, base._params)
            thrusts.append(thr)
            x = base.integrate(x, thr, base._params, dt=2.0, n_sub=1)
        assert torch.allclose(out["state"], x, rtol=1e-12, atol=1e-12)
        norm = torch.stack([t.norm(dim=-1) for t in thrusts]).mean(0)
        assert torch.allclose(out[keys.THRUST_NORM][:, 0], norm, rtol=1e-12)

    @pytest.mark.parametrize("reuse, expansions", [(1, 10), (5, 2), (3, 4), (10, 1)])
    def test_margin_reuse_expands_once_per_window(self, monkeypatch, reuse, expansions):
        from safe_metarl.safety.margin import TimeSampledMargin

        env, _, filt = _inspection(
            num_envs=2, margin="da", smoothing=1e-9, substeps=10, margin_reuse=reuse
        )
        periods = []
        orig = TimeSampledMargin.__call__

        def counting(self, x, params, thetas, theta_N, sample_time, uncertainty=None):
            periods.append(float(torch.as_tensor(sample_time).reshape(-1)[0]))
            return orig(self, x, params, thetas, theta_N, sample_time, uncertainty)

        monkeypatch.setattr(TimeSampledMargin, "__call__", counting)
        td = env.reset()
        td["action"] = filt.codec.encode([[0.003, 1.0, 0.3]] * 3).expand(2, -1).clone()
        out = env.step(td)["next"]
        # one expansion per window of `reuse` 1 s substeps (the last window may be shorter)
        spans = [min(reuse, 10 - s) for s in range(0, 10, reuse)]
        assert periods == [float(w) for w in spans] and len(periods) == expansions
        if reuse <= 5:  # one expansion for the whole 10 s step asks more than 1 N can give
            assert (out["qp_status"] == 0).all() and torch.isfinite(out["margin"]).all()

    def test_margin_reuse_applies_to_the_papers_margin_with_held_gains(self):
        from safe_metarl.transforms.safety_filter import reuse_in_effect

        sys = InspectionEnv(1, inspection_settings()).system
        with pytest.raises(ValueError, match="margin_reuse must be an int >= 1"):
            SafetyFilter(sys, margin="da", substeps=4, margin_reuse=0)
        assert SafetyFilter(sys, margin="da", substeps=4, margin_reuse=5).margin_reuse == 4
        assert SafetyFilter(sys, margin="none", substeps=4, margin_reuse=2).margin_reuse == 1
        assert (
            SafetyFilter(sys, margin="da", robust=1.0, substeps=4, margin_reuse=2).margin_reuse == 1
        )
        assert reuse_in_effect(3, 10, "da", None, prior=object()) == 1
        assert reuse_in_effect(3, 10, "da", None, None) == 3

    def test_substeps_need_a_safe_control_env(self):
        from safe_metarl.systems.cruise import CruiseControl

        filt = SafetyFilter(CruiseControl(), orders=2, substeps=2)
        td = CruiseEnv(1, seed=0).reset()
        td["action"] = torch.zeros(1, filt.codec.action_dim)
        with pytest.raises(ValueError, match="SafeControlEnv"):
            filt._inv_call(td)


class TestStateSource:
    """`state_source="true"` is the reference's filter (the simulator's state), the default
    `"measured"` the noisy state the policy observes, at the sample and between samples."""

    @staticmethod
    def _docking(source, substeps=1):
        s = docking_settings()
        s.noise.sigma_u = s.noise.sigma_gamma = 0.0  # state noise only: thrusts reproducible
        base = DockingEnv(3, s, seed=0)
        filt = SafetyFilter(
            base.system, margin="none", smoothing=1e-9, state_source=source, substeps=substeps
        )
        return TransformedEnv(base, filt), base, filt

    @pytest.mark.parametrize("source", ["measured", "true"])
    def test_filter_reads_the_chosen_state(self, source):
        env, _base, filt = self._docking(source)
        td = env.reset()
        td["action"] = torch.zeros(3, filt.codec.action_dim)
        true, meas = td[keys.STATE], td[keys.STATE_MEASURED]
        assert (true - meas).abs().max() > 1e-3  # the noise is on
        u = filt._inv_call(td.clone())[keys.CONTROL]
        want = filt.filter(td["action"], true if source == "true" else meas, td[keys.PARAMS])
        other = filt.filter(td["action"], meas if source == "true" else true, td[keys.PARAMS])
        assert torch.allclose(u, want[keys.CONTROL], rtol=0, atol=1e-12)
        assert not torch.allclose(u, other[keys.CONTROL], rtol=0, atol=1e-6)

    def test_true_state_between_samples(self):
        env, base, filt = self._docking("true", substeps=2)
        td = env.reset()
        td["action"] = torch.zeros(3, filt.codec.action_dim)
        x = base._x.clone()
        out = env.step(td)["next"]
        for _ in range(2):  # the step by hand: every solve at the true state
            u = filt.filter(td["action"], x, base.observed_params(), 0.05)[keys.CONTROL]
            x = base.integrate(x, base.saturate(u, base._params), base._params, dt=0.05, n_sub=2)
        assert torch.allclose(out["state"], x, rtol=1e-12, atol=1e-12)

    def test_unknown_state_source(self):
        with pytest.raises(ValueError, match="state_source must be one of"):
            SafetyFilter(DockingEnv(1).system, state_source="estimated")
