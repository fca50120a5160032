"""Evaluation on a task's fixed bank of cases: `python -m safe_metarl.evaluate`.

Usage:

```
python -m safe_metarl.evaluate run_dir=outputs/ppo/gru/cruise/seed0   # a trained run
python -m safe_metarl.evaluate task=cruise policy=fixed               # the fixed-gain ICCBF
python -m safe_metarl.evaluate task=docking policy=fixed save_trajectories=true
```

The bank (initial states and hidden parameters of `eval.episodes` cases) is generated
from `eval.bank_seed` and is the same for every policy. Policies run deterministically
(PPO: the TanhNormal's `tanh(loc)`). Results go to `eval.json` in the run directory (or
`outputs/eval/<policy>/<task>` for the fixed baseline). With `save_trajectories=true`
the rollout is also written, next to `eval.json`, as `trajectories.npz` (see
[`trajectory_arrays`][safe_metarl.evaluate.trajectory_arrays] for its arrays), which `python -m safe_metarl.report` plots.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from safe_metarl import keys
from safe_metarl.algos.common import (
    base_env_of,
    fixed_gain_action,
    make_base_env,
    make_env,
    make_models,
    set_threads,
    write_json,
)
from safe_metarl.envs.base import EvalBank, SafeControlEnv
from safe_metarl.metrics import episode_metrics, first_episode_mask, summarize
from safe_metarl.progress import progress_bar
from safe_metarl.validate import ConfigError, check_config, exits_on_config_error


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
        return make_base_env(cfg.task, 1, seed).make_bank(n, seed)
    if not Path(str(path)).exists():
        raise FileNotFoundError(f"eval.bank_file={path} does not exist")
    bank = EvalBank.load(str(path), task=str(cfg.task.name))
    if len(bank) != n:
        raise ValueError(
            f"eval.bank_file={path} holds {len(bank)} cases but eval.episodes={n}; "
            f"set eval.episodes={len(bank)}"
        )
    return bank


@torch.no_grad()
def run_bank(
    cfg,
    policy: TensorDictModuleBase,
    progress: bool = True,
    deterministic: bool = True,
    bank: EvalBank | None = None,
):
    """Run `policy` on the task's bank; returns `(summary, per_episode, rollout)`.

    `deterministic=False` samples from the policy (as during training) instead of using
    its deterministic action. `bank` replaces the task's bank (`load_bank`); the
    tuning command runs a grid of gains as one bank of cases x grid points.
    """
    bank = load_bank(cfg) if bank is None else bank
    n = len(bank)
    modules = () if isinstance(policy, FixedGainPolicy) else (policy,)  # primers for its state
    # the noise stream follows the bank (a loaded bank reproduces its evaluation exactly)
    env = make_env(cfg, n, bank.seed + 1, bank=bank, modules=modules)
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
            "bank_seed": bank.seed,
            "fuel_unit": base.fuel_unit,
            "margin": str(cfg.filter.margin),
            "qp": str(cfg.filter.qp),
        }
    )
    return summary, per, rollout


def trajectory_arrays(
    rollout: TensorDictBase,
    base: SafeControlEnv,
    task: str | None = None,
    per_episode: dict[str, torch.Tensor] | None = None,
) -> dict[str, np.ndarray]:
    """The arrays of `trajectories.npz` from a `(E, T)` bank rollout of `run_bank`.

    Time `k` runs over the `T + 1` samples `t_k = k dt` (the reset state and the state
    after each step), step `k` over the `T` control periods, `T` the task's horizon.
    Every value after an episode's end (its first `done`) is NaN: the sample of the
    terminal step is the last finite one. The arrays (float64 unless noted):

    * `t` `(T+1,)` seconds, `dt` scalar;
    * `state` `(E, T+1, n)`: the true state (inspection: the six CW states
      `[x, y, z, vx, vy, vz]`, the Sun angle is `sun_angle`), `state_names`;
    * `control` `(E, T, m)`: the thrust actually applied (after noise and saturation),
      `qp_status` `(E, T)` (0: solved);
    * `h` `(E, T+1, n_barriers)`, `h_intersample` `(E, T, n_barriers)` (the minimum
      over the step's RK4 substeps), `barrier_names`;
    * `clf` `(E, T+1)`: `V(x_k)` where the task has a CLF;
    * `gains` `(E, T, n_gains)`: the decoded class-K gains (and `c_V`) of each step,
      where the safety filter recorded them;
    * one array per hidden parameter, named as in the task (`param_names`): `(E,)`, or
      `(E, T)` if it changes during episodes (adversarial docking's spin rate `omega`:
      entry `k` is the rate the chief spun at during step `k`);
    * scenario extras: `coverage` `(E, T+1)` (fraction of points inspected) and
      `sun_angle` `(E, T+1)` (rad) for inspection, `port_angle` `(E, T+1)` (rad)
      for docking;
    * `task`, `fuel_unit` (strings) and `episode_*` `(E,)`.

    Args:
        rollout: `(E, T)` rollout (root and `("next", ...)` entries of every step).
        base: the base env of the task (its system, settings and scenario keys).
        task: the task's name, stored as `task` (default: the system's name).
        per_episode: optional per-episode metrics ([`episode_metrics`][safe_metarl.metrics.episode_metrics]); each is stored
            as `episode_<name>` `(E,)`.

    Returns:
        `{name: array}`, the arrays listed above.

    Examples:
        >>> from safe_metarl.envs.cruise import CruiseEnv, default_settings
        >>> env = CruiseEnv(num_envs=2, settings=default_settings(horizon=4), seed=0)
        >>> z = trajectory_arrays(env.rollout(4), env, task="cruise")
        >>> z["state"].shape, z["control"].shape, z["h"].shape, z["mass"].shape
        ((2, 5, 2), (2, 4, 1), (2, 5, 1), (2,))
    """
    nxt = rollout.get("next")
    # run_bank stops once every episode is done: pad the time axis to the full horizon
    T = max(base.settings.horizon, rollout.batch_size[1])
    valid_step = first_episode_mask(nxt.get(keys.DONE))  # (E, T_run)
    # the sample at time k + 1 ends step k: finite while that step belongs to the episode
    valid_time = torch.cat((torch.ones_like(valid_step[:, :1]), valid_step), dim=1)

    def masked(x: torch.Tensor, valid: torch.Tensor) -> np.ndarray:
        x = x.to(torch.float64)
        pad = T - valid_step.shape[1]  # as many for (E, T+1) samples as for (E, T) steps
        if pad > 0:
            x = torch.cat((x, x[:, -1:].expand(-1, pad, *x.shape[2:])), dim=1)
            valid = torch.cat((valid, valid.new_zeros(valid.shape[0], pad)), dim=1)
        v = valid.reshape(*valid.shape, *([1] * (x.dim() - valid.dim())))
        return torch.where(v, x, torch.full_like(x, float("nan"))).numpy()

    def over_time(key) -> np.ndarray:  # (E, T+1, ...): the reset sample, then every step's
        return masked(torch.cat((rollout.get(key)[:, :1], nxt.get(key)), dim=1), valid_time)

    system = base.system
    names = list(system.state_names)
    state = over_time(keys.STATE)
    out: dict[str, np.ndarray] = {
        "t": np.arange(T + 1, dtype=np.float64) * base.settings.dt,
        "dt": np.asarray(base.settings.dt, dtype=np.float64),
        "task": np.asarray(task or system.name),
        "fuel_unit": np.asarray(base.fuel_unit),
    }
    separate, named = base.trajectory_separate_states, base.trajectory_named_states
    for i, name in enumerate(names):
        if name in separate:
            out[separate[name]] = state[..., i]
        elif name in named:
            out[named[name]] = state[..., i]
    keep = [i for i, name in enumerate(names) if name not in separate]
    out["state"] = state[..., keep]
    out["state_names"] = np.asarray([names[i] for i in keep])
    out["control"] = masked(nxt.get(keys.THRUST), valid_step)
    out["h"] = over_time(keys.BARRIER_TRUE)
    out["barrier_names"] = np.asarray(list(system.barrier_names))
    if keys.BARRIER_INTERSAMPLE in nxt.keys():
        out["h_intersample"] = masked(nxt.get(keys.BARRIER_INTERSAMPLE), valid_step)
    if system.has_clf:
        out["clf"] = over_time(keys.CLF_TRUE)[..., 0]
    if keys.QP_STATUS in nxt.keys():
        out["qp_status"] = masked(nxt.get(keys.QP_STATUS)[..., 0], valid_step)
    if keys.GAINS in nxt.keys():
        out["gains"] = masked(nxt.get(keys.GAINS), valid_step)
    out.update(base.trajectory_extras(over_time))  # scenario arrays (inspection: coverage)
    for name in system.params:
        # ("next", params) of step k holds the parameters in force during step k (for the
        # adversarial docking env the rate it reports one step late, i.e. the one applied)
        during = nxt.get((keys.PARAMS, name))  # (E, T)
        first = during[:, :1]
        constant = bool(((during == first) | ~valid_step).all())
        out[name] = first[:, 0].numpy().copy() if constant else masked(during, valid_step)
    out["param_names"] = np.asarray(list(system.params))
    for name, v in (per_episode or {}).items():
        out[f"episode_{name}"] = v.detach().cpu().numpy()
    return out


def save_trajectories(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write `arrays` to `path` as a compressed `.npz` (atomically)."""
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    tmp.replace(path)


