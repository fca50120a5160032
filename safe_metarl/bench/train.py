"""`bench train`: end-to-end training frames/s, our PPO vs SB3-contrib `RecurrentPPO`.

Ours is the project's own pipeline as `python -m safe_metarl.train` builds it
(`RecurrentPPO.from_config`: batched env + filter + primers, TorchRL `Collector`, the
burn-in PPO update), driven by `RecurrentPPO.train`. The reference is SB3-contrib's
`RecurrentPPO` with `MlpLstmPolicy` on the same task (`safe_metarl.bench.sb3`):
28 copies of our env at batch 1 in SB3's `DummyVecEnv`, each filter solving one
Clarabel QP per step, which is how a user runs SB3 (`loop`, the reference the goal is
checked against), and our batched env of 28 as one SB3 `VecEnv` (`batched`), which
separates SB3's learner from the env's cost; `--sb3-env both` (the default) times the
two.

Both sides: the same networks (MLP `mlp_cells` -> LSTM `hidden_size` -> linear head,
separate actor and critic), rollouts of `rollout_len` steps per env, `epochs` passes
per rollout, no target-KL early stop (so both run every epoch), one torch thread (the
project's default). Frames/s is steady state: `measure` rollouts + updates after
`warmup` of them, wall clock from the end of the last warm-up update to the end of the
last measured one (collection + update).

Settings:

* `matched`: ours at SB3's shape: 28 envs, `n_steps = rollout_len`, minibatches of
  `minibatch_chunks` sequences of `chunk_len` steps, SB3's `batch_size` the same
  number of frames;
* `best`: ours with `best_envs` batched envs and minibatches of
  `best_minibatch_chunks` sequences (by default as many minibatches per epoch, hence
  gradient steps per rollout, as the matched setting and SB3), SB3 at 28 envs and the
  fastest of the `sb3_batches` minibatch sizes.

Network sizes, rollout and sequence lengths are the config's, per-task presets included
(`conf/preset/`), for both sides; `--hidden-size` and `--mlp-cells` override them.

`ratio_matched` = ours matched / SB3; `ratio_best` = ours best / SB3 best, per task
and backbone (our GRU and LSTM against SB3's LSTM).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch

from safe_metarl.bench.common import compose_cfg

SB3_ENVS = ("loop", "batched", "both")


def sb3_status() -> dict:
    """Whether the optional SB3 reference is importable (and the versions, if so)."""
    try:
        import gymnasium
        import sb3_contrib
        import stable_baselines3
    except ImportError as err:
        return {
            "available": False,
            "reason": f"{err}; install it with pip install 'safe_metarl[bench]'",
        }
    return {
        "available": True,
        "sb3_contrib": sb3_contrib.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
    }


def run_ours(
    task: str,
    backbone: str,
    num_envs: int,
    minibatch_chunks: int,
    rollout_len: int | None = None,
    chunk_len: int | None = None,
    burn_in: int | None = None,
    epochs: int = 10,
    warmup: int = 1,
    measure: int = 1,
    seed: int = 0,
    qp: str = "batched",
    overrides: Sequence[str] = (),
) -> dict:
    """Steady-state training frames/s of our recurrent PPO for one setting.

    Args:
        task, backbone: the grid cell.
        num_envs: batched envs.
        minibatch_chunks: sequences per minibatch.
        rollout_len, chunk_len, burn_in: `algo.*` (`None`: the config's).
        epochs: passes over each rollout.
        warmup: untimed rollout + update iterations first (>= 1).
        measure: timed iterations.
        seed: run seed.
        qp: the filter's QP backend.
        overrides: further Hydra overrides (e.g. `backbone.hidden_size=64`).

    Returns:
        A row: the setting, `frames`, `seconds`, `frames_per_s` and its split into
        `collect_s` and `update_s`, minibatches per update, parameter count.
    """
    from safe_metarl.algos.ppo import RecurrentPPO

    if warmup < 1 or measure < 1:
        raise ValueError(f"warmup and measure must be >= 1, got {warmup}, {measure}")
    algo_over = {
        "rollout_len": rollout_len,
        "chunk_len": chunk_len,
        "burn_in": burn_in,
    }
    base = compose_cfg(task, backbone, qp=qp, overrides=overrides)
    T = int(rollout_len or base.algo.rollout_len)
    full = [
        *overrides,
        f"num_envs={num_envs}",
        f"algo.minibatch_chunks={minibatch_chunks}",
        f"algo.epochs={epochs}",
        "algo.target_kl=0",  # every epoch runs, as SB3's (target_kl=None)
        f"total_frames={(warmup + measure) * num_envs * T}",
        f"seed={seed}",
        *(f"algo.{k}={v}" for k, v in algo_over.items() if v is not None),
    ]
    cfg = compose_cfg(task, backbone, qp=qp, overrides=full)
    torch.manual_seed(seed)
    algo = RecurrentPPO.from_config(cfg)
    marks: list[tuple[float, float, float, int]] = []

    def on_batch(algo, data, metrics):
        marks.append(
            (
                time.perf_counter(),
                metrics["time/collect_s"],
                metrics["time/update_s"],
                int(metrics["loss/minibatches"]),
            )
        )

    algo.train(on_batch)
    timed = marks[warmup:]
    seconds = marks[-1][0] - marks[warmup - 1][0]
    frames = measure * algo.frames_per_batch
    s = algo.s
    return {
        "task": task,
        "impl": "ours",
        "backbone": backbone,
        "num_envs": num_envs,
        "rollout_len": s.rollout_len,
        "chunk_len": s.chunk_len,
        "burn_in": s.burn_in,
        "minibatch_frames": minibatch_chunks * s.chunk_len,
        "epochs": s.epochs,
        "gradient_steps_per_rollout": timed[-1][3],
        "qp": qp,
        "hidden_size": int(cfg.backbone.hidden_size),
        "mlp_cells": list(cfg.backbone.mlp_cells),
        "frames": frames,
        "seconds": seconds,
        "frames_per_s": frames / seconds,
        "collect_s": sum(m[1] for m in timed),
        "update_s": sum(m[2] for m in timed),
        "parameters": sum(p.numel() for p in algo.params),
    }


def run_sb3(
    task: str,
    num_envs: int,
    rollout_len: int,
    batch_size: int,
    epochs: int = 10,
    warmup: int = 1,
    measure: int = 1,
    vec_env: str = "loop",
    seed: int = 0,
    overrides: Sequence[str] = (),
) -> dict:
    """Steady-state training frames/s of SB3-contrib `RecurrentPPO` (`MlpLstmPolicy`).

    Args:
        task: task name.
        num_envs: env copies.
        rollout_len: `n_steps`.
        batch_size: frames per minibatch.
        epochs: `n_epochs`.
        warmup, measure: untimed and timed rollout + update iterations.
        vec_env: `"loop"` (`DummyVecEnv` of batch-1 copies, one Clarabel QP per env per
            step) or `"batched"` (our batched env as one `VecEnv`, batched QP backend).
        seed: seed of the learner and the envs.
        overrides: further Hydra overrides (the network sizes come from the config's
            LSTM backbone, presets included, as ours).

    Returns:
        A row like `run_ours`'s.
    """
    from omegaconf import OmegaConf

    from safe_metarl.bench import sb3

    qp = "clarabel" if vec_env == "loop" else "batched"
    cfg = compose_cfg(
        task, "lstm", qp=qp, overrides=[*overrides, f"algo.rollout_len={rollout_len}"]
    )
    ppo = {**OmegaConf.to_container(cfg.algo), "batch_size": batch_size, "epochs": epochs}
    venv = sb3.make_vec_env(cfg, num_envs, seed, vec_env)
    model = sb3.make_learner(
        venv,
        ppo,
        seed,
        hidden_size=int(cfg.backbone.hidden_size),
        mlp_cells=tuple(cfg.backbone.mlp_cells),
    )
    marks = sb3.RolloutMarks()
    model.learn(total_timesteps=(warmup + measure) * num_envs * rollout_len, callback=marks)
    t_end = time.perf_counter()
    seconds = t_end - marks.starts[warmup]
    collect = sum(e - s for s, e in zip(marks.starts[warmup:], marks.ends[warmup:]))
    frames = measure * num_envs * rollout_len
    venv.close()
    return {
        "task": task,
        "impl": f"sb3_{vec_env}",
        "backbone": "lstm",
        "num_envs": num_envs,
        "rollout_len": rollout_len,
        "minibatch_frames": batch_size,
        "epochs": epochs,
        "gradient_steps_per_rollout": epochs * -(-num_envs * rollout_len // batch_size),
        "qp": qp,
        "hidden_size": int(cfg.backbone.hidden_size),
        "mlp_cells": list(cfg.backbone.mlp_cells),
        "frames": frames,
        "seconds": seconds,
        "frames_per_s": frames / seconds,
        "collect_s": collect,
        "update_s": seconds - collect,
        "parameters": sum(p.numel() for p in model.policy.parameters()),
    }


def bench_train(
    tasks: Sequence[str] = ("cruise", "docking"),
    backbones: Sequence[str] = ("gru", "lstm"),
    matched_envs: int = 28,
    minibatch_chunks: int = 28,
    best_envs: int = 512,
    best_minibatch_chunks: int | None = None,
    rollout_len: int | None = None,
    chunk_len: int | None = None,
    burn_in: int | None = None,
    epochs: int = 10,
    warmup: int = 1,
    measure: int = 1,
    sb3_env: str = "both",
    sb3_batches: Sequence[int] | None = None,
    use_sb3: bool = True,
    seed: int = 0,
    hidden_size: int | None = None,
    mlp_cells: Sequence[int] | None = None,
) -> dict:
    """Ours (matched and best) and SB3 (per `sb3_env`), with the ratios.

    Args:
        tasks, backbones: what to train (ours: each backbone; SB3: its LSTM).
        matched_envs, minibatch_chunks: the matched setting (SB3's env count and batch).
        best_envs, best_minibatch_chunks: our best setting (`None`: as many minibatches
            per epoch as the matched setting).
        rollout_len, chunk_len, burn_in: `algo.*` overrides (`None`: the config's).
        epochs: passes per rollout, both sides.
        warmup, measure: iterations before and inside the timed window.
        sb3_env: `"loop" | "batched" | "both"` (see the module doc).
        sb3_batches: SB3 minibatch sizes (frames) to try; the fastest is SB3's best
            (default: the matched batch only).
        use_sb3: `False` times ours only (no ratios).
        seed: run seed.
        hidden_size, mlp_cells: network sizes for both sides (`None`: the config's,
            per-task presets included).

    Returns:
        `{"settings", "sb3", "results": [rows], "ratios": [per task and backbone]}`.
    """
    if sb3_env not in SB3_ENVS:
        raise ValueError(f"unknown --sb3-env {sb3_env!r}; valid choices: {list(SB3_ENVS)}")
    status = sb3_status() if use_sb3 else {"available": False, "reason": "--no-sb3"}
    if use_sb3 and not status["available"]:
        raise SystemExit(
            f"bench train: the SB3 reference is not installed ({status['reason']}); "
            "pass --no-sb3 to time ours only"
        )
    net = []
    if hidden_size is not None:
        net.append(f"backbone.hidden_size={int(hidden_size)}")
    if mlp_cells is not None:
        net.append(f"backbone.mlp_cells=[{','.join(str(int(c)) for c in mlp_cells)}]")
    rows, ratios = [], []
    for task in tasks:
        algo = compose_cfg(task).algo
        T, L = int(rollout_len or algo.rollout_len), int(chunk_len or algo.chunk_len)
        per_epoch = max(1, matched_envs * T // L // minibatch_chunks)
        best_mb = best_minibatch_chunks or max(1, best_envs * T // L // per_epoch)
        common = dict(
            rollout_len=rollout_len,
            chunk_len=chunk_len,
            burn_in=burn_in,
            epochs=epochs,
            warmup=warmup,
            measure=measure,
            seed=seed,
            overrides=net,
        )
        ours = {}
        for bb in backbones:
            for setting, n, mb in (
                ("matched", matched_envs, minibatch_chunks),
                ("best", best_envs, best_mb),
            ):
                row = {"setting": setting, **run_ours(task, bb, n, mb, **common)}
                rows.append(row)
                ours[bb, setting] = row["frames_per_s"]
        if not status["available"]:
            continue
        kinds = ("loop", "batched") if sb3_env == "both" else (sb3_env,)
        batches = list(sb3_batches or [minibatch_chunks * L])
        sb3_fps = {}
        for kind in kinds:
            for bs in batches:
                row = run_sb3(
                    task, matched_envs, T, bs, epochs, warmup, measure, kind, seed, overrides=net
                )
                row["setting"] = "matched" if bs == minibatch_chunks * L else "sweep"
                rows.append(row)
                sb3_fps.setdefault(kind, {})[bs] = row["frames_per_s"]
        for bb in backbones:
            for kind in kinds:
                matched = sb3_fps[kind].get(minibatch_chunks * L)
                best = max(sb3_fps[kind].values())
                ratios.append(
                    {
                        "task": task,
                        "backbone": bb,
                        "sb3_env": kind,
                        "ours_matched_fps": ours[bb, "matched"],
                        "ours_best_fps": ours[bb, "best"],
                        "sb3_matched_fps": matched,
                        "sb3_best_fps": best,
                        "ratio_matched": None if matched is None else ours[bb, "matched"] / matched,
                        "ratio_best": ours[bb, "best"] / best,
                    }
                )
    settings = {
        "tasks": list(tasks),
        "backbones": list(backbones),
        "matched_envs": matched_envs,
        "minibatch_chunks": minibatch_chunks,
        "best_envs": best_envs,
        "best_minibatch_chunks": best_minibatch_chunks,
        "rollout_len": rollout_len,
        "chunk_len": chunk_len,
        "burn_in": burn_in,
        "epochs": epochs,
        "warmup": warmup,
        "measure": measure,
        "sb3_env": sb3_env,
        "sb3_batches": sb3_batches,
        "hidden_size": hidden_size,
        "mlp_cells": None if mlp_cells is None else list(mlp_cells),
        "target_kl": "off (both sides run every epoch)",
        "threads": torch.get_num_threads(),
    }
    return {
        "settings": settings,
        "sb3": status,
        "results": rows,
        "ratios": ratios,
        "goal": _goal(ratios),
    }


def _goal(ratios: list[dict], target: float = 10.0) -> dict:
    """Training goal: `ratio_best >= target` against the reference-shaped SB3 (loop)."""
    ref = [r for r in ratios if r["sb3_env"] == "loop"] or ratios
    return {
        "target_ratio_best": target,
        "against": ref[0]["sb3_env"] if ref else None,
        "met": {f"{r['task']}/{r['backbone']}": r["ratio_best"] >= target for r in ref},
    }


def run(args) -> dict:
    """`bench train` from parsed arguments (with the update's GEMM floor unless `--no-floor`)."""
    from safe_metarl.bench.floor import VARIANTS

    bad = sorted(set(v for v in args.variants if v) - set(VARIANTS))
    if bad:  # before any timing: a typo must not cost the SB3 runs
        raise SystemExit(f"bench train: unknown --variants {bad}; valid choices: {list(VARIANTS)}")
    if args.floor_only and args.no_floor:
        raise SystemExit("bench train: --floor-only and --no-floor exclude each other")
    res = {"settings": {}, "sb3": {}, "results": [], "ratios": [], "goal": {}}
    if not args.floor_only:
        res = bench_train(
            tasks=args.tasks,
            backbones=args.backbones,
            matched_envs=args.matched_envs,
            minibatch_chunks=args.minibatch_chunks,
            best_envs=args.best_envs,
            best_minibatch_chunks=args.best_minibatch_chunks,
            rollout_len=args.rollout_len,
            chunk_len=args.chunk_len,
            burn_in=args.burn_in,
            epochs=args.epochs,
            warmup=args.warmup,
            measure=args.measure,
            sb3_env=args.sb3_env,
            sb3_batches=args.sb3_batches,
            use_sb3=not args.no_sb3,
            seed=args.seed,
            hidden_size=args.hidden_size,
            mlp_cells=args.mlp_cells,
        )
    if not args.no_floor:
        from safe_metarl.bench.floor import bench_floor

        algo = [
            f"algo.{k}={v}"
            for k, v in (
                ("rollout_len", args.rollout_len),
                ("chunk_len", args.chunk_len),
                ("burn_in", args.burn_in),
                ("epochs", args.floor_epochs),
            )
            if v is not None
        ]
        res["floor"] = bench_floor(
            task=args.floor_task or args.tasks[0],
            backbones=args.floor_backbones,
            num_envs=args.floor_envs,
            reps=args.floor_reps,
            overrides=algo,
            variants=[v for v in args.variants if v],
        )
    return res
