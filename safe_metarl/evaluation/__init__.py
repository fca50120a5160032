"""Evaluation on a fixed bank of cases, shared by `train`, `evaluate` and `tune`.

* `metrics`: per-episode metrics of a rollout and the `eval.json` statistics;
* `rollout`: the fixed-gain policy, the task's bank and one deterministic run over it
  (`run_bank`), with the task's own metrics from its registry entry;
* `paired`: the paired comparison with the fixed gains on the same cases;
* `digest`: the keys of stored results (the fixed gains' cache, a rollout's progress);
* `npz`: the arrays of `trajectories.npz` (the file `report` plots);
* `ceiling`: what any controller could do on a docking bank (minimum time and least fuel
  to dock, by convex optimisation with the true parameters), the bound the Results page
  reads the policies against.

This layer sits above `algos/` (it builds the filtered env from the config with
`algos.common`) and below the entry points.
"""
