"""The collect-then-update loop every algorithm shares (timing, metrics, shutdown)."""

from __future__ import annotations

import time
from collections.abc import Callable


def run_collector(algo, collector, update: Callable, on_batch=None) -> None:
    """Iterate ``collector``; ``update(data) -> metrics`` advances the algorithm.

    Adds ``time/collect_s``, ``time/update_s`` and ``time/fps`` to the metrics, then calls
    ``on_batch(algo, data, metrics)``; the collector is shut down whatever happens.
    """
    t_collect = time.perf_counter()
    try:
        for data in collector:
            t_update = time.perf_counter()
            metrics = update(data)
            now = time.perf_counter()
            metrics.update(
                {
                    "time/collect_s": t_update - t_collect,
                    "time/update_s": now - t_update,
                    "time/fps": data.numel() / max(now - t_collect, 1e-9),
                }
            )
            if on_batch is not None:
                on_batch(algo, data, metrics)
            t_collect = time.perf_counter()
    finally:
        collector.shutdown()