def paired_vs_fixed(cfg, per: dict[str, torch.Tensor], progress: bool = False) -> dict:
    """Compare per-episode results with the fixed-gain baseline on the same cases.

    The baseline runs on the same bank with the same noise stream (common random numbers),
    so the per-episode fuel difference removes the spread between cases: its mean and
    standard error say whether a policy that is "0.5 % better on average" is better at all.
    Returns the `vs_fixed_*` entries of `eval.json` (fuel differences in the task's
    fuel unit; negative is better).
    """
    import math

    _, base, _ = run_bank(cfg, fixed_policy(cfg), progress=progress)
    d = (per["fuel"] - base["fuel"]).double()
    n = d.numel()
    return {
        "vs_fixed_fuel_diff_mean": float(d.mean()),
        "vs_fixed_fuel_diff_se": float(d.std() / math.sqrt(n)) if n > 1 else 0.0,
        "vs_fixed_less_fuel_rate": float((d < 0).double().mean()),
        "vs_fixed_fuel_mean": float(base["fuel"].double().mean()),
        "vs_fixed_safe_rate": float(base["safe"].double().mean()),
    }


def format_paired(summary: dict) -> str:
    """One line on the paired comparison with the fixed gains (`paired_vs_fixed`)."""
    d, se = summary["vs_fixed_fuel_diff_mean"], summary["vs_fixed_fuel_diff_se"]
    z = d / se if se > 0 else float("nan")
    return (
        f"vs fixed gains on the same cases: fuel {d:+.4f} ± {se:.4f} {summary['fuel_unit']} "
        f"(paired s.e., z = {z:+.1f}; fixed {summary['vs_fixed_fuel_mean']:.3f}, "
        f"safe {100 * summary['vs_fixed_safe_rate']:.1f}%), less fuel on "
        f"{100 * summary['vs_fixed_less_fuel_rate']:.0f}% of cases"
    )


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
    """`(cfg, actor)` of a finished or checkpointed training run."""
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
    """The `evaluate` entry point's body (Hydra-free: pass any composed config).

    Writes `eval.json` and, with `save_trajectories`, `trajectories.npz` beside it.
    """
    check_config(cfg, training=False)
    set_threads(cfg)
    policy_kind = str(cfg.get("policy", "learned"))
    if cfg.get("run_dir_in"):
        run_dir = Path(str(cfg.run_dir_in))
        run_cfg, actor = load_run(run_dir)
        for k in ("episodes", "bank_seed", "bank_file"):  # the caller's bank settings win
            run_cfg.eval[k] = cfg.eval.get(k)
        summary, per, rollout = run_bank(run_cfg, actor, progress=cfg.get("progress", True))
        summary.update({"algo": run_cfg.algo.name, "backbone": run_cfg.backbone.name})
        if cfg.eval.get("compare_fixed", True):
            summary.update(paired_vs_fixed(run_cfg, per))
        out = run_dir / "eval.json"
        task_cfg = run_cfg.task
    elif policy_kind == "fixed":
        summary, per, rollout = run_bank(cfg, fixed_policy(cfg), progress=cfg.get("progress", True))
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
    print(format_row(summary))
    if "vs_fixed_fuel_diff_mean" in summary:
        print(format_paired(summary))
    print(f"wrote {out}")
    if cfg.eval.get("save_bank", False):
        src = run_cfg if cfg.get("run_dir_in") else cfg
        bank_path = out.parent / "bank.npz"
        load_bank(src).save(bank_path, task=str(task_cfg.name))
        print(f"wrote {bank_path} (reuse it with eval.bank_file={bank_path})")
    if cfg.get("save_trajectories", False):
        base = make_base_env(task_cfg, 1, 0)  # the task's system and settings, for metadata
        arrays = trajectory_arrays(rollout, base, task=str(task_cfg.name), per_episode=per)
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
