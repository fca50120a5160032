"""The command line of `python -m safe_metarl.bench` (see the package docstring)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from safe_metarl.bench import common
from safe_metarl.bench.common import parse_list, print_table
from safe_metarl.envs.registry import load_task_module, task_names
from safe_metarl.errors import ConfigError, exits_on_config_error
from safe_metarl.runtime import ALLOCATORS, tune_allocator
from safe_metarl.safety.qp_backends import BACKENDS as QP_BACKENDS


def _ints(text: str) -> list[int]:
    return parse_list(text, int)


def _strs(text: str) -> list[str]:
    return parse_list(text)


def _parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The parser and its subcommand parsers by name."""
    shared = argparse.ArgumentParser(add_help=False)
    shared.add_argument(
        "--threads", type=int, default=1, help="torch intra-op threads (default 1, the config's)"
    )
    shared.add_argument(
        "--allocator",
        default="tuned",
        choices=list(ALLOCATORS),
        help="the C allocator's thresholds (default tuned, the config's; safe_metarl.runtime)",
    )
    shared.add_argument("--json", type=Path, default=None, help="also write the JSON here")
    shared.add_argument("--quick", action="store_true", help="tiny sizes, for the test suite")
    shared.add_argument(
        "--task-module",
        action="append",
        default=[],
        metavar="MODULE",
        help="import MODULE first: it registers a task defined outside the package",
    )

    ap = argparse.ArgumentParser(
        prog="python -m safe_metarl.bench",
        description="Benchmarks of safe_metarl: env stepping, onboard latency, training "
        "throughput against SB3-contrib, scaling.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Each subcommand prints JSON on stdout and a table on stderr.",
    )
    sub = ap.add_subparsers(dest="cmd", required=True)

    e = sub.add_parser("env", parents=[shared], help="filtered env steps/s vs the per-env loop")
    e.add_argument("--tasks", type=_strs, default=None, help="default: every task")
    e.add_argument("--batches", type=_ints, default=[1, 32, 256, 1024, 4096])
    e.add_argument("--backends", type=_strs, default=["batched", "clarabel"])
    e.add_argument("--budget", type=float, default=2.0, help="timing budget per cell (s)")
    e.add_argument("--min-reps", type=int, default=3, help="fewest timed steps per cell")
    e.add_argument("--loop-envs", type=int, default=28, help="copies in the per-env loop")
    e.add_argument("--margin", default="none", choices=["none", "da"], help="filter.margin")
    e.add_argument("--max-step-s", type=float, default=5.0, help="skip cells predicted slower")
    e.add_argument("--max-minutes", type=float, default=9.0, help="wall-clock allowance")

    mg = sub.add_parser(
        "margin", parents=[shared], help="filtered env step time, margin on vs off (one run)"
    )
    mg.add_argument("--tasks", type=_strs, default=None, help="default: every task")
    mg.add_argument("--batches", type=_ints, default=[32, 1024])
    mg.add_argument("--budget", type=float, default=2.0, help="timing budget per cell (s)")
    mg.add_argument("--min-reps", type=int, default=3, help="fewest timed steps per cell")
    mg.add_argument(
        "--reuse",
        type=_ints,
        default=[],
        help="also time filter.margin_reuse=R for each R (e.g. 2,5): one margin expansion "
        "per R filter substeps (tasks with at least R substeps)",
    )
    mg.add_argument(
        "--dense",
        action="store_true",
        help="also time the margin's expansion on dense DA coefficients (every monomial of "
        "the basis; the compact default gives the same margins to the last bit)",
    )

    al = sub.add_parser(
        "allocator",
        parents=[shared],
        help="filtered env step time, glibc's allocator thresholds vs allocator=tuned",
    )
    al.add_argument("--tasks", type=_strs, default=None, help="default: every task")
    al.add_argument("--batches", type=_ints, default=[32, 256])
    al.add_argument("--margin", default="da", choices=["none", "da"], help="filter.margin")
    al.add_argument("--budget", type=float, default=2.0, help="timing budget per cell (s)")
    al.add_argument("--min-reps", type=int, default=3, help="fewest timed steps per cell")
    al.add_argument(
        "--pairs",
        type=int,
        default=2,
        help="fresh-process pairs per task, alternating (system, tuned), (tuned, system)",
    )

    f = sub.add_parser(
        "filter", parents=[shared], help="`env` for one task (the original subcommand)"
    )
    f.add_argument("--task", default="cruise")
    f.add_argument("--batches", type=_ints, default=[1, 32, 256, 1024])
    f.add_argument("--backends", type=_strs, default=["clarabel", "batched"])
    f.add_argument("--steps", type=int, default=3, help="fewest timed steps per cell")
    f.add_argument("--budget", type=float, default=2.0, help="timing budget per cell (s)")
    f.add_argument("--loop-envs", type=int, default=32)
    f.add_argument("--margin", default="none", choices=["none", "da"], help="filter.margin")
    f.add_argument("--max-step-s", type=float, default=5.0)

    q = sub.add_parser(
        "qp", parents=[shared], help="the QP alone and the env, two QP backends, one batch"
    )
    q.add_argument("--task", default="inspection")
    q.add_argument("--batch", type=int, default=1024)
    q.add_argument(
        "--backends", type=_strs, default=["enumerate", "batched"], help="first = baseline"
    )
    q.add_argument("--regimes", type=_strs, default=["fixed_gains", "random_gains"])
    q.add_argument("--steps", type=int, default=10, help="recorded env steps (QPs) per regime")
    q.add_argument("--warmup-steps", type=int, default=10, help="env steps before recording")
    q.add_argument("--reps", type=int, default=10, help="timed passes over the recorded QPs")
    q.add_argument("--budget", type=float, default=2.0, help="env timing budget per cell (s)")
    q.add_argument("--env-repeats", type=int, default=3, help="env timings per backend (best)")
    q.add_argument("--min-reps", type=int, default=3, help="fewest timed env steps per cell")

    i = sub.add_parser("inference", parents=[shared], help="batch-1 policy + filter latency")
    i.add_argument("--tasks", "--task", type=_strs, default=None, help="default: every task")
    i.add_argument("--backbones", type=_strs, default=["lstm", "gru", "mamba2", "mlp"])
    i.add_argument("--reps", type=int, default=200)
    i.add_argument("--qp", default="batched", choices=sorted(QP_BACKENDS), help="filter.qp")
    i.add_argument(
        "--exported",
        action="store_true",
        help="also compile and time the exported controller (minutes per row)",
    )
    i.add_argument("--margin", default="none", choices=["none", "da"], help="filter.margin")

    t = sub.add_parser("train", parents=[shared], help="training frames/s vs SB3 RecurrentPPO")
    t.add_argument("--tasks", type=_strs, default=["cruise", "docking"])
    t.add_argument("--backbones", type=_strs, default=["gru", "lstm"])
    t.add_argument("--matched-envs", type=int, default=28, help="SB3's env count")
    t.add_argument("--minibatch-chunks", type=int, default=28, help="matched minibatch (seqs)")
    t.add_argument("--best-envs", type=int, default=512)
    t.add_argument(
        "--best-minibatch-chunks",
        type=int,
        default=None,
        help="default: as many minibatches per epoch as the matched setting",
    )
    t.add_argument("--rollout-len", type=int, default=None, help="default: algo.rollout_len")
    t.add_argument("--chunk-len", type=int, default=None, help="default: algo.chunk_len")
    t.add_argument("--burn-in", type=int, default=None, help="default: algo.burn_in")
    t.add_argument("--epochs", type=int, default=10)
    t.add_argument("--warmup", type=int, default=1, help="untimed iterations first")
    t.add_argument("--measure", type=int, default=1, help="timed iterations")
    t.add_argument(
        "--sb3-env", default="both", choices=["loop", "batched", "both"], help="SB3's vec env"
    )
    t.add_argument("--sb3-batches", type=_ints, default=None, help="SB3 batch sizes to try")
    t.add_argument("--no-sb3", action="store_true", help="time ours only")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--hidden-size", type=int, default=None, help="default: the config's")
    t.add_argument("--mlp-cells", type=_ints, default=None, help="default: the config's")
    t.add_argument("--no-floor", action="store_true", help="skip the update's GEMM floor")
    t.add_argument("--floor-only", action="store_true", help="only the floor (no frames/s runs)")
    t.add_argument("--floor-task", default=None, help="default: the first of --tasks")
    t.add_argument("--floor-backbones", type=_strs, default=["lstm", "gru", "mamba2", "mlp"])
    t.add_argument("--floor-envs", type=int, default=32, help="envs of the floor's rollout")
    t.add_argument("--floor-reps", type=int, default=3, help="timed updates per backbone")
    t.add_argument("--floor-epochs", type=int, default=None, help="default: algo.epochs")
    t.add_argument(
        "--variants",
        type=_strs,
        default=["threads2", "compile"],
        help="update variants timed against the default (threads2, compile; '' for none)",
    )

    s = sub.add_parser("scaling", parents=[shared], help="cost and memory vs batch and horizon")
    s.add_argument("--tasks", type=_strs, default=["cruise", "docking", "inspection"])
    s.add_argument("--batches", type=_ints, default=[1, 16, 256, 1024, 4096, 16384])
    s.add_argument("--qp", default="batched", choices=sorted(QP_BACKENDS), help="filter.qp")
    s.add_argument("--episode-task", default="cruise")
    s.add_argument("--episode-batch", type=int, default=1024)
    s.add_argument("--episode-lens", type=_ints, default=[10, 50, 200, 1000])
    s.add_argument("--train-task", default="cruise")
    s.add_argument("--train-backbone", default="gru")
    s.add_argument("--rollout-lens", type=_ints, default=[50, 100, 200, 400])
    s.add_argument("--rollout-envs", type=int, default=64)
    s.add_argument("--train-envs", type=_ints, default=[32, 128, 512])
    s.add_argument("--train-rollout-len", type=int, default=200)
    s.add_argument("--chunk-len", type=int, default=None)
    s.add_argument("--burn-in", type=int, default=None)
    s.add_argument("--epochs", type=int, default=10)
    s.add_argument("--budget", type=float, default=1.0, help="timing budget per env cell (s)")
    s.add_argument("--min-reps", type=int, default=2)
    s.add_argument("--plot", type=Path, default=None, help="write the figure (PNG) here")
    return ap, dict(sub.choices)


