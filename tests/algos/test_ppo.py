"""Recurrent PPO: GAE across episode ends, burn-in masking, a short learning run."""

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from safe_metarl.algos.common import make_env, make_models
from safe_metarl.algos.ppo import RecurrentPPO
from safe_metarl.algos.settings import EvalConfig, PPOSettings, defaults, load_option
from safe_metarl.modules.registry import recurrent_state_keys


def _cfg(**over):
    cfg = OmegaConf.create(
        {
            "algo": load_option("algo", "ppo"),
            "backbone": load_option("backbone", "gru"),
            "task": load_option("task", "cruise"),
            "filter": load_option("filter", "default"),
            "logger": {"backend": "none", "project": "x"},
            "seed": 0,
            "device": "cpu",
            "num_envs": 3,
            "total_frames": 60,
            "eval": defaults(EvalConfig),
        }
    )
    cfg.backbone.hidden_size = 8
    cfg.backbone.mlp_cells = [8]
    cfg.task.settings = {"horizon": 7}
    cfg.algo.rollout_len = 20
    cfg.algo.chunk_len = 10
    cfg.algo.burn_in = 4
    return OmegaConf.merge(cfg, OmegaConf.create(over))


def _algo(cfg):
    actor, critic = make_models(cfg)
    env = make_env(cfg, cfg.num_envs, 0, modules=(actor, critic))
    return RecurrentPPO(env, actor, critic, PPOSettings.from_cfg(cfg.algo), cfg.total_frames)


def _collect(algo):
    collector = algo.make_collector()
    data = next(iter(collector))
    collector.shutdown()
    return data


class TestRecurrentPPO:
    @pytest.mark.parametrize("privileged, bootstrap", [(False, True), (True, True), (True, False)])
    def test_gae_matches_python_loop_across_episode_ends(self, privileged, bootstrap):
        torch.manual_seed(0)
        cfg = _cfg(algo={"privileged_critic": privileged, "bootstrap_truncation": bootstrap})
        algo = _algo(cfg)
        data = _collect(algo)
        assert data.shape == (3, 20)
        assert data["next", "done"].sum() >= 3  # horizon 7: episode ends inside the rollout
        assert data["next", "truncated"].sum() >= 1  # ... and the horizon cuts some
        obs_key = "critic_observation" if privileged else "observation"
        assert algo.critic_obs == obs_key
        assert (obs_key == "critic_observation") == ("critic_observation" in data.keys())
        data = algo.compute_advantage(data)
        critic, skeys = algo.critic, recurrent_state_keys(algo.critic)
        gamma, lmbda, scale = algo.s.gamma, algo.s.lmbda, algo.s.reward_scale
        for b in range(3):
            # independent values: run the critic step by step, resetting at is_init
            state = {k: torch.zeros_like(data[b, 0][k]) for k in skeys}
            values, next_values = [], []
            for t in range(20):
                td = TensorDict(
                    {
                        obs_key: data[b, t][obs_key],
                        "is_init": data[b, t]["is_init"],
                        **state,
                    },
                    [],
                )
                td = critic(td.unsqueeze(0)).squeeze(0)
                values.append(td["state_value"])
                state = {k: td["next", k] for k in skeys}
                nt = TensorDict(
                    {
                        obs_key: data[b, t]["next", obs_key],
                        "is_init": torch.zeros(1, dtype=torch.bool),
                        **state,
                    },
                    [],
                )
                next_values.append(critic(nt.unsqueeze(0)).squeeze(0)["state_value"])
            adv = [0.0] * 20
            last = 0.0
            for t in reversed(range(20)):
                r = data[b, t]["next", "reward"].item() * scale
                done = data[b, t]["next", "done"].item()
                term = data[b, t]["next", "terminated" if bootstrap else "done"].item()
                delta = r + gamma * (1 - term) * next_values[t].item() - values[t].item()
                last = delta + gamma * lmbda * (1 - done) * last
                adv[t] = last
            assert torch.allclose(data[b]["advantage"].squeeze(-1), torch.tensor(adv), atol=1e-4)
            assert torch.allclose(
                data[b]["state_value"].squeeze(-1), torch.stack(values).squeeze(-1), atol=1e-5
            )

    def test_burn_in_gets_no_gradient_but_sets_the_state(self):
        torch.manual_seed(0)
        algo = _algo(_cfg())
        data = algo.compute_advantage(_collect(algo))
        algo.make_chunks(data)  # first call: context of resets
        data2 = algo.compute_advantage(_collect(algo))
        chunks = algo.make_chunks(data2)  # second call: the previous rollout's tail as context
        K = algo.s.burn_in
        assert chunks.shape[1] == K + algo.s.chunk_len
        batch = chunks[:4].clone()
        batch["is_init"][:, K] = False  # make the loss steps depend on the burnt-in state
        obs = batch["observation"].clone().requires_grad_(True)
        batch["observation"] = obs
        from torchrl.modules import set_recurrent_mode

        with set_recurrent_mode(True):
            burnt = algo.burn_in(batch.clone())
            assert burnt.shape[1] == algo.s.chunk_len
            out = algo.loss(burnt)
        loss = out["loss_objective"] + out["loss_critic"]
        loss.backward()
        assert obs.grad is None or torch.count_nonzero(obs.grad[:, :K]) == 0
        # the loss steps received gradient through the observation
        assert obs.grad is not None and torch.count_nonzero(obs.grad[:, K:]) > 0
        # and burn-in changed the recurrent state the loss steps start from
        for k in recurrent_state_keys(algo.actor):
            assert not torch.allclose(burnt[k][:, 0], torch.zeros_like(burnt[k][:, 0]))

    def test_settings_validation(self):
        with pytest.raises(ValueError, match="multiple"):
            PPOSettings(rollout_len=30, chunk_len=20).validate()
        with pytest.raises(ValueError, match="lr_schedule"):
            PPOSettings(lr_schedule="cosine").validate()

    @pytest.mark.parametrize("backbone", ["gru", "lstm", "mamba2", "mlp"])
    def test_update_smoke_every_backbone(self, backbone):
        torch.manual_seed(0)
        cfg = _cfg()
        cfg.backbone = load_option("backbone", backbone)
        cfg.backbone.hidden_size = 16
        cfg.backbone.mlp_cells = [8]
        if backbone == "mamba2":
            cfg.backbone.kwargs = {"d_state": 4, "headdim": 8, "chunk_size": 8}
        algo = _algo(cfg)
        before = [p.detach().clone() for p in algo.params]
        algo.train()
        assert algo.frames == 60
        assert any(not torch.equal(a, b.detach()) for a, b in zip(before, algo.params))
        assert all(torch.isfinite(p).all() for p in algo.params)


