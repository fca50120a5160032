"""The collect-then-update loop every algorithm shares (timing, metrics, resume, shutdown).

A checkpoint taken between two batches holds the models and optimisers (the algorithm's
`state_dict`) and, from `collector_state`, everything the next batch depends on
besides them: the collector's carried tensordict (observations, recurrent states,
running episode returns, trajectory ids), the tensors of the episodes in flight inside
the base env (state, hidden parameters, step counts, scenario state such as the points
inspected) and the random streams (torch's and the env's generator). A resumed job
restores it right after its collector is built (building it resets the envs), so it
continues the episodes that were in flight and draws the same random numbers: the run
ends where an uninterrupted one ends, bit for bit.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from tensordict import TensorDictBase


def _base_env(env):
    while hasattr(env, "base_env"):
        env = env.base_env
    return env


def _is_state(value) -> bool:
    if isinstance(value, torch.Tensor):
        return True
    return (
        isinstance(value, dict)
        and bool(value)
        and all(isinstance(v, torch.Tensor) for v in value.values())
    )


def env_tensors(base) -> dict:
    """The base env's tensor attributes (and dicts of tensors): its episodes in flight.

    Constants (bounds, sphere normals) come along too; they are small and restoring them
    is harmless. Non-tensor attributes are configuration, rebuilt from the config.
    """
    out = {}
    for name, value in vars(base).items():
        if _is_state(value):
            out[name] = (
                value.clone()
                if isinstance(value, torch.Tensor)
                else {k: v.clone() for k, v in value.items()}
            )
    return out


def load_env_tensors(base, tensors: dict) -> None:
    """Restore `env_tensors(base)` into a freshly built env of the same task."""
    for name, value in tensors.items():
        if not hasattr(base, name):
            raise KeyError(
                f"checkpoint holds env state {name!r} that {type(base).__name__} does not "
                "have: the checkpoint belongs to another task or version"
            )
        setattr(base, name, value)


def collector_state(collector, algo=None) -> dict:
    """What the collector's next batch depends on besides the policy's weights.

    An algorithm that carries more from batch to batch (SAC's chunk writer holds the tail
    of the last batch) says so with `runtime_state()` / `load_runtime_state(state)`.

    Returns:
        `{"carrier": TensorDict, "env": {name: tensor | {key: tensor}}, "traj_pool":
        dict | None, "rng": {"torch": ByteTensor, "env": ByteTensor}, "algo": dict | None}`.
    """
    base = _base_env(collector.env)
    pool = getattr(collector, "_traj_pool", None)
    runtime = getattr(algo, "runtime_state", None)
    return {
        "algo": runtime() if callable(runtime) else None,
        "carrier": collector._carrier.clone(),
        "env": env_tensors(base),
        "traj_pool": pool.state_dict() if getattr(collector, "track_traj_ids", False) else None,
        "rng": {"torch": torch.get_rng_state(), "env": base.rng.get_state()},
    }


def load_collector_state(collector, state: dict, algo=None) -> None:
    """Restore `collector_state` into a freshly built collector (before iterating)."""
    base = _base_env(collector.env)
    if state.get("algo") is not None:
        algo.load_runtime_state(state["algo"])
    load_env_tensors(base, state["env"])
    carrier = state["carrier"]
    if not isinstance(carrier, TensorDictBase):
        raise TypeError(f"checkpoint carrier is a {type(carrier).__name__}, not a TensorDict")
    collector._carrier = carrier.clone()
    if state.get("traj_pool") is not None:
        collector._traj_pool.load_state_dict(state["traj_pool"])
    torch.set_rng_state(state["rng"]["torch"])
    base.rng.set_state(state["rng"]["env"])


def run_collector(algo, collector, update: Callable, on_batch=None) -> None:
    """Iterate `collector`; `update(data) -> metrics` advances the algorithm.

    Adds `time/collect_s`, `time/update_s` and `time/fps` to the metrics, then calls
    `on_batch(algo, data, metrics)`; the collector is shut down whatever happens.
    While it runs, `algo.collector` is the collector (a checkpoint reads its state with
    `collector_state`); a `algo.resume_state` left by a resumed run is restored
    into it first.
    """
    resume = getattr(algo, "resume_state", None)
    if resume is not None:
        load_collector_state(collector, resume, algo)
        algo.resume_state = None
    algo.collector = collector
    t_collect = time.perf_counter()
    try:
        for data in collector:
            t_update = time.perf_counter()
            metrics = update(data)
            now = time.perf_counter()
            metrics.update(
                {
                    "time/collect_s": t_update - t_collect,
                    "time/update_s": now - t_update,
                    "time/fps": data.numel() / max(now - t_collect, 1e-9),
                }
            )
            if on_batch is not None:
                on_batch(algo, data, metrics)
            t_collect = time.perf_counter()
    finally:
        algo.collector = None
        collector.shutdown()
