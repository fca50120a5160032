"""Residual learning on a prior (`task.prior`): a zero residual is the teacher exactly, the
residual moves the gains and the thrust by its scale, the fixed-gain baseline keeps the
paper's filter, and the errors name the keys."""

import math

import pytest
import torch

from safe_metarl import keys
from safe_metarl.algos.common import (
    make_codec,
    make_env,
    make_models,
    make_prior,
    without_prior,
)
from safe_metarl.algos.settings import load_option
from safe_metarl.algos.teachers import make_teacher
from safe_metarl.errors import ConfigError
from safe_metarl.evaluation.paired import fixed_cache_key
from safe_metarl.transforms.safety_filter import SafetyFilter
from safe_metarl.validate import check_config
from tests.algos.test_clone import _cfg as clone_cfg


def _cfg(prior="docking_guidance", **task):
    """`test_clone`'s small docking config, as an MLP with the guidance prior on the wedge
    (the guidance's slack weight, no cloning)."""
    over = {
        "backbone": {"name": "mlp"},
        "num_envs": 6,
        "filter": {"slack_weight": 100.0},
        "algo": {"clone": {"teacher": None}},
        "task": {
            "nominal_control": True,
            "settings": {"barrier": "wedge"},
            "fixed_gains": {"theta": [[1.0, 0.3, 0.3], [1.0, 0.3, 0.3]]},
            "prior": prior,
            **task,
        },
    }
    return clone_cfg(**over)


def _roll(env, act, steps=25):
    """Step `env` with `act(td) -> action`, returning the controls and QP statuses."""
    td = env.reset()
    u, st = [], []
    for _ in range(steps):
        td.set(keys.ACTION, act(td))
        td = env.step(td)
        u.append(td["next", keys.CONTROL].clone())
        st.append(td["next", keys.QP_STATUS].clone())
        td = env.step_mdp(td) if hasattr(env, "step_mdp") else td["next"]
    return torch.stack(u), torch.stack(st)


def test_a_zero_residual_flies_the_teacher_exactly():
    cfg = _cfg()
    with_prior = make_env(cfg, cfg.num_envs, 3)
    plain = make_env(without_prior(cfg), cfg.num_envs, 3)  # same seed: same cases, same noise
    codec = make_codec(cfg.task)
    teacher = make_teacher("docking_guidance", "docking", codec)
    assert with_prior.transform[0].prior is not None and plain.transform[0].prior is None
    zeros = torch.zeros(cfg.num_envs, codec.action_dim)
    u_res, st_res = _roll(with_prior, lambda td: zeros)
    u_tch, st_tch = _roll(plain, lambda td: teacher.action(td[keys.STATE_MEASURED]))
    assert u_res.abs().max() > 0.1  # the teacher thrusts (N), not a trivial zero
    torch.testing.assert_close(u_res, u_tch, rtol=0, atol=1e-12)
    assert torch.equal(st_res, st_tch)


def test_the_residual_moves_gains_in_log_and_thrust_in_fractions_of_u_max():
    cfg = _cfg(prior_scale=0.2)
    env = make_env(cfg, cfg.num_envs, 0)
    flt = env.transform[0]
    codec = flt.codec
    x = env.reset()[keys.STATE_MEASURED]
    base = flt.prior.action(x).double()
    r = torch.linspace(-0.9, 0.9, codec.action_dim, dtype=torch.float64).expand(x.shape[0], -1)
    a = flt.filter_action(r, x)
    torch.testing.assert_close(a, (base + 0.2 * r).clamp(-1, 1))
    th0, cv0, u0 = codec.decode(base)
    th1, cv1, u1 = codec.decode(a)
    # log-gain step: 0.2 * r * (log hi - log lo) / 2, where nothing was clipped
    half = 0.5 * (math.log(10.0) - math.log(0.01))
    free = (base + 0.2 * r).abs() < 1
    # the class-K gains of both edges, then c_V (the same log step: the same range)
    d_log = torch.cat(
        [*(t1.log() - t0.log() for t0, t1 in zip(th0, th1)), (cv1.log() - cv0.log())[:, None]], -1
    )
    n = d_log.shape[-1]
    torch.testing.assert_close(d_log[free[:, :n]], (0.2 * r[:, :n] * half)[free[:, :n]])
    ok = free[:, -2:]
    torch.testing.assert_close((u1 - u0)[ok], (0.2 * r[:, -2:])[ok])
    # non-finite residual entries count as zero; saturation clips to the action box
    bad = r.clone()
    bad[:, 0] = float("nan")
    assert torch.equal(flt.filter_action(bad, x)[:, 0], base[:, 0])
    assert flt.filter_action(torch.ones_like(r) * 50, x).max() <= 1


