"""The batched docking envs: specs, partial resets, noise, initial states, success, adversary."""

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from safe_metarl.envs import get_task
from safe_metarl.envs.docking import (
    DockingAdversarialEnv,
    DockingEnv,
    adversarial_settings,
    default_settings,
)
from safe_metarl.evaluation.metrics import first_episode_mask
from safe_metarl.transforms.safety_filter import SafetyFilter

F64 = torch.float64
TASKS = ["docking", "docking_adversarial"]


def _quiet(**kw):
    s = default_settings(**kw)
    s.noise.enabled = False
    return s


def _control(B, u=None):
    u = torch.zeros(B, 2, dtype=F64) if u is None else u
    return TensorDict({"control": u}, batch_size=[B])


class TestDockingEnv:
    @pytest.mark.parametrize("task", TASKS)
    def test_specs(self, task):
        spec = get_task(task)
        env_cls, settings = spec.env_class, spec.settings_factory
        check_env_specs(env_cls(4, settings(), seed=0))

    @pytest.mark.parametrize("task", TASKS)
    def test_specs_with_filter(self, task):
        spec = get_task(task)
        env_cls, settings = spec.env_class, spec.settings_factory
        base = env_cls(4, settings(), seed=0)
        env = TransformedEnv(base, SafetyFilter(base.system, orders=1))
        check_env_specs(env)
        td = env.reset()
        td["action"] = torch.zeros(4, 4)
        out = env.step(td)["next"]
        assert (out["qp_status"] == 0).all()  # the initial states are feasible

    def test_defaults_and_horizons(self):
        s, a = default_settings(), adversarial_settings()
        assert (s.dt, s.horizon, a.horizon) == (0.1, 500, 1000)
        spec = get_task("docking")
        assert spec.fuel_per_mass and spec.fuel_unit == "m/s" and spec.env_class is DockingEnv

    def test_initial_states_inside_the_cone(self):
        env = DockingEnv(2000, seed=1)
        p = env.sample_params(2000)
        x = env.sample_initial_state(2000, p)
        assert torch.all(x[:, 0] == 100.0) and torch.all(x[:, 2:] == 0.0)
        half = 0.7 * (100.0 - p["rho"]) * torch.tan(p["gamma"])
        assert (x[:, 1].abs() <= half).all()
        frac = x[:, 1] / half
        assert frac.abs().max() > 0.99 and abs(frac.mean().item()) < 0.05  # uniform, symmetric
        assert (env.system.barriers(x, p) > 0).all()
        for k, hp in env.system.params.items():
            assert p[k].min() >= hp.low and p[k].max() <= hp.high

    def test_noise_statistics(self):
        B = 20000
        env = DockingEnv(B, seed=2)
        e = env.measure(torch.zeros(B, 5, dtype=F64))
        assert e.std(0)[:4].tolist() == pytest.approx([0.1, 0.1, 0.002, 0.002], rel=0.03)
        assert e[:, 4].abs().max() == 0.0  # the port angle is measured exactly
        p = env.system.nominal_params(B)
        u = torch.tensor([[30.0, 40.0]], dtype=F64).expand(B, 2)
        ue = env.actuate(u.clone(), p)
        assert (ue.norm(dim=-1) / 50.0 - 1).std().item() == pytest.approx(0.05, rel=0.05)
        dang = torch.atan2(ue[:, 0], ue[:, 1]) - math.atan2(30.0, 40.0)
        assert dang.std().item() == pytest.approx(math.radians(0.1), rel=0.05)
        big = env.actuate(torch.tensor([[300.0, 400.0]], dtype=F64).expand(B, 2).clone(), p)
        assert big.norm(dim=-1).max().item() <= 250.0 + 1e-9

    def test_partial_reset(self):
        env = DockingEnv(4, seed=0)
        env.reset()
        nxt = env.step(_control(4))["next"]
        mask = torch.tensor([True, False, True, False]).unsqueeze(-1)
        out = env.reset(nxt.clone().set("_reset", mask))
        assert torch.equal(out["state"][1], nxt["state"][1])
        assert torch.equal(out["state"][3], nxt["state"][3])
        assert out["step_count"][:, 0].tolist() == [0, 1, 0, 1]
        assert (out["state"][[0, 2], 2:] == 0).all()  # fresh episodes start at rest

    def test_docking_terminates_with_success_and_extras(self):
        env = DockingEnv(3, _quiet(), seed=0)
        env.reset()
        rho = env._params["rho"]
        x = torch.zeros(3, 5, dtype=F64)
        x[:, 0] = rho + torch.tensor([2.0, 2.0, 20.0], dtype=F64)  # r_cp = 2, 2, 20 m
        x[1, 2] = -1.0  # env 1 approaches too fast to count as docked
        env._x = x
        steps = [env.step(_control(3))]
        nxt = steps[0]["next"]
        assert nxt["terminated"][:, 0].tolist() == [True, False, False]
        assert nxt["done"][:, 0].tolist() == [True, False, False]
        ro = torch.stack(steps, 1)
        spec, valid = get_task("docking"), first_episode_mask(ro["next", "done"])
        assert spec.completion(env, ro, valid).tolist() == [1.0, 0.0, 0.0]
        ex = spec.episode_extras(env, ro, valid)
        assert ex["tof"][0].item() == pytest.approx(0.1)
        assert math.isnan(ex["tof"][1].item())
        assert 0.0 < ex["dock_angle_error"][0].item() < 0.2  # the port turned 0.06 deg
        assert ex["final_distance"][2].item() == pytest.approx(20.0, abs=0.01)

    @staticmethod
    def _law_states(env, rho):
        """env 0 tracks the guidance law 50 m out (V = 0), env 1 rests there (V = 25),
        env 2 is 2 m from the port at 1 m/s (V = 0.64): on the cone's axis (phi = 0)."""
        x = torch.zeros(3, 5, dtype=F64)
        x[:, 0] = rho + torch.tensor([50.0, 50.0, 2.0], dtype=F64)
        x[0, 2], x[2, 2] = -5.0, -1.0
        env._x = x

    @pytest.mark.parametrize("rule, done", [("clf", [True, False, False]), ("dock", [False] * 3)])
    def test_success_rules(self, rule, done):
        """`success="clf"` is the reference's V <= rho_V; `"dock"` the 3 m capture."""
        env = DockingEnv(3, _quiet(success=rule), seed=0)
        env.reset()
        self._law_states(env, env._params["rho"])
        nxt = env.step(_control(3))["next"]
        assert nxt["clf"][0, 0].item() <= 0.03 < nxt["clf"][2, 0].item()
        assert nxt["terminated"][:, 0].tolist() == done

    def test_unknown_success_rule(self):
        with pytest.raises(ValueError, match=r"task\.settings\.success must be one of"):
            DockingEnv(1, _quiet(success="capture"))

    def test_reference_rule_read_off_a_dock_rollout(self):
        """Under the 3 m rule, `ref_*` score the same steps as the reference would: env 0
        succeeds at its first sample, env 1 never, env 2's failed QP ends it unsafe."""
        env = DockingEnv(3, _quiet(), seed=0)
        env.reset()
        self._law_states(env, env._params["rho"])
        td = _control(3)
        td["qp_status"] = torch.tensor([[0], [0], [1]])
        ro = torch.stack([env.step(td)], 1)
        ro["next", "qp_status"] = td["qp_status"].unsqueeze(1)  # as the filter records it
        valid = first_episode_mask(ro["next", "done"])
        ex = get_task("docking").episode_extras(env, ro, valid)
        assert ex["ref_success"].tolist() == [1.0, 0.0, 0.0]
        assert ex["ref_safe"].tolist() == [1.0, 1.0, 0.0]
        assert ex["ref_tof"][0].item() == pytest.approx(0.1)
        assert math.isnan(ex["ref_tof"][1].item())
        assert ex["ref_fuel"].tolist() == [0.0, 0.0, 0.0]  # no thrust

    @pytest.mark.parametrize("rule", ["terminate", "continue"])
    def test_qp_failure_rule(self, rule):
        """A failed QP ends the episode only under `"terminate"`; it is penalised both ways."""
        env = DockingEnv(2, _quiet(qp_failure=rule), seed=0)
        env.reset()
        td = _control(2)
        td["qp_status"] = torch.tensor([[0], [1]])
        nxt = env.step(td)["next"]
        assert nxt["terminated"][:, 0].tolist() == [False, rule == "terminate"]
        w_fail = env.settings.reward.w_fail
        r = nxt["reward"][:, 0]
        assert (r[0] - r[1]).item() == pytest.approx(w_fail, rel=1e-6)

    @pytest.mark.parametrize("rule, docked", [("terminate", 0.0), ("continue", 1.0)])
    def test_goal_on_a_failed_qp_step(self, rule, docked):
        """Under "continue" a goal reached on a step whose QP failed counts (the episode
        ends at the goal either way); under "terminate" the failure comes first."""
        env = DockingEnv(3, _quiet(success="clf", qp_failure=rule), seed=0)
        env.reset()
        self._law_states(env, env._params["rho"])
        td = _control(3)
        td["qp_status"] = torch.tensor([[1], [0], [0]])
        ro = torch.stack([env.step(td)], 1)
        ro["next", "qp_status"] = td["qp_status"].unsqueeze(1)
        assert ro["next", "terminated"][0, 0, 0].item()
        valid = first_episode_mask(ro["next", "done"])
        spec = get_task("docking")
        assert spec.completion(env, ro, valid)[0].item() == docked
        assert spec.episode_extras(env, ro, valid)["ref_success"][0].item() == docked

    def test_unknown_qp_failure_rule(self):
        with pytest.raises(ValueError, match=r"task\.settings\.qp_failure must be one of"):
            DockingEnv(1, _quiet(qp_failure="ignore"))

    def test_goal_bonus_and_progress_shaping(self):
        """`w_goal` is paid once, on the docking step; `w_progress` pays the decrease of
        the distance to the port; with both 0 the reward is the paper's."""
        x = torch.zeros(3, 5, dtype=F64)
        rewards = {}
        for w in (0.0, 1.0):
            s = _quiet()
            s.reward.w_goal, s.reward.w_progress = 10.0 * w, 0.5 * w
            env = DockingEnv(3, s, seed=0)
            env.reset()
            rho = env._params["rho"]
            x[:, 0] = rho + torch.tensor([2.0, 2.0, 20.0], dtype=F64)
            x[1, 2] = -1.0  # too fast to dock
            env._x = x.clone()
            d0 = env.goal_distance(env._x)
            nxt = env.step(_control(3))["next"]
            d1 = env.goal_distance(env._x)
            rewards[w] = (nxt["reward"][:, 0].double(), d0 - d1)
        base, (shaped, dd) = rewards[0.0][0], rewards[1.0]
        assert dd[1] > 0.05  # env 1 closed in at 1 m/s
        want = base + 0.5 * dd + torch.tensor([10.0, 0.0, 0.0], dtype=F64)
        torch.testing.assert_close(shaped, want, rtol=0, atol=1e-5)

    def test_progress_shaping_needs_a_goal_distance(self):
        from safe_metarl.envs.cruise import CruiseEnv
        from safe_metarl.envs.cruise import default_settings as cruise_settings

        s = cruise_settings()
        s.reward.w_progress = 1.0
        env = CruiseEnv(2, s, seed=0)
        env.reset()
        with pytest.raises(ValueError, match=r"w_progress=1\.0.*no goal distance"):
            env.step(TensorDict({"control": torch.zeros(2, 1, dtype=F64)}, batch_size=[2]))


