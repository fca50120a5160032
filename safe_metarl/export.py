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

Not covered: `filter.robust` (its bounds are read from the env at run time),
`filter.substeps > 1` (the filter runs several times per policy step; export
the filter alone for that, not done yet) and `filter.qp=clarabel` (a C library call).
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


class OnboardController(nn.Module):
    """Policy + safety filter, one control step, tensors in and out (see the module doc).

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
        if filt.substeps > 1:
            raise ConfigError(
                f"export: filter.substeps={filt.substeps} runs the filter several times per "
                "policy step, which one exported step does not cover yet; export a run "
                "trained with filter.substeps=1"
            )
        if dtype not in (torch.float32, torch.float64):
            raise ConfigError(f"export: precision must be float32 or float64, got {dtype}")
        if dtype == torch.float64:
            actor = copy.deepcopy(actor).double()
        self.dtype = dtype
        self.policy = OnboardPolicy(actor)
        self.filt = filt
        self.param_names = tuple(filt.system.params)

    def forward(self, obs: Tensor, x_meas: Tensor, params: Tensor, *state: Tensor):
        action, new_state = self.policy(obs.to(self.dtype), tuple(state))
        p = {k: params[:, i] for i, k in enumerate(self.param_names)}
        with torch.no_grad():
            out = self.filt.filter(action, x_meas, p)
        return (out[keys.CONTROL], out[keys.QP_STATUS], *new_state)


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


def layout(ctl: OnboardController, example: tuple, cfg) -> dict:
    """The JSON sidecar: inputs, outputs and what they mean."""
    names = ["obs", "x_meas", "params"] + [f"state{i}" for i in range(len(example) - 3)]
    return {
        "task": str(cfg.task.name),
        "backbone": str(cfg.backbone.name),
        "dt": None,
        "inputs": [
            {"name": n, "shape": list(t.shape), "dtype": str(t.dtype).replace("torch.", "")}
            for n, t in zip(names, example)
        ],
        "outputs": [
            {"name": "control", "shape": [1, ctl.filt.system.control_dim], "dtype": "float64"},
            {"name": "qp_status", "shape": [1, 1], "dtype": "int64"},
            *[
                {"name": n, "shape": list(t.shape), "dtype": str(t.dtype).replace("torch.", "")}
                for n, t in zip(names[3:], example[3:])
            ],
        ],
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
            "substeps": int(ctl.filt.substeps),
            # task.prior: the graph holds the teacher, the policy's action is its residual
            "prior": cfg.task.get("prior"),
            "prior_scale": ctl.filt.prior_scale.tolist() if ctl.filt.prior is not None else None,
        },
        "call": "runner = torch._inductor.aoti_load_package(path); "
        "control, qp_status, *state = runner(obs, x_meas, params, *state)",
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
    ep = export_program(ctl, example)
    meta["export_s"] = time.perf_counter() - t0
    out = Path(out) if out else run_dir / "controller.pt2"
    out.parent.mkdir(parents=True, exist_ok=True)
    if compile_package:
        t0 = time.perf_counter()
        torch._inductor.aoti_compile_and_package(ep, package_path=str(out))
        meta["compile_s"] = time.perf_counter() - t0
    else:  # the exported program alone (torch.export.load)
        out = out.with_suffix(".ep.pt2")
        torch.export.save(ep, str(out))
    meta["package"] = out.name
    side = out.with_name(out.name.removesuffix(".pt2").removesuffix(".ep") + ".json")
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
