"""Two evaluations of the same bank, case by case: fuel, completion and safety of A against B.

```
python tools/paired.py results/study/ppo/mamba2/inspection/seed0 results/study/ppo/lstm/inspection/seed0
python tools/paired.py RUN results/fixed_cache/inspection-81a28ed3c8e5e2a686af.pt --json out.json
```

A and B are run or evaluation folders (their `eval_episodes.npz`), such files, or a
fixed-gain cache file (`results/fixed_cache/*.pt`). Their banks must be the same: the
digests of the cases are compared where both files carry one (a cache file does not: its
key covers the bank but cannot be read back, so only the case counts are checked, and the
output says so). Differences are A - B with their paired standard errors; `on cases safe
in both` repeats them where neither run stopped at a failure (an episode that ends in a
failed QP stops spending, which biases the plain fuel difference in its favour).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from safe_metarl.evaluation.episodes import compare, load_episodes


def describe(res: dict, name_a: str, name_b: str) -> str:
    """The comparison as a few lines of text."""
    n = res["cases"]
    lines = [
        f"A = {name_a}",
        f"B = {name_b}",
        f"{n} cases; bank "
        + ("checked (same case digests)" if res["bank_checked"] else "NOT checked (a cache file)"),
        f"safe: both {res['safe_both']}, A only {res['safe_a_only']}, "
        f"B only {res['safe_b_only']}, neither {res['safe_neither']}",
    ]
    for k in ("fuel", "completion"):
        if f"{k}_diff_mean" not in res:
            continue
        line = (
            f"{k}: A {res[f'{k}_a_mean']:.4g}, B {res[f'{k}_b_mean']:.4g}, "
            f"A - B {res[f'{k}_diff_mean']:+.4g} ± {res[f'{k}_diff_se']:.2g} (paired s.e.), "
            f"A lower on {100 * res[f'{k}_a_lower_rate']:.1f} % of cases"
        )
        if res[f"{k}_diff_mean_safe_both"] is not None:
            line += (
                f"; on cases safe in both {res[f'{k}_diff_mean_safe_both']:+.4g} "
                f"± {res[f'{k}_diff_se_safe_both']:.2g}"
            )
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", help="run folder, eval_episodes.npz or fixed-cache .pt")
    ap.add_argument("b", help="the same for the other evaluation")
    ap.add_argument("--json", help="also write the comparison here")
    args = ap.parse_args(argv)
    try:
        res = compare(load_episodes(args.a), load_episodes(args.b))
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    res = {"a": args.a, "b": args.b, **res}
    print(describe(res, args.a, args.b))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    return res


if __name__ == "__main__":
    main()
