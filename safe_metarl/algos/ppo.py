"""Recurrent PPO with burn-in: the paper's Algorithm 1 on TorchRL's `ClipPPOLoss`.

Implementation details (each one is a choice a reader should know about):

1. **Rollouts.** A `torchrl.collectors.Collector` steps `num_envs` batched envs for
   `T = rollout_len` steps with the actor *and* the critic in step mode, so the critic's
   value `v_t` and recurrent state are recorded at every step, as in Algorithm 1. Hidden
   states are zeroed at episode starts through `is_init`.
2. **GAE across episode ends.** `V(s_{t+1})` is one batched step of the critic from the
   recorded state after step `t` (`("next", "critic_rs_*")`) on the next observation:
   exact for every `t`, including the last step of the rollout and truncated episodes,
   with no sequence re-run. Advantages then come from TorchRL's
   `vec_generalized_advantage_estimate` with `done`/`terminated` masks (bootstrap on
   truncation, not on termination; `bootstrap_truncation=false` treats the horizon as
   the end of the task, which is what the evaluation measures and is only consistent
   with a critic that sees the time left, e.g. the privileged one). Rewards are
   multiplied by `reward_scale` first.
2b. **Privileged critic** (`privileged_critic=true`): the critic reads
   [`CRITIC_OBS`][safe_metarl.keys.CRITIC_OBS] (true state, hidden parameters, time left, the
   running CLF minimum) instead of the noisy observation; the actor is unchanged, so the
   deployed policy still infers the hidden parameters from its history.
2c. **Exploration.** `init_scale` may give one std per action dimension;
   `noise_period > 1` holds each noise draw for that many steps
   ([`safe_metarl.modules.exploration`][safe_metarl.modules.exploration]); `max_scale` bounds the std.
3. **Sequences with burn-in.** The rollout is cut into chunks of `L = chunk_len` steps;
   each chunk is preceded by the `K = burn_in` steps before it (for the first chunk, the
   tail of the previous rollout, which Algorithm 1 saves as its context `C`;
   [`SequenceWindows`][safe_metarl.algos.sequences.SequenceWindows]). Every minibatch
   burns its context in from a zero state without gradient, the state zeroed where the
   chunk starts an episode ([`split_burn_in`][safe_metarl.algos.sequences.split_burn_in], shared with
   SAC), then computes the loss over the chunk in recurrent mode.
   `burn_in_state=stored` starts the burn-in from the recurrent state the collector
   recorded at the context's first step instead: the sequence then reproduces the
   rollout's own states, so the first epoch's probability ratio is 1 also for a policy
   whose output depends on more than K steps of history (a zero-state burn-in gave
   approximate KLs of 2-37 per update on docking after cloning a teacher).
4. **Loss.** `ClipPPOLoss` (clip 0.2, entropy bonus 0.01 with a one-sample estimate for
   the TanhNormal, value loss weight 0.5, advantage normalised per minibatch).
5. **Updates.** `epochs` passes over shuffled minibatches of `minibatch_chunks` chunks;
   gradient norm clipped at `max_grad_norm`; the epoch loop stops once the minibatch's
   approximate KL exceeds `target_kl`. Optional linear learning-rate decay.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value.functional import vec_generalized_advantage_estimate

from safe_metarl import keys
from safe_metarl.algos.loop import run_collector
from safe_metarl.algos.sequences import SequenceWindows, split_burn_in, zero_first_states
from safe_metarl.algos.settings import PPOSettings
from safe_metarl.modules.registry import recurrent_state_keys


class RecurrentPPO:
    """Algorithm 1: rollout, GAE, updates over burnt-in sequences.

    Args:
        env: the (transformed, primed) training env, `batch_size=(num_envs,)`.
        actor: probabilistic actor (`ProbabilisticActor`) whose trunk is recurrent.
        critic: value module writing `"state_value"`.
        settings: `PPOSettings`.
        total_frames: training budget in environment steps.
    """

    def __init__(
        self, env, actor, critic, settings: PPOSettings, total_frames: int, exploration=None
    ):
        self.env, self.actor, self.critic, self.s = env, actor, critic, settings
        self.exploration = exploration  # e.g. HeldNoise: runs after the actor when collecting
        self.num_envs = env.batch_size[0]
        self.frames_per_batch = self.num_envs * settings.rollout_len
        self.total_frames = math.ceil(total_frames / self.frames_per_batch) * self.frames_per_batch
        self.loss = ClipPPOLoss(
            actor_network=actor,
            critic_network=critic,
            clip_epsilon=settings.clip_epsilon,
            entropy_bonus=settings.entropy_coef > 0,
            entropy_coeff=settings.entropy_coef,
            critic_coeff=settings.critic_coef,
            loss_critic_type="l2",
            normalize_advantage=True,
        )
        self.loss.set_keys(sample_log_prob=keys.SAMPLE_LOG_PROB)
        self.params = list(actor.parameters()) + list(critic.parameters())
        self.optim = torch.optim.Adam(self.params, lr=settings.lr)
        self.critic_rs = recurrent_state_keys(critic)
        # the critic's input: the observation, or the privileged CRITIC_OBS
        self.critic_obs = keys.CRITIC_OBS if keys.CRITIC_OBS in critic.in_keys else keys.OBS
        self.actor_rs = recurrent_state_keys(actor)
        K, L = settings.burn_in, settings.chunk_len
        self.windows = SequenceWindows(K + L, L, pad_first=True)
        self.frames = 0
        self.updates = 0

    name = "ppo"

    @classmethod
    def from_config(cls, cfg) -> RecurrentPPO:
        """Build env (filter, init tracker, primers, episode returns), models and PPO."""
        from torchrl.envs import RewardSum

        from safe_metarl.algos.common import make_env, make_exploration, make_models

        s = PPOSettings.from_cfg(cfg.algo)
        actor, critic = make_models(cfg)
        explore = make_exploration(cfg, s.noise_period)
        env = make_env(cfg, int(cfg.num_envs), int(cfg.seed), modules=(actor, critic, explore))
        env.append_transform(RewardSum())
        return cls(env, actor, critic, s, int(cfg.total_frames), exploration=explore)

    def make_collector(self) -> Collector:
        return Collector(
            self.env,
            TensorDictSequential(
                *[m for m in (self.actor, self.exploration, self.critic) if m is not None]
            ),
            frames_per_batch=self.frames_per_batch,
            total_frames=self.total_frames - self.frames,
            exploration_type=ExplorationType.RANDOM,
            trust_policy=True,
        )

    # ------------------------------------------------------------------------------ GAE
    @torch.no_grad()
    def compute_advantage(self, data: TensorDictBase) -> TensorDictBase:
        """Write `advantage` and `value_target` into a `(B, T)` rollout."""
        nxt = data.get("next")
        step_in = TensorDict(
            {
                self.critic_obs: nxt.get(self.critic_obs),
                keys.IS_INIT: torch.zeros_like(nxt.get(keys.DONE)),
                **{k: nxt.get(k) for k in self.critic_rs},
            },
            batch_size=data.batch_size,
        ).reshape(-1)
        next_value = self.critic(step_in).get(keys.STATE_VALUE).reshape(*data.batch_size, 1)
        adv, target = vec_generalized_advantage_estimate(
            self.s.gamma,
            self.s.lmbda,
            data.get(keys.STATE_VALUE),
            next_value,
            nxt.get(keys.REWARD) * self.s.reward_scale,
            nxt.get(keys.DONE),
            nxt.get(keys.TERMINATED) if self.s.bootstrap_truncation else nxt.get(keys.DONE),
            time_dim=-2,
        )
        data.set(keys.ADVANTAGE, adv)
        data.set(keys.VALUE_TARGET, target)
        return data

    # ------------------------------------------------------------------------- chunking
    def make_chunks(self, data: TensorDictBase) -> TensorDictBase:
        """`(B, T)` rollout -> `(B * T / L, K + L)` sequences whose first K steps are context."""
        fields = [
            keys.OBS,
            *([self.critic_obs] if self.critic_obs != keys.OBS else []),
            keys.IS_INIT,
            keys.ACTION,
            keys.SAMPLE_LOG_PROB,
            keys.ADVANTAGE,
            keys.VALUE_TARGET,
            keys.STATE_VALUE,
            *self.actor_rs,
            *self.critic_rs,
        ]
        chunks = self.windows(data.select(*fields))
        if self.s.burn_in_state == "stored":  # burn in from the states the rollout recorded
            return chunks
        return zero_first_states(chunks, (*self.actor_rs, *self.critic_rs))

    def burn_in(self, batch: TensorDictBase) -> TensorDictBase:
        """Burn actor and critic in over the first K steps of `(n, K + L)` sequences
        ([`split_burn_in`][safe_metarl.algos.sequences.split_burn_in]); returns the last L steps."""
        _, rest = split_burn_in(
            batch, self.s.burn_in, (self.actor, self.critic), (*self.actor_rs, *self.critic_rs)
        )
        return rest

    # --------------------------------------------------------------------------- update
    def update(self, data: TensorDictBase) -> dict[str, float]:
        data = self.compute_advantage(data)
        chunks = self.make_chunks(data)
        n = chunks.shape[0]
        mb = min(self.s.minibatch_chunks, n)
        stats = {"loss/objective": 0.0, "loss/critic": 0.0, "loss/entropy": 0.0, "loss/kl": 0.0}
        count, stopped = 0, False
        for _ in range(self.s.epochs):
            perm = torch.randperm(n)
            for i in range(0, n - mb + 1, mb):
                out = self.minibatch_step(chunks[perm[i : i + mb]])
                kl = float(out.get("kl_approx", torch.tensor(0.0)).detach())
                stats["loss/objective"] += float(out["loss_objective"].detach())
                stats["loss/critic"] += float(out["loss_critic"].detach())
                if "loss_entropy" in out.keys():
                    stats["loss/entropy"] += float(out["loss_entropy"].detach())
                stats["loss/kl"] += kl
                count += 1
                if self.s.target_kl and kl > self.s.target_kl:
                    stopped = True
                    break
            if stopped:
                break
        self.updates += 1
        out = {k: v / max(count, 1) for k, v in stats.items()}
        out["loss/minibatches"] = count
        out["loss/early_stop"] = float(stopped)
        return out

    def minibatch_step(self, batch: TensorDictBase):
        """One gradient step on `(n, K + L)` sequences: burn-in, loss, backward, clipping,
        Adam (skipped on a non-finite gradient norm); returns the loss's outputs."""
        with set_recurrent_mode(True):
            if self.s.burn_in:
                batch = self.burn_in(batch.clone())
            out = self.loss(batch)
        loss = out["loss_objective"] + out["loss_critic"]
        if "loss_entropy" in out.keys():
            loss = loss + out["loss_entropy"]
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(self.params, self.s.max_grad_norm)
        if torch.isfinite(gn):
            self.optim.step()
        return out

    def set_lr(self) -> float:
        lr = self.s.lr
        if self.s.lr_schedule == "linear":
            lr = self.s.lr * max(0.0, 1.0 - self.frames / self.total_frames)
        for g in self.optim.param_groups:
            g["lr"] = lr
        return lr

    # ------------------------------------------------------------------------ training
    def train(self, on_batch=None) -> None:
        """Run until `total_frames`; `on_batch(self, data, metrics)` after every update."""
        collector = self.make_collector()

        def step(data):
            lr = self.set_lr()
            metrics = self.update(data)
            self.frames += data.numel()
            metrics["train/lr"] = lr
            collector.update_policy_weights_()
            return metrics

        run_collector(self, collector, step, on_batch)

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "optim": self.optim.state_dict(),
            "frames": self.frames,
            "updates": self.updates,
            # the last K steps of the previous rollout (Algorithm 1's context C)
            # (the recurrent states only at the steps that start a window)
            "context": self.windows.state_dict(sparse=(*self.actor_rs, *self.critic_rs)),
        }

    def load_state_dict(self, sd: dict) -> None:
        self.actor.load_state_dict(sd["actor"])
        self.critic.load_state_dict(sd["critic"])
        self.optim.load_state_dict(sd["optim"])
        self.frames = sd["frames"]
        self.updates = sd["updates"]
        self.windows.load_state_dict(sd.get("context"))
