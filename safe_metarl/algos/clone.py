"""Start the policy from a teacher: behaviour cloning before reinforcement learning.

`algo.clone.teacher=<name>` ([`safe_metarl.algos.teachers`][safe_metarl.algos.teachers])
runs, once, before the first update of a fresh run (a resumed run has the cloned weights
in its checkpoint):

1. **Teacher rollouts.** The teacher acts on the training envs (the training filter,
   noise and hidden parameters) for `algo.clone.frames` frames; episodes reset as they end.
2. **Sequences.** The rollout is cut into the algorithm's training sequences
   (`burn_in + chunk_len` steps, [`SequenceWindows`][safe_metarl.algos.sequences.SequenceWindows]);
   each burns the recurrent state in, as in PPO's updates.
3. **Actor.** `epochs` passes of Adam on the squared error between the actor's mean
   before the tanh (`loc`) and `atanh` of the teacher's action (clipped to
   `|a| <= 0.995`, where `tanh` still has slope): the deterministic policy `tanh(loc)`
   becomes the teacher. The policy's std is left at `algo.init_scale`.
4. **Critic** (PPO, `algo.clone.critic=true`): the same passes fit the value to the
   teacher's discounted returns (rewards times `algo.reward_scale`, `algo.gamma`), on the
   steps of episodes that end inside the rollout (a return cut by the rollout's end is
   unknown). Without it PPO's first advantages come from an untrained critic and its
   first updates move the policy away from the teacher at random.

The result (`clone/*` scalars) says how close the policy came: the mean absolute error of
`tanh(loc)` against the teacher's action, and the teacher's own completion and safety on
its rollouts.
"""

from __future__ import annotations

import math
import time

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from safe_metarl import keys
from safe_metarl.algos.common import base_env_of, make_codec, model_options, step_outcomes
from safe_metarl.algos.sequences import SequenceWindows, split_burn_in, zero_first_states
from safe_metarl.algos.teachers import make_teacher
from safe_metarl.modules.registry import recurrent_state_keys

TEACHER_ACTION = "teacher_action"
RETURN = "clone_return"
RETURN_KNOWN = "clone_return_known"
A_CLIP = 0.995


def discounted_returns(reward, done, gamma: float):
    """`(B, T)` rewards and done flags -> `(returns, known)`, both `(B, T)`.

    `returns[t] = sum_k gamma^k reward[t + k]` up to the end of `t`'s episode; `known[t]` is
    false where that episode does not end inside the rollout.

    Examples:
        >>> r = torch.tensor([[1.0, 1.0, 1.0, 1.0]])
        >>> d = torch.tensor([[False, True, False, False]])
        >>> g, k = discounted_returns(r, d, 0.5)
        >>> g.tolist(), k.tolist()
        ([[1.5, 1.0, 1.75, 1.5]], [[True, True, False, False]])
    """
    B, T = reward.shape
    g = torch.zeros_like(reward)
    known = torch.zeros_like(done)
    acc = torch.zeros(B, dtype=reward.dtype)
    seen = torch.zeros(B, dtype=torch.bool)
    for t in range(T - 1, -1, -1):
        d = done[:, t]
        acc = reward[:, t] + gamma * torch.where(d, torch.zeros_like(acc), acc)
        seen = d | seen
        g[:, t], known[:, t] = acc, seen
    return g, known


@torch.no_grad()
def teacher_rollout(env, teacher, frames: int) -> TensorDictBase:
    """`(num_envs, T)` steps of `teacher` on `env`, `T = ceil(frames / num_envs)`."""
    n = env.batch_size[0]
    steps = max(1, math.ceil(frames / n))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        data = env.rollout(steps, policy=teacher, auto_reset=True, break_when_any_done=False)
    return data


