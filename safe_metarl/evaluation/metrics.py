"""Per-episode evaluation metrics, computed from a rollout tensordict.

A rollout has batch shape `(B, T)`; environment `b` runs one episode that ends at its
first `("next", "done")` (steps after it, if any, belong to an auto-reset and are
ignored). Per episode:

* `fuel`: `sum_k ||u_k|| dt` of the executed thrust (`∫||u|| dt` under a zero-order
  hold). Cruise control's `u` is the paper's dimensionless thrust in units of `g0`;
  for docking and inspection the thrust is a force and fuel is reported as total
  `Δv = sum_k ||u_k|| / m dt` in m/s.
* `safe`: every barrier `h_j >= 0` at every sample of the episode *and* the episode ran
  to its end: a QP failure terminates the episode (the paper's `P_fail`), after which
  nothing certifies the rest of the horizon, so it does not count as safe.
* `violation`: some barrier was negative at a sample.
* `safe_continuous`: like `safe` but checked between samples too, on the RK4 substep
  states of the integration (`("next", "h_intersample")`): what `margin=none` cannot
  promise and the time-sampled margin should.
* `h_safe`, `h_safe_continuous`: no barrier negative, at the samples (the reference
  code's and the paper's "safe": a failed QP alone does not count) and between them.
  With `settings.qp_failure="terminate"` an episode ends at its first QP failure, so
  these hold for a failed episode only up to that step.
* `violation_steps`: steps whose true state was unsafe at the sample or between samples
  (at most one at a sample: a negative barrier ends the episode).
* `qp_failure`: the safety QP failed (infeasible or numerical) at least once;
  `qp_failure_steps`: at how many steps (more than one only with
  `settings.qp_failure="continue"`).
* `length`: number of steps; `return`: the undiscounted sum of rewards.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from safe_metarl import keys
from safe_metarl.envs.registry import step_fuel


def first_episode_mask(done: torch.Tensor) -> torch.Tensor:
    """`(B, T)` bool: steps up to and including the first `done` of each row."""
    d = done.reshape(done.shape[0], done.shape[1]).to(torch.int64)
    before = torch.cumsum(d, dim=1) - d  # number of dones strictly before t
    return before == 0


def episode_metrics(
    rollout: TensorDictBase, dt: float, mass_normalised: bool = False
) -> dict[str, torch.Tensor]:
    """Per-episode metrics of a `(B, T)` rollout.

    Args:
        rollout: a rollout with `("next", "thrust" | "h" | "done")` and, if filtered,
            `("next", "qp_status")`.
        dt: control period (s).
        mass_normalised: report fuel as `Δv` (thrust divided by the episode's mass).

    Returns:
        `{"fuel", "safe", "safe_continuous", "h_safe", "h_safe_continuous", "violation",
        "qp_failure", "qp_failure_steps", "violation_steps", "length", "return"}`, each
        `(B,)`.
    """
    nxt = rollout.get("next")
    valid = first_episode_mask(nxt.get(keys.DONE))  # (B, T)
    fuel = (step_fuel(rollout, dt, mass_normalised) * valid).sum(-1)
    reward = nxt.get(keys.REWARD, None)
    ret = (
        torch.zeros_like(fuel) if reward is None else (reward.squeeze(-1).double() * valid).sum(-1)
    )
    unsafe_step = (nxt.get(keys.BARRIER_TRUE) < 0).any(-1) | ~torch.isfinite(
        nxt.get(keys.STATE)
    ).all(-1)
    violation = (unsafe_step & valid).any(-1)
    between = nxt.get(keys.BARRIER_INTERSAMPLE, None)
    bad_step = unsafe_step if between is None else unsafe_step | (between < 0).any(-1)
    violation_c = (bad_step & valid).any(-1)
    status = nxt.get(keys.QP_STATUS, None)
    if status is None:
        fail_steps = torch.zeros_like(fuel)
    else:
        fail_steps = ((status.squeeze(-1) != 0) & valid).sum(-1).to(torch.float64)
    qp_fail = fail_steps > 0
    return {
        "fuel": fuel,
        "safe": ~violation & ~qp_fail,
        "safe_continuous": ~violation_c & ~qp_fail,
        "h_safe": ~violation,
        "h_safe_continuous": ~violation_c,
        "violation": violation,
        "qp_failure": qp_fail,
        "qp_failure_steps": fail_steps,
        "violation_steps": (bad_step & valid).sum(-1).to(torch.float64),
        "length": valid.sum(-1),
        "return": ret,
    }


def summarize(per_episode: dict[str, torch.Tensor]) -> dict[str, float | None]:
    """The `eval.json` statistics from per-episode metrics (rates are fractions)."""
    fuel = per_episode["fuel"].double()
    q = torch.quantile(fuel, torch.tensor([0.25, 0.5, 0.75], dtype=torch.float64))
    out = {
        "episodes": int(fuel.numel()),
        "fuel_mean": float(fuel.mean()),
        "fuel_std": float(fuel.std(unbiased=False)) if fuel.numel() > 1 else 0.0,
        "fuel_q1": float(q[0]),
        "fuel_q2": float(q[1]),
        "fuel_q3": float(q[2]),
        "safe_rate": float(per_episode["safe"].double().mean()),
        "safe_rate_continuous": float(per_episode["safe_continuous"].double().mean()),
        "qp_failure_rate": float(per_episode["qp_failure"].double().mean()),
        "violation_rate": float(per_episode["violation"].double().mean()),
        "h_safe_rate": float(per_episode["h_safe"].double().mean()),
        "h_safe_rate_continuous": float(per_episode["h_safe_continuous"].double().mean()),
        "qp_failure_steps_mean": float(per_episode["qp_failure_steps"].double().mean()),
        "violation_steps_total": int(per_episode["violation_steps"].sum()),
        "mean_length": float(per_episode["length"].double().mean()),
        "return_mean": float(per_episode["return"].double().mean()),
        "completion_rate": None,
    }
    if "completion" in per_episode:
        out["completion_rate"] = float(per_episode["completion"].double().mean())
    return out
