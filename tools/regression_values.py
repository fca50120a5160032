"""Record the numbers a structural change must not move (`tests/test_regression.py`).

Runs the entry points as a user does (subprocesses of `python -m safe_metarl.evaluate` and
`python -m safe_metarl.train`), so the values survive any refactor of the package's insides,
and writes their `eval.json` files (less wall-clock fields) into
`tests/data/regression/<profile>.json`:

- `quick`: the fixed gains of every task on 8 bank cases, 30 steps (the default suite);
- `full`: the fixed gains of every task on a 50-case bank, full episodes (slow);
- `train`: `make train`'s run (cruise, PPO + GRU, its default budget) and its `eval.json` (slow).

Usage: `python tools/regression_values.py quick full train` (from the repository root). Run it
on the commit whose numbers are the reference; the test then recomputes and compares.
`--tasks T1,T2` re-records those tasks' entries only, the others kept as they are: for a
deliberate change to one task's definition (session 18: inspection's `theta_range`, which
moves its fixed gains by the float32 action's rounding), never to hide a refactor's drift.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "data" / "regression"
TASKS = ("cruise", "docking", "docking_adversarial", "inspection", "inspection_adversarial")
#: fields that measure the machine rather than the maths
VOLATILE = ("train_seconds", "wall_seconds", "fps")

PROFILES = {
    "quick": {"episodes": 8, "extra": ["task.settings.horizon=30"]},
    "full": {"episodes": 50, "extra": []},
}


def _clean(d: dict) -> dict:
    return {k: v for k, v in d.items() if not any(s in k for s in VOLATILE)}


def fixed_gain_eval(task: str, episodes: int, extra: list[str], out_dir: Path) -> dict:
    """`eval.json` of `python -m safe_metarl.evaluate task=T policy=fixed` on `episodes` cases."""
    cmd = [
        sys.executable,
        "-m",
        "safe_metarl.evaluate",
        f"task={task}",
        "policy=fixed",
        f"eval.episodes={episodes}",
        "progress=false",
        f"hydra.run.dir={out_dir}",
        *extra,
    ]
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True, text=True)
    return _clean(json.loads((out_dir / "eval.json").read_text()))


def train_eval(out_dir: Path) -> dict:
    """`eval.json` of `make train`'s run (`python -m safe_metarl.train` with the defaults)."""
    cmd = [sys.executable, "-m", "safe_metarl.train", "progress=false", f"hydra.run.dir={out_dir}"]
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True, text=True)
    return _clean(json.loads((out_dir / "eval.json").read_text()))


def profile_values(profile: str, tasks: tuple[str, ...] = TASKS) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        if profile == "train":
            return {"cruise": train_eval(Path(tmp) / "train")}
        spec = PROFILES[profile]
        return {
            t: fixed_gain_eval(t, spec["episodes"], spec["extra"], Path(tmp) / t) for t in tasks
        }


def main(argv: list[str]) -> None:
    valid = (*PROFILES, "train")
    tasks = TASKS
    if "--tasks" in argv:
        i = argv.index("--tasks")
        if i + 1 >= len(argv):
            raise SystemExit(f"--tasks needs a comma-separated list of {list(TASKS)}")
        tasks = tuple(t for t in argv[i + 1].split(",") if t)
        argv = argv[:i] + argv[i + 2 :]
        if not tasks or set(tasks) - set(TASKS) or "train" in argv:
            raise SystemExit(f"--tasks takes some of {list(TASKS)}, with the fixed-gain profiles")
    bad = [p for p in argv if p not in valid]
    if not argv or bad:
        raise SystemExit(
            f"usage: regression_values.py PROFILE... [--tasks T1,T2]; profiles: {list(valid)}"
        )
    OUT.mkdir(parents=True, exist_ok=True)
    for p in argv:
        path = OUT / f"{p}.json"
        values = json.loads(path.read_text()) if tasks != TASKS and path.exists() else {}
        values.update(profile_values(p, tasks))
        path.write_text(json.dumps(values, indent=1, sort_keys=True) + "\n")
        print(f"wrote {path} ({', '.join(tasks) if tasks != TASKS else 'every task'})")


if __name__ == "__main__":
    main(sys.argv[1:])
