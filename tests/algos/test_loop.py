"""The shared training loop: a run stopped between batches and resumed from its checkpoint
state (models + `collector_state`) ends exactly where an uninterrupted run ends."""

import io

import pytest
import torch
from hydra import compose, initialize_config_module

from safe_metarl.algos import get_algo
from safe_metarl.algos.common import base_env_of
from safe_metarl.algos.loop import collector_state
from tests.tiny import TINY

CELLS = {
    "ppo": [*TINY, "total_frames=360", "task.settings.horizon=50"],
    # the states of a long memory, the rollout's own burn-in: the checkpoint keeps the
    # context's states only where a window starts
    "ppo-mamba2": [
        *TINY,
        "total_frames=360",
        "task.settings.horizon=50",
        "backbone=mamba2",
        "backbone.kwargs.headdim=8",
        "backbone.kwargs.d_state=4",
        "backbone.kwargs.chunk_size=8",
        "algo.burn_in_state=stored",
        "algo.privileged_critic=true",
    ],
    "sac": [
        *[o for o in TINY if not o.startswith("algo.rollout_len")],
        "algo=sac",
        "total_frames=360",
        "task.settings.horizon=50",
        "algo.train_freq=40",
        "algo.init_random_frames=120",
        "algo.batch_size=4",
    ],
}


def _saved(obj):
    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    return buf


class Stop(Exception):
    pass


def _build(overrides):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
    torch.manual_seed(int(cfg.seed))
    return get_algo(cfg.algo.name).from_config(cfg)


def test_mamba2_context_checkpoint_keeps_window_starts_only():
    algo = _build(CELLS["ppo-mamba2"])
    saved = {}

    def stop(algo, data, metrics):
        saved["ctx"] = algo.state_dict()["context"]
        raise Stop

    with pytest.raises(Stop):
        algo.train(stop)
    tail = algo.windows.tail
    K, L = algo.s.burn_in, algo.s.chunk_len
    assert tail.shape[1] == K  # rollout 40, windows of 25 steps 20 apart
    kept = dict(saved["ctx"]["starts"])
    assert sorted(kept) == sorted((*algo.actor_rs, *algo.critic_rs)) and len(kept) == 4
    for k, v in kept.items():
        assert v.shape[1] == len(range(0, K, L)) and torch.equal(v, tail.get(k)[:, ::L])


def _params(algo):
    return torch.cat([p.detach().flatten() for p in algo.actor.parameters()])


@pytest.mark.parametrize("algo_name", sorted(CELLS))
def test_resume_from_collector_state_is_exact(algo_name):
    overrides = CELLS[algo_name]
    whole = _build(overrides)
    whole.train()

    first = _build(overrides)
    saved = {}

    def stop_after_first(algo, data, metrics):
        saved["algo"] = algo.state_dict()
        saved["runtime"] = collector_state(algo.collector, algo)
        raise Stop

    with pytest.raises(Stop):
        first.train(stop_after_first)
    assert saved["algo"]["frames"] == 120
    saved = torch.load(_saved(saved), weights_only=False)  # through a checkpoint file

    def resumed(runtime):
        algo = _build(overrides)
        algo.load_state_dict(saved["algo"])
        algo.resume_state = runtime
        algo.train()
        return algo

    exact = resumed(saved["runtime"])
    assert exact.frames == whole.frames == 360
    assert torch.equal(_params(exact), _params(whole))
    assert torch.equal(base_env_of(exact.env)._x, base_env_of(whole.env)._x)
    # without the carried state the resumed run starts new episodes: it ends elsewhere
    fresh = resumed(None)
    assert not torch.equal(_params(fresh), _params(whole))