#: ``--quick`` defaults per subcommand (seconds-long sizes, for the test suite); flags
#: given on the command line still win
QUICK = {
    "margin": {"tasks": ["cruise", "docking"], "batches": [4], "budget": 0.0, "min_reps": 2},
    "allocator": {"tasks": ["cruise"], "batches": [4], "budget": 0.0, "min_reps": 2, "pairs": 1},
    # max_step_s: the skip predicts batch 8 as 8x batch 1 (an upper bound), which on a
    # loaded machine passes 5 s for inspection's per-env Clarabel path; the tiny sizes run
    "env": {"batches": [1, 8], "budget": 0.0, "min_reps": 2, "loop_envs": 3, "max_step_s": 60.0},
    "filter": {
        "batches": [1, 8],
        "budget": 0.0,
        "steps": 3,
        "loop_envs": 4,
        "max_step_s": 60.0,
    },
    "qp": {
        "batch": 8,
        "steps": 2,
        "warmup_steps": 1,
        "reps": 1,
        "budget": 0.0,
        "env_repeats": 1,
        "min_reps": 1,
    },
    "inference": {"reps": 5, "tasks": ["cruise"]},
    "train": {
        "tasks": ["cruise"],
        "matched_envs": 2,
        "minibatch_chunks": 2,
        "best_envs": 8,
        "best_minibatch_chunks": 4,
        "rollout_len": 20,
        "chunk_len": 10,
        "burn_in": 5,
        "epochs": 1,
        "warmup": 1,
        "measure": 1,
        "floor_backbones": ["gru", "lstm"],
        "floor_envs": 4,
        "floor_reps": 1,
        "floor_epochs": 1,
        "variants": [],
    },
    "scaling": {
        "tasks": ["cruise"],
        "batches": [1, 8],
        "budget": 0.0,
        "min_reps": 2,
        "episode_batch": 8,
        "episode_lens": [5, 20],
        "rollout_lens": [20, 40],
        "rollout_envs": 2,
        "train_envs": [2, 4],
        "train_rollout_len": 20,
        "chunk_len": 10,
        "burn_in": 5,
        "epochs": 1,
    },
}


