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

    Raises:
        ValueError: for a task with an external force (its push is not recorded), one
            whose filter was told other parameters than the true ones without recording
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
    # the env's own state: the check must not depend on the rollout's batch size
    if base.disturbance_bound() is not None or base.external_force(base._x) is not None:
        raise ValueError(f"{type(base).__name__}: an external force is not recorded")
    # an env that tells the filter stale parameters records the true ones beside them
    stale = base.observed_params() is not base._params or base.tells_stale_params
    if stale and keys.TRUE_PARAMS not in rollout.keys():
        raise ValueError(
            f"{type(base).__name__}: the recorded parameters are not the true ones and the "
            f"rollout has no {keys.TRUE_PARAMS!r} (set tells_stale_params on the env)"
        )
    told = rollout.get(keys.TRUE_PARAMS if stale else keys.PARAMS)
    p = {k_: v.reshape(B * T).to(torch.float64) for k_, v in told.items()}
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
        x, hj = base.integrate(x, u, p, dt=base.settings.dt / k, track=True, n_sub=stages)
        h = hj if h is None else torch.minimum(h, hj)
    h = h.reshape(B, T, -1)
    valid = first_episode_mask(rollout.get(("next", keys.DONE)))
    h = torch.where(valid.unsqueeze(-1), h, torch.full_like(h, float("inf")))
    return ((h < 0).any(-1) & valid).sum(-1), h.amin(1)
