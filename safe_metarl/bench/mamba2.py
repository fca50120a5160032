"""Mamba2's chunked scan against its step loop on one block (`bench inference` reports it).

The ratio says how much a whole-sequence pass (losses, burn-in) gains over stepping the
recurrence one step at a time (collection) at the same sizes.
"""

from __future__ import annotations

import time

import torch

from safe_metarl.modules.ssd import Mamba2Block


def benchmark_scan_vs_step(
    L: int = 256,
    batch: int = 16,
    d_model: int = 32,
    d_state: int = 16,
    headdim: int = 32,
    chunk_size: int = 32,
    repeats: int = 5,
    backward: bool = False,
    reset_every: int | None = None,
    num_threads: int | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
) -> float:
    """Times the chunked scan against the step loop on one block.

    Args:
        L: sequence length.
        batch: batch size.
        d_model, d_state, headdim, chunk_size: block sizes.
        repeats: timed repetitions (the best is kept), after one warm-up.
        backward: time forward + backward instead of forward under `no_grad`.
        reset_every: also mark `is_init` every that many steps (staggered across the
            batch), which exercises the masked (reset-aware) scan; `None`: only step 0.
        num_threads: temporarily set `torch.set_num_threads` (CPU timings on a loaded
            machine are much steadier with 1).
        device: where to run.
        seed: RNG seed.

    Returns:
        `time(step loop) / time(chunked scan)`: values above 1 mean the scan is faster.

    Examples:
        >>> ratio = benchmark_scan_vs_step(L=64, batch=2, repeats=1)
        >>> ratio > 0
        True
    """
    gen_state = torch.random.get_rng_state()
    prev_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    torch.manual_seed(seed)
    try:
        block = Mamba2Block(
            d_model, d_state=d_state, headdim=headdim, chunk_size=chunk_size, device=device
        )
        x = torch.randn(batch, L, d_model, device=device)  # (b, L, d_model)
        is_init = torch.zeros(batch, L, dtype=torch.bool, device=device)  # (b, L)
        is_init[:, 0] = True
        if reset_every:
            for row in range(batch):
                is_init[row, (row % reset_every) :: reset_every] = True
        conv0, ssm0 = block.initial_state(batch)

        def run_scan():
            y, _, _ = block.forward_sequence(x, conv0, ssm0, is_init)
            return y

        def run_step():
            conv, ssm = conv0, ssm0
            ys = []
            for t in range(L):
                y, conv, ssm = block.step(x[:, t], conv, ssm, is_init[:, t])
                ys.append(y)
            return torch.stack(ys, 1)

        def timed(fn) -> float:
            best = float("inf")
            for i in range(repeats + 1):
                if device != "cpu" and torch.cuda.is_available():
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                if backward:
                    fn().square().mean().backward()
                else:
                    with torch.no_grad():
                        fn()
                if device != "cpu" and torch.cuda.is_available():
                    torch.cuda.synchronize()
                if i:  # the first run is a warm-up
                    best = min(best, time.perf_counter() - t0)
            return best

        return timed(run_step) / timed(run_scan)
    finally:
        torch.random.set_rng_state(gen_state)
        torch.set_num_threads(prev_threads)
