"""Evaluation banks: fixed cases (initial states and hidden parameters) as data.

A bank is drawn once from a seed (`EvalBank.draw`), saved and loaded as `.npz`
(`x0`, `param_<name>`, `seed`, `task`), and handed to `env.reset(td)`
(`EvalBank.reset_td`): the env samples nothing for the cases it is given.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict

from safe_metarl import keys
from safe_metarl.envs.base import SafeControlEnv


@dataclass
class EvalBank:
    """A fixed bank of evaluation cases: initial states `(K, n)` and parameters `(K,)` each.

    It is data: [`reset_td`][safe_metarl.evaluation.bank.EvalBank.reset_td] is the
    tensordict handed to `env.reset(td)` of a `K`-env batch; `seed` names the bank (and the
    evaluation's noise stream, `seed + 1`).

    Examples:
        >>> from safe_metarl.envs import CruiseEnv
        >>> env = CruiseEnv(num_envs=3, seed=0)
        >>> bank = EvalBank.draw(env, size=3, seed=7)
        >>> td = env.reset(bank.reset_td())
        >>> bool((td["state"] == bank.x0).all())
        True
    """

    x0: torch.Tensor
    params: dict[str, torch.Tensor]
    seed: int

    def __len__(self) -> int:
        return self.x0.shape[0]

    @classmethod
    def draw(cls, env: SafeControlEnv, size: int, seed: int) -> EvalBank:
        """A reproducible bank of `size` cases of `env`'s task from `seed` (the env's own
        random stream is left as it was)."""
        saved = env.rng.get_state()
        env.rng.manual_seed(seed)
        params = env.sample_params(size)
        x0 = env.sample_initial_state(size, params)
        env.rng.set_state(saved)
        return cls(x0=x0, params=params, seed=seed)

    def reset_td(self) -> TensorDict:
        """`{INIT_STATE: (K, n), INIT_PARAMS: {name: (K,)}}`, batch `(K,)`: the cases as
        the input of `env.reset`."""
        K = len(self)
        return TensorDict(
            {
                keys.INIT_STATE: self.x0,
                keys.INIT_PARAMS: TensorDict(dict(self.params), batch_size=[K]),
            },
            batch_size=[K],
        )

    def save(self, path, task: str) -> None:
        """Write the bank to `path` (`.npz`: `x0`, `param_<name>`, `seed`, `task`)."""
        import numpy as np

        arrays = {"x0": self.x0.cpu().numpy(), "seed": np.int64(self.seed), "task": np.str_(task)}
        arrays.update({f"param_{k}": v.cpu().numpy() for k, v in self.params.items()})
        with open(path, "wb") as f:  # an open file: numpy adds no ``.npz`` to the name
            np.savez(f, **arrays)

    @classmethod
    def load(cls, path, task: str | None = None) -> EvalBank:
        """Read a bank written by `save`; `task` checks it belongs to that task."""
        import numpy as np

        with np.load(path, allow_pickle=False) as z:
            saved_task = str(z["task"])
            if task is not None and saved_task != task:
                raise ValueError(f"{path} holds a bank for task {saved_task!r}, not {task!r}")
            params = {
                k[len("param_") :]: torch.from_numpy(z[k].copy())
                for k in z.files
                if k.startswith("param_")
            }
            return cls(x0=torch.from_numpy(z["x0"].copy()), params=params, seed=int(z["seed"]))
