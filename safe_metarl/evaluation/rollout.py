"""One deterministic run of a policy over a task's bank of cases.

The bank (initial states and hidden parameters of `eval.episodes` cases) is generated
from `eval.bank_seed` and is the same for every policy, or read from `eval.bank_file`.
The environment's noise stream follows the bank (seed `bank_seed + 1`), so a loaded bank
reproduces its evaluation exactly.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from safe_metarl import keys
from safe_metarl.algos.common import base_env_of, fixed_gain_action, make_base_env, make_env
from safe_metarl.algos.loop import env_tensors, load_env_tensors
from safe_metarl.envs.base import SafeControlEnv
from safe_metarl.envs.registry import TaskSpec, get_task
from safe_metarl.evaluation.bank import EvalBank
from safe_metarl.evaluation.digest import bank_digest, bank_key, module_digest, save_atomic
from safe_metarl.evaluation.metrics import episode_metrics, first_episode_mask, summarize
from safe_metarl.progress import progress_bar


class FixedGainPolicy(TensorDictModuleBase):
    """Writes the same action (a fixed set of ICCBF gains) for every env at every step."""

    def __init__(self, action: torch.Tensor):
        super().__init__()
        self.in_keys = [keys.OBS]
        self.out_keys = [keys.ACTION]
        self.register_buffer("action", action)

    def forward(self, td):
        # an (n_a,) action for every env, or a (B, n_a) one per env (the tuning grid)
        td.set(keys.ACTION, self.action.expand(*td.batch_size, -1).clone())
        return td


def fixed_policy(cfg) -> FixedGainPolicy:
    """The fixed-gain baseline of `task.fixed_gains`."""
    return FixedGainPolicy(fixed_gain_action(cfg))


def load_bank(cfg) -> EvalBank:
    """The task's evaluation bank: from `eval.bank_file` if set, else from `bank_seed`.

    A bank file (written by `EvalBank.save`, e.g. with `eval.save_bank=true`) must
    belong to the task and hold `eval.episodes` cases.
    """
    n, seed = int(cfg.eval.episodes), int(cfg.eval.bank_seed)
    path = cfg.eval.get("bank_file")
    if not path:
        return EvalBank.draw(make_base_env(cfg.task, 1, seed), n, seed)
    if not Path(str(path)).exists():
        raise FileNotFoundError(f"eval.bank_file={path} does not exist")
    bank = EvalBank.load(str(path), task=str(cfg.task.name))
    if len(bank) != n:
        raise ValueError(
            f"eval.bank_file={path} holds {len(bank)} cases but eval.episodes={n}; "
            f"set eval.episodes={len(bank)}"
        )
    return bank


def task_metrics(
    spec: TaskSpec, base: SafeControlEnv, rollout: TensorDictBase
) -> tuple[dict, dict[str, torch.Tensor]]:
    """`(summary, per_episode)` of a `(B, T)` bank rollout: the common metrics, the
    task's completion and its extra metrics (registry entry `spec`)."""
    per = episode_metrics(rollout, base.settings.dt, mass_normalised=spec.fuel_per_mass)
    valid = first_episode_mask(rollout.get(("next", keys.DONE)))
    if spec.completion is not None:
        per["completion"] = spec.completion(base, rollout, valid)
    summary = summarize(per)
    extras = {} if spec.episode_extras is None else spec.episode_extras(base, rollout, valid)
    for name, values in extras.items():
        # scenario metrics (docking: time of flight, angle error) over episodes where defined
        v = values.double()
        ok = torch.isfinite(v)
        summary[f"{name}_mean"] = float(v[ok].mean()) if ok.any() else None
        summary[f"{name}_defined"] = int(ok.sum())
    return summary, per


class PartialRollout:
    """The saved progress of one bank rollout (`run_bank(partial=...)`), under its key.

    The file holds the next step's index and input tensordict (the policy's recurrent
    state included), the done mask, the steps so far, the base env's tensors and both
    random streams: a resumed rollout continues exactly where the saved one stood. Its
    name carries the key (`eval.partial.pt` -> `eval.partial-<key>.pt`), so runs of other
    policies, configs, banks or code never read, overwrite or remove it; files of other
    keys untouched for an hour (or three save intervals) are swept as abandoned.
    """

    def __init__(self, path: Path, key: str, every_s: float):
        base = Path(path)
        stem = base.name[: -len(".pt")] if base.name.endswith(".pt") else base.name
        self.path = base.with_name(f"{stem}-{key[:16]}.pt")
        self.key, self.every_s = key, float(every_s)
        self._sweep(base.parent, stem, max(3600.0, 3.0 * self.every_s))
        self._last = time.monotonic()

    def _sweep(self, folder: Path, stem: str, age_s: float) -> None:
        if not folder.is_dir():
            return
        now = time.time()
        for f in [*folder.glob(f"{stem}-*.pt"), *folder.glob("tmp*.tmp")]:
            try:
                if f != self.path and now - f.stat().st_mtime > age_s:
                    f.unlink()
            except OSError:  # gone already, or not ours to remove
                pass

    def load(self) -> dict | None:
        if not self.path.is_file():
            return None
        try:
            state = torch.load(self.path, map_location="cpu", weights_only=False)
        except Exception:  # a torn or foreign file: start over
            return None
        return state if isinstance(state, dict) and state.get("key") == self.key else None

    def due(self) -> bool:
        return self.every_s > 0 and time.monotonic() - self._last >= self.every_s

    def save(self, state: dict) -> None:
        """Write atomically (a failure warns and the rollout goes on)."""
        save_atomic({"key": self.key, **state}, self.path, "the rollout's progress")
        self._last = time.monotonic()

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def _internal_keys(td) -> list:
    """The keys of a step that no metric reads: the modules' own entries (`actor_*`,
    `critic_*`, `_*`, recurrent states), at the top level and under `"next"`."""
    prefixes = ("actor_", "critic_", "_")
    return [
        k
        for k in td.keys(include_nested=True)
        if (k if isinstance(k, str) else k[-1]).startswith(prefixes)
    ]


