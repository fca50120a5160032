"""The exported controller (policy + filter) against the training-time path.

An episode is recorded through the TorchRL actor and the `SafetyFilter` in the env, then
replayed through the exported graph with its recurrent state carried by hand: the
controls must match to 1e-9 and the QP statuses exactly.
"""

import json

import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_metarl import keys
from safe_metarl.algos.common import make_env, make_models
from safe_metarl.bench.common import compose_cfg
from safe_metarl.errors import ConfigError
from safe_metarl.export import build_controller, export_program, export_programs, layout, main


def _record(cfg, actor, steps: int):
    env = make_env(cfg, 1, 3, modules=(actor,))
    rec = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for _ in range(steps):
            names = list(env.base_env.system.params)
            p = torch.stack([td.get(keys.PARAMS)[k] for k in names], -1)
            obs, x = td.get(keys.OBS).clone(), td.get(keys.STATE_MEASURED).clone()
            td = env.step(actor(td))
            nxt = td.get("next")
            rec.append((obs, x, p, nxt.get(keys.CONTROL), nxt.get(keys.QP_STATUS)))
            if bool(nxt.get(keys.DONE).any()):
                break
            td = env.step_mdp(td)
    return rec


def _replay(fn, state, rec, dtype=torch.float32):
    out = []
    for obs, x, p, _, _ in rec:
        control, status, *state = fn(obs.to(dtype), x, p, *state)
        out.append((control, status))
    return out


@pytest.mark.parametrize(
    ("task", "backbone"),
    # docking's margin graph compiles for about a minute: `make test-slow`
    [pytest.param("docking", "mlp", marks=pytest.mark.slow), ("cruise", "lstm")],
)
def test_exported_controller_matches_the_training_path(task, backbone):
    torch.manual_seed(0)
    cfg = compose_cfg(task, backbone, qp="enumerate", margin="da")
    actor, _ = make_models(cfg)
    actor.eval()
    rec = _record(cfg, actor, steps=12)
    assert len(rec) >= 5
    ctl, example, _ = build_controller(cfg, actor)
    ep = export_program(ctl, example)
    graph = ep.module()
    s0 = ctl.policy.initial_state(1)
    for fn in (ctl, graph):  # the plain module, and the static graph
        with torch.no_grad():
            got = _replay(fn, s0, rec)
        for (_, _, _, control, status), (c, st) in zip(rec, got):
            assert torch.equal(st, status)
            assert torch.allclose(c, control, rtol=0, atol=1e-9), (c, control)
    # the margin was on and certified, and the QP's answer was used (a non-zero thrust
    # where the nominal control is zero), otherwise the check would be vacuous
    assert any(int(r[4].item()) == 0 for r in rec)
    assert any(float(r[3].abs().max()) > 0 and int(r[4].item()) == 0 for r in rec)


def _record_filter_calls(cfg, actor, steps: int):
    """Every filter call of `steps` policy steps of a 1-env episode with `filter.substeps`
    > 1: the policy's inputs per policy step, and per filter call (the transform's own and
    the env's between samples) its inputs and control. Its outputs are recorded as the
    training-time path made them."""
    env = make_env(cfg, 1, 3, modules=(actor,))
    filt = env.transform[0]
    names = list(env.base_env.system.params)
    calls, policy_steps = [], []
    plain = type(filt).filter.__get__(filt)

    def recording(action, x, params, sample_time=None, substep=0):
        out = plain(action, x, params, sample_time, substep)
        p = torch.stack([params[k] for k in names], -1)
        calls.append((action.clone(), x.clone(), p, out[keys.CONTROL], out[keys.QP_STATUS]))
        return out

    filt.filter = recording  # the transform and the env call it through the instance
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for _ in range(steps):
            policy_steps.append((td.get(keys.OBS).clone(), len(calls)))
            td = env.step(actor(td))
            if bool(td.get("next").get(keys.DONE).any()):
                break
            td = env.step_mdp(td)
    return policy_steps, calls


