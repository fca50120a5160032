r"""`python -m safe_metarl.export run_dir=DIR`: the trained policy and its safety filter as one file.

A flight computer runs, once per control period and for one spacecraft, the policy on the
observation and the filter on its action: the gains are decoded, the ICCBF hierarchy (and,
with `filter.margin=da`, the DA time-sampled margin) is evaluated at the measured state,
and the QP gives the thrust. [`OnboardController`][safe_metarl.export.OnboardController]
is that step as a plain `nn.Module` with tensor inputs and outputs:

```
control, qp_status, *state = controller(obs, x_meas, params, *state)
```

* `obs (1, n_obs)`: the env's observation vector (float32, or float64 with
  `precision=float64`);
* `x_meas (1, n)` float64: the measured state the filter acts on;
* `params (1, n_params)` float64: the physical parameters in the order of
  `param_names` (the filter's model; the simulator passes the episode's values);
* `state`: the policy's recurrent state (GRU `(h,)`, LSTM `(h, c)`, Mamba2 `(conv, ssm)`,
  MLP none), zeros at an episode start;
* `control (1, m)` float64: the thrust; `qp_status (1, 1)` int64: 0 solved, otherwise the
  QP (or the margin) failed and `control` is the best-effort fallback.

**The file.** `torch.export` traces the module into one static graph (no Python, no
TensorDict, no Hydra, no TorchRL, no `safe_metarl`), and AOTInductor compiles that graph
to C++ in a `.pt2` package, loaded with torch alone:

```
import torch
runner = torch._inductor.aoti_load_package("controller.pt2")
control, qp_status, *state = runner(obs, x_meas, params, *state)
```

Why AOTInductor: it removes the per-op overhead that is almost all of a batch-1 step
(`python -m safe_metarl.bench inference --exported --margin da`, a loaded machine:
0.10-0.18 ms for cruise control and 0.55-0.89 ms for docking with the margin, against
5.5-37 ms for the TorchRL actor + filter), and it needs only the torch runtime. TorchScript is deprecated and keeps the
per-op interpreter overhead that dominates a batch-1 step. `controller.json` beside the
package records the input and output layout, the parameter order and the task.

**What makes the graph static.** Under `torch.compiler.is_exporting()` the filter takes
the paths that have no data-dependent control flow: the enumeration QP runs every active
set for every env (no early exit at the nominal control), the secular Newton iteration
runs all its steps, the reachable-box iteration of the margin runs all `max_iter` steps,
and the DA products use the full pair tables (the eager path drops the monomials a batch
does not use). The numbers are the same: the tests compare the exported graph with the
training-time path (the TorchRL actor and `SafetyFilter` with `filter.qp=enumerate` in the
env) on recorded episodes, and the compiled float64 package with the float64 module. AOTInductor's compiled float32 policy rounds differently from eager PyTorch (the
controls differ by about 2e-8 N on cruise control, float32 rounding of the gains);
`precision=float64` runs the policy in float64, and then the package matches the float64
module to 1e-9.

The graph's QP is the enumeration backend (`filter.qp=enumerate`): a run trained with
`batched` (the dual active set, whose iterations are data-dependent) gets the enumeration,
which solves the same strictly convex QP exactly (both match Clarabel to 1e-7).
A run with a prior (`task.prior`, residual learning) exports it inside the filter: the
teacher is part of `SafetyFilter.filter`, so the graph computes the prior's action from
`x_meas` and adds the policy's residual.

**A filter faster than the policy** (`filter.substeps = k > 1`, inspection's default: the
policy acts every `dt`, the filter re-solves every `dt / k` on a fresh measurement with
the policy's action held). The package then holds two models, loaded by name:

```
from torch._inductor.package import load_package
policy = load_package("controller.pt2", "policy")
filt = load_package("controller.pt2", "filter")
action, *state = policy(obs, *state)                  # every dt
control, qp_status = filt(action, x_meas, params)     # every dt / k, the first at once
```

`filter` carries the margin for its own period `dt / k`, as in training.

Not covered: `filter.robust` (its bounds are read from the env at run time) and
`filter.qp=clarabel` (a C library call).
"""

from __future__ import annotations

import copy
import json
import sys
import time
from pathlib import Path

import torch
from torch import Tensor, nn

from safe_metarl import keys
from safe_metarl.errors import ConfigError
from safe_metarl.modules.onboard import OnboardPolicy

