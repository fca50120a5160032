"""The arrays of `trajectories.npz`, the file `python -m safe_metarl.report` plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from safe_metarl import keys
from safe_metarl.envs.base import SafeControlEnv
from safe_metarl.envs.registry import TaskSpec
from safe_metarl.evaluation.metrics import first_episode_mask


def trajectory_arrays(
    rollout: TensorDictBase,
    base: SafeControlEnv,
    spec: TaskSpec,
    per_episode: dict[str, torch.Tensor] | None = None,
) -> dict[str, np.ndarray]:
    """The arrays of `trajectories.npz` from a `(E, T)` bank rollout of [`run_bank`][safe_metarl.evaluation.rollout.run_bank].

    Time `k` runs over the `T + 1` samples `t_k = k dt` (the reset state and the state
    after each step), step `k` over the `T` control periods, `T` the task's horizon.
    Every value after an episode's end (its first `done`) is NaN: the sample of the
    terminal step is the last finite one. The arrays (float64 unless noted):

    * `t` `(T+1,)` seconds, `dt` scalar;
    * `state` `(E, T+1, n)`: the true state (inspection: the six CW states
      `[x, y, z, vx, vy, vz]`, the Sun angle is `sun_angle`), `state_names`;
    * `control` `(E, T, m)`: the thrust actually applied (after noise and saturation),
      `qp_status` `(E, T)` (0: solved);
    * `h` `(E, T+1, n_barriers)`, `h_intersample` `(E, T, n_barriers)` (the minimum
      over the step's RK4 substeps), `barrier_names`;
    * `clf` `(E, T+1)`: `V(x_k)` where the task has a CLF;
    * `gains` `(E, T, n_gains)`: the decoded class-K gains (and `c_V`) of each step,
      where the safety filter recorded them;
    * one array per hidden parameter, named as in the task (`param_names`): `(E,)`, or
      `(E, T)` if it changes during episodes (adversarial docking's spin rate `omega`:
      entry `k` is the rate the chief spun at during step `k`);
    * scenario extras: `coverage` `(E, T+1)` (fraction of points inspected) and
      `sun_angle` `(E, T+1)` (rad) for inspection, `port_angle` `(E, T+1)` (rad)
      for docking;
    * `task`, `fuel_unit` (strings) and `episode_*` `(E,)`.

    Args:
        rollout: `(E, T)` rollout (root and `("next", ...)` entries of every step).
        base: the base env of the task (its system and settings).
        spec: the task's registry entry (its name, fuel unit and scenario arrays).
        per_episode: optional per-episode metrics ([`episode_metrics`][safe_metarl.evaluation.metrics.episode_metrics]); each is stored
            as `episode_<name>` `(E,)`.

    Returns:
        `{name: array}`, the arrays listed above.

    Examples:
        >>> from safe_metarl.envs.cruise import CruiseEnv, default_settings
        >>> from safe_metarl.envs.registry import get_task
        >>> env = CruiseEnv(num_envs=2, settings=default_settings(horizon=4), seed=0)
        >>> z = trajectory_arrays(env.rollout(4), env, get_task("cruise"))
        >>> z["state"].shape, z["control"].shape, z["h"].shape, z["mass"].shape
        ((2, 5, 2), (2, 4, 1), (2, 5, 1), (2,))
    """
    nxt = rollout.get("next")
    # run_bank stops once every episode is done: pad the time axis to the full horizon
    T = max(base.settings.horizon, rollout.batch_size[1])
    valid_step = first_episode_mask(nxt.get(keys.DONE))  # (E, T_run)
    # the sample at time k + 1 ends step k: finite while that step belongs to the episode
    valid_time = torch.cat((torch.ones_like(valid_step[:, :1]), valid_step), dim=1)

    def masked(x: torch.Tensor, valid: torch.Tensor) -> np.ndarray:
        x = x.to(torch.float64)
        pad = T - valid_step.shape[1]  # as many for (E, T+1) samples as for (E, T) steps
        if pad > 0:
            x = torch.cat((x, x[:, -1:].expand(-1, pad, *x.shape[2:])), dim=1)
            valid = torch.cat((valid, valid.new_zeros(valid.shape[0], pad)), dim=1)
        v = valid.reshape(*valid.shape, *([1] * (x.dim() - valid.dim())))
        return torch.where(v, x, torch.full_like(x, float("nan"))).numpy()

    def over_time(key) -> np.ndarray:  # (E, T+1, ...): the reset sample, then every step's
        return masked(torch.cat((rollout.get(key)[:, :1], nxt.get(key)), dim=1), valid_time)

    system = base.system
    names = list(system.state_names)
    state = over_time(keys.STATE)
    out: dict[str, np.ndarray] = {
        "t": np.arange(T + 1, dtype=np.float64) * base.settings.dt,
        "dt": np.asarray(base.settings.dt, dtype=np.float64),
        "task": np.asarray(spec.name),
        "fuel_unit": np.asarray(spec.fuel_unit),
    }
    separate, named = spec.separate_states, spec.named_states
    for i, name in enumerate(names):
        if name in separate:
            out[separate[name]] = state[..., i]
        elif name in named:
            out[named[name]] = state[..., i]
    keep = [i for i, name in enumerate(names) if name not in separate]
    out["state"] = state[..., keep]
    out["state_names"] = np.asarray([names[i] for i in keep])
    out["control"] = masked(nxt.get(keys.THRUST), valid_step)
    out["h"] = over_time(keys.BARRIER_TRUE)
    out["barrier_names"] = np.asarray(list(system.barrier_names))
    if keys.BARRIER_INTERSAMPLE in nxt.keys():
        out["h_intersample"] = masked(nxt.get(keys.BARRIER_INTERSAMPLE), valid_step)
    if system.has_clf:
        out["clf"] = over_time(keys.CLF_TRUE)[..., 0]
    if keys.QP_STATUS in nxt.keys():
        out["qp_status"] = masked(nxt.get(keys.QP_STATUS)[..., 0], valid_step)
    if keys.GAINS in nxt.keys():
        out["gains"] = masked(nxt.get(keys.GAINS), valid_step)
    if spec.trajectory_extras is not None:  # scenario arrays (inspection: coverage)
        out.update(spec.trajectory_extras(base, over_time))
    for name in system.params:
        # ("next", params) of step k holds the parameters in force during step k (for the
        # adversarial docking env the rate it reports one step late, i.e. the one applied)
        during = nxt.get((keys.PARAMS, name))  # (E, T)
        first = during[:, :1]
        constant = bool(((during == first) | ~valid_step).all())
        out[name] = first[:, 0].numpy().copy() if constant else masked(during, valid_step)
    out["param_names"] = np.asarray(list(system.params))
    for name, v in (per_episode or {}).items():
        out[f"episode_{name}"] = v.detach().cpu().numpy()
    return out


def save_trajectories(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write `arrays` to `path` as a compressed `.npz` (atomically)."""
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    tmp.replace(path)
