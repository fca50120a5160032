"""Evaluation on a task's fixed bank of cases: ``python -m safe_metarl.evaluate``.

Usage::

    python -m safe_metarl.evaluate run_dir=outputs/ppo/gru/cruise/seed0   # a trained run
    python -m safe_metarl.evaluate task=cruise policy=fixed               # the fixed-gain ICCBF

The bank (initial states and hidden parameters of ``eval.episodes`` cases) is generated
from ``eval.bank_seed`` and is the same for every policy. Policies run deterministically
(PPO: the TanhNormal's ``tanh(loc)``). Results go to ``eval.json`` in the run directory (or
``outputs/eval/<policy>/<task>`` for the fixed baseline).
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from safe_metarl import keys
from safe_metarl.algos.common import (
    base_env_of,
    fixed_gain_action,
    make_base_env,
    make_env,
    make_models,
    write_json,
)
from safe_metarl.metrics import episode_metrics, summarize
from safe_metarl.progress import progress_bar


class FixedGainPolicy(TensorDictModuleBase):
    """Writes the same action (a fixed set of ICCBF gains) for every env at every step."""

    def __init__(self, action: torch.Tensor):
        super().__init__()
        self.in_keys = [keys.OBS]
        self.out_keys = [keys.ACTION]
        self.register_buffer("action", action)

    def forward(self, td):
        td.set(keys.ACTION, self.action.expand(*td.batch_size, -1).clone())
        return td


def fixed_policy(cfg) -> FixedGainPolicy:
    """The fixed-gain baseline of ``task.fixed_gains``."""
    return FixedGainPolicy(fixed_gain_action(cfg))


@torch.no_grad()
def run_bank(cfg, policy: TensorDictModuleBase, progress: bool = True, deterministic: bool = True):
    """Run ``policy`` on the task's bank; returns ``(summary, per_episode, rollout)``.

    ``deterministic=False`` samples from the policy (as during training) instead of using
    its deterministic action.
    """
    n, seed = int(cfg.eval.episodes), int(cfg.eval.bank_seed)
    bank = make_base_env(cfg.task, 1, seed).make_bank(n, seed)
    modules = () if isinstance(policy, FixedGainPolicy) else (policy,)  # primers for its state
    env = make_env(cfg, n, seed + 1, bank=bank, modules=modules)
    base = base_env_of(env)
    horizon = base.settings.horizon
    steps = []
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with set_exploration_type(mode):
        td = env.reset()
        done = torch.zeros(n, dtype=torch.bool)
        for _ in progress_bar(range(horizon), desc=f"eval {cfg.task.name}", enabled=progress):
            td = policy(td)
            td = env.step(td)
            steps.append(
                td.exclude(*[k for k in td.keys() if str(k).startswith(("actor_", "critic_", "_"))])
            )
            done |= td.get(("next", keys.DONE)).reshape(n)
            if bool(done.all()):
                break
            td = step_mdp(td)
    rollout = torch.stack(steps, dim=1)
    per = episode_metrics(rollout, base.settings.dt, mass_normalised=base.fuel_as_delta_v)
    completion = base.completion(rollout)
    if completion is not None:
        per["completion"] = completion
    summary = summarize(per)
    for name, values in base.episode_extras(rollout).items():
        # scenario metrics (docking: time of flight, angle error) over episodes where defined
        v = values.double()
        ok = torch.isfinite(v)
        summary[f"{name}_mean"] = float(v[ok].mean()) if ok.any() else None
        summary[f"{name}_defined"] = int(ok.sum())
    summary.update(
        {
            "task": cfg.task.name,
            "bank_seed": seed,
            "fuel_unit": base.fuel_unit,
            "margin": str(cfg.filter.margin),
            "qp": str(cfg.filter.qp),
        }
    )
    return summary, per, rollout


def format_row(summary: dict) -> str:
    """One human-readable line: fuel mean ± std [Q1, Q2, Q3], safe %, completion %."""
    comp = summary.get("completion_rate")
    comp_s = "--" if comp is None else f"{100 * comp:.1f}%"
    return (
        f"{summary.get('task')} {summary.get('algo', '')}+{summary.get('backbone', '')}: "
        f"fuel {summary['fuel_mean']:.3f} ± {summary['fuel_std']:.3f} {summary['fuel_unit']} "
        f"[{summary['fuel_q1']:.3f}, {summary['fuel_q2']:.3f}, {summary['fuel_q3']:.3f}]  "
        f"safe {100 * summary['safe_rate']:.1f}%  completion {comp_s}  "
        f"QP failures {100 * summary['qp_failure_rate']:.1f}%  ({summary['episodes']} cases)"
    )


def load_run(run_dir: Path):
    """``(cfg, actor)`` of a finished or checkpointed training run."""
    cfg_path, ckpt_path = run_dir / "config.yaml", run_dir / "checkpoint.pt"
    for p in (cfg_path, ckpt_path):
        if not p.exists():
            raise FileNotFoundError(f"{p} not found: is {run_dir} a training run directory?")
    cfg = OmegaConf.load(cfg_path)
    actor, _ = make_models(cfg)
    sd = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    actor.load_state_dict(sd["algo"]["actor"])
    return cfg, actor.eval()


def evaluate(cfg: DictConfig) -> dict:
    """The ``evaluate`` entry point's body (Hydra-free: pass any composed config)."""
    policy_kind = str(cfg.get("policy", "learned"))
    if cfg.get("run_dir_in"):
        run_dir = Path(str(cfg.run_dir_in))
        run_cfg, actor = load_run(run_dir)
        for k in ("episodes", "bank_seed"):  # the caller's bank settings win
            run_cfg.eval[k] = cfg.eval[k]
        summary, _, _ = run_bank(run_cfg, actor, progress=cfg.get("progress", True))
        summary.update({"algo": run_cfg.algo.name, "backbone": run_cfg.backbone.name})
        out = run_dir / "eval.json"
    elif policy_kind == "fixed":
        summary, _, _ = run_bank(cfg, fixed_policy(cfg), progress=cfg.get("progress", True))
        summary.update(
            {
                "algo": "fixed",
                "backbone": "none",
                "gains": OmegaConf.to_container(cfg.task.fixed_gains),
            }
        )
        out = Path(str(cfg.output_dir)) / "eval.json"
    else:
        raise ValueError("nothing to evaluate: give run_dir=DIR (a training run) or policy=fixed")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, summary)
    print(format_row(summary))
    print(f"wrote {out}")
    return summary


@hydra.main(version_base=None, config_path="conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    evaluate(cfg)


if __name__ == "__main__":
    # `run_dir=DIR` reads nicer than Hydra's own keys; map it before Hydra parses argv
    sys.argv = [
        a.replace("run_dir=", "run_dir_in=", 1) if a.startswith("run_dir=") else a for a in sys.argv
    ]
    main()
