"""Which bank cases fail their first policy step: at the fixed gains, at the start an
untrained policy takes (`task.init_at_fixed_gains`), and at other values of one gain.

```
python tools/policy_start.py --task inspection --gain 1=0.955 --gain 1=0.794 --gain 1=0.631 \
    --out results/probes/inspection_edge_start/first_step.json task.theta_range=[1e-4,1.0]
```

Each row runs one env step of the whole bank (noise and the margin on, as the evaluation)
with one action for every case and lists the cases whose step ends the episode (a failed
QP, `h < 0` or the goal). `--gain LEVEL=VALUE` sets the class-K gain `theta_LEVEL` of
every barrier to `VALUE`, the others at the fixed gains. The `policy start` row is an
untrained PPO + MLP policy's deterministic action on each case's first observation (every
backbone starts at the same head bias). Extra arguments are Hydra overrides. Session 18
found inspection's start clipped at the top of `theta_range` with it
([Results](../docs/results.md), "Session 18").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from hydra import compose, initialize_config_module
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_metarl import keys
from safe_metarl.algos.common import fixed_gain_action, make_codec, make_env, make_models
from safe_metarl.evaluation.rollout import load_bank
from safe_metarl.runtime import configure_process


def _row(cfg, bank, name: str, action=None, actor=None) -> dict:
    n = len(bank)
    env = make_env(cfg, n, bank.seed + 1, modules=() if actor is None else (actor,))
    td = env.reset(bank.reset_td()).exclude(keys.INIT_STATE, keys.INIT_PARAMS)
    if actor is not None:
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            td = actor(td)
    else:
        td.set(keys.ACTION, action.expand(n, -1).clone())
    with torch.no_grad():
        td = env.step(td)
    nxt = td.get("next")
    ended = torch.nonzero(nxt.get(keys.DONE).reshape(n)).flatten().tolist()
    failed = torch.nonzero(nxt.get(keys.QP_STATUS).reshape(n) != 0).flatten().tolist()
    thetas, cv, _ = make_codec(cfg.task).decode(td.get(keys.ACTION)[:1])
    gains = [[round(float(g), 6) for g in t[0]] for t in thetas]
    return {"row": name, "gains": gains, "cv": None if cv is None else float(cv[0]),
            "ended": ended, "qp_failed": failed}  # fmt: skip


def start_rows(cfg, gains: list[tuple[int, float]] = ()) -> list[dict]:
    """The rows of the module doc for the composed `cfg` (its bank, `eval.episodes`)."""
    bank = load_bank(cfg)
    fixed = fixed_gain_action(cfg)
    rows = [_row(cfg, bank, "fixed gains", fixed)]
    torch.manual_seed(int(cfg.seed))
    actor, _ = make_models(cfg)
    rows.append(_row(cfg, bank, "policy start", actor=actor))
    codec = make_codec(cfg.task)
    fg = cfg.task.fixed_gains
    for level, value in gains:
        theta = [[float(g) for g in row] for row in fg.theta]
        for row in theta:
            if not 0 <= level < len(row):
                raise SystemExit(f"--gain {level}=...: the barriers have levels 0..{len(row) - 1}")
            row[level] = value
        rows.append(_row(cfg, bank, f"theta_{level} = {value:g}", codec.encode(theta, fg.cv)))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="inspection")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--gain", action="append", default=[], help="LEVEL=VALUE (repeatable)")
    ap.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides")
    args = ap.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"--episodes must be >= 1, got {args.episodes}")
    gains = []
    for g in args.gain:
        level, _, value = g.partition("=")
        try:
            gains.append((int(level), float(value)))
        except ValueError:
            raise SystemExit(f"--gain takes LEVEL=VALUE (e.g. 1=0.794), got {g!r}") from None
    overrides = [f"task={args.task}", "backbone=mlp", "algo=ppo", "filter.margin=da",
                 f"eval.episodes={args.episodes}", "threads=1", *args.overrides]  # fmt: skip
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
    configure_process(cfg)
    rows = start_rows(cfg, gains)
    for r in rows:
        print(f"{r['row']:<22} gains {r['gains'][0]}  first step ends {len(r['ended'])} of "
              f"{args.episodes} ({len(r['qp_failed'])} failed QPs): {r['ended'][:12]}")  # fmt: skip
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        blob = {"task": args.task, "episodes": args.episodes, "overrides": args.overrides,
                "bank_seed": int(cfg.eval.bank_seed), "rows": rows}  # fmt: skip
        args.out.write_text(json.dumps(blob, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
