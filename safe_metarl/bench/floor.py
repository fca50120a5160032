r"""The PPO update against what this core's GEMMs allow (`bench train`, `--floor-only`).

For each backbone, on one collected rollout of the task, this measures:

* **the update** (`update_s`): `RecurrentPPO.update` on the rollout, every epoch and
  minibatch (burn-in, loss, backward, clipping, Adam), the median of `reps` calls;
* **its FLOPs**, counted over one minibatch step with the FLOP formulas of
  `torch.utils.flop_counter` (its `flop_registry`: matrix products, convolutions,
  attention) in a dispatch mode of our own (`FlopCounterMode`'s module tracker cannot
  hash TensorDict modules), multiplied by the minibatches of the update. Elementwise
  work is not counted: that is what a GEMM floor leaves out. On CPU, `nn.LSTM` runs as
  one oneDNN op (`aten.mkldnn_rnn_layer`) that the registry does not know; it is counted
  as its GEMMs: `2 T B 4H (I + H)` forward, twice that backward;
* **the floor** (`floor_s`): every matrix product the minibatch step ran, recorded with
  its shape by a dispatch mode, then timed alone at that shape on this core (same dtype,
  same thread count), summed, times the minibatches. An LSTM layer is its input
  projection `(T B, I) x (I, 4H)` plus `T` recurrent products `(B, H) x (H, 4H)`, once
  forward and twice backward (so the LSTM's floor is generous: oneDNN runs the sequence in
  one op). Each product is timed as one `torch.mm` call, its dispatch included: the floor
  is what the update's products cost as calls, not a bound on the arithmetic.
  `gemm_gflops` is the FLOP rate those isolated products reach; `peak_gflops` a large
  square product's, for scale. `update_s` also holds `compute_advantage`'s critic pass
  (about 2 % of it), which the floor does not count.

`ratio = update_s / floor_s` is how many times slower the update runs than its own
matrix products would back to back: the part a fused or compiled update could win
back. Every figure comes from the same process, so load on the machine affects the
update and its floor alike.

`bench train --variants` also times the update under other settings, as ratios to the default in
the same run (`speedup`): `threads2` (two intra-op threads) and `compile`
(`torch.compile` of the PPO loss module, which holds the actor and critic it trains; the
burn-in stays eager; a failure is recorded with its message, never raised).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from safe_metarl.bench.common import compose_cfg

_aten = torch.ops.aten
#: products whose shapes are recorded and timed alone
_GEMMS = {_aten.mm.default, _aten.addmm.default, _aten.bmm.default, _aten.baddbmm.default}
_RNN = (_aten.mkldnn_rnn_layer.default,)
_RNN_BACKWARD = (_aten.mkldnn_rnn_layer_backward.default,)
VARIANTS = ("threads2", "compile")


def _rnn_dims(x, w_ih) -> tuple[int, int, int, int]:
    """`(T, B, I, H)` of a oneDNN LSTM layer (gates are `4H`). `nn.LSTM` hands the op a
    time-major input whatever its `batch_first` flag says (it transposes first)."""
    return int(x.shape[0]), int(x.shape[1]), int(w_ih.shape[1]), int(w_ih.shape[0] // 4)


class GemmRecorder(TorchDispatchMode):
    """Counts the FLOPs of one pass and records every matrix product's shape.

    `flops` sums `torch.utils.flop_counter.flop_registry` over the ops it sees, plus the
    oneDNN LSTM layers (see the module doc); `shapes` counts `(kind, batch, m, k, n,
    dtype)` per product, `kind` `"mm"` (also `addmm`) or `"bmm"` (also `baddbmm`),
    with an LSTM layer recorded as its GEMMs.
    """

    def __init__(self):
        super().__init__()
        self.shapes: Counter = Counter()
        self.flops = 0
        self.unknown: Counter = Counter()  # ops with weights but no FLOP formula

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        packet = func._overloadpacket
        if packet in flop_registry:
            self.flops += int(flop_registry[packet](*args, **kwargs, out_val=out))
        if func in _GEMMS:
            a, b = args[1:3] if func in (_aten.addmm.default, _aten.baddbmm.default) else args[:2]
            if a.dim() == 2:
                self.shapes["mm", 1, a.shape[0], a.shape[1], b.shape[1], a.dtype] += 1
            else:
                self.shapes["bmm", a.shape[0], a.shape[1], a.shape[2], b.shape[2], a.dtype] += 1
        elif func in _RNN or func in _RNN_BACKWARD:
            # forward and backward both start (input, w_ih, w_hh, ...)
            x, w_ih = args[0], args[1]
            T, B, n_in, H = _rnn_dims(x, w_ih)
            times = 1 if func in _RNN else 2
            self.flops += times * 2 * T * B * 4 * H * (n_in + H)
            self.shapes["mm", 1, T * B, n_in, 4 * H, x.dtype] += times
            self.shapes["mm", 1, B, H, 4 * H, x.dtype] += times * T
        return out


def gemm_seconds(kind: str, b: int, m: int, k: int, n: int, dtype, min_time: float = 0.02) -> float:
    """Seconds per product of that shape alone on this core (the median of repeats)."""
    if kind == "mm":
        x, y = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)

        def op():
            return torch.mm(x, y)
    else:
        x, y = torch.randn(b, m, k, dtype=dtype), torch.randn(b, k, n, dtype=dtype)

        def op():
            return torch.bmm(x, y)

    op()
    t0, reps = time.perf_counter(), 0
    while time.perf_counter() - t0 < min_time / 4:
        op()
        reps += 1
    batch = max(1, reps)
    times = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(batch):
            op()
        times.append((time.perf_counter() - t) / batch)
    times.sort()
    return times[len(times) // 2]


def peak_gflops(size: int = 512, dtype=torch.float32) -> float:
    """GFLOP/s of a `size`-square product on this core, for scale."""
    return 2 * size**3 / gemm_seconds("mm", 1, size, size, size, dtype) / 1e9


def _algo_and_rollout(task: str, backbone: str, num_envs: int, overrides: Sequence[str]):
    from safe_metarl.algos.ppo import RecurrentPPO

    cfg = compose_cfg(task, backbone, overrides=[f"num_envs={num_envs}", *overrides])
    torch.manual_seed(int(cfg.seed))
    algo = RecurrentPPO.from_config(cfg)
    collector = algo.make_collector()
    data = next(iter(collector))
    collector.shutdown()
    return algo, data


def _minibatch_step(algo, data):
    """A callable that runs one minibatch step of `algo.update` (the first minibatch)."""
    prepared = algo.make_chunks(algo.compute_advantage(data.clone()))
    mb = min(algo.s.minibatch_chunks, prepared.shape[0])
    batch0 = prepared[:mb]

    def step():
        algo.minibatch_step(batch0)

    minibatches = prepared.shape[0] // mb * algo.s.epochs
    return step, minibatches


def _time_update(algo, data, reps: int) -> float:
    algo.update(data)  # warm-up (allocator, lazy modules, compiled graphs)
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        algo.update(data)
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def floor_row(
    task: str,
    backbone: str,
    num_envs: int = 32,
    reps: int = 3,
    overrides: Sequence[str] = (),
    variants: Sequence[str] = (),
) -> dict:
    """One backbone's update time, FLOPs and GEMM floor (see the module doc)."""
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        raise ValueError(f"unknown --variants {unknown}; valid choices: {list(VARIANTS)}")
    ov = [*overrides, "algo.target_kl=0"]  # every epoch runs: a fixed amount of work
    algo, data = _algo_and_rollout(task, backbone, num_envs, ov)
    step, minibatches = _minibatch_step(algo, data)
    step()  # warm-up outside the counters
    rec = GemmRecorder()
    with rec:
        step()
    flops_mb = rec.flops
    gemm_mb = sum(cnt * gemm_seconds(*shape) for shape, cnt in rec.shapes.items())
    gemm_flops_mb = sum(cnt * 2 * s[1] * s[2] * s[3] * s[4] for s, cnt in rec.shapes.items())
    update_s = _time_update(algo, data, reps)
    frames = data.numel()
    epochs = algo.s.epochs
    floor_s = gemm_mb * minibatches
    row = {
        "task": task,
        "backbone": backbone,
        "num_envs": num_envs,
        "rollout_frames": frames,
        "epochs": epochs,
        "minibatches": minibatches,
        "threads": torch.get_num_threads(),
        "parameters": sum(p.numel() for p in algo.params),
        "update_s": update_s,
        "update_flops": flops_mb * minibatches,
        "flops_per_frame_epoch": flops_mb * minibatches / (frames * epochs),
        "gemm_shapes": len(rec.shapes),
        "gemm_calls_per_minibatch": sum(rec.shapes.values()),
        "gemm_gflops": gemm_flops_mb / gemm_mb / 1e9 if gemm_mb > 0 else float("nan"),
        "floor_s": floor_s,
        "ratio": update_s / floor_s if floor_s > 0 else float("nan"),
        "us_per_frame_epoch": update_s / (frames * epochs) * 1e6,
    }
    for v in variants:
        row[f"{v}_speedup"], row[f"{v}_note"] = _variant(
            task, backbone, num_envs, ov, reps, v, update_s
        )
    return row


