"""Training entry point: `python -m safe_metarl.train algo=ppo backbone=gru task=cruise`.

With no arguments it trains the embedded default (cruise control, PPO + GRU), then
evaluates the deterministic policy on the task's fixed bank and prints the row. The run
directory (`outputs/<algo>/<backbone>/<task>/seed<seed>`) holds the resolved
`config.yaml`, `checkpoint.pt`, the metrics log (`logs/`) and `eval.json`.

Sweeps: `python -m safe_metarl.train -m algo=ppo backbone=lstm,gru task=cruise seed=0,1`.
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from safe_metarl.algos import get_algo
from safe_metarl.algos.clone import clone_teacher
from safe_metarl.algos.common import (
    base_env_of,
    check_logger_available,
    close_logger,
    constant_metrics,
    eval_metrics,
    log_config,
    log_metrics,
    make_logger,
    model_options,
    step_outcomes,
    write_json,
)
from safe_metarl.algos.loop import collector_state
from safe_metarl.envs.base import SafeControlEnv
from safe_metarl.envs.registry import load_task_module, task_list
from safe_metarl.evaluation.episodes import FILE as EPISODES_FILE
from safe_metarl.evaluation.episodes import save_episodes
from safe_metarl.evaluation.paired import format_paired, paired_vs_fixed
from safe_metarl.evaluation.rollout import format_row, load_bank, periodic_eval, run_bank
from safe_metarl.progress import TrainingProgress, format_duration
from safe_metarl.runtime import configure_process, eval_deferred
from safe_metarl.validate import budget_note, check_config, exits_on_config_error

# `${tasks:}` in sweep files (conf/experiment/): the registered tasks, not a list by hand
OmegaConf.register_new_resolver("tasks", task_list, replace=True)
log = logging.getLogger("safe_metarl.train")


def _rollout_stats(
    data, dt: float, with_margin: bool = True, has_goal: bool = False, qp_failure="terminate"
) -> dict[str, float]:
    """Training statistics of a `(B, T)` rollout (over the episodes that ended in it);
    `with_margin=False` (`filter.margin=none`: zero at every step) leaves the margin out.

    An episode that ended is unsafe if its last step failed the QP or left the safe set
    (`h < 0`); on a goal task (`has_goal`, e.g. docking) the other terminated episodes
    reached the goal (`train/goal_rate`), so termination alone is not a failure. With
    `task.settings.qp_failure="continue"` an episode's failed QPs do not end it:
    `train/safe_rate` then counts `h < 0` only (the reference's "safe"), and
    `safety/qp_failure_step_rate` the failures.
    """
    nxt = data.get("next")
    done = nxt.get("done").squeeze(-1)
    ep_return = nxt.get("episode_reward", None)
    stats = {
        "train/reward_mean": float(nxt.get("reward").mean()),
        "train/episodes": float(done.sum()),
        "safety/qp_failure_step_rate": float((nxt.get("qp_status") != 0).double().mean()),
        "safety/unsafe_step_rate": float((nxt.get("h") < 0).any(-1).double().mean()),
        "safety/b_N_min": float(nxt.get("iccbf").min()),
        "safety/gain_mean": float(nxt.get("gains").mean()),
    }
    margin = nxt.get("margin", None)  # the time-sampled margin nu_k (0 with margin=none)
    if margin is not None and with_margin:
        m = margin[torch.isfinite(margin)]
        if m.numel():
            stats["safety/margin_mean"] = float(m.mean())
            stats["safety/margin_max"] = float(m.max())
    if ep_return is not None and done.any():
        stats["train/return"] = float(ep_return.squeeze(-1)[done].mean())
        failed, unsafe, goal = step_outcomes(nxt, qp_failure)
        bad = unsafe if qp_failure == "continue" else failed | unsafe
        stats["train/safe_rate"] = 1.0 - float(bad[done].double().mean())
        if has_goal:
            stats["train/goal_rate"] = float(goal[done].double().mean())
    stats["train/fuel_per_step"] = float(nxt.get("thrust").norm(dim=-1).mean() * dt)
    return stats


def trim_csv_logs(run_dir: Path, frames: int) -> None:
    """Drop CSV rows logged after `frames` (a killed job re-runs them after resuming)."""
    for f in (run_dir / "logs" / "scalars").rglob("*.csv"):
        rows = [
            r for r in f.read_text().splitlines() if r and int(float(r.split(",")[0])) <= frames
        ]
        f.write_text("".join(r + "\n" for r in rows))


class Preempted(Exception):
    """Raised inside the loop after SIGTERM once the checkpoint is written."""


class PreemptionSignals:
    """SIGTERM / SIGUSR2 become "checkpoint at the next batch, then stop or requeue".

    A signal handler only sets a flag: the checkpoint is written between batches, so it is
    never taken from a half-finished update. Then [`handle`][safe_metarl.train.PreemptionSignals.handle]:

    * plain runs (SIGTERM from Slurm, `kill`, Ctrl-C's cousin): raise `Preempted`,
      which exits with code 143 after the checkpoint; re-running the job resumes;
    * under submitit (Hydra's `submitit_slurm` / `submitit_local` launchers), which
      installs its own handlers before the job starts: USR2 (time-out or preemption,
      `signal_delay_s` before the kill) is passed on to submitit's handler, which
      requeues the job and exits; the requeued job resumes from the checkpoint. submitit
      ignores SIGTERM on purpose (USR2 follows), so a SIGTERM there (`scancel`,
      `scontrol requeue`, preemption) checkpoints and then waits (up to
      `term_wait_s`) for Slurm's SIGKILL or a USR2; a job Slurm requeues then resumes
      from that checkpoint, exactly
      (the checkpoint holds the collector's and the envs' state, see
      `safe_metarl.algos.loop`).

    Handlers are installed only in the main thread (Python's rule); elsewhere nothing is.
    """

    SIGNALS = tuple(s for s in (signal.SIGTERM, getattr(signal, "SIGUSR2", None)) if s)

    def __init__(self, term_wait_s: float = 300.0):
        self.previous: dict = {}
        self.received: list[int] = []
        self.term_wait_s = float(term_wait_s)
        self._install()

    def _install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in self.SIGNALS:
            self.previous[sig] = signal.getsignal(sig)
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum, frame) -> None:
        self.received.append(signum)

    @property
    def pending(self) -> bool:
        return bool(self.received)

    def restore(self) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)
        self.previous = {}

    def handle(self) -> None:
        """Called after the checkpoint: exit, or hand the signal to the launcher's handler."""
        signum = self.received.pop(0)
        prev = self.previous.get(signum)
        if callable(prev):  # a launcher (submitit) asked for this signal: let it act
            self.restore()
            prev(signum, None)  # submitit: requeue + exit on USR2, log-and-ignore on SIGTERM
            self._install()  # still running (the launcher ignored it): listen again
            if signum == signal.SIGTERM:
                self._wait_after_term()
            return
        raise Preempted

    def _wait_after_term(self) -> None:
        """After a SIGTERM under submitit (the checkpoint is written): Slurm's SIGKILL
        follows `KillWait` seconds later (`scancel`, `scontrol requeue`, preemption) or
        a USR2 does (time-out). Wait for it rather than train frames the resumed job would
        discard; go on training if neither comes within `term_wait_s`."""
        deadline = time.monotonic() + self.term_wait_s
        while not self.received and time.monotonic() < deadline:
            time.sleep(0.05)
        if self.received:
            self.handle()


def _ensure_log_output() -> None:
    """Under Hydra the job logging sends our lines to the console and `train.log`; called
    as a function (a test, a notebook) with no logging set up, show them on stdout."""
    if not logging.getLogger().handlers and not log.handlers:
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(handler)
        log.propagate = False
    if log.getEffectiveLevel() > logging.INFO:
        log.setLevel(logging.INFO)


def start_from_teacher(cfg: DictConfig, algo, logger, run_dir: Path) -> dict:
    """Behaviour-clone `algo.clone.teacher` into the fresh policy (`safe_metarl.algos.clone`);
    its metrics go to the logger (step 0) and `clone.json`."""
    c = model_options(cfg).clone
    log.info(f"cloning the teacher {c.teacher} ({c.frames:,} frames, {c.epochs} epochs)")
    metrics = clone_teacher(algo, cfg, log=log.info)
    log_metrics(logger, metrics, 0)
    write_json(run_dir / "clone.json", {"teacher": str(c.teacher), **metrics})
    m = metrics
    log.info(
        f"cloned {c.teacher} in {format_duration(m['clone/seconds'])}: action error "
        f"{m['clone/action_mae']:.3f} (mean |tanh(loc) - teacher|), teacher on its rollouts: "
        f"goal {m.get('clone/teacher_goal_rate', float('nan')):.0%}, QP failures "
        f"{m.get('clone/teacher_qp_failure_rate', float('nan')):.0%} of "
        f"{m['clone/teacher_episodes']:.0f} episodes"
    )
    return metrics


def train(cfg: DictConfig) -> dict:
    """Train one grid cell as configured; returns the evaluation summary (or `{}`)."""
    _ensure_log_output()
    load_task_module(cfg.task.get("module"))  # a task registered outside the package
    for note in check_config(cfg):
        print(note, file=sys.stderr)
    check_logger_available(cfg)  # before anything is written: a missing package says so now
    eval_deferred(0.0)  # a malformed deadline fails now, not after the training
    algo_cls = get_algo(cfg.algo.name)
    log.info(configure_process(cfg))
    torch.manual_seed(int(cfg.seed))
    run_dir = Path(str(cfg.run_dir))
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    log.info(f"{cfg.algo.name}+{cfg.backbone.name} {cfg.task.name} seed {cfg.seed}: {run_dir}")
    algo = algo_cls.from_config(cfg)
    note = budget_note(cfg, algo.total_frames, algo.frames_per_batch)
    if note:
        print(note, file=sys.stderr)
    base = base_env_of(algo.env)
    dt = base.settings.dt
    ckpt_path = run_dir / "checkpoint.pt"
    resumed = bool(cfg.get("resume", True) and ckpt_path.exists())
    elapsed_before = 0.0  # training seconds of the earlier processes of a resumed run
    if resumed:
        sd = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        elapsed_before = float(sd.get("elapsed_s", 0.0))
        algo.load_state_dict(sd["algo"])
        torch.set_rng_state(sd["rng"]["torch"])
        base.rng.set_state(sd["rng"]["env"])
        # the episodes in flight and the random streams, restored once the collector is
        # built: the resumed run continues exactly where the checkpoint was taken
        algo.resume_state = sd.get("runtime")
        trim_csv_logs(run_dir, algo.frames)
        log.info(f"resumed from {ckpt_path} at {algo.frames} frames")
    logger = make_logger(cfg, run_dir)
    log_config(logger, cfg)
    if not resumed and model_options(cfg).clone.teacher:  # a resumed run has it in its weights
        start_from_teacher(cfg, algo, logger, run_dir)
    progress = TrainingProgress(
        total=algo.total_frames,
        initial=algo.frames,
        desc=f"{cfg.algo.name}+{cfg.backbone.name} {cfg.task.name}",
        enabled=bool(cfg.progress),
        interval_s=float(cfg.get("progress_interval_s", 30.0)),
    )
    ckpt_every = int(cfg.get("checkpoint_every_frames", 0) or 0)
    eval_every = int(cfg.eval.get("every_frames", 0) or 0)
    eval_cases = int(cfg.eval.get("periodic_episodes", 32))
    constants = constant_metrics(cfg)
    margin_on = "safety/margin_mean" not in constants
    has_goal = type(base).goal_reached is not SafeControlEnv.goal_reached
    qp_failure = base.settings.qp_failure
    last_ckpt = [0]
    last_eval = [0]
    t0 = time.perf_counter()

    def save_checkpoint():
        collector = getattr(algo, "collector", None)
        state = {
            "algo": algo.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "env": base.rng.get_state()},
            "cfg": OmegaConf.to_container(cfg, resolve=True),
            # between batches only: the collector's carried state and the envs' episodes
            "runtime": None if collector is None else collector_state(collector, algo),
            "elapsed_s": elapsed_before + time.perf_counter() - t0,
        }
        torch.save(state, run_dir / "checkpoint.pt.tmp")
        (run_dir / "checkpoint.pt.tmp").replace(ckpt_path)  # atomic: never a torn checkpoint

    signals = PreemptionSignals()

    def on_batch(algo, data, metrics):
        metrics.update(
            _rollout_stats(
                data, dt, with_margin=margin_on, has_goal=has_goal, qp_failure=qp_failure
            )
        )
        metrics["time/elapsed_s"] = elapsed_before + time.perf_counter() - t0
        for k in constants:
            metrics.pop(k, None)
        if eval_every and algo.frames - last_eval[0] >= eval_every:
            last_eval[0] = algo.frames - algo.frames % eval_every
            if algo.frames < algo.total_frames or not cfg.eval.get("at_end", True):
                t_eval = time.perf_counter()
                metrics.update(eval_metrics(periodic_eval(cfg, algo.actor, eval_cases)))
                metrics["time/eval_s"] = time.perf_counter() - t_eval
        log_metrics(logger, metrics, algo.frames)  # one call: one history row per iteration
        progress.update(algo.frames, metrics)
        if signals.pending or (ckpt_every and algo.frames - last_ckpt[0] >= ckpt_every):
            save_checkpoint()
            last_ckpt[0] = algo.frames
        if signals.pending:
            signals.handle()  # exits (SIGTERM), or hands over to submitit's requeue (USR2)

    last_ckpt[0] = algo.frames
    last_eval[0] = algo.frames - algo.frames % eval_every if eval_every else 0
    try:
        if algo.frames < algo.total_frames:
            algo.train(on_batch)
    except Preempted:
        progress.close()
        close_logger(logger)
        log.info(
            f"stop signal: checkpoint saved at {algo.frames} frames in {run_dir}; re-run to resume"
        )
        raise SystemExit(143) from None
    except SystemExit:  # submitit requeued the job after our checkpoint
        progress.close()
        close_logger(logger)
        log.info(f"requeued: checkpoint saved at {algo.frames} frames in {run_dir}")
        raise
    finally:
        signals.restore()
    progress.close()
    train_seconds = elapsed_before + time.perf_counter() - t0  # all processes of the run
    log.info(
        f"trained {algo.frames:,} frames in {format_duration(train_seconds)}"
        f" ({progress.fps():,.0f} fps)"
    )
    save_checkpoint()
    summary = {}
    deferred = eval_deferred() if cfg.eval.get("at_end", True) else None
    if deferred:
        log.info(f"trained at {algo.frames:,} frames; {deferred}")
    elif cfg.eval.get("at_end", True):
        # resumable: a run stopped during its evaluation continues it when re-run
        summary, per, _ = run_bank(cfg, algo.actor.eval(), progress=bool(cfg.progress),
                                   partial=run_dir / "eval.partial.pt")  # fmt: skip
        if cfg.eval.get("compare_fixed", True):
            summary.update(paired_vs_fixed(cfg, per, partial=run_dir / "fixed.partial.pt"))
        summary.update(
            {
                "algo": cfg.algo.name,
                "backbone": cfg.backbone.name,
                "seed": int(cfg.seed),
                "frames": algo.frames,
                "train_seconds": train_seconds,
            }
        )
        write_json(run_dir / "eval.json", summary)
        meta = {k: summary[k] for k in ("algo", "backbone", "seed", "frames")}
        save_episodes(run_dir / EPISODES_FILE, per, load_bank(cfg),
                      {"task": str(cfg.task.name), **meta})  # fmt: skip
        log_metrics(logger, eval_metrics(summary), algo.frames)
        log.info(format_row(summary))
        if "vs_fixed_fuel_diff_mean" in summary:
            log.info(format_paired(summary))
    close_logger(logger)
    log.info(f"run directory: {run_dir}")
    return summary


@hydra.main(version_base=None, config_path="conf", config_name="config")
@exits_on_config_error
def main(cfg: DictConfig) -> None:
    train(cfg)


if __name__ == "__main__":
    main()
