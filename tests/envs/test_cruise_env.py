"""The batched cruise env: specs, partial resets, noise, banks, reward and termination."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from safe_metarl.envs.base import NoiseModel
from safe_metarl.envs.cruise import CruiseEnv, default_settings
from safe_metarl.evaluation.bank import EvalBank
from safe_metarl.transforms.safety_filter import SafetyFilter


class TestCruiseEnv:
    def test_specs(self):
        check_env_specs(CruiseEnv(4, seed=0))

    def test_params_within_table1_ranges(self):
        env = CruiseEnv(2000, seed=1)
        p = env.sample_params(2000)
        for k, hp in env.system.params.items():
            assert p[k].min() >= hp.low and p[k].max() <= hp.high
            assert p[k].mean().item() == pytest.approx(hp.nominal, rel=0.02)
            # a uniform on [(1-d)p, (1+d)p] has std d p / sqrt(3)
            assert p[k].std().item() == pytest.approx(hp.delta * hp.nominal / 3**0.5, rel=0.08)

    def test_state_noise_statistics(self):
        env = CruiseEnv(20000, seed=2)
        x = torch.zeros(20000, 2, dtype=torch.float64)
        e = env.measure(x)
        assert e.mean(0).abs().max() < 0.05
        assert e.std(0).tolist() == pytest.approx([2.0, 0.5], rel=0.03)

    def test_thrust_noise_statistics_and_saturation(self):
        env = CruiseEnv(20000, seed=3)
        p = env.system.nominal_params(20000)
        u = torch.full((20000, 1), 0.1, dtype=torch.float64)
        ue = env.actuate(u, p)
        assert (ue / 0.1 - 1).std().item() == pytest.approx(0.1, rel=0.05)
        big = env.actuate(torch.full((20000, 1), 0.25, dtype=torch.float64), p)
        assert big.max().item() <= 0.25 + 1e-12

    def test_noise_off_is_exact(self):
        s = default_settings(noise=NoiseModel(sigma_state=(2.0, 0.5), sigma_u=0.1, enabled=False))
        env = CruiseEnv(3, s, seed=0)
        td = env.reset()
        assert torch.equal(td["state"], td["state_measured"])

    def test_partial_reset(self):
        env = CruiseEnv(4, seed=0)
        td = env.reset()
        x0 = td["state"].clone()
        td["control"] = torch.zeros(4, 1, dtype=torch.float64)
        td = env.step(td)["next"]
        mask = torch.tensor([True, False, True, False]).unsqueeze(-1)
        out = env.reset(td.clone().set("_reset", mask))
        assert torch.equal(out["state"][1], td["state"][1])
        assert not torch.equal(out["state"][0], td["state"][0])
        assert out["step_count"][:, 0].tolist() == [0, 1, 0, 1]
        assert not torch.equal(out["state"][0], x0[0])  # a fresh draw

    def test_bank_is_reproducible_and_used(self):
        env = CruiseEnv(5, seed=0)
        rng = env.rng.get_state()
        b1, b2 = EvalBank.draw(env, 5, 7), EvalBank.draw(env, 5, 7)
        assert torch.equal(env.rng.get_state(), rng)  # the env's own stream is untouched
        assert torch.equal(b1.x0, b2.x0)
        assert all(torch.equal(b1.params[k], b2.params[k]) for k in b1.params)
        benv = CruiseEnv(5, seed=9)
        td = benv.reset(b1.reset_td())  # the bank is data handed to the reset
        assert torch.equal(td["state"], b1.x0)
        assert torch.equal(td["params", "mass"], b1.params["mass"])
        # a partial reset supplies only the envs that reset; the others keep their episode
        td = benv.step(td.set("control", torch.zeros(5, 1, dtype=torch.float64)))["next"]
        mask = torch.tensor([True, False, False, False, True]).unsqueeze(-1)
        b3 = EvalBank.draw(env, 5, 8)
        out = benv.reset(td.clone().update(b3.reset_td()).set("_reset", mask))
        assert torch.equal(out["state"][[0, 4]], b3.x0[[0, 4]])
        assert torch.equal(out["state"][1:4], td["state"][1:4])
        assert out["step_count"][:, 0].tolist() == [0, 1, 1, 1, 0]

    def test_termination_and_reward(self):
        s = default_settings(noise=NoiseModel(sigma_state=(0.0, 0.0), enabled=False))
        env = CruiseEnv(2, s, seed=0)
        env.reset()
        env._x = torch.tensor(
            [[36.5, 20.0], [100.0, 20.0]], dtype=torch.float64
        )  # env 0: h = 0.5, closing
        td = TensorDict(
            {
                "control": torch.tensor([[0.2], [0.0]], dtype=torch.float64),
                "qp_status": torch.tensor([[0], [1]]),
            },
            batch_size=[2],
        )
        out = env.step(td)["next"]
        assert out["terminated"][:, 0].tolist() == [True, True]  # h < 0, and a QP failure
        h = out["h"][0, 0].item()
        assert h < 0
        rw = s.reward
        assert out["reward"][0, 0].item() == pytest.approx(-rw.w_u * 0.2 - rw.w_h * (-h), rel=1e-5)
        assert out["reward"][1, 0].item() == pytest.approx(-rw.w_fail, rel=1e-5)

    def test_terminal_clf_penalty_at_horizon(self):
        s = default_settings(horizon=2, noise=NoiseModel(sigma_state=(0.0, 0.0), enabled=False))
        env = CruiseEnv(1, s, seed=0)
        r0 = env.reset()
        ctrl = TensorDict({"control": torch.zeros(1, 1, dtype=torch.float64)}, batch_size=[1])
        r1 = env.step(ctrl.clone())["next"]
        r2 = env.step(ctrl.clone())["next"]
        assert not r1["truncated"].item() and r2["truncated"].item()
        minV = min(r0["clf"].item(), r1["clf"].item(), r2["clf"].item())  # min over the episode
        assert r2["reward"].item() == pytest.approx(-s.reward.w_V * minV, rel=1e-4)


class TestSafetyFilterTransform:
    def test_specs_with_filter(self):
        base = CruiseEnv(4, seed=0)
        check_env_specs(TransformedEnv(base, SafetyFilter(base.system, orders=2)))

    def test_records_next_to_raw_action(self):
        base = CruiseEnv(3, seed=0)
        filt = SafetyFilter(base.system, orders=2)
        env = TransformedEnv(base, filt)
        td = env.reset()
        a = filt.codec.encode([[0.5, 0.5, 0.5]], 0.1).expand(3, -1).clone()
        td["action"] = a
        out = env.step(td)
        assert torch.equal(out["action"], a)  # the raw action is untouched
        nxt = out["next"]
        for k in ("control", "qp_status", "gains", "iccbf", "margin"):
            assert k in nxt.keys()
        assert nxt["gains"][0].tolist() == pytest.approx([0.5, 0.5, 0.5, 0.1], rel=1e-5)
        assert nxt["iccbf"].shape == (3, 3)
        # the filter acted on the measured state: b_0 equals h of the measured state
        hm = td["state_measured"][:, 0] - 1.8 * td["state_measured"][:, 1]
        assert torch.allclose(nxt["iccbf"][:, 0], hm)

    def test_gain_codec_roundtrip_and_errors(self):
        base = CruiseEnv(1)
        codec = SafetyFilter(base.system, orders=2).codec
        a = codec.encode([[0.1, 1.0, 5.0]], 2.0)
        th, cv, _ = codec.decode(a[None])
        assert th[0][0].tolist() == pytest.approx([0.1, 1.0, 5.0], rel=1e-5)
        assert cv.item() == pytest.approx(2.0, rel=1e-5)
        with pytest.raises(ValueError, match="outside"):
            codec.encode([[100.0, 1.0, 1.0]], 1.0)
        with pytest.raises(ValueError, match="per barrier"):
            codec.encode([[1.0]], 1.0)
        with pytest.raises(ValueError, match="margin"):
            SafetyFilter(base.system, margin="magic")
        with pytest.raises(ValueError, match="order"):
            SafetyFilter(base.system, orders=[1, 2])

    def test_nominal_param_source(self):
        base = CruiseEnv(2, seed=0)
        filt = SafetyFilter(base.system, orders=1, param_source="nominal")
        td = base.reset()
        a = torch.zeros(2, filt.codec.action_dim)
        p_bad = {k: v * 0 + 1e9 for k, v in td["params"].items()}  # ignored under "nominal"
        out1 = filt.filter(a, td["state_measured"], p_bad)
        out2 = SafetyFilter(base.system, orders=1).filter(
            a, td["state_measured"], base.system.nominal_params(2)
        )
        assert torch.allclose(out1["control"], out2["control"])
