"""The privileged critic's input (``EnvSettings.critic_observation``) on every task."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from safe_metarl import keys
from safe_metarl.envs import get_task, task_names


@pytest.mark.parametrize("task", task_names())
def test_critic_observation_layout(task):
    spec = get_task(task)
    env_cls, factory = spec.env_class, spec.settings_factory
    s = factory()
    s.critic_observation = True
    s.horizon = 5
    env = env_cls(6, s, seed=0)
    check_env_specs(env)
    td = env.reset()
    co = td[keys.CRITIC_OBS]
    n_obs, n_p = env_cls.observation_size(), len(env.system.params)
    n_clf = int(env.system.has_clf)
    assert co.shape == (6, env_cls.critic_observation_size()) == (6, n_obs + n_p + 1 + n_clf)
    assert co.dtype == torch.float32
    # the observation map of the true state (the policy's OBS is of the noisy one)
    assert torch.allclose(co[:, :n_obs], env.observe(td[keys.STATE]), atol=1e-6)
    if s.noise.enabled and any(s.noise.sigma_state):
        assert not torch.allclose(co[:, :n_obs], td[keys.OBS])
    # hidden parameters scaled to [-1, 1] by their Table 1 spread
    for j, (k, hp) in enumerate(env.system.params.items()):
        col = co[:, n_obs + j].double()
        want = (td[keys.PARAMS][k] - hp.nominal) / (hp.delta * abs(hp.nominal) or abs(hp.nominal))
        assert torch.allclose(col, want.clamp(-10, 10), atol=1e-5), k
        if hp.delta > 0 and s.randomize_params:
            assert col.abs().max() <= 1.0 + 1e-6
    # time left: 1 at a reset, down by 2 / horizon per step
    t = n_obs + n_p
    assert torch.all(co[:, t] == 1.0)
    clf0 = td[keys.CLF_TRUE].squeeze(-1)
    tds = [env.rand_step(td)]
    for _ in range(2):
        tds.append(env.rand_step(tds[-1]["next"].clone()))
    nxt = tds[0]["next"]
    assert torch.allclose(nxt[keys.CRITIC_OBS][:, t], torch.full((6,), 1 - 2 / 5))
    if n_clf:  # the running minimum of the CLF over the episode so far, log(1 + .)
        running = torch.minimum(
            clf0, torch.stack([d["next", keys.CLF_TRUE] for d in tds]).squeeze(-1).min(0).values
        )
        got = tds[-1]["next", keys.CRITIC_OBS][:, -1].double()
        assert torch.allclose(got, torch.log1p(running), rtol=1e-5)


def test_off_by_default():
    spec = get_task("cruise")
    env_cls, factory = spec.env_class, spec.settings_factory
    td = env_cls(2, factory(), seed=0).reset()
    assert keys.CRITIC_OBS not in td.keys()
