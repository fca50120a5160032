"""`bench env` (and its one-task alias `bench filter`): safety-filtered env steps/s.

For every task, batch size and QP backend it times `EnvBase.step_and_maybe_reset`
of the training env (`make_env`: scenario + [`SafetyFilter`][safe_metarl.transforms.safety_filter.SafetyFilter] + `InitTracker`)
under the task's fixed-gain action, and, in the same run, the reference way of stepping
the same task: `loop_envs` copies at batch 1, each with its own filter solving one
Clarabel QP per step, stepped one after the other in a Python loop. `ratio` is batched
env steps/s over per-env-loop env steps/s.

Each cell times steps until `budget_s` is spent (after one warm-up step and at least
`min_reps` steps). A cell is skipped, with the reason recorded, when its per-step time
predicted from the previous batch size of the same backend (linear in the batch: an upper
bound, batched work grows sub-linearly) exceeds `max_step_s`, or when the cell would not
fit in what is left of the subcommand's wall-clock allowance.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import torch

from safe_metarl import keys
from safe_metarl.bench.common import WallBudget, compose_cfg, time_adaptive

BATCHES = (1, 32, 256, 1024, 4096)
BACKENDS = ("batched", "clarabel")


def batched_stepper(env, action: torch.Tensor):
    """A closure that steps `env` once (auto-reset of finished envs) under `action`.

    Args:
        env: a batched env, `batch_size=(B,)`.
        action: `(B, n_a)` the action every step applies.
    """
    state = {"td": env.reset()}

    def step():
        td = state["td"]
        td.set(keys.ACTION, action)
        _, state["td"] = env.step_and_maybe_reset(td)

    return step


def loop_stepper(cfg, n_envs: int, action: torch.Tensor):
    """The reference way: `n_envs` batch-1 envs stepped one by one in a Python loop.

    Args:
        cfg: the project config (`filter.qp=clarabel` for the reference).
        n_envs: copies; copy `i` is seeded `i`.
        action: `(n_a,)` the action every copy applies.
    """
    from safe_metarl.algos.common import make_env

    envs = [make_env(cfg, 1, i) for i in range(n_envs)]
    tds = [e.reset() for e in envs]
    a1 = action.reshape(1, -1).clone()

    def step():
        for i, e in enumerate(envs):  # the reference's loop over envs (the baseline only)
            tds[i].set(keys.ACTION, a1)
            _, tds[i] = e.step_and_maybe_reset(tds[i])

    return step


def bench_env_task(
    task: str,
    batches: Sequence[int] = BATCHES,
    backends: Sequence[str] = BACKENDS,
    budget_s: float = 2.0,
    min_reps: int = 3,
    loop_envs: int = 28,
    margin: str = "none",
    max_step_s: float = 5.0,
    wall: WallBudget | None = None,
) -> dict:
    """Batched vs per-env-loop env steps/s of one task.

    Args:
        task: task name.
        batches: batch sizes (timed in increasing order).
        backends: QP backends (`filter.qp`).
        budget_s: timing budget per cell (s).
        min_reps: fewest timed steps per cell.
        loop_envs: copies in the per-env loop baseline.
        margin: `filter.margin` (`none | da`).
        max_step_s: skip a cell whose predicted step time exceeds this (s).
        wall: the subcommand's wall-clock allowance (cells are skipped once spent).

    Returns:
        `{"task", "margin", "loop_envs", "per_env_loop_steps_per_s",
        "per_env_loop_ms_per_env_step", "results": [row, ...]}`, one row per
        `(backend, batch)` with `env_steps_per_s`, `us_per_env_step`, `reps` and
        `ratio` (or `skipped: True` and a `reason`).
    """
    from safe_metarl.algos.common import fixed_gain_action, make_env

    wall = wall or WallBudget(None)
    cfg_ref = compose_cfg(task, qp="clarabel", margin=margin)
    action = fixed_gain_action(cfg_ref)
    loop = time_adaptive(loop_stepper(cfg_ref, loop_envs, action), budget_s, min_reps=min_reps)
    loop_sps = loop_envs / loop.seconds
    out = {
        "task": task,
        "margin": margin,
        "loop_envs": loop_envs,
        "per_env_loop_steps_per_s": loop_sps,
        "per_env_loop_ms_per_env_step": 1e3 / loop_sps,
        "results": [],
    }
    for backend in backends:
        cfg = compose_cfg(task, qp=backend, margin=margin)
        prev: tuple[int, float] | None = None  # (batch, seconds per step)
        for B in sorted(batches):
            row = {"task": task, "backend": backend, "batch": B}
            reason = _skip_reason(B, prev, min_reps, budget_s, max_step_s, wall)
            if reason:
                out["results"].append({**row, "skipped": True, "reason": reason})
                continue
            env = make_env(cfg, B, 0)
            t = time_adaptive(
                batched_stepper(env, action.expand(B, -1).clone()), budget_s, min_reps=min_reps
            )
            prev = (B, t.seconds)
            sps = B / t.seconds
            out["results"].append(
                {
                    **row,
                    "reps": t.reps,
                    "ms_per_step": 1e3 * t.seconds,
                    "ms_per_step_mean": 1e3 * t.mean,
                    "cpu_ms_per_step": 1e3 * t.cpu_seconds,
                    "us_per_env_step": 1e6 / sps,
                    "env_steps_per_s": sps,
                    "ratio": sps / loop_sps,
                }
            )
            del env
    return out


def _skip_reason(B, prev, min_reps, budget_s, max_step_s, wall: WallBudget) -> str | None:
    if prev is None:
        predicted = None
    else:
        predicted = prev[1] * B / prev[0]
        if predicted > max_step_s:
            return (
                f"predicted {predicted:.2f} s per step (linear from batch {prev[0]}) "
                f"> max_step_s={max_step_s}"
            )
    cost = max(budget_s, (min_reps + 1) * (predicted or 0.0))
    if cost > wall.left:
        return f"about {cost:.0f} s needed, {max(wall.left, 0):.0f} s left of the wall budget"
    return None


def summarise(tasks: list[dict], goal_batch: int = 1024, goal_ratio: float = 100.0) -> dict:
    """The goal check: best ratio at `goal_batch` per task (not asserted anywhere)."""
    per_task = {}
    for t in tasks:
        rows = [r for r in t["results"] if r["batch"] == goal_batch and not r.get("skipped", False)]
        if not rows:
            per_task[t["task"]] = {"met": None, "reason": f"no measurement at batch {goal_batch}"}
            continue
        best = max(rows, key=lambda r: r["ratio"])
        per_task[t["task"]] = {
            "best_backend": best["backend"],
            "ratio": best["ratio"],
            "ratio_by_backend": {r["backend"]: r["ratio"] for r in rows},
            "met": best["ratio"] >= goal_ratio,
        }
    return {"batch": goal_batch, "target_ratio": goal_ratio, "per_task": per_task}


def run(args) -> dict:
    """`bench env`: every task (`--tasks`) at every batch and backend."""
    wall = WallBudget(60.0 * args.max_minutes)
    tasks = [
        bench_env_task(
            task,
            args.batches,
            args.backends,
            budget_s=args.budget,
            min_reps=args.min_reps,
            loop_envs=args.loop_envs,
            margin=args.margin,
            max_step_s=args.max_step_s,
            wall=wall,
        )
        for task in args.tasks
    ]
    loops = [
        {
            "task": t["task"],
            "loop_envs": t["loop_envs"],
            "per_env_loop_steps_per_s": t["per_env_loop_steps_per_s"],
            "per_env_loop_ms_per_env_step": t["per_env_loop_ms_per_env_step"],
        }
        for t in tasks
    ]
    return {
        "settings": {
            "batches": list(args.batches),
            "backends": list(args.backends),
            "budget_s": args.budget,
            "min_reps": args.min_reps,
            "loop_envs": args.loop_envs,
            "margin": args.margin,
            "max_step_s": args.max_step_s,
            "max_minutes": args.max_minutes,
            "action": "the task's fixed gains (task.fixed_gains), auto-reset on done",
        },
        "loop": loops,
        "tasks": tasks,
        "results": [r for t in tasks for r in t["results"]],
        "goal": summarise(tasks),
    }


def bench_allocator(
    tasks: Sequence[str],
    batches: Sequence[int] = (32, 256),
    budget_s: float = 2.0,
    min_reps: int = 3,
    margin: str = "da",
    threads: int = 1,
    pairs: int = 2,
) -> dict:
    """The C allocator's share of a filtered env step: glibc's own behaviour
    (`allocator=system`: its thresholds start at 128 kB and move with the program)
    against `allocator=tuned`, each in a fresh process (a process cannot go back to
    glibc's moving thresholds once `mallopt` has set them), `pairs` pairs of processes per
    task in alternating order (the default two: system, tuned, tuned, system), keeping the
    best of each setting (with an even count a drift of the machine's load favours
    neither; `--quick` runs one pair). Fixed gains, the packaged filter with
    `filter.margin=margin`. Speed only: both give the same numbers.

    Returns:
        `{"results": [{"task", "batch", "margin", "ms_system", "ms_tuned", "speedup"}, ...]}`.
    """
    import subprocess
    import sys

    modes = [m for i in range(pairs) for m in (("system", "tuned"), ("tuned", "system"))[i % 2]]
    rows = []
    for task in tasks:
        ms: dict[str, dict[int, float]] = {"system": {}, "tuned": {}}
        for mode in modes:
            spec = json.dumps([task, list(batches), budget_s, min_reps, margin, mode, threads])
            code = "import sys; from safe_metarl.bench.env import _allocator_child as c; c(sys.argv[1])"
            out = subprocess.run(
                [sys.executable, "-c", code, spec], capture_output=True, text=True, check=False
            )
            if out.returncode != 0:
                raise RuntimeError(
                    f"bench allocator: the {mode} process failed:\n{out.stderr[-2000:]}"
                )
            for B, t in json.loads(out.stdout.strip().splitlines()[-1]).items():
                ms[mode][int(B)] = min(ms[mode].get(int(B), float("inf")), t)
        for B in batches:
            rows.append(
                {
                    "task": task,
                    "batch": B,
                    "margin": margin,
                    "ms_system": ms["system"][B],
                    "ms_tuned": ms["tuned"][B],
                    "speedup": ms["system"][B] / ms["tuned"][B],
                }
            )
    return {
        "results": rows,
        "note": "system: glibc's own thresholds (a fresh process, no mallopt); tuned: "
        f"allocator=tuned. {2 * pairs} processes per task ({', '.join(modes)}); the best "
        "of each setting.",
    }


def _allocator_child(spec: str) -> None:
    """One process of `bench_allocator`: prints `{batch: ms per filtered env step}`."""
    from safe_metarl.algos.common import fixed_gain_action, make_env
    from safe_metarl.runtime import tune_allocator

    task, batches, budget_s, min_reps, margin, mode, threads = json.loads(spec)
    torch.set_num_threads(int(threads))
    tune_allocator(mode)  # system: nothing set, glibc's own behaviour
    cfg = compose_cfg(task, qp="batched", margin=margin)
    action = fixed_gain_action(cfg)
    out = {}
    for B in batches:
        env = make_env(cfg, B, 0)
        t = time_adaptive(
            batched_stepper(env, action.expand(B, -1).clone()), budget_s, min_reps=min_reps
        )
        out[B] = 1e3 * t.seconds
        del env
    print(json.dumps(out), flush=True)


def _dense_margin(env) -> None:
    """Switch every safety filter's margin in `env` to dense DA coefficients."""
    found = [t for t in env.transform.modules() if getattr(t, "margin_fn", None) is not None]
    if not found:
        raise RuntimeError("bench margin --dense: the env has no margin to switch")
    for t in found:
        t.margin_fn.compact = False


def bench_margin(
    tasks: Sequence[str],
    batches: Sequence[int] = (32, 1024),
    budget_s: float = 2.0,
    min_reps: int = 3,
    reuse: Sequence[int] = (),
    dense: bool = False,
) -> dict:
    """The time-sampled margin's cost: filtered env steps with `filter.margin` none vs da.

    Both configurations of a cell run in the same process, alternately timed, with the
    task's fixed gains and its packaged filter settings (inspection: `substeps=10` on both
    sides, so the ratio is the margin's alone). The goal of the issue "The paper's filter"
    is `ratio <= 2` at batch 1024. `reuse`: also time `filter.margin_reuse=r` for each
    `r` (tasks with at least `r` filter substeps), one row each, against the same margin-off
    timing. `dense`: also time the margin expanded on dense DA coefficients
    (`TimeSampledMargin(compact=False)`, the expansion before compact coefficients; the
    same margins to the last bit), a row with `expansion: dense`.

    Returns:
        `{"results": [{"task", "batch", "substeps", "margin_reuse", "expansion", "ms_none",
        "ms_da", "ratio", "cpu_ms_none", "cpu_ms_da", "cpu_ratio", "cpu_speedup_vs_reuse1",
        "cpu_speedup_vs_dense"}, ...]}` (the last where `dense` ran):
        wall-clock and CPU-time medians per step (read the CPU ratio where other jobs share
        the cores; see `Timing.cpu_seconds`).
    """
    from safe_metarl.algos.common import fixed_gain_action, make_env

    rows = []
    for task in tasks:
        cfgs = {("none", 1): compose_cfg(task, qp="batched", margin="none")}
        cfgs[("da", 1)] = compose_cfg(task, qp="batched", margin="da")
        if dense:
            cfgs[("dense", 1)] = cfgs[("da", 1)]
        substeps = int(cfgs[("da", 1)].filter.get("substeps", 1))
        for r in sorted({int(r) for r in reuse if 1 < int(r) <= substeps}):
            over = [f"filter.margin_reuse={r}"]
            cfgs[("da", r)] = compose_cfg(task, qp="batched", margin="da", overrides=over)
        action = fixed_gain_action(cfgs[("da", 1)])
        for B in batches:
            ms, cpu = {}, {}
            for key, cfg in cfgs.items():
                env = make_env(cfg, B, 0)
                if key[0] == "dense":
                    _dense_margin(env)
                t = time_adaptive(
                    batched_stepper(env, action.expand(B, -1).clone()), budget_s, min_reps=min_reps
                )
                ms[key], cpu[key] = 1e3 * t.seconds, 1e3 * t.cpu_seconds
                del env
            for key in cfgs:
                if key[0] == "none":
                    continue
                rows.append(
                    {
                        "task": task,
                        "batch": B,
                        "substeps": substeps,
                        "margin_reuse": key[1],
                        "expansion": "dense" if key[0] == "dense" else "compact",
                        "ms_none": ms[("none", 1)],
                        "ms_da": ms[key],
                        "ratio": ms[key] / ms[("none", 1)],
                        "goal_met": ms[key] / ms[("none", 1)] <= 2.0,
                        "cpu_ms_none": cpu[("none", 1)],
                        "cpu_ms_da": cpu[key],
                        "cpu_ratio": cpu[key] / cpu[("none", 1)],
                        "cpu_speedup_vs_reuse1": cpu[("da", 1)] / cpu[key],
                        **({"cpu_speedup_vs_dense": cpu[("dense", 1)] / cpu[key]} if dense else {}),
                    }
                )
    return {"results": rows, "goal": "ratio = ms_da / ms_none <= 2 at batch 1024"}
