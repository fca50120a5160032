"""The Python entry point: exports, make_env as training builds it, the fixed-gain policy."""

import warnings

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf
from torchrl.envs.utils import check_env_specs

import safe_metarl
from safe_metarl import fixed_gain_policy, make_env
from safe_metarl.algos import common
from safe_metarl.envs import QPFailureWarning, task_names

TASKS = task_names()


def _training_cfg(task, *overrides):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        return compose(config_name="config", overrides=[f"task={task}", *overrides])


class TestExports:
    def test_every_public_name_resolves(self):
        for name in safe_metarl.__all__:
            assert getattr(safe_metarl, name) is not None, name
        from safe_metarl.envs import DockingEnv, InspectionAdversarialEnv, SafeControlEnv
        from safe_metarl.modules import Mamba2Module, make_actor_critic, make_backbone
        from safe_metarl.transforms import GainCodec, SafetyFilter

        assert issubclass(DockingEnv, SafeControlEnv)
        assert issubclass(InspectionAdversarialEnv, SafeControlEnv)
        assert safe_metarl.SafetyFilter is SafetyFilter and safe_metarl.GainCodec is GainCodec
        assert callable(make_actor_critic) and callable(make_backbone) and Mamba2Module
        with pytest.raises(AttributeError):
            safe_metarl.no_such_name  # noqa: B018


class TestMakeEnv:
    @pytest.mark.parametrize("task", TASKS)
    def test_config_is_what_training_composes(self, task):
        mine = safe_metarl.env_config(task)
        theirs = _training_cfg(task)
        for node in ("task", "filter"):
            assert OmegaConf.to_container(mine[node]) == OmegaConf.to_container(theirs[node])

    @pytest.mark.parametrize("task", ["docking", "inspection"])
    def test_same_env_and_same_rollout_as_training(self, task):
        env = make_env(task, num_envs=2, seed=3, horizon=8)
        cfg = _training_cfg(task, "task.settings.horizon=8")
        ref = common.make_env(cfg, 2, 3)
        f, g = env.transform[0], ref.transform[0]
        assert f.codec.orders == g.codec.orders
        assert f.codec.action_dim == g.codec.action_dim
        assert (f.margin, f.slack_weight, type(f.qp)) == (g.margin, g.slack_weight, type(g.qp))
        policy = fixed_gain_policy(task)
        torch.manual_seed(0)
        a = env.rollout(8, policy)
        torch.manual_seed(0)
        b = ref.rollout(8, policy)
        assert a.shape == b.shape == (2, 8)
        for key in (("next", "state"), ("next", "control"), ("next", "reward")):
            torch.testing.assert_close(a[key], b[key])
        check_env_specs(env)

    def test_overrides_reach_the_env_and_the_filter(self):
        env = make_env("cruise", num_envs=2, noise=False, horizon=7, w_u=0.5, slack_weight=3.0)
        base = common.base_env_of(env)
        assert base.settings.horizon == 7 and base.settings.reward.w_u == 0.5
        assert base.settings.noise.enabled is False
        assert env.transform[0].slack_weight == 3.0
        nested = make_env("cruise", settings={"horizon": 9}, filter={"qp": "clarabel"})
        assert common.base_env_of(nested).settings.horizon == 9
        assert type(nested.transform[0].qp).__name__ == "ClarabelBackend"

    def test_unknown_override_lists_the_valid_names(self):
        with pytest.raises(ValueError, match=r"unknown override 'horizn'; valid: .*horizon"):
            make_env("docking", horizn=5)
        with pytest.raises(ValueError, match="unknown task 'dock'"):
            make_env("dock")

    def test_wrong_values_name_the_key(self):
        with pytest.raises(ValueError, match=r"task.settings.horizon must be an integer"):
            make_env("cruise", horizon="long")
        with pytest.raises(ValueError, match=r"filter.margin='dA'; valid choices: da, none"):
            make_env("cruise", margin="dA")
        with pytest.raises(ValueError, match="has 2 entries but task=inspection has 3"):
            make_env("inspection", iccbf_order=[2, 2])

    def test_per_barrier_orders_build_and_step(self):
        theta = [[1e-3, 0.4, 0.4], [1e-3, 0.4, 0.4], [1e-3, 0.4]]
        kw = {"iccbf_order": [2, 2, 1], "fixed_gains": {"theta": theta, "cv": None}}
        env = make_env("inspection", num_envs=2, horizon=3, **kw)
        assert env.transform[0].codec.orders == [2, 2, 1]
        assert env.action_spec.shape[-1] == 3 + 3 + 2 + 3
        # these made-up order-2 gains need not keep the QP feasible: roll through resets
        td = env.rollout(3, fixed_gain_policy("inspection", **kw), break_when_any_done=False)
        assert td.shape == (2, 3)
        assert td["next", "iccbf"].shape[-1] == 3 + 3 + 2  # b_0..b_N of every barrier
        assert torch.isfinite(td["next", "iccbf"][:, 0]).all()
        with pytest.raises(ValueError, match=r"iccbf_order \+ 1 = \[3, 3, 2\]"):
            fixed_gain_policy("inspection", iccbf_order=[2, 2, 1])  # the YAML's rows of 2


class TestFixedGainPolicy:
    @pytest.mark.parametrize("task", TASKS)
    def test_action_decodes_to_the_fixed_gains(self, task):
        policy = fixed_gain_policy(task)
        env = make_env(task)
        thetas, cv, _ = env.transform[0].codec.decode(policy.action[None])
        fg = safe_metarl.env_config(task).task.fixed_gains
        for got, want in zip(thetas, fg.theta, strict=True):
            torch.testing.assert_close(got[0], torch.tensor(list(want), dtype=torch.float64))
        if fg.cv is not None:
            assert float(cv[0]) == pytest.approx(float(fg.cv))

    def test_runs_in_a_collector(self):
        from torchrl.collectors import Collector

        env = make_env("cruise", num_envs=2, horizon=10)
        collector = Collector(
            env, fixed_gain_policy("cruise"), frames_per_batch=10, total_frames=20
        )
        batches = list(collector)
        collector.shutdown()
        assert len(batches) == 2 and batches[0].numel() == 10
        assert (batches[0]["next", "qp_status"] == 0).all()


class TestQPFailureHint:
    def test_a_rollout_cut_short_by_a_failed_qp_warns_once_with_the_status(self):
        env = make_env("cruise", num_envs=8, seed=0)
        torch.manual_seed(0)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            td = env.rollout(50)  # random gains
        assert td.shape[-1] < 50 and (td["next", "qp_status"][:, -1] != 0).any()
        hints = [w for w in caught if issubclass(w.category, QPFailureWarning)]
        assert len(hints) == 1
        msg = str(hints[0].message)
        assert "qp_status=" in msg and "break_when_any_done=False" in msg
        assert "using-torchrl" in msg

    def test_no_hint_when_the_caller_chose(self):
        env = make_env("cruise", num_envs=8, seed=0)
        torch.manual_seed(0)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            td = env.rollout(50, break_when_any_done=False)
            env.rollout(20, fixed_gain_policy("cruise"))
        assert td.shape == (8, 50) and (td["next", "qp_status"] != 0).any()
        assert not [w for w in caught if issubclass(w.category, QPFailureWarning)]
