"""safe_metarl: TorchRL components for meta-RL of input-constrained control barrier functions.

The package is layered so that data flows one way:

```
systems/     the maths of each scenario (f, g, barriers, CLF, input set) as torch functions
safety/      ICCBF recursion, time-sampled margin, QP backends (know systems, not envs)
envs/        batched TorchRL environments built on systems/
transforms/  the SafetyFilter transform: class-K gains in, safe control out
modules/     backbones (GRU, LSTM, Mamba2, MLP) and actor/critic factories
algos/       the training loops (PPO, SAC)
```

From Python (no Hydra):

    >>> import safe_metarl
    >>> env = safe_metarl.make_env("cruise", num_envs=4, seed=0)
    >>> td = env.rollout(50, safe_metarl.fixed_gain_policy("cruise"))

The names below are imported on first use, so `import safe_metarl` stays light.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: public name -> the module it lives in
_EXPORTS = {
    "make_env": "safe_metarl.api",
    "env_config": "safe_metarl.api",
    "fixed_gain_policy": "safe_metarl.api",
    "override_names": "safe_metarl.api",
    "FixedGainPolicy": "safe_metarl.evaluation.rollout",
    "ConfigError": "safe_metarl.errors",
    "get_task": "safe_metarl.envs",
    "register_task": "safe_metarl.envs",
    "TaskSpec": "safe_metarl.envs",
    "task_names": "safe_metarl.envs",
    "CruiseEnv": "safe_metarl.envs",
    "DockingEnv": "safe_metarl.envs",
    "DockingAdversarialEnv": "safe_metarl.envs",
    "InspectionEnv": "safe_metarl.envs",
    "InspectionAdversarialEnv": "safe_metarl.envs",
    "SafeControlEnv": "safe_metarl.envs",
    "FilteredEnv": "safe_metarl.envs",
    "QPFailureWarning": "safe_metarl.envs",
    "EnvSettings": "safe_metarl.envs",
    "DockingSettings": "safe_metarl.envs",
    "InspectionSettings": "safe_metarl.envs",
    "NoiseModel": "safe_metarl.envs",
    "RewardWeights": "safe_metarl.envs",
    "EvalBank": "safe_metarl.evaluation.bank",
    "SafetyFilter": "safe_metarl.transforms",
    "GainCodec": "safe_metarl.transforms",
    "make_actor_critic": "safe_metarl.modules",
    "make_backbone": "safe_metarl.modules",
    "make_qcritic": "safe_metarl.modules",
    "Mamba2Module": "safe_metarl.modules",
    "HeldNoise": "safe_metarl.modules",
    "OnboardPolicy": "safe_metarl.modules",
    "backbone_names": "safe_metarl.modules",
}

__all__ = ["__version__", *sorted(_EXPORTS)]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'safe_metarl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
