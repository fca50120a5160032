"""Collecting `eval.json` files into the cases of the table (a case: one task, algorithm
and backbone; its records: one per seed).

Task names, labels and their order come from the task registry
([`safe_metarl.envs.registry`][safe_metarl.envs.registry]); an `eval.json` of a task
registered outside the package names its module (`task_module`), imported here so that
its entry is found.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from safe_metarl.envs.registry import TaskSpec, find_task, task_names
from safe_metarl.modules.registry import backbone_display

ALGO_LABELS = {"ppo": "PPO", "sac": "SAC"}
FIXED = "fixed"
FIXED_LABEL = "Fixed ICCBF"
#: keys every eval.json must have
REQUIRED = ("task", "algo", "backbone", "fuel_mean", "fuel_std", "fuel_q1", "fuel_q2", "fuel_q3")
REQUIRED_RATES = ("safe_rate",)


def task_spec(task: str) -> TaskSpec | None:
    """The registry entry of `task` (`None`: not registered, e.g. a task of another
    checkout; the report then shows its name and the generic panels)."""
    return find_task(task)


def task_label(task: str) -> str:
    """The table's row-group label of `task` (its registry entry's, else the name)."""
    spec = task_spec(task)
    return task if spec is None else spec.label


@dataclass
class EvalRecord:
    """One `eval.json`: a seed of a case.

    Attributes:
        path: the `eval.json` file.
        summary: its contents.
        seed: the training seed (`config.yaml`'s `seed`, else `seed<k>` in the
            directory name); `None` for the fixed baseline or when unknown.
    """

    path: Path
    summary: dict
    seed: int | None = None

    @property
    def task(self) -> str:
        return str(self.summary["task"])

    @property
    def algo(self) -> str:
        return str(self.summary["algo"])

    @property
    def backbone(self) -> str:
        return str(self.summary["backbone"])

    @property
    def trajectories(self) -> Path | None:
        """`trajectories.npz` beside the `eval.json`, if it was written."""
        p = self.path.parent / "trajectories.npz"
        return p if p.is_file() else None


def _seed_of(run_dir: Path) -> int | None:
    cfg = run_dir / "config.yaml"
    if cfg.is_file():
        from omegaconf import OmegaConf

        seed = OmegaConf.load(cfg).get("seed")
        if seed is not None:
            return int(seed)
    m = re.fullmatch(r"seed(\d+)", run_dir.name)
    return int(m.group(1)) if m else None


def load_record(path: Path) -> EvalRecord:
    """Read one `eval.json`; errors name the file and what is wrong with it."""
    try:
        summary = json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(summary, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(summary).__name__}")
    missing = [k for k in (*REQUIRED, *REQUIRED_RATES) if k not in summary]
    if missing:
        raise ValueError(f"{path}: missing keys {missing} (is it an evaluate eval.json?)")
    seed = None if summary["algo"] == FIXED else _seed_of(Path(path).parent)
    if summary.get("task_module"):  # registers a task defined outside the package
        find_task(str(summary["task"]), str(summary["task_module"]))
    return EvalRecord(Path(path), summary, seed)


def collect(dirs: Sequence[str | Path]) -> list[EvalRecord]:
    """Every `eval.json` under `dirs` (recursively; a directory may also be the file).

    Raises:
        FileNotFoundError: a directory does not exist, or none holds an `eval.json`.
        ValueError: an `eval.json` is malformed, or two files claim the same task,
            algorithm, backbone and seed.
    """
    if not dirs:
        raise ValueError("give at least one directory to search for eval.json")
    found: dict[Path, EvalRecord] = {}
    searched = []
    for d in map(Path, dirs):
        if not d.exists():
            raise FileNotFoundError(f"{d} does not exist")
        paths = [d] if d.is_file() else sorted(d.rglob("eval.json"))
        searched.append(str(d / "**" / "eval.json") if d.is_dir() else str(d))
        for p in paths:
            found.setdefault(p.resolve(), load_record(p))  # the same file given twice: once
    if not found:
        raise FileNotFoundError(
            "no eval.json found; searched " + ", ".join(searched) + " (run "
            "`python -m safe_metarl.evaluate` first, or point at the run directories)"
        )
    records = sorted(found.values(), key=lambda r: str(r.path))
    seen: dict[tuple, Path] = {}
    for r in records:
        k = (r.task, r.algo, r.backbone, r.seed)
        if k in seen:
            raise ValueError(
                f"two evaluations of task={r.task} algo={r.algo} backbone={r.backbone} "
                f"seed={r.seed}: {seen[k]} and {r.path}; pass directories that hold each once"
            )
        seen[k] = r.path
    return records


def _order(key: str, known: Sequence[str]) -> tuple[int, str]:
    return (known.index(key) if key in known else len(known), key)


@dataclass
class Case:
    """The evaluations of one task, algorithm and backbone (one per seed): a table row."""

    task: str
    algo: str
    backbone: str
    records: list[EvalRecord] = field(default_factory=list)

    @property
    def label(self) -> str:
        """`"Mamba2+PPO"`, or `"Fixed ICCBF"` for the baseline."""
        if self.algo == FIXED:
            return FIXED_LABEL
        b = backbone_display(self.backbone)[1]
        return f"{b}+{ALGO_LABELS.get(self.algo, self.algo.upper())}"

    @property
    def n_seeds(self) -> int:
        return len(self.records)

    def values(self, key: str) -> np.ndarray:
        """`(n_seeds,)` float: `key` of every seed (NaN where missing or null)."""
        vals = [r.summary.get(key) for r in self.records]
        return np.array([np.nan if v is None else float(v) for v in vals], dtype=np.float64)

    def stat(self, key: str, spread_key: str | None = None) -> tuple[float, float | None]:
        """`(value, spread)` of a metric as the table shows it.

        One seed: its value and, if given, `spread_key` (fuel's std over episodes).
        Several seeds: the mean across seeds and their sample std (`ddof=1`). The value
        is NaN where no seed reports the metric.
        """
        v = self.values(key)
        ok = v[np.isfinite(v)]
        if ok.size == 0:
            return math.nan, None
        if self.n_seeds == 1:
            spread = None if spread_key is None else self.values(spread_key)[0]
            return float(ok[0]), (None if spread is None or not np.isfinite(spread) else spread)
        return float(ok.mean()), (float(ok.std(ddof=1)) if ok.size > 1 else None)

    @property
    def trajectory_record(self) -> EvalRecord | None:
        """The record of the lowest seed that saved trajectories (`None`: no seed did)."""
        with_traj = [r for r in self.records if r.trajectories is not None]
        return min(with_traj, key=lambda r: -1 if r.seed is None else r.seed, default=None)


def group(records: Iterable[EvalRecord]) -> dict[str, list[Case]]:
    """`{task: [Case, ...]}`: tasks in the paper's order, then the fixed baseline and the
    cases by backbone (LSTM, GRU, Mamba2, MLP) and algorithm (PPO, SAC), seeds ascending."""
    cases: dict[tuple, Case] = {}
    for r in records:
        k = (r.task, r.algo, r.backbone)
        cases.setdefault(k, Case(*k)).records.append(r)
    for c in cases.values():
        c.records.sort(key=lambda r: -1 if r.seed is None else r.seed)
    out: dict[str, list[Case]] = {}
    for task in sorted({k[0] for k in cases}, key=lambda t: _order(t, task_names())):
        rows = [c for k, c in cases.items() if k[0] == task]
        rows.sort(
            key=lambda c: (
                c.algo != FIXED,
                backbone_display(c.backbone)[0],
                _order(c.algo, list(ALGO_LABELS)),
            )
        )
        out[task] = rows
    return out


def bank_notes(groups: dict[str, list[Case]]) -> list[str]:
    """Warnings for tasks whose cases were not all evaluated on the same bank."""
    notes = []
    for task, cases in groups.items():
        banks = {
            (r.summary.get("bank_seed"), r.summary.get("episodes"))
            for c in cases
            for r in c.records
        }
        if len(banks) > 1:
            desc = ", ".join(f"bank_seed={b} episodes={n}" for b, n in sorted(banks, key=str))
            notes.append(f"note: {task} mixes evaluation banks ({desc}); rows are not comparable")
    return notes
