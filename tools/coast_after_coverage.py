"""What an inspection policy spends after it has inspected every point: the trained
policy evaluated on the bank as it is, except that once all surface points are inspected
its action is replaced by a rule (`--then`):

* `coast` (default): the nominal thrust is zero, the ICCBF gains stay the policy's (the
  filter still thrusts where a barrier needs it);
* `fixed`: the task's fixed-gain action (the fixed gains, zero nominal thrust): the
  learned policy until the coverage is complete, the fixed ICCBF after it.

    python tools/coast_after_coverage.py results/study/ppo/mlp/inspection/seed0 \\
        --out results/probes/coast_after_coverage/ppo_mlp_seed0
    python tools/coast_after_coverage.py results/study/ppo/mlp/inspection/seed0 --then fixed \\
        --out results/probes/coast_after_coverage/ppo_mlp_seed0_then_fixed

The bank, noise stream, filter and horizon are those of the run's evaluation
(`python -m safe_metarl.evaluate run_dir=...`), so the result pairs case by case with
the run's own `eval.json` (`python tools/paired.py OUT RUN_DIR`) and with the fixed
gains (`eval.fixed_cache`, default `results/fixed_cache`). A hand rule on top of a
learned policy, not a learned policy: it measures what the policy's behaviour after the
coverage is complete costs, since the episode runs on to its horizon. Writes `eval.json`
(with `policy_rule`) and `eval_episodes.npz` into `--out`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase

from safe_metarl import keys
from safe_metarl.algos.common import fixed_gain_action, make_base_env, write_json
from safe_metarl.envs.inspection import POINTS_INSPECTED
from safe_metarl.evaluate import load_run
from safe_metarl.evaluation.episodes import FILE as EPISODES_FILE
from safe_metarl.evaluation.episodes import save_episodes
from safe_metarl.evaluation.paired import format_paired, paired_vs_fixed
from safe_metarl.evaluation.rollout import format_row, load_bank, run_bank
from safe_metarl.runtime import configure_process

#: `--then` -> what `eval.json`'s `policy_rule` says
RULES = {
    "coast": "nominal thrust zero once every surface point is inspected",
    "fixed": "the fixed-gain action once every surface point is inspected",
}


class AfterCoverage(TensorDictModuleBase):
    """`policy`, with its action replaced where `points_inspected >= n_points`: by
    `action` (a `(n_a,)` tensor) where given, else with its last `control_dim` entries
    (the nominal thrust fraction, `nominal_control: true`) set to 0."""

    def __init__(self, policy, n_points: int, control_dim: int, action: torch.Tensor | None = None):
        super().__init__()
        if n_points < 1 or control_dim < 1:
            raise ValueError(
                f"need n_points >= 1 and control_dim >= 1, got {n_points}, {control_dim}"
            )
        self.policy, self.n_points, self.control_dim = policy, int(n_points), int(control_dim)
        self.register_buffer("action", None if action is None else torch.as_tensor(action))
        self.in_keys = [*policy.in_keys, POINTS_INSPECTED]
        self.out_keys = list(policy.out_keys)

    def forward(self, td):
        td = self.policy(td)
        action = td.get(keys.ACTION)
        full = td.get(POINTS_INSPECTED).reshape(action.shape[:-1]) >= self.n_points
        if self.action is not None:
            if self.action.shape != action.shape[-1:]:
                raise ValueError(f"the replacement action has shape {tuple(self.action.shape)}, "
                                 f"the policy's {tuple(action.shape[-1:])}")  # fmt: skip
            after = self.action.to(action).expand_as(action)
        else:
            after = action.clone()
            after[..., -self.control_dim :] = 0.0
        td.set(keys.ACTION, torch.where(full.unsqueeze(-1), after, action))
        return td


def after_coverage(run_cfg, actor, then: str = "coast") -> AfterCoverage:
    """The run's actor with the rule `then` (`RULES`), checked against the run's task."""
    if then not in RULES:
        raise ValueError(f"unknown rule {then!r}; valid choices: {', '.join(RULES)}")
    task = run_cfg.task
    base = make_base_env(task, 1, 0)
    if POINTS_INSPECTED not in base.observation_spec.keys():
        raise ValueError(f"task {task.name!r} has no surface points: the rule is for inspection")
    if not task.get("nominal_control", False):
        raise ValueError(
            f"task {task.name!r} has no nominal thrust in its action (nominal_control)"
        )
    if task.get("prior") is not None:
        raise ValueError(
            f"{task.name!r} runs with a prior (its action is a residual): not supported"
        )
    action = fixed_gain_action(run_cfg) if then == "fixed" else None
    return AfterCoverage(actor, int(base.settings.n_points), int(base.system.control_dim), action)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path, help="a trained inspection run")
    p.add_argument("--out", type=Path, required=True, help="where eval.json goes")
    p.add_argument(
        "--episodes", type=int, default=None, help="the bank's first cases (default: the run's)"
    )
    p.add_argument(
        "--fixed-cache", default="results/fixed_cache", help="'' to rerun the fixed gains"
    )
    p.add_argument("--then", choices=sorted(RULES), default="coast", help="the rule after coverage")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    run_cfg, actor = load_run(args.run_dir)
    if args.episodes is not None:
        if args.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
        run_cfg.eval.episodes = int(args.episodes)
    run_cfg.eval.fixed_cache = args.fixed_cache or None
    run_cfg.threads = 1
    print(configure_process(run_cfg), file=sys.stderr)
    policy = after_coverage(run_cfg, actor, args.then)
    args.out.mkdir(parents=True, exist_ok=True)
    summary, per, _ = run_bank(run_cfg, policy, partial=args.out / "eval.partial.pt")
    summary.update({"algo": run_cfg.algo.name, "backbone": run_cfg.backbone.name,
                    "policy_rule": RULES[args.then], "run_dir": str(args.run_dir)})  # fmt: skip
    summary.update(paired_vs_fixed(run_cfg, per, partial=args.out / "fixed.partial.pt"))
    write_json(args.out / "eval.json", summary)
    meta = {"task": str(run_cfg.task.name), "algo": summary["algo"],
            "backbone": summary["backbone"], "run_dir": str(args.run_dir)}  # fmt: skip
    save_episodes(args.out / EPISODES_FILE, per, load_bank(run_cfg), meta)
    print(format_row(summary))
    print(format_paired(summary))
    print(f"wrote {args.out / 'eval.json'}")
    return summary


if __name__ == "__main__":
    main()
