"""`bench inference`: the onboard case, one env at batch 1 on one CPU thread.

Per task and backbone at the paper's sizes: parameter count, recurrent-state size in bytes,
and the per-step latency of the deterministic policy alone (`policy_ms`), of the safety
filter alone (`filter_ms`: decode gains, ICCBF hierarchy with its Lie derivatives, QP)
and of both in sequence (`policy_plus_filter_ms`), which is what a flight computer runs
every control period; each the median over `reps` steps. Two diagnostics split the
cost: `policy_plain_torch_ms` runs the same actor weights through
[`OnboardPolicy`][safe_metarl.modules.onboard.OnboardPolicy] (plain torch, no TensorDict: the
onboard export; `onboard_policy_plus_filter_ms` is it followed by the filter), and
`filter_iccbf_ms` is
the hierarchy with its autograd Lie derivatives alone (the rest of `filter_ms` is the
QP). The recurrent state is carried
from step to step as in a rollout.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from omegaconf import OmegaConf
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_metarl import keys
from safe_metarl.bench.common import compose_cfg, time_adaptive
from safe_metarl.modules.onboard import OnboardPolicy
from safe_metarl.modules.registry import recurrent_state_keys


def state_bytes(module) -> int:
    """Bytes of the recurrent state `module` carries per env (its primers' specs)."""
    total = 0
    for m in module.modules():
        if hasattr(m, "make_tensordict_primer"):
            primer = m.make_tensordict_primer()
            for spec in primer.primers.values(True, True):
                total += spec.shape.numel() * spec.dtype.itemsize
    return total


def _seconds(fn, reps: int) -> float:
    """Median seconds per call over `reps` calls (see `time_adaptive`)."""
    return time_adaptive(fn, 0.0, min_reps=reps, max_reps=reps, warmup=0).seconds


def bench_inference(
    tasks: Sequence[str],
    backbones: Sequence[str],
    reps: int,
    qp: str = "batched",
    exported: bool = False,
    margin: str = "none",
) -> dict:
    """Latency of policy, filter and both at batch 1 on one thread.

    Args:
        tasks: task names.
        backbones: backbone names.
        reps: timed steps per figure (after 5 warm-up steps).
        qp: the filter's QP backend.
        margin: `filter.margin` of every path (`none`, the default; `da`: the DA
            time-sampled margin, which the exported controller carries too).
        exported: also compile the controller with `safe_metarl.export` (AOTInductor,
            minutes per row) and time it (`exported_ms`, `ratio_exported`: today's
            TorchRL actor + filter over it).

    Returns:
        `{"threads": 1, "qp", "results": [row per (task, backbone)]}` and, if Mamba2 is
        among the backbones, its scan-vs-step ratio at sequence length 256.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    out = {"threads": 1, "qp": qp, "margin": margin, "results": []}
    try:
        for task in tasks:
            for name in backbones:
                out["results"].append(_one(task, name, reps, qp, exported, margin))
        if "mamba2" in backbones:
            from safe_metarl.bench.mamba2 import benchmark_scan_vs_step

            kw = dict(OmegaConf.to_container(compose_cfg(tasks[0], "mamba2").backbone.kwargs))
            out["mamba2_scan_vs_step_ratio_L256"] = benchmark_scan_vs_step(
                L=256,
                batch=16,
                d_model=32,
                d_state=kw.get("d_state", 16),
                headdim=kw.get("headdim", 32),
                chunk_size=kw.get("chunk_size", 32),
                repeats=1 if reps <= 5 else 5,
                num_threads=1,
            )
    finally:
        torch.set_num_threads(threads)
    return out


def _exported_ms(cfg, actor, reps: int) -> tuple[float | None, str]:
    """Per-step ms of the AOTInductor controller (`safe_metarl.export`), or why not. With
    `filter.substeps > 1` the package's `policy` then `filter` model: the first filter
    call of a policy step, the longest of its `k` (the later ones run `filter` alone)."""
    import tempfile
    from pathlib import Path

    from torch._inductor.package import load_package

    from safe_metarl.errors import ConfigError
    from safe_metarl.export import build_controller, export_programs, package_programs

    try:
        ctl, example, _ = build_controller(cfg, actor)
    except ConfigError as e:
        return None, str(e)
    try:
        programs = export_programs(ctl, example)
        with tempfile.TemporaryDirectory() as tmp:
            path = package_programs(programs, Path(tmp) / "c.pt2")
            runners = {name: load_package(str(path), name) for name in programs}
    except Exception as e:  # one row that does not compile is a finding, not a crash
        return None, f"failed: {type(e).__name__}: {str(e).splitlines()[0][:160]}"
    obs, x, p, *state = example
    box = {"state": list(state)}
    if "model" in runners:
        runner, note = runners["model"], "AOTInductor package"

        def step():
            _, _, *box["state"] = runner(obs, x, p, *box["state"])

    else:
        policy, filt = runners["policy"], runners["filter"]
        note = f"AOTInductor package: policy + the first of {ctl.substeps} filter calls"

        def step():
            action, *box["state"] = policy(obs, *box["state"])
            filt(action, x, p)

    for _ in range(5):
        step()
    return 1e3 * _seconds(step, reps), note


def _one(
    task: str, name: str, reps: int, qp: str, exported: bool = False, margin: str = "none"
) -> dict:
    from safe_metarl.algos.common import make_env, make_models
    from safe_metarl.safety.iccbf import iccbf_hierarchy

    cfg = compose_cfg(task, backbone=name, qp=qp, margin=margin)
    actor, _ = make_models(cfg)
    actor.eval()
    env = make_env(cfg, 1, 0, modules=(actor,))
    filt = env.transform[0]
    td = env.reset()
    skeys = recurrent_state_keys(actor)
    box = {"td": td}

    def policy_step():
        t = actor(box["td"])
        for k in skeys:  # carry the recurrent state, as a rollout does
            t.set(k, t.get(("next", k)))
        t.set(keys.IS_INIT, torch.zeros_like(t.get(keys.IS_INIT)))
        box["td"] = t

    x, p = td.get(keys.STATE_MEASURED), td.get(keys.PARAMS)

    def filter_step():
        filt.filter(box["td"].get(keys.ACTION), x, p)

    def iccbf_step():  # the hierarchy and its Lie derivatives alone (autograd)
        thetas, _, _ = filt.codec.decode(box["td"].get(keys.ACTION))
        iccbf_hierarchy(filt.system, x, p, [t[:, :-1] for t in thetas])

    onboard = OnboardPolicy(actor)
    pbox = {"state": onboard.initial_state(1)}
    obs = td.get(keys.OBS)

    def plain_step():
        pbox["action"], pbox["state"] = onboard(obs, pbox["state"])

    def both():
        policy_step()
        filter_step()

    def onboard_both():  # the exported policy, then the filter on its action
        plain_step()
        filt.filter(pbox["action"], x, p)

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(5):
            both()
        t_policy = _seconds(policy_step, reps)
        t_plain = _seconds(plain_step, reps)
        t_filter = _seconds(filter_step, reps)
        t_iccbf = _seconds(iccbf_step, reps)
        t_both = _seconds(both, reps)
        t_onboard_both = _seconds(onboard_both, reps)
    row_exp = {}
    if exported:
        ms, note = _exported_ms(cfg, actor, reps)
        row_exp = {
            "exported_ms": ms,
            "ratio_exported": None if ms is None else 1e3 * t_both / ms,
            "exported_note": note,
        }
    return {
        "task": task,
        "backbone": name,
        "hidden_size": int(cfg.backbone.hidden_size),
        "parameters": sum(q.numel() for q in actor.parameters()),
        "state_bytes": state_bytes(actor),
        "policy_ms": 1e3 * t_policy,
        "policy_plain_torch_ms": 1e3 * t_plain,
        "filter_ms": 1e3 * t_filter,
        "filter_iccbf_ms": 1e3 * t_iccbf,
        "policy_plus_filter_ms": 1e3 * t_both,
        "onboard_policy_plus_filter_ms": 1e3 * t_onboard_both,
        **row_exp,
    }


def summarise(res: dict, target_ms: float = 1.0, exported_target_ms: float = 0.25) -> dict:
    """The onboard goals per row (reported, not asserted): policy + filter under `target_ms`
    with the TorchRL actor (`met`) and with the plain-torch policy (`met_onboard`), and the
    exported controller under `exported_target_ms` (`met_exported`, rows that have one)."""
    exp = [r for r in res["results"] if r.get("exported_ms") is not None]
    return {
        "exported_target_ms": exported_target_ms,
        "met_exported": {
            f"{r['task']}/{r['backbone']}": r["exported_ms"] <= exported_target_ms for r in exp
        },
        "target_ms": target_ms,
        "met": {
            f"{r['task']}/{r['backbone']}": r["policy_plus_filter_ms"] < target_ms
            for r in res["results"]
        },
        "met_onboard": {
            f"{r['task']}/{r['backbone']}": r["onboard_policy_plus_filter_ms"] < target_ms
            for r in res["results"]
        },
    }
