"""Safety between samples, checked by dense re-integration of recorded trajectories.

With the DA margin on and the noise off, the fixed gains must keep every barrier
non-negative at every point of every sample interval: each recorded step is re-integrated
from its true state with its executed thrust at 200 RK4 stages (the env uses a few), and
``h`` is checked at each stage. The count with the margin off is reported beside it.
"""

import pytest
import torch
from hydra import compose, initialize_config_module

from safe_metarl import keys
from safe_metarl.algos.common import base_env_of, make_env
from safe_metarl.evaluation.dense import dense_violations
from safe_metarl.evaluation.metrics import first_episode_mask
from safe_metarl.evaluation.rollout import fixed_policy, run_bank

DENSE = 200


def env_min(ro):
    """Per episode, the env's own minimum of each barrier over its substeps (first
    episode of each row only)."""
    env_h = ro.get(("next", keys.BARRIER_INTERSAMPLE))
    valid = first_episode_mask(ro.get(("next", keys.DONE))).unsqueeze(-1)
    return torch.where(valid, env_h, torch.full_like(env_h, float("inf"))).amin(1)


def dense_count(task: str, margin: str, episodes: int, horizon: int | None = None, extra=()):
    """``(violating steps, steps, episodes with a QP failure)`` of the fixed gains."""
    over = [f"task={task}", "task.noise=false", f"filter.margin={margin}", "progress=false"]
    over += list(extra)
    over += [f"eval.episodes={episodes}", "eval.bank_seed=99"]
    if horizon is not None:
        over.append(f"task.settings.horizon={horizon}")
    with initialize_config_module("safe_metarl.conf", version_base=None):
        cfg = compose("config", overrides=over)
    _, per, ro = run_bank(cfg, fixed_policy(cfg), progress=False)
    base = base_env_of(make_env(cfg, 1, 0))
    bad, _ = dense_violations(
        base, ro, n_sub=DENSE, filter_substeps=int(cfg.filter.get("substeps", 1))
    )
    steps = int(first_episode_mask(ro.get(("next", keys.DONE))).sum())
    return int(bad.sum()), steps, int(per["qp_failure"].sum())


class TestDenseReintegration:
    @pytest.mark.parametrize(
        "task,horizon,episodes", [("cruise", None, 8), ("docking", 150, 8), ("inspection", 8, 4)]
    )
    def test_margin_leaves_no_violation_between_samples(self, task, horizon, episodes):
        bad, steps, _ = dense_count(task, "da", episodes=episodes, horizon=horizon)
        assert steps > (500 if task != "inspection" else 31)
        assert bad == 0, f"{task}: {bad} of {steps} sample intervals leave the safe set"

    def test_reused_margin_leaves_no_violation_between_samples(self):
        # one expansion per 5 of inspection's 10 filter substeps (filter.margin_reuse)
        bad, steps, _ = dense_count("inspection", "da", 4, 8, ["filter.margin_reuse=5"])
        assert steps > 31 and bad == 0, f"{bad} of {steps} sample intervals leave the safe set"

    @pytest.mark.slow
    @pytest.mark.parametrize("task", ["cruise", "docking", "inspection"])
    def test_200_episodes(self, task, capsys):
        # inspection: about an hour on one core (the margin at ten filter substeps)
        bad, steps, fails = dense_count(task, "da", episodes=200)
        off = dense_count(task, "none", episodes=200)
        with capsys.disabled():
            print(
                f"\n{task}: margin da {bad}/{steps} violating intervals ({fails} QP failures);"
                f" margin none {off[0]}/{off[1]} ({off[2]} QP failures)"
            )
        assert bad == 0


