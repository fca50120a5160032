"""`bench scaling`: what a run costs as it grows, to size runs before launching them.

Four series, each a list of rows with a time per unit of work and the peak resident
memory above the process's memory before the cell (`PeakMemory`):

* `env_vs_batch`: µs per env step of the safety-filtered env against the batch size,
  per task (`filter.qp` as configured);
* `env_vs_episode_len`: the same at a fixed batch against the episode length
  (`task.settings.horizon`): short episodes pay for more partial resets;
* `train_vs_rollout_len`: µs per training frame (collection + PPO update, as
  `bench train`) against the rollout length `T` at a fixed env count; the rollout
  and its sequences are held in memory, so memory grows with `num_envs * T`;
* `train_vs_envs`: the same against the env count at a fixed `T`.

Training cells use four minibatches per epoch (as `bench train`'s best setting).
`--plot PATH` draws the four series into one PNG.
"""

from __future__ import annotations

import gc
from collections.abc import Sequence

from safe_metarl.bench.common import PeakMemory, compose_cfg, time_adaptive
from safe_metarl.bench.env import batched_stepper


def env_cell(cfg, batch: int, budget_s: float, min_reps: int) -> dict:
    """Time and peak memory of stepping `make_env(cfg, batch)` (build included in memory)."""
    from safe_metarl.algos.common import fixed_gain_action, make_env

    action = fixed_gain_action(cfg).expand(batch, -1).clone()
    with PeakMemory() as mem:
        env = make_env(cfg, batch, 0)
        t = time_adaptive(batched_stepper(env, action), budget_s, min_reps=min_reps)
    del env
    gc.collect()
    return {
        "batch": batch,
        "reps": t.reps,
        "us_per_env_step": 1e6 * t.seconds / batch,
        "env_steps_per_s": batch / t.seconds,
        "peak_mem_mb": mem.delta_mb,
        "mem_method": mem.method,
    }


def env_vs_batch(
    tasks: Sequence[str], batches: Sequence[int], budget_s: float, min_reps: int, qp: str
) -> list[dict]:
    """µs per env step and peak memory against the batch size (increasing), per task."""
    rows = []
    for task in tasks:
        cfg = compose_cfg(task, qp=qp)
        for B in sorted(batches):
            rows.append({"task": task, **env_cell(cfg, B, budget_s, min_reps)})
    return rows


def env_vs_episode_len(
    task: str, batch: int, lengths: Sequence[int], budget_s: float, min_reps: int, qp: str
) -> list[dict]:
    """µs per env step at a fixed batch against the episode length (partial resets)."""
    rows = []
    for H in sorted(lengths):
        cfg = compose_cfg(task, qp=qp, overrides=[f"task.settings.horizon={H}"])
        rows.append({"task": task, "episode_len": H, **env_cell(cfg, batch, budget_s, min_reps)})
    return rows


