"""Benchmarks: ``python -m safe_metarl.bench {filter,inference} [--quick]``.

Every subcommand prints JSON (and a readable table on stderr). Speed-ups are ratios
measured in the same run against a baseline, never absolute claims:

* ``filter``: safety-filtered env steps per second of a task at several batch sizes, for
  each QP backend, and the same step done the reference way (one env at a time in a Python
  loop, one Clarabel solve per env); ``ratio`` = batched / per-env-loop steps per second.
* ``inference``: per backbone at the paper's sizes, parameter count, recurrent-state size in
  bytes and per-step latency of policy (and policy + filter) at batch 1 on one CPU thread:
  the onboard case.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp


def _cfg(task: str = "cruise", backbone: str = "gru", qp: str = "batched", margin: str = "none"):
    from hydra import compose, initialize_config_module

    overrides = [
        f"task={task}",
        f"backbone={backbone}",
        f"filter.qp={qp}",
        "logger=none",
        f"filter.margin={margin}",
    ]
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        return compose(config_name="config", overrides=overrides)


def _time_steps(env, action, steps: int) -> float:
    """Seconds per env step of ``env`` under a constant action (no auto-reset)."""
    td = env.reset()
    td.set("action", action)
    env.step(td)  # warm-up
    t0 = time.perf_counter()
    for _ in range(steps):
        td.set("action", action)
        td = step_mdp(env.step(td))
    return (time.perf_counter() - t0) / steps


def bench_filter(task: str, batches, backends, steps: int, loop_envs: int, margin="none") -> dict:
    from safe_metarl.algos.common import fixed_gain_action, make_env

    out = {"task": task, "steps": steps, "margin": margin, "results": []}
    cfg = _cfg(task, qp="clarabel", margin=margin)
    action = fixed_gain_action(cfg)
    # the reference way: one env per slot, one QP per env per step, a Python loop over envs
    envs = [make_env(cfg, 1, i) for i in range(loop_envs)]
    tds = [e.reset() for e in envs]
    a1 = action.expand(1, -1).clone()
    for e, td in zip(envs, tds):
        td.set("action", a1)
        e.step(td)
    n_loop = max(2, steps // 4)
    t0 = time.perf_counter()
    for _ in range(n_loop):
        for i, e in enumerate(envs):
            tds[i].set("action", a1)
            tds[i] = step_mdp(e.step(tds[i]))
    loop_sps = n_loop * loop_envs / (time.perf_counter() - t0)
    out["per_env_loop_steps_per_s"] = loop_sps
    for backend in backends:
        cfg = _cfg(task, qp=backend, margin=margin)
        for B in batches:
            env = make_env(cfg, B, 0)
            dt = _time_steps(env, action.expand(B, -1).clone(), steps)
            sps = B / dt
            out["results"].append(
                {"backend": backend, "batch": B, "env_steps_per_s": sps, "ratio": sps / loop_sps}
            )
    return out


def _state_bytes(module) -> int:
    total = 0
    for m in module.modules():
        if hasattr(m, "make_tensordict_primer"):
            primer = m.make_tensordict_primer()
            for spec in primer.primers.values(True, True):
                total += spec.shape.numel() * spec.dtype.itemsize
    return total


def bench_inference(task: str, backbones, reps: int) -> dict:
    from safe_metarl.algos.common import make_env, make_models
    from safe_metarl.algos.ppo import recurrent_state_keys

    torch.set_num_threads(1)
    out = {"task": task, "threads": 1, "results": []}
    for name in backbones:
        cfg = _cfg(task, backbone=name)
        actor, _ = make_models(cfg)
        actor.eval()
        env = make_env(cfg, 1, 0, modules=(actor,))
        filt = env.transform[0]
        td = env.reset()
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            skeys = recurrent_state_keys(actor)

            def policy_step(td, actor=actor, skeys=skeys):
                td = actor(td)
                for k in skeys:  # carry the recurrent state, as a rollout does
                    td.set(k, td.get(("next", k)))
                td.set("is_init", torch.zeros_like(td.get("is_init")))
                return td

            for _ in range(5):
                td = policy_step(td)
            t0 = time.perf_counter()
            for _ in range(reps):
                td = policy_step(td)
            t_policy = (time.perf_counter() - t0) / reps
            x, p = td.get("state_measured"), td.get("params")
            t0 = time.perf_counter()
            for _ in range(reps):
                td = policy_step(td)
                filt.filter(td.get("action"), x, p)
            t_both = (time.perf_counter() - t0) / reps
        out["results"].append(
            {
                "backbone": name,
                "hidden_size": int(cfg.backbone.hidden_size),
                "parameters": sum(p.numel() for p in actor.parameters()),
                "state_bytes": _state_bytes(actor),
                "policy_ms": 1e3 * t_policy,
                "policy_plus_filter_ms": 1e3 * t_both,
            }
        )
    if "mamba2" in backbones:
        from safe_metarl.modules.mamba2 import benchmark_scan_vs_step

        kw = dict(OmegaConf.to_container(_cfg(task, backbone="mamba2").backbone.kwargs))
        out["mamba2_scan_vs_step_ratio_L256"] = benchmark_scan_vs_step(
            L=256,
            batch=16,
            d_model=32,
            d_state=kw.get("d_state", 16),
            headdim=kw.get("headdim", 32),
            chunk_size=kw.get("chunk_size", 32),
            repeats=1 if reps <= 5 else 5,
            num_threads=1,
        )
    return out


def _print_table(res: dict) -> None:
    rows = res.get("results", [])
    if not rows:
        return
    cols = list(rows[0])
    print(" | ".join(cols), file=sys.stderr)
    for r in rows:
        print(
            " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values()),
            file=sys.stderr,
        )


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(
        prog="python -m safe_metarl.bench", description=__doc__.split("\n")[0]
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("filter", help="filtered env steps/s vs the per-env loop")
    f.add_argument("--task", default="cruise")
    f.add_argument("--batches", default="1,32,256,1024")
    f.add_argument("--backends", default="clarabel,batched")
    f.add_argument("--steps", type=int, default=50)
    f.add_argument("--loop-envs", type=int, default=32)
    f.add_argument("--margin", default="none", help="none | da")
    f.add_argument("--quick", action="store_true", help="tiny sizes, for the test suite")
    i = sub.add_parser("inference", help="per-step policy latency at batch 1, one thread")
    i.add_argument("--task", default="cruise")
    i.add_argument("--backbones", default="lstm,gru,mamba2,mlp")
    i.add_argument("--reps", type=int, default=200)
    i.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.cmd == "filter":
        batches = [int(b) for b in args.batches.split(",")]
        steps, loop_envs = args.steps, args.loop_envs
        if args.quick:
            batches, steps, loop_envs = [1, 8], 3, 4
        res = bench_filter(
            args.task, batches, args.backends.split(","), steps, loop_envs, args.margin
        )
    else:
        res = bench_inference(args.task, args.backbones.split(","), 5 if args.quick else args.reps)
    res["machine"] = {
        "platform": platform.platform(),
        "torch": torch.__version__,
        "cpu_threads": torch.get_num_threads(),
    }
    _print_table(res)
    print(json.dumps(res, indent=2))
    return res


if __name__ == "__main__":
    main()