def _variant(task, backbone, num_envs, ov, reps, name, base_s) -> tuple[float, str]:
    """Speed-up of the update under variant `name` against `base_s`, and a note."""
    threads = torch.get_num_threads()
    try:
        if name == "threads2":
            torch.set_num_threads(2)
            algo, data = _algo_and_rollout(task, backbone, num_envs, ov)
            return base_s / _time_update(algo, data, reps), "2 intra-op threads"
        torch._dynamo.reset()  # a fresh recompile budget per backbone
        algo, data = _algo_and_rollout(task, backbone, num_envs, ov)
        algo.loss = torch.compile(algo.loss)  # the loss holds the networks it trains
        t0 = time.perf_counter()
        speedup = base_s / _time_update(algo, data, reps)
        return speedup, f"torch.compile(loss); {time.perf_counter() - t0:.0f} s with compiling"
    except Exception as e:  # a variant that does not run is a finding, not a crash
        return float("nan"), f"failed: {type(e).__name__}: {str(e).splitlines()[0][:160]}"
    finally:
        torch.set_num_threads(threads)


def bench_floor(
    task: str = "cruise",
    backbones: Sequence[str] = ("lstm", "gru", "mamba2", "mlp"),
    num_envs: int = 32,
    reps: int = 3,
    overrides: Sequence[str] = (),
    variants: Sequence[str] = (),
) -> dict:
    """The floor of `bench train`: one row per backbone, and the core's peak GEMM rate."""
    rows = [floor_row(task, bb, num_envs, reps, overrides, variants) for bb in backbones]
    return {
        "settings": {
            "task": task,
            "backbones": list(backbones),
            "num_envs": num_envs,
            "reps": reps,
            "overrides": list(overrides),
            "variants": list(variants),
            "threads": torch.get_num_threads(),
        },
        "peak_gflops": peak_gflops(),
        "results": rows,
    }
