"""Safety between samples, checked by dense re-integration of recorded trajectories.

With the DA margin on and the noise off, the fixed gains must keep every barrier
non-negative at every point of every sample interval: each recorded step is re-integrated
from its true state with its executed thrust at 200 RK4 stages (the env uses a few), and
``h`` is checked at each stage. The count with the margin off is reported beside it.
"""

import pytest
import torch
from hydra import compose, initialize_config_module

from safe_metarl.algos.common import base_env_of, make_env
from safe_metarl.evaluation.rollout import fixed_policy, run_bank

DENSE = 200


def dense_violations(task: str, margin: str, episodes: int, horizon: int | None = None):
    """``(violating steps, steps, episodes with a QP failure)`` of the fixed gains."""
    over = [f"task={task}", "task.noise=false", f"filter.margin={margin}", "progress=false"]
    over += [f"eval.episodes={episodes}", "eval.bank_seed=99"]
    if horizon is not None:
        over.append(f"task.settings.horizon={horizon}")
    with initialize_config_module("safe_metarl.conf", version_base=None):
        cfg = compose("config", overrides=over)
    _, per, ro = run_bank(cfg, fixed_policy(cfg), progress=False)
    base = base_env_of(make_env(cfg, 1, 0))
    valid = ~torch.cumsum(ro["next", "done"].squeeze(-1).int(), 1).roll(1, 1).clamp(max=1).bool()
    valid[:, 0] = True
    E, T = valid.shape
    x = ro["state"].reshape(E * T, -1)
    u = ro["next", "thrust"].reshape(E * T, -1)
    params = {k: v.reshape(E * T) for k, v in ro["params"].items()}
    _, h_min = base.integrate(x, u, params, track=True, n_sub=DENSE)
    bad = (h_min < 0).any(-1).reshape(E, T) & valid
    return int(bad.sum()), int(valid.sum()), int(per["qp_failure"].sum())


class TestDenseReintegration:
    @pytest.mark.parametrize("task,horizon", [("cruise", None), ("docking", 150)])
    def test_margin_leaves_no_violation_between_samples(self, task, horizon):
        bad, steps, _ = dense_violations(task, "da", episodes=8, horizon=horizon)
        assert steps > 500
        assert bad == 0, f"{task}: {bad} of {steps} sample intervals leave the safe set"

    @pytest.mark.slow
    @pytest.mark.parametrize("task", ["cruise", "docking"])
    def test_200_episodes(self, task, capsys):
        bad, steps, fails = dense_violations(task, "da", episodes=200)
        off = dense_violations(task, "none", episodes=200)
        with capsys.disabled():
            print(
                f"\n{task}: margin da {bad}/{steps} violating intervals ({fails} QP failures);"
                f" margin none {off[0]}/{off[1]} ({off[2]} QP failures)"
            )
        assert bad == 0
