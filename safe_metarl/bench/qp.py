"""`bench qp`: the safety QP alone and the filtered env, for two QP backends in one run.

For one task and batch size (default inspection at 1024 envs) and each of two regimes,

* `fixed_gains`: every env applies the task's fixed gains (what `bench env` steps);
* `random_gains`: every env holds its own uniformly random action in `[-1, 1]` (gains
  spread over their whole range, as an untrained policy explores),

it records the QPs the filter builds over `steps` env steps (after `warmup_steps`), then
times each backend solving them (seconds per solve of the whole batch: the best, over
`reps` passes with the backends alternating, of the mean over the recorded problems -- on
a shared machine the best is the least disturbed), checks that the backends agree (statuses, scaled `|du|`), and times
the filtered env stepping under the same actions (`env steps/s`: the best of `env_repeats`
medians, the backends interleaved). `ratio_*` fields are the first backend's time over
each other backend's: with the default `enumerate,batched` the speed-up of `qp:
batched` over the active-set enumeration it replaced.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch

from safe_metarl.bench.common import compose_cfg, time_adaptive
from safe_metarl.bench.env import batched_stepper
from safe_metarl.safety.qp import QPProblem, QPStatus
from safe_metarl.safety.qp_backends import make_qp_backend

REGIMES = ("fixed_gains", "random_gains")


def regime_action(cfg, regime: str, batch: int, seed: int = 0) -> torch.Tensor:
    """`(batch, n_a)` the action every step applies in a regime (see the module doc)."""
    from safe_metarl.algos.common import fixed_gain_action

    fixed = fixed_gain_action(cfg)
    if regime == "fixed_gains":
        return fixed.expand(batch, -1).clone()
    if regime == "random_gains":
        gen = torch.Generator().manual_seed(seed)
        return torch.rand(batch, fixed.shape[-1], generator=gen, dtype=fixed.dtype) * 2 - 1
    raise ValueError(f"unknown regime {regime!r}; valid choices: {list(REGIMES)}")


class _Recorder:
    """A QP backend that records every problem and delegates to another backend."""

    name = "recorder"

    def __init__(self, inner):
        self.inner, self.problems = inner, []

    def solve(self, problem: QPProblem):
        self.problems.append(problem)
        return self.inner.solve(problem)


def _filter_of(env):
    return next(t for t in env.transform if hasattr(t, "qp"))


def record_problems(task: str, batch: int, regime: str, steps: int, warmup_steps: int = 10):
    """The QPs the filter of `task`'s env builds over `steps` steps of a regime."""
    from safe_metarl.algos.common import make_env

    cfg = compose_cfg(task, qp="enumerate")
    env = make_env(cfg, batch, 0)
    filt = _filter_of(env)
    rec = _Recorder(filt.qp)
    step = batched_stepper(env, regime_action(cfg, regime, batch))
    for _ in range(warmup_steps):
        step()
    filt.qp = rec
    for _ in range(steps):
        step()
    return rec.problems


def time_solves(backends: dict, problems: Sequence[QPProblem], reps: int) -> dict[str, float]:
    """Seconds per solve per backend: the best over `reps` passes of the mean over `problems`.

    The passes of the backends alternate, so a burst of load on a shared machine falls on
    all of them alike rather than on the one being timed.
    """
    best = {name: float("inf") for name in backends}
    for solver in backends.values():
        solver.solve(problems[0])  # warm-up (tables, allocator)
    for _ in range(max(1, reps)):
        for name, solver in backends.items():
            t0 = time.perf_counter()
            for pb in problems:
                solver.solve(pb)
            best[name] = min(best[name], (time.perf_counter() - t0) / len(problems))
    return best


def _agreement(problems, a, b) -> dict:
    worst, mismatched, total = 0.0, 0, 0
    for pb in problems:
        sa, sb = a.solve(pb), b.solve(pb)
        mismatched += int((sa.status != sb.status).sum())
        total += pb.batch
        both = (sa.status == QPStatus.SOLVED) & (sb.status == QPStatus.SOLVED)
        scale = pb.u_max.norm(dim=-1) + pb.u_nom.norm(dim=-1) + 1.0
        err = torch.maximum((sa.u - sb.u).abs().amax(-1), (sa.eps - sb.eps).abs()) / scale
        if bool(both.any()):
            worst = max(worst, float(err[both].max()))
    return {"status_mismatches": mismatched, "envs": total, "max_scaled_du": worst}


