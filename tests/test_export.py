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
from safe_metarl.export import build_controller, export_program, main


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


@pytest.mark.parametrize(("task", "backbone"), [("docking", "mlp"), ("cruise", "lstm")])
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


def test_export_refuses_what_one_step_does_not_cover(capsys):
    cfg = compose_cfg("cruise", "mlp", qp="clarabel")
    actor, _ = make_models(cfg)
    with pytest.raises(ConfigError, match="not a torch backend"):
        build_controller(cfg, actor)
    cfg = compose_cfg("cruise", "mlp", qp="enumerate", overrides=["filter.substeps=2"])
    actor, _ = make_models(cfg)
    with pytest.raises(ConfigError, match="substeps"):
        build_controller(cfg, actor)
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