#: `precision=` of the policy's arithmetic
PRECISIONS = {"float32": torch.float32, "float64": torch.float64}
#: the QP backends a run may use: the graph holds the enumeration (pure torch, a static
#: graph); `batched` (the dual active set, whose iterations are data-dependent) solves the
#: same strictly convex QP exactly, so it is swapped for it
EXPORTABLE_QP = ("enumerate", "batched")


class OnboardPolicyStep(nn.Module):
    """The policy's step alone, tensors in and out: `action, *state = step(obs, *state)`
    (the package's `policy` model where the filter runs several times per policy step)."""

    def __init__(self, policy: OnboardPolicy, dtype: torch.dtype):
        super().__init__()
        self.policy, self.dtype = policy, dtype

    def forward(self, obs: Tensor, *state: Tensor):
        action, new_state = self.policy(obs.to(self.dtype), tuple(state))
        return (action, *new_state)


class OnboardFilter(nn.Module):
    """The safety filter's step alone: `control, qp_status = step(action, x_meas, params)`,
    with the margin for the filter's own period `dt / filter.substeps` (the package's
    `filter` model, called every `dt / k` on a fresh measurement, the action held)."""

    def __init__(self, filt):
        super().__init__()
        self.filt = filt
        self.param_names = tuple(filt.system.params)

    def forward(self, action: Tensor, x_meas: Tensor, params: Tensor):
        p = {k: params[:, i] for i, k in enumerate(self.param_names)}
        with torch.no_grad():
            out = self.filt.filter(action, x_meas, p)
        return (out[keys.CONTROL], out[keys.QP_STATUS])


class OnboardController(nn.Module):
    """Policy + safety filter, one control step, tensors in and out (see the module doc).

    With `filter.substeps = k > 1` this is the first of the `k` filter calls of a policy
    step; the package then holds the two halves (`policy_step`, `filter_step`) as separate
    models, since the filter runs `k` times for each policy step.

    Args:
        actor: the trained `ProbabilisticActor` (its parameters are shared in float32;
            copied in float64).
        filt: the `SafetyFilter` attached to an env of the task (it reads the control
            period and, with `filter.robust`, the noise model from it).
        dtype: the policy's arithmetic: `torch.float32` (as trained) or `torch.float64`
            (the filter is float64 either way).
    """

    def __init__(self, actor, filt, dtype: torch.dtype = torch.float32):
        super().__init__()
        if dtype not in (torch.float32, torch.float64):
            raise ConfigError(f"export: precision must be float32 or float64, got {dtype}")
        if dtype == torch.float64:
            actor = copy.deepcopy(actor).double()
        self.dtype = dtype
        self.policy = OnboardPolicy(actor)
        self.filt = filt
        self.param_names = tuple(filt.system.params)
        self.substeps = int(filt.substeps)
        self.policy_step = OnboardPolicyStep(self.policy, dtype)
        self.filter_step = OnboardFilter(filt)

    def forward(self, obs: Tensor, x_meas: Tensor, params: Tensor, *state: Tensor):
        action, *new_state = self.policy_step(obs, *state)
        control, status = self.filter_step(action, x_meas, params)
        return (control, status, *new_state)


def build_controller(cfg, actor, seed: int = 0, dtype: torch.dtype = torch.float32):
    """`(controller, example_inputs, env)` for a run's config and actor: a 1-env env of the
    task provides the filter and the example inputs."""
    from safe_metarl.algos.common import make_env

    qp = str(cfg.filter.qp)
    if cfg.filter.get("robust") is not None:
        raise ConfigError(
            "export: filter.robust reads the env's noise model and disturbance at run time, "
            "which one exported step does not carry yet; export a run without filter.robust"
        )
    if int(cfg.filter.get("margin_reuse", 1)) > 1:
        raise ConfigError(
            f"export: filter.margin_reuse={cfg.filter.margin_reuse} carries the margin's "
            "expansion from one filter call to the next, which the exported filter does not "
            "yet; export with filter.margin_reuse=1 (an expansion at every call: its controls "
            "are those of a run with margin_reuse=1)"
        )
    if qp not in EXPORTABLE_QP:
        raise ConfigError(
            f"export: filter.qp={qp} is not a torch backend; export with one of {EXPORTABLE_QP} "
            "(the solutions agree with Clarabel to 1e-7: tests/safety/test_qp_batched.py)"
        )
    from safe_metarl.safety.qp_backends import make_qp_backend

    env = make_env(cfg, 1, seed, modules=(actor,))
    filt = env.transform[0]
    filt.qp = make_qp_backend("enumerate")
    ctl = OnboardController(actor, filt, dtype)
    td = env.reset()
    params = torch.stack([td.get(keys.PARAMS)[k] for k in ctl.param_names], -1)
    example = (
        td.get(keys.OBS).to(dtype),
        td.get(keys.STATE_MEASURED).to(torch.float64),
        params.to(torch.float64),
        *ctl.policy.initial_state(1),
    )
    return ctl, example, env