def bench_qp(
    task: str = "inspection",
    batch: int = 1024,
    backends: Sequence[str] = ("enumerate", "batched"),
    regimes: Sequence[str] = REGIMES,
    steps: int = 10,
    warmup_steps: int = 10,
    reps: int = 10,
    env_budget_s: float = 2.0,
    env_repeats: int = 3,
    min_reps: int = 3,
) -> dict:
    """The QP alone and the env, per regime and backend (see the module doc).

    Returns:
        `{"settings", "results": [row, ...], "ratios": [row, ...]}`: one result row per
        `(regime, backend)` with `qp_ms` (per solve of the batch), `qp_us_per_env`,
        `env_steps_per_s` and the batched backend's counts (`trivial`, `active_set`,
        `infeasible`, `fallback` per solve, averaged); one ratio row per regime and
        further backend with `ratio_qp` and `ratio_env` (the first backend's time over
        this one's) and the agreement of the two backends' solutions.
    """
    from safe_metarl.algos.common import make_env

    if len(backends) < 2:
        raise ValueError(f"bench qp compares backends: give at least two, got {list(backends)}")
    results, ratios = [], []
    for regime in regimes:
        problems = record_problems(task, batch, regime, steps, warmup_steps)
        solvers = {name: make_qp_backend(name) for name in backends}
        rows = {}
        qp_times = time_solves(solvers, problems, reps)
        for name, solver in solvers.items():
            qp_s = qp_times[name]
            row = {
                "task": task,
                "regime": regime,
                "backend": name,
                "batch": batch,
                "qp_ms": 1e3 * qp_s,
                "qp_us_per_env": 1e6 * qp_s / batch,
            }
            if hasattr(solver, "last_stats"):
                counts: dict[str, float] = {}
                for pb in problems:
                    solver.solve(pb)
                    for key, v in solver.last_stats.items():
                        counts[key] = counts.get(key, 0) + v / len(problems)
                row.update({f"mean_{k}": v for k, v in counts.items()})
            rows[name] = row
        cfg = {name: compose_cfg(task, qp=name) for name in backends}
        action = regime_action(cfg[backends[0]], regime, batch)
        env_s = {name: float("inf") for name in backends}
        for _ in range(max(1, env_repeats)):  # interleaved: the load hits both alike
            for name in backends:
                env = make_env(cfg[name], batch, 0)
                t = time_adaptive(batched_stepper(env, action), env_budget_s, min_reps=min_reps)
                env_s[name] = min(env_s[name], t.seconds)
                del env
        for name in backends:
            rows[name]["env_steps_per_s"] = batch / env_s[name]
            rows[name]["env_us_per_env_step"] = 1e6 * env_s[name] / batch
            results.append(rows[name])
        base = backends[0]
        for name in backends[1:]:
            ratios.append(
                {
                    "task": task,
                    "regime": regime,
                    "batch": batch,
                    "baseline": base,
                    "backend": name,
                    "ratio_qp": rows[base]["qp_ms"] / rows[name]["qp_ms"],
                    "ratio_env": env_s[base] / env_s[name],
                    **_agreement(problems, solvers[base], solvers[name]),
                }
            )
    return {
        "settings": {
            "task": task,
            "batch": batch,
            "backends": list(backends),
            "regimes": list(regimes),
            "steps": steps,
            "warmup_steps": warmup_steps,
            "reps": reps,
            "env_budget_s": env_budget_s,
            "env_repeats": env_repeats,
            "min_reps": min_reps,
            "action": {
                "fixed_gains": "the task's fixed gains (task.fixed_gains)",
                "random_gains": "per env a uniform random action in [-1, 1], held",
            },
        },
        "results": results,
        "ratios": ratios,
    }
