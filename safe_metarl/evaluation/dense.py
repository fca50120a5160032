"""Dense re-integration of a recorded bank rollout: did the true state leave the safe set
between samples?

The env tracks the barriers on its own RK4 substeps (`("next", "h_intersample")`); this
re-integrates every recorded step from the recorded true state with the recorded executed
thrust (a zero-order hold) on a much finer grid, independently of the step's own
integration, and reports per episode how many steps dipped below zero. It is the check
behind `filter.robust` (`docs/robust.md`): a margin that certifies the true state leaves
no such step.
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase

from safe_metarl import keys
from safe_metarl.envs.base import SafeControlEnv
from safe_metarl.evaluation.metrics import first_episode_mask


def dense_violations(
    base: SafeControlEnv,
    rollout: TensorDictBase,
    n_sub: int = 64,
    filter_substeps: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per episode of a `(B, T)` rollout: `(violating_steps (B,), min_h (B, n_barriers))`.

    Args:
        base: the base env the rollout came from (its system, `dt` and integrator).
        rollout: a rollout with the true `state`, `params` (`true_params` where the env
            tells the filter stale ones) and `("next", "thrust")`; with
            filter substeps, `("next", "thrust_substeps")` (each substep's held thrust).
        n_sub: RK4 stages per step of the re-integration (`ceil(n_sub / k)` per filter
            substep).
        filter_substeps: the run's `filter.substeps` `k`: each step is re-integrated as
            `k` zero-order holds of `dt / k`, from the recorded thrust of each. `None`:
            read from the rollout (`thrust_substeps` present: its `k`; else 1); a value
            that contradicts the rollout is an error.

    An external force (the adversarial inspection push) is the env's own
    `external_force`, evaluated at each recorded step's true start state with the recorded
    parameters and held over the step's substeps, as the env applies it.

    Raises:
        ValueError: for a task whose filter was told other parameters than the true ones without recording
            the true ones (`keys.TRUE_PARAMS`; the adversarial chief's rate is recorded); or
            `filter_substeps > 1` without the per-substep thrusts in the rollout.
    """
    key = ("next", keys.THRUST_SUBSTEPS)
    recorded = rollout.get(key) if key in rollout.keys(include_nested=True) else None
    k_rec = 1 if recorded is None else int(recorded.shape[2])
    k = k_rec if filter_substeps is None else int(filter_substeps)
    if k < 1:
        raise ValueError(f"filter_substeps must be >= 1, got {filter_substeps}")
    if recorded is not None and k != k_rec:
        raise ValueError(
            f"filter_substeps={k}, but the rollout records {k_rec} substep thrusts per step"
        )
    B, T = rollout.batch_size[:2]
    x = rollout.get(keys.STATE).reshape(B * T, -1).to(torch.float64)
    # an env that tells the filter stale parameters records the true ones beside them
    stale = base.observed_params() is not base._params or base.tells_stale_params
    if stale and keys.TRUE_PARAMS not in rollout.keys():
        raise ValueError(
            f"{type(base).__name__}: the recorded parameters are not the true ones and the "
            f"rollout has no {keys.TRUE_PARAMS!r} (set tells_stale_params on the env)"
        )
    told = rollout.get(keys.TRUE_PARAMS if stale else keys.PARAMS)
    p = {k_: v.reshape(B * T).to(torch.float64) for k_, v in told.items()}
    push = _push(base, x, p)
    if k == 1:
        holds = [rollout.get(("next", keys.THRUST)).reshape(B * T, -1).to(torch.float64)]
    else:
        if recorded is None:
            raise ValueError(
                f"filter.substeps={k}: the rollout has no {key!r} (each substep's thrust); "
                f"record it with a SafetyFilter(substeps={k}) attached to the env"
            )
        per = recorded.to(torch.float64)
        holds = [per[:, :, j].reshape(B * T, -1) for j in range(k)]
    stages = max(1, -(-int(n_sub) // k))
    h = None
    for u in holds:
        u = u if push is None else u + push
        x, hj = base.integrate(x, u, p, dt=base.settings.dt / k, track=True, n_sub=stages)
        h = hj if h is None else torch.minimum(h, hj)
    h = h.reshape(B, T, -1)
    valid = first_episode_mask(rollout.get(("next", keys.DONE)))
    h = torch.where(valid.unsqueeze(-1), h, torch.full_like(h, float("inf")))
    return ((h < 0).any(-1) & valid).sum(-1), h.amin(1)


def _push(base: SafeControlEnv, x: torch.Tensor, p: dict) -> torch.Tensor | None:
    """The env's external force `(N, m)` at the recorded step-start states `x` `(N, n)`
    under the recorded parameters `p`, or `None` for a task without one.

    The env computes its push once per step from the state at the step's start and its
    parameters (`SafeControlEnv.external_force`, which reads them from the env); here the
    same method runs on a shallow copy of the env whose parameters are the recorded ones,
    so the formula has one home (the env) and the check reads no hidden state.
    """
    if base.external_force(base._x) is None:  # the env's own state: independent of `x`
        return None
    env = copy.copy(base)
    env.__dict__["_params"] = p
    force = env.external_force(x)
    if force.shape != (x.shape[0], base.system.control_dim):
        raise ValueError(
            f"{type(base).__name__}.external_force gave {tuple(force.shape)} for {x.shape[0]} "
            f"recorded steps: a push that does not follow the state and parameters it is "
            f"given cannot be re-integrated"
        )
    return force.to(torch.float64)