def export_program(ctl: OnboardController, example: tuple):
    """The controller as a `torch.export.ExportedProgram` (static shapes, batch 1)."""
    with torch.no_grad():
        ctl(*example)  # eager once: bases, caches and lazy tables exist before tracing
        return torch.export.export(ctl, example, strict=False)


def filter_example(ctl: OnboardController, example: tuple) -> tuple:
    """The `filter` model's example inputs `(action, x_meas, params)`: the policy's action
    on the controller's example observation."""
    obs, x, p, *state = example
    with torch.no_grad():
        action = ctl.policy_step(obs, *state)[0]
    return (action, x, p)


def export_programs(ctl: OnboardController, example: tuple) -> dict:
    """The package's models by name, each a `torch.export.ExportedProgram`: `model` (the
    whole step) where the filter runs once per policy step; `policy` and `filter` where it
    runs `filter.substeps > 1` times (the flight loop calls `filter` every `dt / k` with
    the action `policy` gave at the start of the policy step)."""
    if ctl.substeps == 1:
        return {"model": export_program(ctl, example)}
    obs, _, _, *state = example
    fex = filter_example(ctl, example)
    with torch.no_grad():
        ctl.filter_step(*fex)  # eager once, as above
        return {
            "policy": torch.export.export(ctl.policy_step, (obs, *state), strict=False),
            "filter": torch.export.export(ctl.filter_step, fex, strict=False),
        }


def package_programs(programs: dict, path: Path) -> Path:
    """AOTInductor-compile `programs` (`export_programs`) into one `.pt2` at `path`; a
    single `model` loads with `torch._inductor.aoti_load_package(path)`, the halves with
    `torch._inductor.package.load_package(path, name)`."""
    if list(programs) == ["model"]:
        torch._inductor.aoti_compile_and_package(programs["model"], package_path=str(path))
        return path
    from torch._inductor.package import package_aoti

    files = {
        name: torch._inductor.aot_compile(
            ep.module(), ep.example_inputs[0], options={"aot_inductor.package": True}
        )
        for name, ep in programs.items()
    }
    package_aoti(str(path), files)
    return path


def _spec(names, tensors) -> list[dict]:
    return [
        {"name": n, "shape": list(t.shape), "dtype": str(t.dtype).replace("torch.", "")}
        for n, t in zip(names, tensors, strict=True)
    ]