class TestDockingAdversary:
    def test_rate_update_and_clipping(self):
        s = adversarial_settings()
        env = DockingAdversarialEnv(4, s, seed=0)
        env.reset()
        p = env.system.nominal_params(4)
        env._params = dict(p)
        rho = p["rho"][0].item()
        d = math.radians(0.02)
        # chaser 5 deg ahead of the axis (counter-clockwise): spinning faster raises h
        a = math.radians(5.0)
        ahead = [rho + 50 * math.cos(a), 50 * math.sin(a), 0.0, 0.0, 0.0]
        behind = [rho + 50 * math.cos(a), -50 * math.sin(a), 0.0, 0.0, 0.0]
        x = torch.tensor([ahead, behind, ahead, behind], dtype=F64)
        omega = torch.tensor(
            [math.radians(0.6), math.radians(0.6), 0.0, math.radians(0.7)], dtype=F64
        )
        new = env.adversary_rate(x, omega)
        # by hand: h(phi + (w +- d) T) with phi = 0
        for i in range(4):
            hs = []
            for sgn in (1, -1):
                q = x[i : i + 1].clone()
                q[0, 4] = (omega[i].item() + sgn * d) * s.dt
                hs.append(env.system.barriers(q, {k: v[:1] for k, v in p.items()}).item())
            step = -d if hs[1] < hs[0] else d
            want = min(max(omega[i].item() + step, 0.0), math.radians(0.7))
            assert new[i].item() == pytest.approx(want, abs=1e-15)
        # ahead: slowing down lowers h; behind: speeding up lowers h; both clip at the bounds
        assert new.tolist() == pytest.approx(
            [math.radians(0.58), math.radians(0.62), 0.0, math.radians(0.7)], abs=1e-15
        )

    def test_filter_sees_the_rate_one_step_late(self):
        env = DockingAdversarialEnv(3, seed=0)
        td = env.reset()
        seen = [td["params", "omega"].clone()]
        true = [env._params["omega"].clone()]
        for _ in range(4):
            td = env.step(td.set("control", torch.zeros(3, 2, dtype=F64)))["next"]
            seen.append(td["params", "omega"].clone())
            true.append(env._params["omega"].clone())
        assert torch.equal(seen[0], true[0])
        d = math.radians(0.02)
        for k in range(1, 5):
            assert torch.equal(seen[k], true[k - 1])  # the rate that acted over step k
            assert ((true[k] - true[k - 1]).abs() <= d * (1 + 1e-12)).all()

    def test_partial_reset_restores_the_rate(self):
        env = DockingAdversarialEnv(2, seed=0)
        td = env.reset()
        w0 = td["params", "omega"].clone()
        for _ in range(3):
            td = env.step(td.set("control", torch.zeros(2, 2, dtype=F64)))["next"]
        out = env.reset(td.clone().set("_reset", torch.tensor([[True], [False]])))
        assert out["params", "omega"][1] == td["params", "omega"][1]
        # env 0 starts a fresh episode: the filter is told its new initial rate
        assert out["params", "omega"][0] == env._params["omega"][0]
        assert out["params", "omega"][0] != w0[0]