def test_substeps_export_the_policy_and_the_filter_as_two_models():
    """Inspection's filter runs ten times per policy step: the package's `policy` and
    `filter` models, driven as a flight loop drives them, give the training path's
    controls to 1e-9 at every one of the filter calls."""
    torch.manual_seed(0)
    # the exported filter expands the margin at every call (margin_reuse=1; refused below)
    cfg = compose_cfg("inspection", "gru", qp="enumerate", margin="da",
                      overrides=["filter.margin_reuse=1"])  # fmt: skip
    k = int(cfg.filter.substeps)
    assert k > 1
    actor, _ = make_models(cfg)
    actor.eval()
    policy_steps, calls = _record_filter_calls(cfg, actor, steps=2)
    assert len(policy_steps) == 2 and len(calls) == 2 * k
    ctl, example, _ = build_controller(cfg, actor)
    programs = export_programs(ctl, example)
    assert set(programs) == {"policy", "filter"}
    meta = layout(ctl, example, cfg)
    assert set(meta["models"]) == {"policy", "filter"} and "inputs" not in meta
    assert [i["name"] for i in meta["models"]["filter"]["inputs"]] == ["action", "x_meas", "params"]
    assert f"every dt / {k}" in meta["call"]
    policy, filt = programs["policy"].module(), programs["filter"].module()
    state = ctl.policy.initial_state(1)
    solved = 0
    for (obs, first), nxt in zip(policy_steps, [*[s for _, s in policy_steps[1:]], len(calls)]):
        with torch.no_grad():
            action, *state = policy(obs, *state)
        for recorded_action, x, p, control, status in calls[first:nxt]:
            assert torch.allclose(action, recorded_action, rtol=0, atol=1e-6)
            with torch.no_grad():
                c, st = filt(action, x, p)
            assert torch.equal(st, status)
            assert torch.allclose(c, control, rtol=0, atol=1e-9), (c, control)
            solved += int(status.item() == 0 and float(control.abs().max()) > 0)
    assert solved >= k  # the margin certified and the QP's answer used, not a vacuous match


def test_export_refuses_what_one_step_does_not_cover(capsys):
    cfg = compose_cfg("cruise", "mlp", qp="clarabel")
    actor, _ = make_models(cfg)
    with pytest.raises(ConfigError, match="not a torch backend"):
        build_controller(cfg, actor)
    reuse = compose_cfg("inspection", "mlp", qp="batched", margin="da",
                        overrides=["filter.margin_reuse=5"])  # fmt: skip
    with pytest.raises(ConfigError, match=r"export with filter\.margin_reuse=1"):
        build_controller(reuse, make_models(reuse)[0])
    bad = (
        ([], "run_dir"),
        (["bogus=1"], "unknown key"),
        (["run_dir"], "key=value"),
        (["run_dir=x", "precision=half"], "valid choices"),
    )
    for argv, msg in bad:
        with pytest.raises(SystemExit):
            main(argv)
        assert msg in capsys.readouterr().err


@pytest.mark.slow
def test_aoti_package_runs_without_the_package(tmp_path):
    """`python -m safe_metarl.export run_dir=DIR` on a trained run; the package is loaded
    with torch alone and matches the training-time controls."""
    import subprocess
    import sys

    from omegaconf import OmegaConf

    from safe_metarl.evaluate import load_run

    run = tmp_path / "run"
    subprocess.run(
        [sys.executable, "-m", "safe_metarl.train", "experiment=smoke", "task=cruise",
         "backbone=gru", "filter.qp=enumerate", f"hydra.run.dir={run}"],
        check=True,
    )  # fmt: skip
    res = main([f"run_dir={run}", "precision=float64"])
    meta = json.loads((run / "controller.json").read_text())
    assert meta["param_names"]
    assert [o["name"] for o in meta["outputs"][:2]] == ["control", "qp_status"]
    assert meta["filter"]["qp"] == "enumerate" and meta["precision"] == "float64"
    cfg, actor = load_run(run)
    OmegaConf.resolve(cfg)
    rec = _record(cfg, actor, steps=20)
    assert len(rec) >= 5
    inputs = tmp_path / "inputs.pt"
    outputs = tmp_path / "outputs.pt"
    ctl, _, _ = build_controller(cfg, actor, dtype=torch.float64)
    state0 = ctl.policy.initial_state(1)
    # the float64 package takes a float64 observation (its input spec)
    torch.save({"rec": [(r[0].double(), *r[1:3]) for r in rec], "state": state0}, inputs)
    code = f"""
import sys
for name in ("safe_metarl", "torchrl", "tensordict", "hydra", "omegaconf"):
    sys.modules[name] = None  # none of them may be needed
import torch
runner = torch._inductor.aoti_load_package({res["path"]!r})
d = torch.load({str(inputs)!r})
state, out = list(d["state"]), []
for obs, x, p in d["rec"]:
    control, status, *state = runner(obs, x, p, *state)
    out.append((control, status))
torch.save(out, {str(outputs)!r})
"""
    subprocess.run([sys.executable, "-c", code], check=True)
    got = torch.load(outputs)
    assert len(got) == len(rec)
    with torch.no_grad():
        want = _replay(ctl, state0, rec, torch.float64)  # the float64 module, eager
    u_max = float(ctl.filt.system.u_max(ctl.filt.system.nominal_params(1)).max())
    for (_, _, _, control, status), (c, st), (c64, st64) in zip(rec, got, want):
        assert torch.equal(st, st64) and torch.equal(st, status)
        assert torch.allclose(c, c64, rtol=0, atol=1e-9)
        # the training-time path computes the policy in float32
        assert torch.allclose(c, control, rtol=0, atol=1e-5 * u_max)