def layout(ctl: OnboardController, example: tuple, cfg) -> dict:
    """The JSON sidecar: the package's models, their inputs and outputs and what they mean."""
    states = [f"state{i}" for i in range(len(example) - 3)]
    m, n_a = ctl.filt.system.control_dim, ctl.policy.action_dim
    control = [
        {"name": "control", "shape": [1, m], "dtype": "float64"},
        {"name": "qp_status", "shape": [1, 1], "dtype": "int64"},
    ]
    action = {"name": "action", "shape": [1, n_a], "dtype": str(ctl.dtype).replace("torch.", "")}
    if ctl.substeps == 1:
        models = {
            "model": {
                "inputs": _spec(["obs", "x_meas", "params", *states], example),
                "outputs": control + _spec(states, example[3:]),
            }
        }
        call = (
            "runner = torch._inductor.aoti_load_package(path); every dt: "
            "control, qp_status, *state = runner(obs, x_meas, params, *state)"
        )
    else:
        models = {
            "policy": {
                "inputs": _spec(["obs", *states], (example[0], *example[3:])),
                "outputs": [action, *_spec(states, example[3:])],
            },
            "filter": {
                "inputs": [action, *_spec(["x_meas", "params"], example[1:3])],
                "outputs": control,
            },
        }
        call = (
            "from torch._inductor.package import load_package; "
            "policy = load_package(path, 'policy'); filt = load_package(path, 'filter'); "
            "every dt: action, *state = policy(obs, *state); "
            f"every dt / {ctl.substeps} (the first at the same time, each on a fresh "
            "measurement): control, qp_status = filt(action, x_meas, params)"
        )
    single = models.get("model", {})
    return {
        "task": str(cfg.task.name),
        "backbone": str(cfg.backbone.name),
        "dt": None,
        "models": models,
        # the single model's layout at the top level, as before the two-model packages
        **({"inputs": single["inputs"], "outputs": single["outputs"]} if single else {}),
        "param_names": list(ctl.param_names),
        "state_names": list(ctl.filt.system.state_names),
        "qp_status": "0 solved; otherwise the QP or the margin failed and control is the "
        "best-effort fallback",
        "filter": {
            "margin": str(cfg.filter.margin),
            "qp": "enumerate",  # what the graph holds (see EXPORTABLE_QP)
            "trained_qp": str(cfg.filter.qp),
            "orders": list(ctl.filt.codec.orders),
            "state_source": str(ctl.filt.state_source),  # "true": x_meas is the true state
            "param_source": str(ctl.filt.param_source),  # "nominal": params is ignored
            "substeps": ctl.substeps,
            # task.prior: the graph holds the teacher, the policy's action is its residual
            "prior": cfg.task.get("prior"),
            "prior_scale": ctl.filt.prior_scale.tolist() if ctl.filt.prior is not None else None,
        },
        "call": call,
    }


def export_run(
    run_dir: Path,
    out: Path | None = None,
    compile_package: bool = True,
    dtype: torch.dtype = torch.float32,
) -> dict:
    """Export a training run's policy and filter; returns what was written."""
    from safe_metarl.evaluate import load_run

    run_dir = Path(run_dir)
    cfg, actor = load_run(run_dir)
    torch.set_num_threads(1)
    ctl, example, env = build_controller(cfg, actor, dtype=dtype)
    meta = layout(ctl, example, cfg)
    meta["precision"] = str(dtype).replace("torch.", "")
    meta["dt"] = float(env.base_env.settings.dt)
    t0 = time.perf_counter()
    programs = export_programs(ctl, example)
    meta["export_s"] = time.perf_counter() - t0
    out = Path(out) if out else run_dir / "controller.pt2"
    out.parent.mkdir(parents=True, exist_ok=True)
    stem = out.name.removesuffix(".pt2")
    if compile_package:
        t0 = time.perf_counter()
        package_programs(programs, out)
        meta["compile_s"] = time.perf_counter() - t0
        meta["package"] = out.name
    else:  # the exported programs alone (torch.export.load), a file per model
        files = {
            name: f"{stem}.ep.pt2" if name == "model" else f"{stem}.{name}.ep.pt2"
            for name in programs
        }
        for name, ep in programs.items():
            torch.export.save(ep, str(out.with_name(files[name])))
        meta["programs"] = files
        out = out.with_name(next(iter(files.values())))
    side = out.with_name(f"{stem}.json")
    side.write_text(json.dumps(meta, indent=1))
    return {**meta, "path": str(out), "layout": str(side)}


def _parse(argv: list[str]) -> dict:
    known = {"run_dir", "out", "compile", "precision"}
    opts = {}
    for a in argv:
        if "=" not in a:
            raise ConfigError(f"export: arguments are key=value ({sorted(known)}), got {a!r}")
        k, v = a.split("=", 1)
        if k not in known:
            raise ConfigError(f"export: unknown key {k!r}; valid keys: {sorted(known)}")
        opts[k] = v
    if "run_dir" not in opts:
        raise ConfigError("export: give run_dir=DIR (a training run directory)")
    if opts.get("compile", "true") not in ("true", "false"):
        raise ConfigError(f"export: compile=true|false, got {opts['compile']!r}")
    if opts.get("precision", "float32") not in PRECISIONS:
        raise ConfigError(
            f"export: precision={opts['precision']!r}; valid choices: {sorted(PRECISIONS)}"
        )
    return opts


def main(argv: list[str] | None = None) -> dict:
    argv = sys.argv[1:] if argv is None else argv
    try:
        opts = _parse(argv)
        res = export_run(
            Path(opts["run_dir"]),
            opts.get("out"),
            opts.get("compile", "true") == "true",
            PRECISIONS[opts.get("precision", "float32")],
        )
    except (ConfigError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
