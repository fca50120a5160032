"""Recurrent SAC: chunk boundaries, burn-in masking, the shifted next sequence, smoke runs."""

import json

import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode
from torchrl.objectives.sac import compute_rsample_log_prob

from safe_metarl.algos import get_algo
from safe_metarl.algos.sac import (
    LOSS_MASK,
    PREV_ACTION,
    RecurrentSAC,
    make_loss_batch,
)
from safe_metarl.algos.settings import EvalConfig, SACSettings, defaults, load_option
from safe_metarl.modules.registry import backbone_names

BACKBONES = backbone_names()


def _cfg(backbone="gru", total_frames=96, **algo):
    cfg = OmegaConf.create(
        {
            "algo": load_option("algo", "sac"),
            "backbone": load_option("backbone", backbone),
            "task": load_option("task", "cruise"),
            "filter": load_option("filter", "default"),
            "logger": {"backend": "none", "project": "x"},
            "seed": 0,
            "device": "cpu",
            "num_envs": 3,
            "total_frames": total_frames,
            "eval": defaults(EvalConfig),
        }
    )
    cfg.backbone.hidden_size = 8
    cfg.backbone.mlp_cells = [8]
    if backbone == "mamba2":
        cfg.backbone.kwargs = {"d_state": 4, "headdim": 8, "chunk_size": 8}
    cfg.task.settings = {"horizon": 7}
    cfg.algo.update(
        {
            "chunk_len": 6,
            "burn_in": 3,
            "batch_size": 4,
            "buffer_size": 600,
            "init_random_frames": 12,
            "train_freq": 4,
            "gradient_steps": 2,
        }
    )
    cfg.algo.update(algo)
    return cfg


def _fill(algo, batches):
    """Collect ``batches`` collector batches into the algorithm's chunk buffer."""
    collector = algo.make_collector()
    for i, data in enumerate(collector):
        chunks = algo.chunks(data)
        if chunks is not None:
            algo.buffer.extend(chunks)
        if i + 1 == batches:
            break
    collector.shutdown()


def _chunk(algo, B=4, boundary=None, seed=0):
    """A synthetic ``(B, K + L + 1)`` chunk; ``boundary=t`` truncates an episode at step ``t``."""
    g = torch.Generator().manual_seed(seed)
    S = algo.s.burn_in + algo.s.chunk_len + 1
    n_obs = algo.env.observation_spec["observation"].shape[-1]
    n_act = algo.env.full_action_spec["action"].shape[-1]
    action = torch.rand(B, S, n_act, generator=g) * 2 - 1
    is_init = torch.zeros(B, S, 1, dtype=torch.bool)
    is_init[:, 0] = True
    done = torch.zeros(B, S, 1, dtype=torch.bool)
    if boundary is not None:
        done[:, boundary] = True
        is_init[:, boundary + 1] = True
    prev = torch.cat([torch.zeros(B, 1, n_act), action[:, :-1]], 1)
    prev = torch.where(is_init, 0.0, prev)
    return TensorDict(
        {
            "observation": torch.rand(B, S, n_obs, generator=g) * 2 - 1,
            "is_init": is_init,
            "action": action,
            PREV_ACTION: prev,
            "step_count": torch.zeros(B, S, 1, dtype=torch.int64),
            "next": {
                "reward": -torch.rand(B, S, 1, generator=g),
                "done": done,
                "terminated": torch.zeros_like(done),
            },
        },
        [B, S],
    )


def _max_abs(td) -> float:
    return max(float(v.abs().max()) for v in td.values(True, True))


