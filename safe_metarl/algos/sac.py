"""Recurrent SAC with burn-in: the paper's Algorithm 2 on TorchRL's `SACLoss`.

Implementation details (each one is a choice a reader should know about):

1. **Collection.** The first `init_random_frames` (rounded up to whole batches) take
   uniform actions in `[-1, 1]^n` (the `Collector`'s
   `init_random_frames`: `env.rand_action`); afterwards the recurrent actor samples
   from its TanhNormal in step mode, its hidden state zeroed at episode starts through
   `is_init`. One batch is `train_freq` batched steps of the `num_envs` envs
   (`frames_per_batch = num_envs * train_freq`), after which `gradient_steps` updates
   run (once `init_random_frames` are in and the buffer holds `batch_size` chunks).
2. **Replay of chunks.** `ChunkWriter` keeps each env's contiguous time series
   across collector batches and cuts it into chunks of `K + L + 1` steps whose starts are
   `L` apart, so every stored transition is a loss step of exactly one chunk. Chunks go
   to a `LazyTensorStorage` (`buffer_size // L` chunks, i.e. `buffer_size`
   transitions as loss steps) with a `RandomSampler`. A chunk may contain episode
   boundaries: the step after `("next", "done")` is the collector's reset step and
   carries `is_init`, which every backbone honours mid-sequence, so no sequence mixes
   episodes unmarked. Why not `SliceSampler`: slices that may not cross
   `("collector", "traj_ids")` give the first steps of every episode a short or padded
   context, need `strict_length`/padding masks, and the shifted next sequence of item 4
   would have to be reassembled from neighbouring slices; the stream of chunks gives it
   for free, at the price of storing each step about `(K + L + 1) / L` times.
3. **Burn-in inside each network.** `BurnIn` wraps the actor's trunk and each Q
   critic: in recurrent mode it runs the first `K` steps of a sequence without gradient,
   carries the final recurrent state into step `K` (zeroed if `is_init` is set there)
   and runs the last `L` steps with gradient. The loss is reduced over the last `L`
   steps only (`SACLoss.loss_mask_key`). Why not `BurnInTransform` on the sampled
   batch: `SACLoss` runs *four* critics through one functional module (Q1, Q2 and their
   Polyak targets, stacked parameters) and each needs its own burnt-in state; a single
   precomputed state would give all of them Q1's. Running the burn-in inside the module
   gives every parameter set, the target ones included, its own.
4. **Next sequence.** A chunk `c` of `K + L + 1` steps gives the loss batch
   `root = c[0 : K+L]` and `next = c[1 : K+L+1]` (`make_loss_batch`): the next
   observation of step `t` is the root step `t + 1`, with its `is_init` (Algorithm 2's
   "context shifted by 1"). Both are burnt in over their first `K` steps, so the next pass
   of step `t` has the same amount of context as the root pass of step `t`.
5. **Target.** `y = R + gamma (1 - d) [min_i Qbar_i(s', a') - alpha log pi(a'|s')]` with
   `a' ~ pi(.|s')` from the current actor (TorchRL's SAC v2 with `TD0`) and
   `d = done` (`set_keys(terminated="done")`), as in Algorithm 2: truncated episodes
   are *not* bootstrapped, because after a boundary the shifted next sequence holds the
   reset step of the new episode, not the final observation of the old one. With the
   cruise-control observation `[d, v]` (no time) the time limit is not observable anyway.
   With `lmbda > 0` the target is TD(λ) along the replayed sequence instead (TorchRL's
   `TDLambda` estimator, cut at every `done`): `y_t = r_t + γ (1 - d_t) [(1 - λ)
   V̄(s_{t+1}) + λ y_{t+1}]`, bootstrapped at the chunk's end. Uncorrected for the policy
   change since the data were collected (as R2D2's n-step returns): the price of seeing
   consequences tens of steps away in one update instead of learning them through a chain
   of bootstrapped critics, which on cruise control points the actor the wrong way
   (see `docs/algorithms/sac.md`).
6. **Critics.** Twin Q critics (`make_qcritic`),
   independently initialised, each with its own extractor over `[observation,
   prev_action]` and sequence module; the action being scored enters a head after the
   recurrent state, so the replayed history is never replaced by the loss's resampled
   actions. MSE loss (`"l2"`), Polyak targets (`SoftUpdate`, `tau`).
7. **Entropy.** Automatic tuning of `log alpha` towards `-action_dim` (or
   `target_entropy`), `alpha` clamped at `min_alpha` (`SACLoss(min_alpha=...)`).
8. **Updates.** One backward of `loss_actor + loss_qvalue + loss_alpha` (the actor loss
   reads detached critic parameters, the critic target is computed without gradient, so
   the three gradients are disjoint), three Adam optimisers, gradient norms of actor and
   critics clipped at `max_grad_norm` separately; the actor step therefore uses the
   critic before this step's critic update (TorchRL's SAC scripts do the same; Algorithm 2
   updates the critic first). Rewards are multiplied by `reward_scale`. Recurrent
   critics run with `deactivate_vmap=True` (a loop over the twin parameter sets).
9. **Evaluation.** `actor` is the plain actor of `make_models` (same parameters as
   the loss's burn-in view of it); under `ExplorationType.DETERMINISTIC` it outputs
   `tanh(loc)`, the paper's "exploration noise disabled".
10. **Scales (measured on cruise control, GRU).** With the paper's `3e-4` for actor and
    critics, `alpha_init = 1` and 10k random frames, the policy reached the maximal
    entropy (uniform gains, a QP failure in every episode) within about 15k policy frames,
    for `alpha` anywhere between 1 and the 0.05 floor and for `reward_scale` 1 or 10:
    Adam normalises step sizes, so a consistent entropy gradient moves the actor at the
    learning rate's pace while the critic's action gradient is still noise (the random
    warm-up fails almost everywhere, so Q is flat in the action). The defaults let the
    critic lead: critics at `1e-3`, the actor at `1e-4`, `alpha` starting at its
    floor, a 2048-frame warm-up. `reward_scale` 10 stalls the critic (QP-failure
    targets of -1000). Rewards here are small (fuel about 0.02 per step against a -100
    QP-failure penalty), so at the floor the entropy term still outweighs fuel savings,
    and for a narrow policy `-alpha log pi < 0` makes every surviving step cost more
    than its fuel: SAC on this task trades fuel for entropy, as the paper's SAC rows do.
    Measured with these defaults (`python -m safe_metarl.train algo=sac backbone=gru
    task=cruise total_frames=200000 threads=1 seed=0`, 2 busy CPU cores, 11.6 min): the
    stochastic training policy went from 0 % to 40-100 % safe episodes, but the
    deterministic policy is safe on 40.6 % of the 500-case bank (59.4 % QP failures;
    42.0 % after 100k frames) against 100 % for `policy=fixed`: not yet a usable policy.

Sequences start from zero recurrent states at the chunk's first step (as Algorithm 1's
burn-in does); the replay buffer is not part of `RecurrentSAC.state_dict`.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictSequential,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer
from torchrl.envs.utils import ExplorationType
from torchrl.modules import set_recurrent_mode
from torchrl.modules.tensordict_module.rnn import recurrent_mode
from torchrl.objectives import SACLoss, SoftUpdate, ValueEstimators

from safe_metarl import keys
from safe_metarl.algos.loop import run_collector
from safe_metarl.algos.sequences import SequenceWindows, split_burn_in
from safe_metarl.algos.settings import SACSettings
from safe_metarl.modules.registry import recurrent_state_keys

PREV_ACTION = "prev_action"  # the action taken at t - 1 (zero at an episode start)
LOSS_MASK = "loss_mask"  # (B, K + L, 1) bool: False on the burn-in steps

#: what a chunk stores per step
CHUNK_FIELDS = (
    keys.OBS,
    keys.IS_INIT,
    keys.ACTION,
    PREV_ACTION,
    keys.STEP_COUNT,
    ("next", keys.REWARD),
    ("next", keys.DONE),
    ("next", keys.TERMINATED),
)


# ------------------------------------------------------------------------------- burn-in
class BurnIn(TensorDictModuleBase):
    """Runs `module` over `(..., K + L)` sequences, the first `K` steps without gradient.

    Outside recurrent mode (collection, evaluation) it is `module` itself. In recurrent
    mode (the time dim is the last batch dim) it runs `module` on steps `[0, K)` under
    `torch.no_grad()`, sets each recurrent state of step `K` to the state after step
    `K - 1` (zero where `is_init` is set at step `K`: GRU/LSTM in recurrent mode read
    the first state as given), runs `module` on steps `[K, K + L)` and writes the
    outputs of all `K + L` steps (the burn-in ones detached;
    [`split_burn_in`][safe_metarl.algos.sequences.split_burn_in], shared with PPO). Mask
    the burn-in steps out of the loss.

    Args:
        module: a module following the recurrent-state protocol (states read from
            `<prefix>_*`, written under `("next", <prefix>_*)`); memoryless is fine.
        burn_in: `K`.

    Examples:
        >>> from safe_metarl.modules.backbones import make_qcritic
        >>> q = BurnIn(make_qcritic(2, 1, "gru", hidden_size=8, mlp_cells=(8,)), burn_in=3)
        >>> obs = torch.randn(4, 7, 2, requires_grad=True)
        >>> td = TensorDict({"observation": obs, "action": torch.rand(4, 7, 1),
        ...                  "prev_action": torch.rand(4, 7, 1),
        ...                  "is_init": torch.zeros(4, 7, 1, dtype=torch.bool)}, [4, 7])
        >>> with set_recurrent_mode(True):
        ...     out = q(td)
        >>> out["state_action_value"].sum().backward()
        >>> out["state_action_value"].shape, bool(obs.grad[:, :3].any()), bool(obs.grad[:, 3:].all())
        (torch.Size([4, 7, 1]), False, True)
    """

    def __init__(self, module: TensorDictModuleBase, burn_in: int):
        super().__init__()
        self.module = module
        self.burn_in = int(burn_in)
        self.in_keys = list(module.in_keys)
        self.out_keys = list(module.out_keys)
        self.state_keys = recurrent_state_keys(module)

    def forward(self, tensordict: TensorDictBase, *args, **kwargs) -> TensorDictBase:
        if not self.burn_in or not recurrent_mode():
            return self.module(tensordict)
        src = tensordict.select(*self.in_keys, strict=False)
        warm, rest = split_burn_in(src, self.burn_in, [self.module], self.state_keys)
        rest = self.module(rest)
        t = tensordict.ndim - 1  # time dim
        out = torch.cat([warm.select(*self.out_keys), rest.select(*self.out_keys)], t)
        tensordict.update(out)
        return tensordict


# -------------------------------------------------------------------------------- replay
class ChunkWriter:
    """Cuts each env's contiguous time series into chunks of `length` steps, `stride` apart.

    Feed it the collector's `(num_envs, T)` batches in order; it keeps the tail that the
    next chunk still needs ([`SequenceWindows`][safe_metarl.algos.sequences.SequenceWindows]),
    writes `prev_action` (the action of the previous step, zero
    where `is_init`) and returns the chunks completed so far, `(num_envs * n, length)`
    (or `None`). Episode boundaries inside a chunk are marked by the collector's
    `is_init` on the step after `("next", "done")`.

    Args:
        length: steps per chunk (`K + L + 1`).
        stride: steps between chunk starts (`L`).
        fields: keys to keep (`CHUNK_FIELDS`).
    """

    def __init__(self, length: int, stride: int, fields=CHUNK_FIELDS):
        self.windows = SequenceWindows(length, stride)
        self.length, self.stride, self.fields = int(length), int(stride), list(fields)
        self.reset()

    def reset(self) -> None:
        """Forget the pending tail (a new collector starts new episodes)."""
        self.windows.reset()
        self._last_action: torch.Tensor | None = None

    def __call__(self, data: TensorDictBase) -> TensorDictBase | None:
        data = data.select(*[f for f in self.fields if f != PREV_ACTION]).clone()
        action = data.get(keys.ACTION)  # (N, T, A)
        last = (
            self._last_action if self._last_action is not None else torch.zeros_like(action[:, 0])
        )
        prev = torch.cat([last.unsqueeze(1), action[:, :-1]], 1)  # (N, T, A)
        data.set(PREV_ACTION, torch.where(data.get(keys.IS_INIT), 0.0, prev))
        self._last_action = action[:, -1]
        return self.windows(data)


def make_loss_batch(chunks: TensorDictBase, burn_in: int, reward_scale: float = 1.0):
    """`(B, K + L + 1)` chunks -> the `(B, K + L)` batch `SACLoss` reads.

    Root step `t` is chunk step `t`; its `"next"` entries (observation, `is_init`,
    `prev_action`) are chunk step `t + 1`, the root sequence shifted by one; reward and
    done are those of the transition `t -> t + 1`. `LOSS_MASK` is False on the
    first `burn_in` steps.
    """
    B, S = chunks.shape
    root, nxt = chunks[:, :-1], chunks[:, 1:]
    mask = torch.zeros(B, S - 1, 1, dtype=torch.bool, device=chunks.device)
    mask[:, burn_in:] = True
    batch = TensorDict(
        {
            keys.OBS: root.get(keys.OBS),
            keys.IS_INIT: root.get(keys.IS_INIT),
            keys.ACTION: root.get(keys.ACTION),
            PREV_ACTION: root.get(PREV_ACTION),
            LOSS_MASK: mask,
            "next": {
                keys.OBS: nxt.get(keys.OBS),
                keys.IS_INIT: nxt.get(keys.IS_INIT),
                PREV_ACTION: nxt.get(PREV_ACTION),
                keys.REWARD: root.get(("next", keys.REWARD)) * reward_scale,
                keys.DONE: root.get(("next", keys.DONE)),
                keys.TERMINATED: root.get(("next", keys.TERMINATED)),
            },
        },
        batch_size=[B, S - 1],
        device=chunks.device,
    )
    if keys.CRITIC_OBS in chunks.keys():  # a privileged critic's input
        batch.set(keys.CRITIC_OBS, root.get(keys.CRITIC_OBS))
        batch.set(("next", keys.CRITIC_OBS), nxt.get(keys.CRITIC_OBS))
    return batch


# ----------------------------------------------------------------------------- algorithm
class RecurrentSAC:
    """Algorithm 2: random warm-up, collection, replayed burnt-in sequences, SAC updates.

    Args:
        env: the (transformed, primed) training env, `batch_size=(num_envs,)`.
        actor: probabilistic actor (`ProbabilisticActor` whose `module[0]` is the
            recurrent trunk + head and `module[-1]` the TanhNormal module).
        qvalues: the twin Q critics (`make_qcritic`).
        settings: `SACSettings`.
        total_frames: training budget in environment steps.
    """

    name = "sac"

    def __init__(
        self,
        env,
        actor,
        qvalues,
        settings: SACSettings,
        total_frames: int,
        exploration=None,
        anchor: torch.Tensor | None = None,
    ):
        self.env, self.actor, self.s = env, actor, settings
        # pre-tanh action the anchor penalty pulls the policy mean towards (anchor_coef > 0)
        self.anchor = None if anchor is None else torch.atanh(anchor.clamp(-0.95, 0.95)).float()
        if settings.anchored and self.anchor is None:
            raise ValueError("algo.anchor_coef > 0 needs an anchor action (the fixed gains)")
        coefs = torch.tensor(settings.anchor_coefs())
        if self.anchor is not None and coefs.numel() not in (1, self.anchor.numel()):
            raise ValueError(
                f"algo.anchor_coef has {coefs.numel()} entries; give one weight or "
                f"{self.anchor.numel()} (one per action dimension)"
            )
        self.anchor_weights = coefs
        self.exploration = exploration  # e.g. HeldNoise: runs after the actor when collecting
        self.num_envs = env.batch_size[0]
        self.frames_per_batch = self.num_envs * settings.train_freq
        fpb = self.frames_per_batch
        self.total_frames = math.ceil(total_frames / fpb) * fpb
        self.init_random_frames = math.ceil(settings.init_random_frames / fpb) * fpb
        K, L = settings.burn_in, settings.chunk_len
        action_dim = env.full_action_spec[keys.ACTION].shape[-1]
        # the loss sees the actor through a burn-in view that shares its parameters
        self._actor_trunk = BurnIn(actor.module[0], K)  # obs -> loc, scale over a sequence
        loss_actor = ProbabilisticTensorDictSequential(self._actor_trunk, actor.module[-1])
        self.loss = SACLoss(
            loss_actor,
            [BurnIn(q, K) for q in qvalues],
            num_qvalue_nets=len(qvalues),
            loss_function="l2",
            alpha_init=settings.alpha_init,
            min_alpha=settings.min_alpha,
            target_entropy=(
                -float(action_dim) if settings.target_entropy is None else settings.target_entropy
            ),
            deactivate_vmap=True,
        )
        # Algorithm 2's (1 - d) with d = done: see the module docstring, item 5
        self.loss.set_keys(terminated=keys.DONE, log_prob=keys.SAMPLE_LOG_PROB)
        if settings.lmbda > 0:
            self.loss.make_value_estimator(
                ValueEstimators.TDLambda, gamma=settings.gamma, lmbda=settings.lmbda
            )
        else:
            self.loss.make_value_estimator(ValueEstimators.TD0, gamma=settings.gamma)
        self.loss.loss_mask_key = LOSS_MASK
        self.target_update = SoftUpdate(self.loss, tau=settings.tau)
        # (the loss's parameter dicts also hold buffers, e.g. Mamba2's head groups)
        self.actor_params = [
            p for p in self.loss.actor_network_params.values(True, True) if p.requires_grad
        ]
        self.critic_params = [
            p for p in self.loss.qvalue_network_params.values(True, True) if p.requires_grad
        ]
        actor_lr = settings.lr if settings.actor_lr is None else settings.actor_lr
        self.optim_actor = torch.optim.Adam(self.actor_params, lr=actor_lr)
        self.optim_critic = torch.optim.Adam(self.critic_params, lr=settings.lr)
        self.optim_alpha = torch.optim.Adam([self.loss.log_alpha], lr=settings.alpha_lr)
        # a privileged critic's input (algo.privileged_critic) is replayed with the chunks
        extra = (keys.CRITIC_OBS,) if keys.CRITIC_OBS in env.observation_spec.keys() else ()
        self.chunks = ChunkWriter(K + L + 1, L, fields=CHUNK_FIELDS + extra)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(max(1, settings.buffer_size // L)),
            sampler=RandomSampler(),
            batch_size=settings.batch_size,
        )
        self.frames = 0
        self.updates = 0

    @classmethod
    def from_config(cls, cfg) -> RecurrentSAC:
        """Build env (filter, init tracker, actor primers, episode returns), models and SAC."""
        from torchrl.envs import RewardSum

        from safe_metarl.algos.common import (
            critic_obs_dim,
            fixed_gain_action,
            make_env,
            make_exploration,
            make_models,
            model_args,
        )
        from safe_metarl.modules.backbones import make_qcritic

        actor, _ = make_models(cfg)  # the actor `evaluate.load_run` rebuilds
        qvalues = [
            make_qcritic(
                **model_args(cfg), prev_action_key=PREV_ACTION, critic_obs_dim=critic_obs_dim(cfg)
            )
            for _ in range(2)
        ]
        s = SACSettings.from_cfg(cfg.algo)
        explore = make_exploration(cfg, s.noise_period)
        env = make_env(cfg, int(cfg.num_envs), int(cfg.seed), modules=(actor, explore))
        env.append_transform(RewardSum())
        anchor = fixed_gain_action(cfg) if s.anchored else None
        return cls(
            env, actor, qvalues, s, int(cfg.total_frames), exploration=explore, anchor=anchor
        )

    def make_collector(self) -> Collector:
        policy = (
            self.actor
            if self.exploration is None
            else TensorDictSequential(self.actor, self.exploration)
        )
        return Collector(
            self.env,
            policy,
            frames_per_batch=self.frames_per_batch,
            total_frames=self.total_frames - self.frames,
            init_random_frames=max(0, self.init_random_frames - self.frames),
            exploration_type=ExplorationType.RANDOM,
            trust_policy=True,
        )

    # --------------------------------------------------------------------------- update
    def update(self) -> dict[str, float]:
        """One gradient step on a sampled batch of sequences; returns its statistics."""
        batch = make_loss_batch(self.buffer.sample(), self.s.burn_in, self.s.reward_scale)
        with set_recurrent_mode(True):
            out = self.loss(batch)
            anchor = self.anchor_penalty(batch) if self.s.anchored else None
        loss = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        if anchor is not None:
            loss = loss + anchor
        for opt in (self.optim_actor, self.optim_critic, self.optim_alpha):
            opt.zero_grad(set_to_none=True)
        loss.backward()
        gn_actor = torch.nn.utils.clip_grad_norm_(self.actor_params, self.s.max_grad_norm)
        gn_critic = torch.nn.utils.clip_grad_norm_(self.critic_params, self.s.max_grad_norm)
        if torch.isfinite(gn_actor) and torch.isfinite(gn_critic):
            self.optim_actor.step()
            self.optim_critic.step()
            self.optim_alpha.step()
        self.target_update.step()
        self.updates += 1
        mask = batch.get(LOSS_MASK).squeeze(-1)
        return {
            "loss/actor": float(out["loss_actor"].detach()),
            "loss/qvalue": float(out["loss_qvalue"].detach()),
            "loss/alpha": float(out["loss_alpha"].detach()),
            "loss/td_error": float(batch.get("td_error")[mask].mean()),
            "loss/grad_norm_actor": float(gn_actor),
            "loss/grad_norm_critic": float(gn_critic),
            "train/alpha": float(out["alpha"]),
            **({} if anchor is None else {"loss/anchor": float(anchor.detach())}),
            "train/entropy": float(out["entropy"]),
        }

    def anchor_penalty(self, batch: TensorDictBase) -> torch.Tensor:
        """`sum_i c_i (loc_i - anchor_i)^2` over action dims `i`, mean over loss steps.

        `c_i` from `anchor_coef` (one weight, or one per dimension: e.g. hold the
        class-K gains, whose wrong step makes the QP infeasible, and leave the CLF gain,
        whose row has a slack, free), `loc` the policy mean before tanh, the burn-in
        steps masked. A trust region in action space
        around a known-safe controller (the fixed gains): SAC has no clip or KL limit, and on
        a thin feasible set one confident critic step can carry the mean across the
        infeasibility cliff before the critic has seen it (measured, docs/algorithms/sac.md).
        """
        keys_in = [k for k in self._actor_trunk.in_keys if k in batch.keys()]
        td = self._actor_trunk(batch.select(*keys_in).clone())
        loc = td.get(keys.LOC)
        w = self.anchor_weights.to(loc).expand(loc.shape[-1])
        d2 = ((loc - self.anchor.to(loc)).pow(2) * w).sum(-1, keepdim=True)
        mask = batch.get(LOSS_MASK)
        return d2[mask].mean()

    def ready(self) -> bool:
        """Whether updates run: past the random warm-up, with a batch of chunks stored."""
        return self.frames >= self.init_random_frames and len(self.buffer) >= self.s.batch_size

    # ------------------------------------------------------------------------ training
    def train(self, on_batch=None) -> None:
        """Run until `total_frames`; `on_batch(self, data, metrics)` after every batch."""
        collector = self.make_collector()
        self.chunks.reset()

        def step(data):
            self.frames += data.numel()
            chunks = self.chunks(data)
            if chunks is not None:
                self.buffer.extend(chunks)
            metrics: dict[str, float] = {}
            if self.ready():
                steps = [self.update() for _ in range(self.s.gradient_steps)]
                metrics = {k: sum(m[k] for m in steps) / len(steps) for k in steps[0]}
                collector.update_policy_weights_()
            metrics["train/buffer_chunks"] = float(len(self.buffer))
            metrics["train/random_actions"] = float(self.frames <= self.init_random_frames)
            return metrics

        run_collector(self, collector, step, on_batch)

    def runtime_state(self) -> dict:
        """What the next batch needs besides the models (read between batches by a
        checkpoint, see `safe_metarl.algos.loop`): the chunk writer's pending tail."""
        w = self.chunks
        return {"pending": w.windows.tail, "last_action": w._last_action}

    def load_runtime_state(self, state: dict) -> None:
        self.chunks.windows.tail = state["pending"]
        self.chunks._last_action = state["last_action"]

    def buffer_nbytes(self) -> int:
        """Bytes held by the stored chunks (what a checkpoint of the buffer would write)."""
        if len(self.buffer) == 0:
            return 0
        chunk = self.buffer.storage[0]  # every stored chunk has the same shapes: one suffices
        per_chunk = sum(t.numel() * t.element_size() for t in chunk.values(True, True))
        return int(per_chunk * len(self.buffer))

    def state_dict(self) -> dict:
        """Models, optimisers, counters and (`checkpoint_buffer`, size permitting) the buffer.

        The replay buffer goes into the checkpoint when `algo.checkpoint_buffer` is set and
        it holds at most `algo.checkpoint_buffer_max_mb`; otherwise the checkpoint says why
        it left it out (`buffer_skipped`) and a resumed run refills it from fresh
        experience (its random warm-up is not repeated).
        """
        sd = self._model_state()
        mb = self.buffer_nbytes() / 2**20
        if not self.s.checkpoint_buffer:
            sd["buffer_skipped"] = "algo.checkpoint_buffer=false"
        elif mb > self.s.checkpoint_buffer_max_mb:
            sd["buffer_skipped"] = (
                f"buffer holds {mb:.0f} MB > algo.checkpoint_buffer_max_mb="
                f"{self.s.checkpoint_buffer_max_mb:g}"
            )
            if not getattr(self, "_warned_buffer", False):
                print(f"SAC checkpoint without the replay buffer: {sd['buffer_skipped']}")
                self._warned_buffer = True
        else:
            sd["buffer"] = self.buffer.state_dict()
        return sd

    def _model_state(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "loss": self.loss.state_dict(),
            "optim_actor": self.optim_actor.state_dict(),
            "optim_critic": self.optim_critic.state_dict(),
            "optim_alpha": self.optim_alpha.state_dict(),
            "frames": self.frames,
            "updates": self.updates,
        }

    def load_state_dict(self, sd: dict) -> None:
        self.actor.load_state_dict(sd["actor"])
        self.loss.load_state_dict(sd["loss"])
        self.optim_actor.load_state_dict(sd["optim_actor"])
        self.optim_critic.load_state_dict(sd["optim_critic"])
        self.optim_alpha.load_state_dict(sd["optim_alpha"])
        self.frames = sd["frames"]
        self.updates = sd["updates"]
        if "buffer" in sd:
            self.buffer.load_state_dict(sd["buffer"])