def test_a_per_dimension_scale_and_its_checks():
    cfg = _cfg()
    codec = make_codec(cfg.task)
    prior = make_prior(cfg.task, codec)
    scales = [0.05] * (codec.action_dim - 2) + [0.3, 0.3]
    flt = SafetyFilter(
        codec.system, orders=2, nominal_control=True, prior=prior, prior_scale=scales
    )
    x = make_env(cfg, 2, 0).reset()[keys.STATE_MEASURED]
    one = torch.ones(2, codec.action_dim) * 0.5
    got = flt.filter_action(one, x) - prior.action(x).double()
    want = torch.tensor(scales, dtype=torch.float64) * 0.5
    free = (prior.action(x).double() + want).abs() < 1
    torch.testing.assert_close(got[free], want.expand(2, -1)[free])
    with pytest.raises(ValueError, match="prior_scale must be one number"):
        SafetyFilter(
            codec.system, orders=2, nominal_control=True, prior=prior, prior_scale=[0.1, 0.2]
        )
    with pytest.raises(ValueError, match="prior_scale must be one number"):
        SafetyFilter(codec.system, orders=2, nominal_control=True, prior=prior, prior_scale=0)
    with pytest.raises(ValueError, match="prior must have action"):
        SafetyFilter(codec.system, orders=2, nominal_control=True, prior=torch.nn.Identity())


def test_the_untrained_policy_is_a_zero_residual():
    cfg = _cfg()
    actor, _ = make_models(cfg)
    env = make_env(cfg, cfg.num_envs, 0, modules=(actor,))
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        a = actor(env.reset())[keys.ACTION]
    # the head starts at 0 with weights scaled by 0.01: within a few thousandths of 0
    assert a.abs().max() < 0.02
    # without the prior, the same config starts at the fixed gains instead
    fixed = make_models(without_prior(cfg))[0]
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        b = fixed(make_env(without_prior(cfg), cfg.num_envs, 0).reset())[keys.ACTION]
    assert (b - a).abs().max() > 0.1


def test_the_fixed_baseline_keeps_the_papers_filter():
    cfg = _cfg()
    base = without_prior(cfg)
    assert base.task.prior is None and cfg.task.prior == "docking_guidance"  # a copy
    assert without_prior(base) is base
    plain = _cfg(prior=None)
    assert fixed_cache_key(base) == fixed_cache_key(plain)


def test_prior_errors_name_the_keys():
    with pytest.raises(ConfigError, match=r"task.prior='nope' is not a teacher; choose one of"):
        check_config(_cfg(prior="nope"))
    cruise = _cfg()
    cruise.task = load_option("task", "cruise")
    cruise.task.prior = "docking_guidance"
    with pytest.raises(ConfigError, match=r"task.prior=docking_guidance is written for the tasks"):
        check_config(cruise)
    with pytest.raises(ConfigError, match=r"task.prior_options has no key \['speed'\]"):
        check_config(_cfg(prior_options={"speed": 1.0}))
    with pytest.raises(ConfigError, match=r"task.prior_scale must be one number"):
        check_config(_cfg(prior_scale=[0.1, 0.1]))
    both = _cfg()
    both.algo.clone.teacher = "docking_guidance"
    with pytest.raises(ConfigError, match=r"algo.clone.teacher=null"):
        check_config(both)
    with pytest.raises(ConfigError, match=r"task.nominal_control=true"):
        check_config(_cfg(nominal_control=False))
    check_config(_cfg())  # and the configuration itself is valid


def test_the_docking_residual_experiment_composes_and_is_valid():
    from hydra import compose, initialize_config_module

    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(config_name="config", overrides=["experiment=docking_residual"])
        adv = compose(
            config_name="config",
            overrides=["experiment=docking_residual", "task=docking_adversarial", "backbone=gru"],
        )
    for c in (cfg, adv):
        check_config(c)
        assert c.task.prior == "docking_guidance" and c.task.settings.barrier == "wedge"
        assert make_codec(c.task).action_dim == 9  # 3 gains per edge, c_V, 2 thrust fractions
        assert c.algo.clone.teacher is None and c.filter.margin == "da"
    assert (cfg.algo.name, cfg.backbone.name, cfg.task.name) == ("ppo", "mlp", "docking")
    assert (adv.task.name, adv.backbone.name) == ("docking_adversarial", "gru")