@torch.no_grad()
def run_bank(
    cfg,
    policy: TensorDictModuleBase,
    progress: bool = True,
    deterministic: bool = True,
    bank: EvalBank | None = None,
    partial: str | Path | None = None,
):
    """Run `policy` on the task's bank; returns `(summary, per_episode, rollout)`.

    `deterministic=False` samples from the policy (as during training) instead of using
    its deterministic action. `bank` replaces the task's bank (`load_bank`); the
    tuning command runs a grid of gains as one bank of cases x grid points.

    `partial`: a file the rollout saves its progress to every `eval.partial_every_s`
    seconds (default 600; 0: never) and resumes from when it belongs to the same policy,
    config, bank and code ([`bank_key`][safe_metarl.evaluation.digest.bank_key]); it is
    removed when the rollout ends. A resumed rollout gives the same numbers as one that
    ran through (tested). `train` and `evaluate` keep theirs in the run directory.
    """
    bank = load_bank(cfg) if bank is None else bank
    n = len(bank)
    modules = () if isinstance(policy, FixedGainPolicy) else (policy,)  # primers for its state
    # the noise stream follows the bank (a loaded bank reproduces its evaluation exactly)
    env = make_env(cfg, n, bank.seed + 1, modules=modules)
    base = base_env_of(env)
    horizon = base.settings.horizon
    steps = []
    saver = None
    if partial is not None:
        policy_cfg = {k: OmegaConf.to_container(cfg[k], resolve=True) if k in cfg else None
                      for k in ("backbone", "algo")}  # fmt: skip
        key = bank_key(cfg, policy=module_digest(policy), deterministic=bool(deterministic),
                       cases=bank_digest(bank), policy_cfg=policy_cfg)  # fmt: skip
        saver = PartialRollout(Path(partial), key, float(cfg.eval.get("partial_every_s", 600)))
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with set_exploration_type(mode):
        td = env.reset(bank.reset_td()).exclude(keys.INIT_STATE, keys.INIT_PARAMS)
        done = torch.zeros(n, dtype=torch.bool)
        start = 0
        saved = None if saver is None else saver.load()
        if saved is not None:  # the random streams and the episodes in flight as saved
            td, done, start = saved["td"], saved["done"], int(saved["t"])
            steps = list(saved["steps"].unbind(1))
            load_env_tensors(base, saved["env"])
            torch.set_rng_state(saved["rng"]["torch"])
            base.rng.set_state(saved["rng"]["env"])
            if progress:
                print(f"eval {cfg.task.name}: resuming at step {start} of {horizon} "
                      f"({saver.path})", flush=True)  # fmt: skip
        desc = f"eval {cfg.task.name}"
        for t in progress_bar(range(start, horizon), desc=desc, enabled=progress):
            td = policy(td)
            td = env.step(td)
            # the modules' recurrent states (also under "next": Mamba2's are ~20 kB an
            # env-step, 13 GB over inspection's 500 x 1224) are not part of the record
            steps.append(td.exclude(*_internal_keys(td)))
            done |= td.get(("next", keys.DONE)).reshape(n)
            if bool(done.all()):
                break
            td = step_mdp(td)
            if saver is not None and saver.due():
                saver.save(
                    {
                        "t": t + 1,
                        "td": td,
                        "done": done,
                        "steps": torch.stack(steps, dim=1),
                        "env": env_tensors(base),
                        "rng": {"torch": torch.get_rng_state(), "env": base.rng.get_state()},
                    }
                )
    if saver is not None:
        saver.remove()
    rollout = torch.stack(steps, dim=1)
    spec = get_task(str(cfg.task.name))
    summary, per = task_metrics(spec, base, rollout)
    summary.update(
        {
            "task": cfg.task.name,
            "bank_seed": bank.seed,
            "fuel_unit": spec.fuel_unit,
            "margin": str(cfg.filter.margin),
            "qp": str(cfg.filter.qp),
        }
    )
    if spec.external:  # `report` imports it to find the task's entry
        summary["task_module"] = spec.module
    return summary, per, rollout


def periodic_eval(cfg, actor, episodes: int) -> dict:
    """The deterministic policy on a small bank of `episodes` cases (`eval.bank_seed`)
    during training; training's random streams are left untouched, so a run with periodic
    evaluation trains exactly as one without.

    Returns:
        The bank's summary (as in `eval.json`, without the paired comparison).
    """
    from omegaconf import open_dict

    small = cfg.copy()
    with open_dict(small):
        small.eval.episodes = int(episodes)
        small.eval.bank_file = None
    rng = torch.get_rng_state()
    was_training = actor.training
    try:
        summary, _, _ = run_bank(small, actor.eval(), progress=False)
    finally:
        actor.train(was_training)
        torch.set_rng_state(rng)
    return summary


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
