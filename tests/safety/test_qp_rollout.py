"""The batched QP agrees with Clarabel on problems recorded from filtered rollouts."""

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from safe_metarl.envs.cruise import CruiseEnv
from safe_metarl.safety.qp import QPProblem
from safe_metarl.safety.qp_batched import EnumerationBackend
from safe_metarl.transforms.safety_filter import SafetyFilter
from tests.safety.test_qp_batched import AGREE_TOL, clarabel_reference, disagreement


class _Recorder:
    """A QP backend that records every problem and delegates to the batched solver."""

    name = "recorder"

    def __init__(self):
        self.inner, self.problems = EnumerationBackend(), []

    def solve(self, problem):
        self.problems.append(problem)
        return self.inner.solve(problem)


def _cat(problems):
    first = problems[0]
    cat = lambda name: torch.cat([getattr(p, name) for p in problems])  # noqa: E731
    return QPProblem(
        G=cat("G"),
        lb=cat("lb"),
        u_max=cat("u_max"),
        input_set=first.input_set,
        u_nom=cat("u_nom"),
        clf_a=cat("clf_a"),
        clf_c=cat("clf_c"),
        slack_weight=first.slack_weight,
    )


def test_batched_matches_clarabel_on_rollout_states():
    torch.manual_seed(0)
    B = 64
    base = CruiseEnv(B, seed=4)
    filt = SafetyFilter(base.system, orders=2)
    filt.qp = rec = _Recorder()
    env = TransformedEnv(base, filt)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(40):  # random gains: active rows, infeasible steps and CLF activity
        td["action"] = torch.rand(B, filt.codec.action_dim, generator=gen) * 2 - 1
        td = step_mdp(env.step(td))
    pb = _cat(rec.problems)
    ours = EnumerationBackend().solve(pb)
    u, eps, status, *_ = clarabel_reference(pb, ours)
    assert (status == ours.status).all()
    assert float(disagreement(pb, ours, u, eps, status).max()) <= AGREE_TOL
    assert (ours.status != 0).any() and (ours.status == 0).float().mean() > 0.3