def clone_teacher(algo, cfg, log=None) -> dict[str, float]:
    """Fit `algo.actor` (and, for PPO, `algo.critic`) to the configured teacher.

    Args:
        algo: a fresh `RecurrentPPO` or `RecurrentSAC` (its env, actor, critic, settings).
        cfg: the run's config (`algo.clone`, the task for the teacher's codec).
        log: optional `callable(str)` for progress lines.

    Returns:
        `clone/*` metrics (see the module docstring).
    """
    c = model_options(cfg).clone
    t0 = time.perf_counter()
    codec = make_codec(cfg.task)
    teacher = make_teacher(str(c.teacher), str(cfg.task.name), codec, c.options)
    data = teacher_rollout(algo.env, teacher, int(c.frames))
    data.set(TEACHER_ACTION, data.get(keys.ACTION).clone())
    s = algo.s
    scale = float(getattr(s, "reward_scale", 1.0))
    reward = data.get(("next", keys.REWARD))[..., 0].double() * scale
    done = data.get(("next", keys.DONE))[..., 0]
    ret, known = discounted_returns(reward, done, float(s.gamma))
    data.set(RETURN, ret.to(torch.float32).unsqueeze(-1))
    data.set(RETURN_KNOWN, known.unsqueeze(-1))

    critic = getattr(algo, "critic", None) if c.critic else None
    if critic is not None and "state_value" not in critic.out_keys:
        critic = None  # SAC's critics are Q functions: only the actor is cloned
    actor_rs = recurrent_state_keys(algo.actor)
    critic_rs = recurrent_state_keys(critic) if critic is not None else []
    critic_obs = [k for k in (critic.in_keys if critic is not None else []) if k == keys.CRITIC_OBS]
    fields = [keys.OBS, *critic_obs, keys.IS_INIT, TEACHER_ACTION, RETURN, RETURN_KNOWN]
    fields += [*actor_rs, *critic_rs]
    K, L = int(s.burn_in), int(s.chunk_len)
    windows = SequenceWindows(K + L, L, pad_first=True)
    seqs = windows(data.select(*fields, strict=False))
    if seqs is None:
        raise ValueError(
            f"algo.clone.frames={c.frames} gives {data.shape[1]} steps per env, fewer than one "
            f"training sequence (burn_in + chunk_len = {K + L}): raise algo.clone.frames"
        )
    seqs = zero_first_states(seqs, (*actor_rs, *critic_rs))
    modules = [algo.actor] + ([critic] if critic is not None else [])
    params = [p for m in modules for p in m.parameters()]
    optim = torch.optim.Adam(params, lr=float(c.lr))
    target = torch.atanh(seqs.get(TEACHER_ACTION).clamp(-A_CLIP, A_CLIP))
    n = seqs.shape[0]
    mb = min(int(c.minibatch_chunks), n)
    first = last = None
    for epoch in range(int(c.epochs)):
        perm = torch.randperm(n)
        tot, count = 0.0, 0
        for i in range(0, n - mb + 1, mb):
            idx = perm[i : i + mb]
            batch = seqs[idx].clone()
            with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
                if K:
                    _, batch = split_burn_in(batch, K, modules, (*actor_rs, *critic_rs))
                out = algo.actor(batch)
                loss_a = (out.get(keys.LOC) - target[idx][:, K:]).pow(2).mean()
                loss = loss_a
                if critic is not None:
                    v = critic(out).get("state_value")
                    m = out.get(RETURN_KNOWN).to(v.dtype)
                    loss_v = ((v - out.get(RETURN)).pow(2) * m).sum() / m.sum().clamp_min(1)
                    loss = loss + float(getattr(s, "critic_coef", 0.5)) * loss_v
            optim.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, float(getattr(s, "max_grad_norm", 1.0)))
            optim.step()
            tot += float(loss_a.detach())
            count += 1
        last = tot / max(count, 1)
        first = last if first is None else first
        if log is not None and (epoch + 1) % max(1, int(c.epochs) // 5) == 0:
            log(f"clone: epoch {epoch + 1}/{c.epochs}, actor loss {last:.4g}")
    metrics = _agreement(algo.actor, seqs, K, actor_rs, critic, critic_rs)
    ends = data.get(("next", keys.DONE))[..., 0]
    metrics.update(
        {
            "clone/frames": float(data.numel()),
            "clone/seconds": time.perf_counter() - t0,
            "clone/actor_loss_first": float(first),
            "clone/actor_loss_last": float(last),
            "clone/teacher_episodes": float(ends.sum()),
        }
    )
    metrics.update(_teacher_outcomes(data, ends, base_env_of(algo.env).settings.qp_failure))
    return metrics


@torch.no_grad()
def _agreement(actor, seqs, K, actor_rs, critic, critic_rs) -> dict[str, float]:
    """Mean |tanh(loc) - teacher| over the loss steps of every sequence (and the value
    error where the return is known)."""
    modules = [actor] + ([critic] if critic is not None else [])
    errs, verr, vn = [], 0.0, 0.0
    for i in range(0, seqs.shape[0], 256):
        batch = seqs[i : i + 256].clone()
        with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
            if K:
                _, batch = split_burn_in(batch, K, modules, (*actor_rs, *critic_rs))
            out = actor(batch)
            errs.append((out.get(keys.LOC).tanh() - out.get(TEACHER_ACTION)).abs().flatten(0, 1))
            if critic is not None:
                v = critic(out).get("state_value")
                m = out.get(RETURN_KNOWN).to(v.dtype)
                verr += float(((v - out.get(RETURN)).abs() * m).sum())
                vn += float(m.sum())
    e = torch.cat(errs)
    out = {"clone/action_mae": float(e.mean()), "clone/action_mae_max_dim": float(e.mean(0).max())}
    if critic is not None and vn:
        out["clone/value_mae"] = verr / vn
    return out


def _teacher_outcomes(data, ends, qp_failure: str = "terminate") -> dict[str, float]:
    """The teacher's record over the episodes that finished in its rollouts
    ([`step_outcomes`][safe_metarl.algos.common.step_outcomes] at their last steps)."""
    n = float(ends.sum())
    if not n:
        return {}
    failed, unsafe, goal = (o & ends for o in step_outcomes(data.get("next"), qp_failure))
    return {
        "clone/teacher_qp_failure_rate": float(failed.sum()) / n,
        "clone/teacher_violation_rate": float(unsafe.sum()) / n,
        "clone/teacher_goal_rate": float(goal.sum()) / n,
    }