class TestRecurrentSAC:
    def test_registered_and_settings_validation(self):
        assert get_algo("sac") is RecurrentSAC
        with pytest.raises(ValueError, match="buffer_size"):
            SACSettings(buffer_size=10, chunk_len=50, batch_size=32).validate()
        with pytest.raises(ValueError, match="tau"):
            SACSettings(tau=0.0).validate()

    def test_sampled_chunks_never_cross_an_episode_unmarked(self):
        torch.manual_seed(0)
        algo = RecurrentSAC.from_config(_cfg(total_frames=480))
        _fill(algo, batches=40)  # horizon 7, 160 steps per env: many episode ends
        K, L = algo.s.burn_in, algo.s.chunk_len
        # every stored transition is a loss step of one chunk: starts L apart, K + L + 1 long
        assert len(algo.buffer) == 3 * ((160 - (K + L + 1)) // L + 1)
        for _ in range(5):
            c = algo.buffer.sample()
            assert c.shape == (algo.s.batch_size, K + L + 1)
            done = c["next", "done"].squeeze(-1)[:, :-1]
            init = c["is_init"].squeeze(-1)[:, 1:]
            steps = c["step_count"].squeeze(-1)
            assert done.any()
            assert torch.equal(done, init)  # a boundary is marked exactly where one happens
            contiguous = steps[:, 1:] == steps[:, :-1] + 1
            assert torch.equal(~contiguous, init)
            assert (steps[:, 1:][init] == 0).all()
            # prev_action is the previous step's action within an episode, zero at its start
            prev, act = c[PREV_ACTION][:, 1:], c["action"][:, :-1]
            assert torch.equal(prev[~init], act[~init])
            assert (prev[init] == 0).all()

    @pytest.mark.parametrize("backbone", BACKBONES)
    def test_burn_in_gets_no_gradient_but_sets_the_state(self, backbone):
        torch.manual_seed(0)
        algo = RecurrentSAC.from_config(_cfg(backbone))
        K, L = algo.s.burn_in, algo.s.chunk_len
        chunk = _chunk(algo)
        obs = chunk["observation"].clone().requires_grad_(True)
        chunk["observation"] = obs
        batch = make_loss_batch(chunk, K)
        assert torch.equal(batch[LOSS_MASK].squeeze(-1)[0], torch.arange(K + L) >= K)
        torch.manual_seed(1)
        with set_recurrent_mode(True):
            out = algo.loss(batch)
        (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        assert torch.count_nonzero(obs.grad[:, :K]) == 0  # burn-in steps: no gradient
        assert torch.count_nonzero(obs.grad[:, K + L]) == 0  # next-only step: target, no grad
        assert (obs.grad[:, K : K + L].abs().sum(-1) > 0).all()

        def loss_with_burn_in_obs(chunk):
            torch.manual_seed(1)
            with torch.no_grad(), set_recurrent_mode(True):
                return algo.loss(make_loss_batch(chunk, K))["loss_qvalue"]

        base = loss_with_burn_in_obs(chunk.detach())
        other = chunk.detach().clone()
        other["observation"][:, :K] = torch.rand_like(other["observation"][:, :K])
        changed = loss_with_burn_in_obs(other)
        if backbone == "mlp":
            assert torch.allclose(base, changed)
        else:  # the burnt-in state reaches the loss steps
            assert not torch.allclose(base, changed)
        # ... unless the first loss step starts an episode: then it is zeroed
        reset = chunk.detach().clone()
        reset["is_init"][:, K] = True
        reset[PREV_ACTION][:, K] = 0.0
        other = reset.clone()
        other["observation"][:, :K] = torch.rand_like(other["observation"][:, :K])
        assert torch.allclose(loss_with_burn_in_obs(reset), loss_with_burn_in_obs(other))

    def test_target_uses_the_shifted_next_sequence(self):
        torch.manual_seed(0)
        algo = RecurrentSAC.from_config(_cfg("gru"))
        K = algo.s.burn_in
        b = K + 2  # an episode ends at a loss step
        chunk = _chunk(algo, boundary=b)
        batch = make_loss_batch(chunk, K)
        for k in ("observation", "is_init", PREV_ACTION):
            assert torch.equal(batch["next", k][:, :-1], batch[k][:, 1:])
            assert torch.equal(batch["next", k][:, -1], chunk[k][:, -1])
        for k in ("reward", "done"):
            assert torch.equal(batch["next", k], chunk["next", k][:, :-1])
        assert batch["next", "is_init"][:, b].all()

        loss = algo.loss
        torch.manual_seed(3)
        with set_recurrent_mode(True):
            out = loss(batch.clone())
        # an independent target: the actor and target critics over chunk[1:], burnt in over K
        nxt = chunk[:, 1:].select("observation", "is_init", PREV_ACTION).clone()
        torch.manual_seed(3)  # the target's action sample is the loss's first random draw
        with torch.no_grad(), set_recurrent_mode(True):
            dist = loss.actor_network.get_dist(nxt.clone())
            a_next, logp = compute_rsample_log_prob(dist)
            nxt["action"] = a_next
            q_next, q_pred = [], []
            for i in range(2):
                with loss.target_qvalue_network_params[i].to_module(loss.qvalue_network):
                    q_next.append(loss.qvalue_network(nxt.clone())["state_action_value"])
                with loss.qvalue_network_params[i].to_module(loss.qvalue_network):
                    root = batch.select("observation", "is_init", PREV_ACTION, "action")
                    q_pred.append(loss.qvalue_network(root)["state_action_value"])
            alpha = out["alpha"]
            v_next = torch.min(torch.stack(q_next), 0).values - alpha * logp.unsqueeze(-1)
            r, d = batch["next", "reward"], batch["next", "done"].float()
            y = r + algo.s.gamma * (1 - d) * v_next
            mask = batch[LOSS_MASK]
            expected = sum(((q - y) ** 2)[mask].mean() for q in q_pred)
        assert torch.allclose(out["loss_qvalue"], expected, rtol=1e-5, atol=1e-6)
        assert torch.equal(y[:, b], r[:, b])  # done (here a truncation): no bootstrap
        # the entropy coefficient never goes below its floor
        loss.log_alpha.data.fill_(-10.0)
        with set_recurrent_mode(True):
            alpha = loss(batch.clone())["alpha"]
        assert alpha == pytest.approx(algo.s.min_alpha)

    @pytest.mark.parametrize("backbone", BACKBONES)
    def test_train_smoke_every_backbone(self, backbone):
        torch.manual_seed(0)
        algo = RecurrentSAC.from_config(_cfg(backbone, total_frames=240, alpha_init=1.0))
        actor0 = [p.detach().clone() for p in algo.actor_params]
        critic0 = [p.detach().clone() for p in algo.critic_params]
        alpha0 = float(algo.loss.log_alpha.detach())
        logged = []
        algo.train(lambda a, d, m: logged.append(m))
        assert algo.frames == 240 and algo.updates > 0
        assert "loss/qvalue" in logged[-1] and "loss/qvalue" not in logged[0]  # random warm-up
        for before, params in ((actor0, algo.actor_params), (critic0, algo.critic_params)):
            assert any(not torch.equal(a, b.detach()) for a, b in zip(before, params))
            assert all(torch.isfinite(p).all() for p in params)
        assert float(algo.loss.log_alpha.detach()) != alpha0
        # the actor that acts is the one the loss trains (shared parameters)
        assert all(any(p is q for q in algo.actor.parameters()) for p in algo.actor_params)
        # Polyak: after one more update, target = (1 - tau) target + tau online
        target = algo.loss.target_qvalue_network_params.clone()
        algo.update()
        online = algo.loss.qvalue_network_params.detach()
        tau = algo.s.tau
        expected = target.apply(lambda t, o: (1 - tau) * t + tau * o, online)
        new = algo.loss.target_qvalue_network_params.detach()
        assert _max_abs(new - expected) < 1e-6
        assert _max_abs(new - target) > 0


def test_train_entry_point_with_sac(tmp_path):
    from safe_metarl.evaluate import evaluate
    from safe_metarl.train import train

    overrides = [
        "algo=sac",
        "total_frames=96",
        "num_envs=3",
        "algo.chunk_len=6",
        "algo.burn_in=3",
        "algo.batch_size=4",
        "algo.buffer_size=600",
        "algo.init_random_frames=12",
        "algo.train_freq=4",
        "algo.gradient_steps=1",
        "backbone.hidden_size=8",
        "backbone.mlp_cells=[8]",
        "eval.episodes=4",
        "task.settings.horizon=20",
        "progress=false",
        "logger=csv",
        f"run_dir={tmp_path}",
    ]
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
        ecfg = compose(
            config_name="evaluate",
            overrides=["eval.episodes=4", "progress=false", f"+run_dir_in={tmp_path}"],
        )
    summary = train(cfg)
    ev = json.loads((tmp_path / "eval.json").read_text())
    assert ev["algo"] == "sac" and ev["frames"] == 96 and ev["episodes"] == 4
    # the checkpointed actor loads into the evaluator's actor and reproduces the numbers
    again = evaluate(ecfg)
    assert again["fuel_mean"] == pytest.approx(summary["fuel_mean"], rel=1e-9)


def test_checkpoint_keeps_the_replay_buffer():
    algo = RecurrentSAC.from_config(_cfg(total_frames=48))
    algo.train()
    n = len(algo.buffer)
    assert n > 0 and algo.buffer_nbytes() > 0
    sd = algo.state_dict()
    assert "buffer" in sd and "buffer_skipped" not in sd
    fresh = RecurrentSAC.from_config(_cfg(total_frames=48))
    fresh.load_state_dict(sd)
    assert len(fresh.buffer) == n
    a, b = algo.buffer.storage[:n], fresh.buffer.storage[:n]
    for k in (("next", "reward"), "observation", "is_init"):
        assert torch.equal(a.get(k), b.get(k))
    assert fresh.frames == algo.frames and fresh.updates == algo.updates


@pytest.mark.parametrize(
    "opts,reason",
    [
        ({"checkpoint_buffer": False}, "checkpoint_buffer=false"),
        ({"checkpoint_buffer_max_mb": 1e-6}, "checkpoint_buffer_max_mb"),
    ],
)
def test_checkpoint_leaves_the_buffer_out_when_asked_or_too_big(opts, reason):
    algo = RecurrentSAC.from_config(_cfg(total_frames=48, **opts))
    algo.train()
    sd = algo.state_dict()
    assert "buffer" not in sd and reason in sd["buffer_skipped"]
    fresh = RecurrentSAC.from_config(_cfg(total_frames=48, **opts))
    fresh.load_state_dict(sd)
    assert len(fresh.buffer) == 0 and fresh.frames == algo.frames


def test_privileged_critic_reads_the_critic_observation():
    torch.manual_seed(0)
    algo = RecurrentSAC.from_config(_cfg("gru", total_frames=96, privileged_critic=True))
    q = algo.loss.qvalue_network
    assert "critic_observation" in q.in_keys and "observation" not in q.in_keys
    algo.train()
    assert algo.updates > 0
    chunk = algo.buffer.sample()
    assert "critic_observation" in chunk.keys()
    batch = make_loss_batch(chunk, algo.s.burn_in)
    co = batch["critic_observation"]
    assert torch.equal(batch["next", "critic_observation"][:, :-1], co[:, 1:])
    # the Q value moves with the privileged input and ignores the policy's observation
    root = batch.select("critic_observation", "observation", "is_init", PREV_ACTION, "action")
    with torch.no_grad(), set_recurrent_mode(True):
        q0 = q(root.clone())["state_action_value"]
        other = root.clone()
        other["observation"] = torch.rand_like(other["observation"])
        assert torch.equal(q(other)["state_action_value"], q0)
        other["critic_observation"] = torch.rand_like(other["critic_observation"])
        assert not torch.allclose(q(other)["state_action_value"], q0)


def test_td_lambda_target_is_the_lambda_return_along_the_sequence():
    torch.manual_seed(0)
    lam = 0.8
    algo = RecurrentSAC.from_config(_cfg("gru", lmbda=lam))
    K = algo.s.burn_in
    b = K + 2  # an episode ends at a loss step: the recursion restarts there
    batch = make_loss_batch(_chunk(algo, boundary=b), K)
    loss = algo.loss
    nxt = batch["next"].select("observation", "is_init", PREV_ACTION).clone()
    torch.manual_seed(3)
    with torch.no_grad(), set_recurrent_mode(True):
        out = loss(batch.clone())
    torch.manual_seed(3)  # the same next-action draw as the loss's target
    with torch.no_grad(), set_recurrent_mode(True):
        a_next, logp = compute_rsample_log_prob(loss.actor_network.get_dist(nxt.clone()))
        nxt["action"] = a_next
        q_next = []
        for i in range(2):
            with loss.target_qvalue_network_params[i].to_module(loss.qvalue_network):
                q_next.append(loss.qvalue_network(nxt.clone())["state_action_value"])
        v_next = torch.min(torch.stack(q_next), 0).values - out["alpha"] * logp.unsqueeze(-1)
        r, d = batch["next", "reward"], batch["next", "done"].float()
        T = r.shape[1]
        y = torch.zeros_like(r)
        g = algo.s.gamma
        for t in reversed(range(T)):  # y_t = r_t + g (1 - d_t) [(1 - lam) V_{t+1} + lam y_{t+1}]
            tail = v_next[:, t] if t == T - 1 else (1 - lam) * v_next[:, t] + lam * y[:, t + 1]
            y[:, t] = r[:, t] + g * (1 - d[:, t]) * tail
        root = batch.select("observation", "is_init", PREV_ACTION, "action")
        mask = batch[LOSS_MASK]
        expected = 0.0
        for i in range(2):
            with loss.qvalue_network_params[i].to_module(loss.qvalue_network):
                q = loss.qvalue_network(root.clone())["state_action_value"]
            expected = expected + ((q - y) ** 2)[mask].mean()
    assert torch.allclose(out["loss_qvalue"], expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"algo\.lmbda"):
        RecurrentSAC.from_config(_cfg("gru", lmbda=1.5))


def test_anchor_penalty_measures_the_mean_distance_from_the_fixed_gains():
    torch.manual_seed(0)
    algo = RecurrentSAC.from_config(_cfg("gru", total_frames=96, anchor_coef=2.0))
    from safe_metarl.algos.common import fixed_gain_action

    want = torch.atanh(fixed_gain_action(_cfg("gru")).clamp(-0.95, 0.95)).float()
    assert torch.allclose(algo.anchor, want)
    batch = make_loss_batch(_chunk(algo), algo.s.burn_in)
    with set_recurrent_mode(True):
        assert float(algo.anchor_penalty(batch.clone()).detach()) < 1e-3  # starts there
        head = algo.actor.module[0][2].module
        with torch.no_grad():
            head.weight.zero_()
            head.bias[: want.numel()] = want + 0.5
        pen = algo.anchor_penalty(batch.clone())
    # sum over dims of c (0.5)^2 with c = 2
    assert float(pen.detach()) == pytest.approx(2.0 * 0.25 * want.numel(), rel=1e-4)
    pen.backward()
    assert head.bias.grad is not None and head.bias.grad[: want.numel()].abs().sum() > 0
    algo.train()  # the penalty enters the actor's update and is logged
    assert algo.updates > 0
    with pytest.raises(ValueError, match="anchor_coef"):
        RecurrentSAC.from_config(_cfg("gru", anchor_coef=-1.0))
    # per dimension: a zero weight leaves that dimension free
    algo = RecurrentSAC.from_config(_cfg("gru", anchor_coef=[1.0, 1.0, 1.0, 0.0]))
    head = algo.actor.module[0][2].module
    with torch.no_grad():
        head.weight.zero_()
        head.bias[:4] = algo.anchor
        head.bias[3] += 5.0  # only the free dimension is off the anchor
    with set_recurrent_mode(True):
        assert float(algo.anchor_penalty(batch.clone()).detach()) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="one per action dimension"):
        RecurrentSAC.from_config(_cfg("gru", anchor_coef=[1.0, 1.0]))