def test_burn_in_state_zeroed_at_episode_start():
    torch.manual_seed(0)
    algo = _algo(_cfg())
    algo.make_chunks(algo.compute_advantage(_collect(algo)))
    chunks = algo.make_chunks(algo.compute_advantage(_collect(algo)))
    K = algo.s.burn_in
    batch = chunks[:4].clone()
    batch["is_init"][:, K] = torch.tensor([True, False, True, False]).unsqueeze(-1)
    batch["is_init"][:, :K] = False
    from torchrl.modules import set_recurrent_mode

    with set_recurrent_mode(True):
        out = algo.burn_in(batch.clone())
    for k in recurrent_state_keys(algo.actor):
        first = out[k][:, 0].reshape(4, -1)
        assert torch.all(first[0] == 0) and torch.all(first[2] == 0)
        assert first[1].abs().sum() > 0 and first[3].abs().sum() > 0


@pytest.mark.parametrize("backbone", ["lstm", "gru", "mamba2"])
def test_stored_state_burn_in_reproduces_the_rollouts_log_probs(backbone):
    """`burn_in_state=stored`: before any update, the loss's log-probabilities equal the
    collected ones (the sequences start from the rollout's own recurrent states); a zero-
    state burn-in of 2 steps does not reproduce them mid-episode."""
    from torchrl.modules import set_recurrent_mode

    diffs = {}
    for mode in ("stored", "zero"):
        torch.manual_seed(0)
        cfg = _cfg(
            backbone=load_option("backbone", backbone),
            algo={"burn_in_state": mode, "burn_in": 2, "rollout_len": 40, "chunk_len": 10},
            task={"settings": {"horizon": 200}},
            total_frames=240,
        )
        cfg.backbone.hidden_size = 8
        cfg.backbone.mlp_cells = [8]
        if backbone == "mamba2":
            cfg.backbone.kwargs.headdim = 8
        algo = _algo(cfg)
        collector = algo.make_collector()
        it = iter(collector)
        algo.make_chunks(algo.compute_advantage(next(it)))  # leaves the context C
        data = next(it)  # the second rollout: its sequences start mid-episode
        collector.shutdown()
        chunks = algo.make_chunks(algo.compute_advantage(data))
        with set_recurrent_mode(True), torch.no_grad():
            batch = algo.burn_in(chunks.clone())
            dist = algo.actor.get_dist(batch.clone())
            lp = dist.log_prob(batch.get("action"))
        diffs[mode] = float((lp - batch.get("action_log_prob")).abs().max())
    assert diffs["stored"] < 1e-3, diffs
    assert diffs["zero"] > 10 * diffs["stored"], diffs
