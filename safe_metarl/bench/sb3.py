"""Our safety-filtered envs as Stable-Baselines3 environments, and the reference learner.

The reference pipeline trains SB3-contrib's `RecurrentPPO` (`MlpLstmPolicy`) on copies
of one environment stepped in a Python loop. Two wrappers of *our* env (dynamics, noise,
reward and safety filter unchanged) give it the same task:

* `GymEnv`: one copy as a `gymnasium.Env` (our env at batch 1, its filter solving
  one Clarabel QP per step); `n` of them in SB3's `DummyVecEnv` are how a user runs
  SB3, and the reference shape (`vec_env="loop"`, the default of `bench train`);
* `BatchedVecEnv`: our batched env of `n` copies as one SB3 `VecEnv` (one
  batched filter call per step), which isolates SB3's learner from the env's cost
  (`vec_env="batched"`).

`sb3-contrib` and `gymnasium` are optional (`pip install 'safe_metarl[bench]'`);
importing this module without them raises an `ImportError` that says so.

Examples:
    >>> from safe_metarl.bench.common import compose_cfg
    >>> venv = make_vec_env(compose_cfg("cruise", qp="clarabel"), 2, seed=0)
    >>> venv.reset().shape
    (2, 2)
"""

from __future__ import annotations

try:
    import gymnasium
    import numpy as np
    from gymnasium import spaces
    from sb3_contrib import RecurrentPPO as SB3RecurrentPPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "the SB3 reference of `python -m safe_metarl.bench train` needs sb3-contrib and "
        "gymnasium: pip install 'safe_metarl[bench]' (or pass --no-sb3 to time ours only); "
        f"import failed with: {err}"
    ) from err

import time

import torch
from torch import nn
from torchrl.envs.utils import step_mdp

from safe_metarl import keys
from safe_metarl.algos.common import make_env

VEC_ENVS = ("loop", "batched")


def _spaces(env) -> tuple[spaces.Box, spaces.Box]:
    n_obs = env.observation_spec[keys.OBS].shape[-1]
    n_act = env.full_action_spec[keys.ACTION].shape[-1]
    obs = spaces.Box(-np.inf, np.inf, shape=(n_obs,), dtype=np.float32)
    act = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
    return obs, act


class GymEnv(gymnasium.Env):
    """One copy of a task as a `gymnasium.Env`: our env at batch 1 with its filter.

    Observations are the policy's `"observation"` `(n_obs,)` float32; actions the raw
    policy output `(n_a,)` in `[-1, 1]` that the filter decodes into gains. Episodes end
    as ours do (`terminated` on a QP failure, an unsafe state or the goal; `truncated`
    at the horizon).

    Args:
        cfg: the project config (`task`, `filter`); `filter.qp=clarabel` is the
            reference's one-QP-per-env-per-step.
        seed: seed of this copy's generator.
    """

    metadata = {"render_modes": []}

    def __init__(self, cfg, seed: int = 0):
        super().__init__()
        self.env = make_env(cfg, 1, seed)
        self.observation_space, self.action_space = _spaces(self.env)
        self._td = None

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.env.set_seed(seed)
        self._td = self.env.reset()
        return self._td.get(keys.OBS)[0].numpy(), {}

    def step(self, action):
        td = self._td
        td.set(keys.ACTION, torch.as_tensor(action, dtype=torch.float32).reshape(1, -1))
        td = self.env.step(td)
        nxt = td.get("next")
        obs = nxt.get(keys.OBS)[0].numpy()
        reward = float(nxt.get(keys.REWARD))
        terminated = bool(nxt.get(keys.TERMINATED))
        truncated = bool(nxt.get(keys.TRUNCATED))
        self._td = step_mdp(td)
        return obs, reward, terminated, truncated, {}


class BatchedVecEnv(VecEnv):
    """Our batched env of `num_envs` copies as one SB3 `VecEnv` (auto-reset inside).

    Args:
        cfg: the project config.
        num_envs: copies (the env's batch size).
        seed: seed of the env's generator.
    """

    def __init__(self, cfg, num_envs: int, seed: int = 0):
        self.env = make_env(cfg, num_envs, seed)
        self.render_mode = None
        obs_space, act_space = _spaces(self.env)
        super().__init__(num_envs, obs_space, act_space)
        self._td = None
        self._actions = None

    def reset(self):
        self._td = self.env.reset()
        return self._td.get(keys.OBS).numpy().copy()

    def step_async(self, actions) -> None:
        self._actions = actions

    def step_wait(self):
        td = self._td
        td.set(keys.ACTION, torch.as_tensor(self._actions, dtype=torch.float32))
        td, self._td = self.env.step_and_maybe_reset(td)
        nxt = td.get("next")
        done = nxt.get(keys.DONE).reshape(-1).numpy()
        truncated = nxt.get(keys.TRUNCATED).reshape(-1).numpy()
        terminated = nxt.get(keys.TERMINATED).reshape(-1).numpy()
        obs = self._td.get(keys.OBS).numpy().copy()  # reset observations where done
        infos = [{} for _ in range(self.num_envs)]
        if done.any():  # SB3's protocol: per-env dicts with the last observation
            last = nxt.get(keys.OBS).numpy()
            for i in np.flatnonzero(done):
                infos[i]["terminal_observation"] = last[i].copy()
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        reward = nxt.get(keys.REWARD).reshape(-1).numpy().astype(np.float32)
        return obs, reward, done, infos

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        return [getattr(self, attr_name)] * len(self._indices(indices))

    def set_attr(self, attr_name, value, indices=None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [getattr(self, method_name)(*args, **kwargs)] * len(self._indices(indices))

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * len(self._indices(indices))

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)


