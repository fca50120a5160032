"""The onboard export runs the actor's own parameters and gives its deterministic action."""

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_metarl.modules.backbones import make_actor_critic
from safe_metarl.modules.onboard import OnboardPolicy
from safe_metarl.modules.registry import backbone_names, recurrent_state_keys
from tests.modules.test_backbones import _kw, _run_step_by_step, _sequence_td


@pytest.mark.parametrize("backbone", backbone_names())
def test_onboard_policy_equals_the_deterministic_actor(backbone):
    torch.manual_seed(0)
    actor, _ = make_actor_critic(
        3,
        4,
        backbone,
        hidden_size=16,
        mlp_cells=(16,),
        backbone_kwargs=_kw(backbone),
        init_action=torch.tensor([0.3, -0.2, 0.5, -0.6]),
    )
    with torch.no_grad():  # move off the initial head so the check sees the whole network
        for p in actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
    B, T = 3, 13
    obs, is_init = _sequence_td(B, T, 3, resets=[(0, 5), (2, 7), (2, 8)])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        want = _run_step_by_step(
            actor, obs, is_init, recurrent_state_keys(actor.module[0]), "action"
        )
    policy = OnboardPolicy(actor)
    state = policy.initial_state(B)
    got = []
    for t in range(T):
        a, state = policy(obs[:, t], state, is_init[:, t, 0])
        got.append(a)
    got = torch.stack(got, 1)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    # shared parameters, not copies: a change to the actor shows up onboard
    assert {id(p) for p in policy.parameters()} <= {id(p) for p in actor.parameters()}


def test_onboard_policy_rejects_other_modules():
    with pytest.raises(ValueError, match="make_actor_critic"):
        OnboardPolicy(type("A", (), {"module": [[1]]})())