def test_substep_thrusts_are_recorded_and_reproduce_the_step():
    """With `filter.substeps = k` the env records each substep's held thrust; integrating
    them one after the other at the env's own stages gives the recorded next state."""
    over = ["task=inspection", "task.noise=true", "progress=false", "eval.episodes=3"]
    over += ["eval.bank_seed=5", "task.settings.horizon=3"]
    with initialize_config_module("safe_metarl.conf", version_base=None):
        cfg = compose("config", overrides=over)
    k = int(cfg.filter.substeps)
    assert k > 1
    _, _, ro = run_bank(cfg, fixed_policy(cfg), progress=False)
    per = ro.get(("next", keys.THRUST_SUBSTEPS))
    E, T = ro.batch_size
    assert per.shape == (E, T, k, 3)
    torch.testing.assert_close(per.mean(2), ro.get(("next", keys.THRUST)), rtol=0, atol=1e-15)
    assert (per.std(2) > 0).any()  # the filter re-solved: the holds differ
    base = base_env_of(make_env(cfg, 1, 0))
    x = ro.get(keys.STATE).reshape(E * T, -1)
    p = {n: v.reshape(E * T) for n, v in ro.get(keys.PARAMS).items()}
    stages = -(-base.settings.substeps // k)  # what the env integrates per substep
    for j in range(k):
        x = base.integrate(x, per[:, :, j].reshape(E * T, -1), p, dt=base.settings.dt / k,
                           n_sub=stages)  # fmt: skip
    torch.testing.assert_close(
        x.reshape(E, T, -1), ro.get(("next", keys.STATE)), rtol=1e-12, atol=1e-12
    )
    with pytest.raises(ValueError, match="thrust_substeps"):
        dense_violations(base, ro.exclude(("next", keys.THRUST_SUBSTEPS)), filter_substeps=k)
    with pytest.raises(ValueError, match="records 10 substep thrusts"):
        dense_violations(base, ro, filter_substeps=1)  # the mean as one hold: refused
    # k read from the rollout; at the env's own stage count the dense minimum is the env's
    _, h_min = dense_violations(base, ro, n_sub=k * stages)
    torch.testing.assert_close(h_min, env_min(ro), rtol=1e-12, atol=1e-12)


def test_adversarial_docking_records_the_true_rate():
    """The chief's rate is told one step late; the env records the rate the dynamics use
    (`true_params`), integrating with it reproduces the recorded next state at the env's
    own stages, and the dense minimum there is the env's own."""
    over = ["task=docking_adversarial", "task.noise=true", "progress=false", "eval.episodes=3"]
    over += ["eval.bank_seed=5", "task.settings.horizon=40"]
    with initialize_config_module("safe_metarl.conf", version_base=None):
        cfg = compose("config", overrides=over)
    _, _, ro = run_bank(cfg, fixed_policy(cfg), progress=False)
    told, true = ro.get((keys.PARAMS, "omega")), ro.get((keys.TRUE_PARAMS, "omega"))
    assert (told[:, 1:] == true[:, :-1]).all()  # told one step late
    assert (told != true).any()  # the adversary moved it
    base = base_env_of(make_env(cfg, 1, 0))
    E, T = ro.batch_size
    x = ro.get(keys.STATE).reshape(E * T, -1)
    for name, wrong in ((keys.TRUE_PARAMS, False), (keys.PARAMS, True)):
        p = {n: v.reshape(E * T) for n, v in ro.get(name).items()}
        nxt = base.integrate(x, ro.get(("next", keys.THRUST)).reshape(E * T, -1), p,
                             n_sub=base.settings.substeps).reshape(E, T, -1)  # fmt: skip
        same = torch.allclose(nxt, ro.get(("next", keys.STATE)), rtol=1e-12, atol=1e-12)
        assert same != wrong
    _, h_min = dense_violations(base, ro, n_sub=base.settings.substeps)
    torch.testing.assert_close(h_min, env_min(ro), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="true_params"):
        dense_violations(base, ro.exclude(keys.TRUE_PARAMS))


def test_adversarial_inspection_push_is_reintegrated():
    """The push is the env's `external_force` at each step's true start state, held over
    the step's filter substeps: with it the recorded next states are reproduced and the
    dense minimum at the env's own stages is the env's; without it they are not."""
    over = ["task=inspection_adversarial", "task.noise=true", "progress=false"]
    over += ["eval.episodes=3", "eval.bank_seed=5", "task.settings.horizon=6"]
    with initialize_config_module("safe_metarl.conf", version_base=None):
        cfg = compose("config", overrides=over)
    _, _, ro = run_bank(cfg, fixed_policy(cfg), progress=False)
    base = base_env_of(make_env(cfg, 1, 0))
    k = int(cfg.filter.substeps)
    stages = -(-base.settings.substeps // k)
    E, T = ro.batch_size
    x0 = ro.get(keys.STATE).reshape(E * T, -1)
    p = {n: v.reshape(E * T) for n, v in ro.get(keys.PARAMS).items()}
    per = ro.get(("next", keys.THRUST_SUBSTEPS))
    rhat = x0[:, :3] / x0[:, :3].norm(dim=-1, keepdim=True)
    push = (p["mass"] * p["push_dv_total"] / base.settings.horizon / base.settings.dt)[:, None]
    for force, same in ((push * rhat, True), (0.0 * rhat, False)):
        x = x0
        for j in range(k):
            u = per[:, :, j].reshape(E * T, -1) + force
            x = base.integrate(x, u, p, dt=base.settings.dt / k, n_sub=stages)
        close = torch.allclose(x.reshape(E, T, -1), ro.get(("next", keys.STATE)), rtol=1e-12,
                               atol=1e-12)  # fmt: skip
        assert close == same
    _, h_min = dense_violations(base, ro, n_sub=k * stages)
    torch.testing.assert_close(h_min, env_min(ro), rtol=1e-12, atol=1e-12)