@pytest.mark.slow
def test_two_model_package_runs_without_the_package(tmp_path):
    """`filter.substeps=2`: the package holds `policy` and `filter`, each loaded by name
    with torch alone; driven as a flight loop drives them they give the training path's
    controls at every filter call."""
    import subprocess
    import sys

    from omegaconf import OmegaConf

    from safe_metarl.evaluate import load_run

    run = tmp_path / "run"
    subprocess.run(
        [sys.executable, "-m", "safe_metarl.train", "experiment=smoke", "task=cruise",
         "backbone=gru", "filter.qp=enumerate", "filter.margin=da", "filter.substeps=2",
         f"hydra.run.dir={run}"],
        check=True,
    )  # fmt: skip
    res = main([f"run_dir={run}", "precision=float64"])
    meta = json.loads((run / "controller.json").read_text())
    assert set(meta["models"]) == {"policy", "filter"} and meta["filter"]["substeps"] == 2
    cfg, actor = load_run(run)
    OmegaConf.resolve(cfg)
    policy_steps, calls = _record_filter_calls(cfg, actor, steps=10)
    assert len(calls) == 2 * len(policy_steps) >= 10
    inputs, outputs = tmp_path / "inputs.pt", tmp_path / "outputs.pt"
    ctl, _, _ = build_controller(cfg, actor, dtype=torch.float64)
    firsts = [s for _, s in policy_steps]
    torch.save(
        {
            "obs": [o.double() for o, _ in policy_steps],
            "calls": [c[1:3] for c in calls],  # (x_meas, params) of each filter call
            "state": ctl.policy.initial_state(1),
        },
        inputs,
    )
    code = f"""
import sys
for name in ("safe_metarl", "torchrl", "tensordict", "hydra", "omegaconf"):
    sys.modules[name] = None  # none of them may be needed
import torch
from torch._inductor.package import load_package
policy = load_package({res["path"]!r}, "policy")
filt = load_package({res["path"]!r}, "filter")
d = torch.load({str(inputs)!r})
state, out = list(d["state"]), []
for i, (x, p) in enumerate(d["calls"]):
    if i % 2 == 0:  # every dt the policy, every dt / 2 the filter on the held action
        action, *state = policy(d["obs"][i // 2], *state)
    out.append(filt(action, x, p))
torch.save(out, {str(outputs)!r})
"""
    subprocess.run([sys.executable, "-c", code], check=True)
    got = torch.load(outputs)
    assert len(got) == len(calls) and firsts == list(range(0, len(calls), 2))
    u_max = float(ctl.filt.system.u_max(ctl.filt.system.nominal_params(1)).max())
    for (_, _, _, control, status), (c, st) in zip(calls, got):
        assert torch.equal(st, status)
        # the training-time path computes the policy in float32
        assert torch.allclose(c, control, rtol=0, atol=1e-5 * u_max)
