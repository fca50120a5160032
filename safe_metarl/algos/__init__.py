"""Training algorithms. Each exposes `from_config(cfg)`, `train(on_batch)`, `actor`,
`frames`, `total_frames`, `state_dict()` and `load_state_dict()`."""

from __future__ import annotations


def _ppo():
    from safe_metarl.algos.ppo import RecurrentPPO

    return RecurrentPPO


def _sac():
    from safe_metarl.algos.sac import RecurrentSAC

    return RecurrentSAC


ALGOS = {"ppo": _ppo, "sac": _sac}


def algo_names() -> list[str]:
    return sorted(ALGOS)


def get_algo(name: str):
    """The algorithm class of `algo=<name>`."""
    if name not in ALGOS:
        raise ValueError(f"unknown algo {name!r}; valid choices: {algo_names()}")
    return ALGOS[name]()