def train_cell(
    task: str,
    backbone: str,
    num_envs: int,
    rollout_len: int,
    epochs: int,
    chunk_len: int | None = None,
    burn_in: int | None = None,
) -> dict:
    """One timed PPO iteration (after one warm-up) with its peak memory."""
    from safe_metarl.bench.train import run_ours

    L = int(chunk_len or compose_cfg(task).algo.chunk_len)
    if rollout_len % L:
        raise ValueError(f"rollout_len {rollout_len} must be a multiple of chunk_len {L}")
    mb = max(1, num_envs * rollout_len // L // 4)  # four minibatches per epoch
    with PeakMemory() as mem:
        row = run_ours(
            task,
            backbone,
            num_envs,
            mb,
            rollout_len=rollout_len,
            chunk_len=chunk_len,
            burn_in=burn_in,
            epochs=epochs,
        )
    gc.collect()
    return {
        "task": task,
        "backbone": backbone,
        "num_envs": num_envs,
        "rollout_len": rollout_len,
        "frames_per_batch": num_envs * rollout_len,
        "us_per_frame": 1e6 * row["seconds"] / row["frames"],
        "frames_per_s": row["frames_per_s"],
        "collect_us_per_frame": 1e6 * row["collect_s"] / row["frames"],
        "update_us_per_frame": 1e6 * row["update_s"] / row["frames"],
        "peak_mem_mb": mem.delta_mb,
        "mem_method": mem.method,
    }


def bench_scaling(args) -> dict:
    """All four series from parsed arguments (see the module doc)."""
    out = {
        "settings": {
            "tasks": list(args.tasks),
            "batches": list(args.batches),
            "qp": args.qp,
            "episode_task": args.episode_task,
            "episode_batch": args.episode_batch,
            "episode_lens": list(args.episode_lens),
            "train_task": args.train_task,
            "train_backbone": args.train_backbone,
            "rollout_lens": list(args.rollout_lens),
            "rollout_envs": args.rollout_envs,
            "train_envs": list(args.train_envs),
            "train_rollout_len": args.train_rollout_len,
            "chunk_len": args.chunk_len,
            "burn_in": args.burn_in,
            "epochs": args.epochs,
            "budget_s": args.budget,
            "min_reps": args.min_reps,
        }
    }
    # untimed warm-ups, so lazy imports and first-call caches are not billed to a cell
    env_cell(compose_cfg(args.tasks[0], qp=args.qp), 1, 0.0, 1)
    seq = {"chunk_len": args.chunk_len, "burn_in": args.burn_in}
    L = int(args.chunk_len or compose_cfg(args.train_task).algo.chunk_len)
    train_cell(args.train_task, args.train_backbone, 1, L, 1, **seq)
    out["env_vs_batch"] = env_vs_batch(
        args.tasks, args.batches, args.budget, args.min_reps, args.qp
    )
    out["env_vs_episode_len"] = env_vs_episode_len(
        args.episode_task,
        args.episode_batch,
        args.episode_lens,
        args.budget,
        args.min_reps,
        args.qp,
    )
    task, bb = args.train_task, args.train_backbone
    out["train_vs_rollout_len"] = [
        train_cell(task, bb, args.rollout_envs, T, args.epochs, **seq)
        for T in sorted(args.rollout_lens)
    ]
    out["train_vs_envs"] = [
        train_cell(task, bb, n, args.train_rollout_len, args.epochs, **seq)
        for n in sorted(args.train_envs)
    ]
    if args.plot:
        plot(out, args.plot)
        out["plot"] = str(args.plot)
    return out


def plot(res: dict, path) -> None:
    """Draw the series of `bench_scaling` into one PNG at `path` (2 x 3 panels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5))
    US_STEP, MEM = "µs per env step", "peak memory above start (MiB)"

    def series(ax, rows, x, y, label, fmt="o-"):
        ax.plot([r[x] for r in rows], [r[y] for r in rows], fmt, label=label)

    def style(ax, xlabel, ylabel, title, logx=True, logy=False, ticks=None):
        if logx:
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(ScalarFormatter())
            ax.xaxis.set_minor_formatter(NullFormatter())
        if ticks:
            ax.set_xticks(sorted(set(ticks)))
        if logy:
            ax.set_yscale("log")
        ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)

    env = res["env_vs_batch"]
    tasks = list(dict.fromkeys(r["task"] for r in env))
    for task in tasks:
        rows = [r for r in env if r["task"] == task]
        series(axes[0, 0], rows, "batch", "us_per_env_step", task)
        series(axes[0, 1], rows, "batch", "peak_mem_mb", task)
    batches = [r["batch"] for r in env]
    style(
        axes[0, 0], "batch (envs)", US_STEP, "Filtered env: cost vs batch", logy=True, ticks=batches
    )
    style(axes[0, 1], "batch (envs)", MEM, "Filtered env: memory vs batch", logx=False)

    ep = res["env_vs_episode_len"]
    if ep:
        series(
            axes[0, 2],
            ep,
            "episode_len",
            "us_per_env_step",
            f"{ep[0]['task']}, batch {ep[0]['batch']}",
        )
    ticks = [r["episode_len"] for r in ep]
    style(
        axes[0, 2],
        "episode length (steps)",
        US_STEP,
        "Filtered env: cost vs episode length",
        ticks=ticks,
    )
    axes[0, 2].set_ylim(bottom=0)

    for ax, key, x, xlabel in (
        (axes[1, 0], "train_vs_rollout_len", "rollout_len", "rollout length T (steps)"),
        (axes[1, 1], "train_vs_envs", "num_envs", "batched envs"),
    ):
        rows = res[key]
        if not rows:
            continue
        for y, fmt, label in (
            ("collect_us_per_frame", "o-", "collect"),
            ("update_us_per_frame", "s-", "update"),
            ("us_per_frame", "k^-", "total"),
        ):
            series(ax, rows, x, y, label, fmt)
        fixed = (
            f"{rows[0]['num_envs']} envs" if x == "rollout_len" else f"T = {rows[0]['rollout_len']}"
        )
        title = f"PPO + {rows[0]['backbone'].upper()} on {rows[0]['task']} ({fixed})"
        style(ax, xlabel, "µs per training frame", title, ticks=[r[x] for r in rows])
        ax.set_ylim(bottom=0)
        series(axes[1, 2], rows, "frames_per_batch", "peak_mem_mb", f"vs {xlabel.split(' (')[0]}")
    style(
        axes[1, 2], "frames per rollout (envs x T)", MEM, "PPO: memory vs rollout size", logx=False
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