def _tables(res: dict, cmd: str) -> None:
    if cmd == "env":
        print_table(res["loop"], "per-env loop (the reference way)")
        print_table(res["results"], "batched env steps/s (ratio = vs the per-env loop)")
        rows = [{"task": k, **v} for k, v in res["goal"]["per_task"].items()]
        print_table(rows, f"goal: ratio >= {res['goal']['target_ratio']:g} at batch 1024")
    elif cmd == "margin":
        print_table(res["results"], "margin cost: ms per filtered env step (goal ratio <= 2)")
    elif cmd == "allocator":
        print_table(res["results"], "ms per filtered env step: glibc's thresholds vs tuned")
    elif cmd == "qp":
        print_table(res["results"], "QP alone (ms per solve of the batch) and env steps/s")
        print_table(res["ratios"], "ratios (baseline time / backend time), agreement")
    elif cmd == "train":
        if res["results"]:
            print_table(res["results"], "training frames/s")
            print_table(res["ratios"], "ratios")
        if res.get("floor"):
            fl = res["floor"]
            cols = (
                "backbone",
                "update_s",
                "flops_per_frame_epoch",
                "gemm_gflops",
                "floor_s",
                "ratio",
            )
            extra = [k for k in fl["results"][0] if k.endswith("_speedup")] if fl["results"] else []
            rows = [{k: r[k] for k in (*cols, *extra)} for r in fl["results"]]
            print_table(
                rows,
                f"the update against its GEMM floor ({fl['settings']['task']}; "
                f"peak {fl['peak_gflops']:.0f} GFLOP/s)",
            )
    elif cmd == "scaling":
        for key in ("env_vs_batch", "env_vs_episode_len", "train_vs_rollout_len", "train_vs_envs"):
            print_table(res[key], key)
    else:
        print_table(res.get("results", []), cmd)


