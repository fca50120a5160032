"""Evaluation on a task's fixed bank of cases: `python -m safe_metarl.evaluate`.

Usage:

```
python -m safe_metarl.evaluate run_dir=outputs/ppo/gru/cruise/seed0   # a trained run
python -m safe_metarl.evaluate run_dir=DIR eval.bank_seed=S out_dir=DIR2  # another bank, eval.json in DIR2
python -m safe_metarl.evaluate task=cruise policy=fixed               # the fixed-gain ICCBF
python -m safe_metarl.evaluate task=docking policy=fixed save_trajectories=true
```

The bank (initial states and hidden parameters of `eval.episodes` cases) is generated
from `eval.bank_seed` and is the same for every policy. Policies run deterministically
(PPO: the TanhNormal's `tanh(loc)`). Results go to `eval.json` in the run directory (or
`outputs/eval/<policy>/<task>` for the fixed baseline). With `save_trajectories=true`
the rollout is also written, next to `eval.json`, as `trajectories.npz` (see
[`trajectory_arrays`][safe_metarl.evaluation.npz.trajectory_arrays] for its arrays), which `python -m safe_metarl.report` plots.
The bank run and the paired comparison are `safe_metarl.evaluation`'s, shared with `train`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from safe_metarl.algos.common import (
    make_base_env,
    make_models,
    without_prior,
    write_json,
)
from safe_metarl.envs.registry import get_task, load_task_module
from safe_metarl.evaluation.episodes import FILE as EPISODES_FILE
from safe_metarl.evaluation.episodes import save_episodes
from safe_metarl.evaluation.npz import save_trajectories, trajectory_arrays
from safe_metarl.evaluation.paired import format_paired, paired_vs_fixed
from safe_metarl.evaluation.rollout import fixed_policy, format_row, load_bank, run_bank
from safe_metarl.runtime import configure_process
from safe_metarl.validate import ConfigError, check_config, exits_on_config_error


def load_run(run_dir: Path):
    """`(cfg, actor)` of a finished or checkpointed training run."""
    cfg_path, ckpt_path = run_dir / "config.yaml", run_dir / "checkpoint.pt"
    for p in (cfg_path, ckpt_path):
        if not p.exists():
            raise FileNotFoundError(f"{p} not found: is {run_dir} a training run directory?")
    cfg = OmegaConf.load(cfg_path)
    load_task_module(cfg.task.get("module"))  # a task registered outside the package
    actor, _ = make_models(cfg)
    sd = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    actor.load_state_dict(sd["algo"]["actor"])
    return cfg, actor.eval()


def evaluate(cfg: DictConfig) -> dict:
    """The `evaluate` entry point's body (Hydra-free: pass any composed config).

    Writes `eval.json`, `eval_episodes.npz` (each case's results) and, with
    `save_trajectories`, `trajectories.npz` beside it.
    """
    load_task_module(cfg.task.get("module"))
    check_config(cfg, training=False)
    print(configure_process(cfg), file=sys.stderr)
    policy_kind = str(cfg.get("policy", "learned"))
    if cfg.get("run_dir_in"):
        run_dir = Path(str(cfg.run_dir_in))
        run_cfg, actor = load_run(run_dir)
        dest = Path(str(cfg.out_dir)) if cfg.get("out_dir") else run_dir
        dest.mkdir(parents=True, exist_ok=True)
        for k in ("episodes", "bank_seed", "bank_file"):  # the caller's bank settings win
            run_cfg.eval[k] = cfg.eval.get(k)
        if cfg.eval.get("fixed_cache"):  # and a cache the caller names
            run_cfg.eval.fixed_cache = cfg.eval.fixed_cache
        summary, per, rollout = run_bank(run_cfg, actor, progress=cfg.get("progress", True),
                                         partial=dest / "eval.partial.pt")  # fmt: skip
        summary.update({"algo": run_cfg.algo.name, "backbone": run_cfg.backbone.name})
        if cfg.eval.get("compare_fixed", True):
            summary.update(paired_vs_fixed(run_cfg, per, partial=dest / "fixed.partial.pt"))
        out = dest / "eval.json"
        task_cfg = run_cfg.task
    elif policy_kind == "fixed":
        cfg = without_prior(cfg)  # the fixed gains are the paper's filter, with no prior
        summary, per, rollout = run_bank(
            cfg,
            fixed_policy(cfg),
            progress=cfg.get("progress", True),
            partial=Path(str(cfg.output_dir)) / "eval.partial.pt",
        )
        summary.update(
            {
                "algo": "fixed",
                "backbone": "none",
                "gains": OmegaConf.to_container(cfg.task.fixed_gains),
            }
        )
        out = Path(str(cfg.output_dir)) / "eval.json"
        task_cfg = cfg.task
    else:
        raise ConfigError(  # check_config reports it first; kept for callers that skip it
            f"policy={policy_kind!r}: nothing to evaluate; give run_dir=DIR (a training run) or "
            f"policy=fixed"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, summary)
    src = run_cfg if cfg.get("run_dir_in") else cfg
    meta = {"task": str(task_cfg.name), "algo": summary["algo"], "backbone": summary["backbone"],
            "run_dir": str(cfg.get("run_dir_in") or "")}  # fmt: skip
    save_episodes(out.parent / EPISODES_FILE, per, load_bank(src), meta)
    print(format_row(summary))
    if "vs_fixed_fuel_diff_mean" in summary:
        print(format_paired(summary))
    print(f"wrote {out}")
    if cfg.eval.get("save_bank", False):
        bank_path = out.parent / "bank.npz"
        load_bank(src).save(bank_path, task=str(task_cfg.name))
        print(f"wrote {bank_path} (reuse it with eval.bank_file={bank_path})")
    if cfg.get("save_trajectories", False):
        base = make_base_env(task_cfg, 1, 0)  # the task's system and settings, for metadata
        spec = get_task(str(task_cfg.name))
        arrays = trajectory_arrays(rollout, base, spec, per_episode=per)
        path = out.parent / "trajectories.npz"
        save_trajectories(path, arrays)
        print(f"wrote {path}")
    return summary


@hydra.main(version_base=None, config_path="conf", config_name="evaluate")
@exits_on_config_error
def main(cfg: DictConfig) -> None:
    evaluate(cfg)


if __name__ == "__main__":
    # `run_dir=DIR` reads nicer than Hydra's own keys; map it before Hydra parses argv
    sys.argv = [
        a.replace("run_dir=", "run_dir_in=", 1) if a.startswith("run_dir=") else a for a in sys.argv
    ]
    main()
