"""Benchmarks: `python -m safe_metarl.bench {env,filter,qp,inference,train,scaling} [--quick]`.

Every subcommand prints JSON on stdout (`--json PATH` also writes it) and a readable
table on stderr. Speed-ups are ratios (fields named `ratio*`) of two figures measured in
the same run, never absolute claims; the goals they are checked against are reported
under `goal`, not asserted. Every subcommand runs on one torch thread unless
`--threads` says otherwise.

* `env`: safety-filtered env steps/s of every task at batch 1 to 4096 for each QP
  backend (`filter.qp=batched|clarabel`), against the same task stepped the reference
  way (one batch-1 env per copy in a Python loop, one Clarabel QP per env per step):
  `safe_metarl.bench.env`. `filter` is the same for one task.
* `qp`: for one task and batch (default inspection, 1024 envs), the QP alone (recorded
  from the filtered env under the fixed gains and under random gains) and the env steps/s
  for two QP backends (default `enumerate` against `batched`), with their ratios and
  agreement: `safe_metarl.bench.qp`.
* `inference`: per task and backbone, parameters, recurrent-state bytes and the
  batch-1, one-thread latency of the policy, the filter and both (the onboard case):
  `safe_metarl.bench.inference`.
* `train`: end-to-end training frames/s of our PPO + GRU/LSTM against SB3-contrib's
  `RecurrentPPO` on the same task, matched and at each side's best settings:
  `safe_metarl.bench.train` (needs the optional `bench` extra for SB3).
* `scaling`: cost per env step and per training frame, and peak memory, against the
  batch size, the episode length and the rollout length, with `--plot PATH`:
  `safe_metarl.bench.scaling`.

`--quick` shrinks every subcommand to seconds (the test suite runs it). The figures
and the exact commands behind them are in `docs/benchmarks.md`.
"""

from safe_metarl.bench.cli import main

__all__ = ["main"]