def _check_choices(args) -> None:
    """Names given to list flags (`--tasks`, `--backbones`, `--backends`) must be known."""
    from safe_metarl.modules.registry import backbone_names
    from safe_metarl.safety.qp_backends import BACKENDS

    valid = {"tasks": task_names(), "backbones": backbone_names(), "backends": sorted(BACKENDS)}
    for flag in ("tasks", "task", "episode_task", "train_task", "backbones", "train_backbone"):
        given = getattr(args, flag, None)
        if given is None:
            continue
        names = [given] if isinstance(given, str) else list(given)
        kind = "backbones" if "backbone" in flag else "tasks"
        bad = [n for n in names if n not in valid[kind]]
        if bad:
            raise ConfigError(
                f"--{flag.replace('_', '-')}: unknown {kind} {bad}; valid choices: "
                f"{', '.join(valid[kind])}"
            )
    bad = [b for b in getattr(args, "backends", None) or () if b not in valid["backends"]]
    if bad:
        raise ConfigError(
            f"--backends: unknown QP backends {bad}; valid choices: {', '.join(valid['backends'])}"
        )
    for flag in ("loop_envs", "min_reps", "reps", "steps", "batch", "pairs"):  # counts: >= 1
        v = getattr(args, flag, None)
        if v is not None and v < 1:
            raise ConfigError(f"--{flag.replace('_', '-')} must be >= 1, got {v}")
    for flag in ("batches", "reuse"):
        bad = [b for b in getattr(args, flag, None) or () if b < 1]
        if bad:
            raise ConfigError(f"--{flag} must be >= 1 each, got {bad}")


