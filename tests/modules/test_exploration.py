"""Held exploration noise: draws held per period and per env clock, per-step log-probs."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal, set_recurrent_mode

from safe_metarl.modules.exploration import NOISE, HeldNoise


def _td(steps, held):
    n = len(steps)
    return TensorDict(
        {
            "loc": torch.linspace(-0.5, 0.5, n * 2).reshape(n, 2),
            "scale": torch.full((n, 2), 0.3),
            "step_count": torch.tensor(steps).reshape(n, 1),
            NOISE: held,
        },
        [n],
    )


def test_draw_held_within_a_period_and_fresh_at_its_start():
    m = HeldNoise(2, period=4, generator=torch.Generator().manual_seed(0))
    held = torch.full((5, 2), 0.7)
    td = _td([0, 1, 3, 4, 9], held)
    with set_exploration_type(ExplorationType.RANDOM):
        out = m(td)
    eps = out["next", NOISE]
    assert torch.equal(eps[1:3], held[1:3])  # steps 1 and 3: mid-period, the held draw
    assert torch.equal(eps[4], held[4])  # step 9 = 2 * 4 + 1
    for i in (0, 3):  # step 0 (episode start) and step 4 (a new period): fresh draws
        assert not torch.allclose(eps[i], held[i])
    pre = torch.atanh(out["action"])
    assert torch.allclose(pre, out["loc"] + out["scale"] * eps, atol=1e-5)
    dist = TanhNormal(out["loc"], out["scale"], low=-1.0, high=1.0, event_dims=1)
    assert torch.allclose(out["action_log_prob"], dist.log_prob(out["action"]))
    assert out["action_log_prob"].shape == (5,)


def test_period_one_is_white_noise_and_deterministic_mode_is_untouched():
    m = HeldNoise(2, period=1)
    held = torch.zeros(3, 2)
    with set_exploration_type(ExplorationType.RANDOM):
        eps = m(_td([1, 2, 3], held))["next", NOISE]
    assert (eps != 0).all()
    td = _td([1, 2, 3], held)
    td["action"] = torch.zeros(3, 2)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = m(td.clone())
    assert torch.equal(out["action"], td["action"]) and ("next", NOISE) not in out.keys(True)
    with pytest.raises(ValueError, match="noise_period"):
        HeldNoise(2, period=0)


def test_ppo_collects_segments_of_one_draw_and_scores_them_consistently():
    from safe_metarl.algos.ppo import RecurrentPPO
    from tests.algos.test_ppo import _cfg

    torch.manual_seed(0)
    cfg = _cfg(algo={"noise_period": 5, "burn_in": 0, "chunk_len": 20})
    algo = RecurrentPPO.from_config(cfg)
    collector = algo.make_collector()
    data = next(iter(collector))
    collector.shutdown()
    eps = (torch.atanh(data["action"]) - data["loc"]) / data["scale"]
    steps = data["step_count"].squeeze(-1)
    for b in range(data.shape[0]):
        for t in range(1, data.shape[1]):
            same = steps[b, t] % 5 != 0  # neither an episode start nor a new period
            assert torch.allclose(eps[b, t], eps[b, t - 1], atol=1e-3) == bool(same), (b, t)
    # the loss's log-probability of the stored actions equals the collected one (ratio 1)
    sel = data.select("observation", "is_init", *algo.actor_rs).clone()
    with set_recurrent_mode(True):
        lp = algo.actor.get_dist(sel).log_prob(data["action"])
    assert torch.allclose(lp, data["action_log_prob"], atol=1e-4)


def test_sac_trains_with_held_noise():
    from safe_metarl.algos.sac import RecurrentSAC
    from tests.algos.test_sac import _cfg

    torch.manual_seed(0)
    algo = RecurrentSAC.from_config(_cfg("gru", total_frames=96, noise_period=4))
    assert algo.exploration is not None
    algo.train()
    assert algo.updates > 0
    assert all(torch.isfinite(p).all() for p in algo.actor_params)