def make_vec_env(cfg, num_envs: int, seed: int = 0, kind: str = "loop") -> VecEnv:
    """`num_envs` copies of the config's task for SB3.

    Args:
        cfg: the project config.
        num_envs: copies.
        seed: copy `i` is seeded `seed + i` (`loop`), the batch `seed` (`batched`).
        kind: `"loop"` (`GymEnv` copies in a `DummyVecEnv`) or `"batched"`
            (`BatchedVecEnv`).
    """
    if kind == "loop":
        return DummyVecEnv([lambda i=i: GymEnv(cfg, seed + i) for i in range(num_envs)])
    if kind == "batched":
        return BatchedVecEnv(cfg, num_envs, seed)
    raise ValueError(f"unknown SB3 vec env {kind!r}; valid choices: {list(VEC_ENVS)}")


class MLPFeatures(BaseFeaturesExtractor):
    """Our feature extractor in SB3: `Linear -> Tanh` per cell (ours: `mlp_cells`).

    Args:
        observation_space: a flat `Box`.
        cells: layer widths; the features are `cells[-1]` wide.
    """

    def __init__(self, observation_space: spaces.Box, cells=(64, 64)):
        super().__init__(observation_space, features_dim=int(cells[-1]))
        layers, d = [], int(np.prod(observation_space.shape))
        for c in cells:
            layers += [nn.Linear(d, int(c)), nn.Tanh()]
            d = int(c)
        self.net = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


def policy_kwargs(hidden_size: int = 64, mlp_cells=(64, 64)) -> dict:
    """`MlpLstmPolicy` options matching our LSTM actor-critic layer for layer.

    Ours (`modules.backbones`): per actor and critic, an MLP over the observation
    (`mlp_cells`, tanh), an LSTM of `hidden_size` and a linear head. SB3's default puts
    its MLP after the LSTM; here the MLP is the (unshared) features extractor before the
    LSTMs and `net_arch` is empty, so the two have the same layers and widths (SB3's
    log-std is a free parameter, ours a head output).
    """
    return {
        "lstm_hidden_size": int(hidden_size),
        "n_lstm_layers": 1,
        "shared_lstm": False,
        "enable_critic_lstm": True,
        "net_arch": {"pi": [], "vf": []},
        "activation_fn": nn.Tanh,
        "features_extractor_class": MLPFeatures,
        "features_extractor_kwargs": {"cells": tuple(int(c) for c in mlp_cells)},
        "share_features_extractor": False,
    }


class RolloutMarks(BaseCallback):
    """Wall-clock marks at the start and end of every SB3 rollout (collection phase)."""

    def __init__(self):
        super().__init__()
        self.starts: list[float] = []
        self.ends: list[float] = []

    def _on_rollout_start(self) -> None:
        self.starts.append(time.perf_counter())

    def _on_rollout_end(self) -> None:
        self.ends.append(time.perf_counter())

    def _on_step(self) -> bool:
        return True


def make_learner(venv: VecEnv, ppo, seed: int = 0, **policy) -> SB3RecurrentPPO:
    """SB3-contrib `RecurrentPPO` with our PPO settings (`PPOSettings` or the config).

    `n_steps` is our `rollout_len`, `n_epochs` our `epochs`; `batch_size` (frames
    per minibatch) must be passed through `ppo` as `batch_size`; no target-KL stop.
    """
    return SB3RecurrentPPO(
        "MlpLstmPolicy",
        venv,
        learning_rate=float(ppo["lr"]),
        n_steps=int(ppo["rollout_len"]),
        batch_size=int(ppo["batch_size"]),
        n_epochs=int(ppo["epochs"]),
        gamma=float(ppo["gamma"]),
        gae_lambda=float(ppo["lmbda"]),
        clip_range=float(ppo["clip_epsilon"]),
        ent_coef=float(ppo["entropy_coef"]),
        vf_coef=float(ppo["critic_coef"]),
        max_grad_norm=float(ppo["max_grad_norm"]),
        target_kl=None,
        policy_kwargs=policy_kwargs(**policy),
        seed=seed,
        device="cpu",
        verbose=0,
    )