@exits_on_config_error
def main(argv=None) -> dict:
    """Run one subcommand; print its JSON on stdout (and tables on stderr); return it."""
    argv = sys.argv[1:] if argv is None else list(argv)
    ap, subparsers = _parser()
    if "--quick" in argv:
        for cmd, defaults in QUICK.items():
            subparsers[cmd].set_defaults(**defaults)
    args = ap.parse_args(argv)
    for module in args.task_module:
        load_task_module(module)
    if hasattr(args, "tasks") and args.tasks is None:
        args.tasks = task_names()  # every registered task, the paper's order
    _check_choices(args)
    threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    allocator = tune_allocator(args.allocator)
    t0 = time.perf_counter()
    try:
        res = _dispatch(args)
    finally:
        machine = common.machine_info()
        torch.set_num_threads(threads)
    res["command"] = "python -m safe_metarl.bench " + " ".join(argv)
    res["wall_s"] = time.perf_counter() - t0
    res["machine"] = {**machine, "allocator": allocator}
    _tables(res, args.cmd)
    text = json.dumps(res, indent=2)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    print(text)
    return res


def _dispatch(args) -> dict:
    if args.cmd == "env":
        from safe_metarl.bench import env

        common.check_tasks(args.tasks)
        return env.run(args)
    if args.cmd == "margin":
        from safe_metarl.bench.env import bench_margin

        common.check_tasks(args.tasks)
        return bench_margin(
            args.tasks, args.batches, args.budget, args.min_reps, args.reuse, args.dense
        )
    if args.cmd == "allocator":
        from safe_metarl.bench.env import bench_allocator

        common.check_tasks(args.tasks)
        return bench_allocator(
            args.tasks,
            args.batches,
            args.budget,
            args.min_reps,
            args.margin,
            args.threads,
            pairs=args.pairs,
        )
    if args.cmd == "filter":
        from safe_metarl.bench.env import bench_env_task

        common.check_tasks([args.task])
        return bench_env_task(
            args.task,
            args.batches,
            args.backends,
            budget_s=args.budget,
            min_reps=args.steps,
            loop_envs=args.loop_envs,
            margin=args.margin,
            max_step_s=args.max_step_s,
        )
    if args.cmd == "qp":
        from safe_metarl.bench import qp

        common.check_tasks([args.task])
        return qp.bench_qp(
            args.task,
            args.batch,
            args.backends,
            args.regimes,
            steps=args.steps,
            warmup_steps=args.warmup_steps,
            reps=args.reps,
            env_budget_s=args.budget,
            env_repeats=args.env_repeats,
            min_reps=args.min_reps,
        )
    if args.cmd == "inference":
        from safe_metarl.bench import inference

        tasks = common.check_tasks(args.tasks)
        res = inference.bench_inference(
            tasks, args.backbones, args.reps, qp=args.qp, exported=args.exported, margin=args.margin
        )
        res["goal"] = inference.summarise(res)
        return res
    if args.cmd == "train":
        from safe_metarl.bench import train

        common.check_tasks(args.tasks)
        return train.run(args)
    from safe_metarl.bench import scaling

    common.check_tasks([*args.tasks, args.episode_task, args.train_task])
    return scaling.bench_scaling(args)
