"""The batched inspection envs: specs, partial resets, coverage, observation, noise, push."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from safe_metarl.envs import get_task
from safe_metarl.envs.inspection import (
    InspectionAdversarialEnv,
    InspectionEnv,
    adversarial_settings,
    default_settings,
)
from safe_metarl.evaluation.metrics import first_episode_mask
from safe_metarl.transforms.safety_filter import SafetyFilter

F64 = torch.float64
TASKS = ["inspection", "inspection_adversarial"]


def _quiet(**kw):
    s = default_settings(**kw)
    s.noise.enabled = False
    return s


def _control(B):
    return TensorDict({"control": torch.zeros(B, 3, dtype=F64)}, batch_size=[B])


class TestInspectionEnv:
    @pytest.mark.parametrize("task", TASKS)
    def test_specs(self, task):
        spec = get_task(task)
        env_cls, settings = spec.env_class, spec.settings_factory
        check_env_specs(env_cls(3, settings(), seed=0))

    @pytest.mark.parametrize("task", TASKS)
    def test_specs_with_filter(self, task):
        spec = get_task(task)
        env_cls, settings = spec.env_class, spec.settings_factory
        base = env_cls(3, settings(), seed=0)
        filt = SafetyFilter(base.system, orders=1, nominal_control=True)
        assert filt.codec.action_dim == 6 + 3  # two gains per barrier, a nominal thrust
        env = TransformedEnv(base, filt)
        check_env_specs(env)

    def test_defaults(self):
        s = default_settings()
        assert (s.dt, s.horizon, s.n_points, s.n_clusters) == (10.0, 1224, 100, 4)
        assert s.noise.sigma_state == (0.1, 0.1, 0.1, 0.002, 0.002, 0.002, 0.0)
        assert s.noise.sigma_beta == pytest.approx(math.radians(0.1))
        assert InspectionEnv.observation_size() == 11

    def test_initial_states(self):
        env = InspectionEnv(4000, seed=1)
        p = env.sample_params(4000)
        x = env.sample_initial_state(4000, p)
        r = x[:, :3].norm(dim=-1)
        assert r.min() >= 50.0 and r.max() <= 100.0
        assert (x[:, 3:6] == 0).all()
        assert x[:, 6].min() >= 0 and x[:, 6].max() < 2 * math.pi
        theta_b = env.system.boresight_sun_angle(x)
        assert theta_b.min() >= math.radians(40.0) - 1e-12
        assert (env.system.barriers(x, p) > 0).all()
        d = x[:, :3] / r[:, None]
        assert d.mean(0).abs().max() < 0.1  # spread over the sphere (up to the Sun flip)

    def test_observation_layout(self):
        env = InspectionEnv(5, _quiet(), seed=3)
        td = env.reset()
        obs = td["observation"]
        assert obs.shape == (5, 11) and obs.dtype == torch.float32
        x = td["state"]
        lo, hi = env._obs_low, env._obs_high
        assert torch.allclose(obs[:, :6].double(), 2 * (x[:, :6] - lo[:6]) / (hi[:6] - lo[:6]) - 1)
        n = td["points_inspected"][:, 0]
        assert torch.allclose(obs[:, 7].double(), 2 * n.double() / 100 - 1, atol=1e-6)
        d = obs[:, 8:].double()
        assert torch.allclose(d.norm(dim=-1), torch.ones(5, dtype=F64), atol=1e-6)

    def test_coverage_reward_and_completion(self):
        env = InspectionEnv(2, _quiet(), seed=0)
        td = env.reset()
        n0 = td["points_inspected"][:, 0].clone()
        assert (n0 == env.visible(env._x).sum(-1)).all()
        steps = []
        for _ in range(5):
            out = env.step(_control(2))
            steps.append(out)
            nxt = out["next"]
            new = nxt["points_inspected"][:, 0] - n0
            n0 = nxt["points_inspected"][:, 0].clone()
            w = env.settings.reward.w_cov
            u_pen = 0.0  # zero thrust
            assert nxt["reward"][:, 0].double() == pytest.approx(w * new.double() - u_pen)
        ro = torch.stack(steps, 1)
        valid = first_episode_mask(ro["next", "done"])
        got = get_task("inspection").completion(env, ro, valid)
        assert got.tolist() == pytest.approx((n0.double() / 100).tolist())

    def test_partial_reset_keeps_coverage_of_running_envs(self):
        env = InspectionEnv(3, seed=0)
        env.reset()
        for _ in range(3):
            nxt = env.step(_control(3))["next"]
        before = env._inspected.clone()
        mask = torch.tensor([[True], [False], [False]])
        out = env.reset(nxt.clone().set("_reset", mask))
        assert torch.equal(env._inspected[1:], before[1:])
        assert torch.equal(env._inspected[0], env.visible(env._x)[0])
        assert out["points_inspected"][0, 0] == env._inspected[0].sum()

    def test_noise_statistics(self):
        B = 20000
        env = InspectionEnv(B, seed=4)
        e = env.measure(torch.zeros(B, 7, dtype=F64))
        want = [0.1, 0.1, 0.1, 0.002, 0.002, 0.002]
        assert e.std(0)[:6].tolist() == pytest.approx(want, rel=0.03)
        assert e.mean(0)[:3].abs().max() < 0.005
        assert e[:, 6].abs().max() == 0.0  # the Sun angle is known exactly
        p = env.system.nominal_params(B)
        u = torch.tensor([[0.3, 0.4, 0.2]], dtype=F64).expand(B, 3).clone()
        ue = env.actuate(u, p)
        mag = u[0].norm()
        assert (ue.norm(dim=-1) / mag - 1).std().item() == pytest.approx(0.05, rel=0.05)
        beta = torch.asin(ue[:, 2] / ue.norm(dim=-1)) - torch.asin(u[0, 2] / mag)
        assert beta.std().item() == pytest.approx(math.radians(0.1), rel=0.05)
        big = env.actuate(torch.full((B, 3), 2.0, dtype=F64), p)
        assert big.abs().max() <= 1.0 + 1e-12  # the box


class TestInspectionAdversary:
    def test_push_budget_sums_to_total(self):
        s = adversarial_settings(horizon=50)
        env = InspectionAdversarialEnv(64, s, seed=0)
        td = env.reset()
        total = td["params", "push_dv_total"]
        assert total.min() >= 0.5 and total.max() <= 5.0
        assert torch.allclose(env.push_per_step() * s.horizon, total)
        # each step's push is an acceleration of magnitude dv_k / T along r_hat
        f = env.external_force(env._x)
        a = f / env._params["mass"][:, None]
        assert torch.allclose(a.norm(dim=-1) * s.dt, env.push_per_step())
        rhat = env._x[:, :3] / env._x[:, :3].norm(dim=-1, keepdim=True)
        assert torch.allclose(a / a.norm(dim=-1, keepdim=True), rhat)

    def test_push_changes_velocity_by_dv_per_step(self):
        s = adversarial_settings(horizon=20)
        s.noise.enabled = False
        adv = InspectionAdversarialEnv(8, s, seed=1)
        adv.reset()
        coop = InspectionEnv(8, _quiet(horizon=20), seed=1)
        coop.reset()
        coop._x, coop._params = adv._x.clone(), {k: adv._params[k] for k in coop._params}
        rhat = adv._x[:, :3] / adv._x[:, :3].norm(dim=-1, keepdim=True)
        adv.step(_control(8))
        coop.step(_control(8))
        dv = adv._x[:, 3:6] - coop._x[:, 3:6]
        # one step of the push changes the velocity by dv_k along r_hat, up to the CW
        # coupling over the step (2 n T ~ 2 %)
        assert torch.allclose(dv.norm(dim=-1), adv.push_per_step(), rtol=0.02)
        assert ((dv * rhat).sum(-1) / dv.norm(dim=-1)).min() > 0.999
