"""Backbones behind one recurrent-state protocol, and the actor/critic factories.

Every backbone is a `tensordict.nn.TensorDictModuleBase` that reads an embedding and
writes features; recurrent ones read their state from `<prefix>_*` keys, write the next
state under `("next", <prefix>_*)`, zero it where `"is_init"` is set, provide
`make_tensordict_primer()`, and run step by step by default or over the last (time)
dimension inside `torchrl.modules.set_recurrent_mode`. The backbones are entries of
`safe_metarl.modules.registry`: GRU and LSTM wrap TorchRL's `GRUModule` and
`LSTMModule`, Mamba2 is `safe_metarl.modules.mamba2`, the MLP baseline is memoryless.

The paper's network: actor and critic each have their own feature extractor (an MLP) and
their own sequence module, followed by a linear head.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import (
    NormalParamExtractor,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

from safe_metarl import keys
from safe_metarl.modules.registry import get_backbone

#: the largest `|a|` an untrained policy's mean starts at (`init_action` is clipped to it:
#: `atanh` of the tanh-squashed mean). A fixed gain whose action lies beyond it (a gain at
#: the edge of `task.theta_range`) cannot be the start; `validate.check_config` refuses
#: such a config for training with `task.init_at_fixed_gains`.
INIT_ACTION_LIMIT = 0.95


class BoundedNormalParams(nn.Module):
    """Split `(..., 2A)` into `loc` and a scale squashed into `(min_scale, max_scale)`.

    `scale = min + (max - min) * sigmoid(x + b)` with `b` chosen so that `x = 0` gives
    `init_scale`: the exploration noise can never grow past `max_scale`, whatever the
    loss rewards (an off-policy critic that is convex in the action off its data pays the
    actor for spreading; see `docs/algorithms/sac.md`).
    """

    def __init__(self, init_scale: float, max_scale: float, min_scale: float = 1e-3):
        super().__init__()
        if not min_scale < init_scale < max_scale:
            raise ValueError(
                f"algo.max_scale={max_scale:g} must exceed algo.init_scale={init_scale:g}, "
                f"and both the std floor {min_scale:g}"
            )
        self.min_scale, self.max_scale = float(min_scale), float(max_scale)
        frac = (init_scale - min_scale) / (max_scale - min_scale)
        self.bias = float(torch.logit(torch.tensor(frac, dtype=torch.float64)))

    def forward(self, tensor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, raw = tensor.chunk(2, -1)
        scale = self.min_scale + (self.max_scale - self.min_scale) * torch.sigmoid(raw + self.bias)
        return loc, scale


def make_backbone(
    name: str,
    input_size: int,
    hidden_size: int,
    in_key: str,
    out_key: str,
    state_prefix: str,
    num_layers: int = 1,
    **kwargs,
) -> TensorDictModuleBase:
    """Build a registered backbone by name ([`get_backbone`][safe_metarl.modules.registry.get_backbone]).

    Args:
        name: a registered backbone (`backbone_names()`: `"gru" | "lstm" | "mamba2" | "mlp"`).
        input_size: features in.
        hidden_size: hidden / model size (`d_model` for Mamba2); the features out.
        in_key: input key (features, shape `(..., input_size)`).
        out_key: output key (`(..., hidden_size)`).
        state_prefix: prefix of the recurrent-state keys (e.g. `"actor_rs"`).
        num_layers: stacked layers.
        **kwargs: backbone-specific options (Mamba2: `d_state`, `headdim`, `expand`,
            `d_conv`, `chunk_size`; RNNs: `recurrent_backend`).

    Returns:
        A TensorDict module following the recurrent-state protocol.

    Examples:
        >>> m = make_backbone("gru", 8, 16, "embed", "feat", "rs")
        >>> sorted(str(k) for k in m.out_keys)
        ["('next', 'rs_h')", 'feat']
    """
    return get_backbone(name).build(
        input_size, hidden_size, in_key, out_key, state_prefix, num_layers, **kwargs
    )


def _trunk(
    obs_dim: int,
    backbone: str,
    hidden_size: int,
    mlp_cells: Sequence[int],
    prefix: str,
    embed_key: str,
    feat_key: str,
    backbone_kwargs: dict | None,
    obs_key: str = keys.OBS,
) -> list[TensorDictModuleBase]:
    """Feature extractor (MLP) then sequence module: `obs_key -> feat_key`."""
    cells = list(mlp_cells)
    extractor = MLP(
        in_features=obs_dim,
        out_features=cells[-1],
        num_cells=cells[:-1],
        activation_class=nn.Tanh,
        activate_last_layer=True,
    )
    return [
        TensorDictModule(extractor, in_keys=[obs_key], out_keys=[embed_key]),
        make_backbone(
            backbone, cells[-1], hidden_size, embed_key, feat_key, prefix, **(backbone_kwargs or {})
        ),
    ]


def _scale_offsets(scales: torch.Tensor, base: float, max_scale: float | None) -> torch.Tensor:
    """Head-bias offsets `x_i` with `mapping(x_i) = scales_i` for the scale mapping that
    gives `base` at 0 (biased softplus, or [`BoundedNormalParams`][safe_metarl.modules.backbones.BoundedNormalParams])."""
    lo = 1e-3
    if max_scale is None:  # softplus(x + inv_softplus(base - lo)) + lo

        def inv(y):
            return torch.log(torch.expm1(y - lo))
    else:  # lo + (max - lo) sigmoid(x + logit((base - lo) / (max - lo)))

        def inv(y):
            return torch.logit((y - lo) / (max_scale - lo))

    return inv(scales) - inv(torch.tensor(base, dtype=torch.float64))


def make_actor_critic(
    obs_dim: int,
    action_dim: int,
    backbone: str = "gru",
    hidden_size: int = 64,
    mlp_cells: Sequence[int] = (64, 64),
    backbone_kwargs: dict | None = None,
    init_scale: float | Sequence[float] = 0.5,
    init_action: torch.Tensor | None = None,
    critic_obs_dim: int | None = None,
    max_scale: float | None = None,
) -> tuple[ProbabilisticActor, TensorDictSequential]:
    """The paper's actor and critic: separate feature extractors and sequence modules.

    The actor outputs a `TanhNormal` over `[-1, 1]^action_dim` (`loc`, `scale`);
    its deterministic action is `tanh(loc)`. The critic writes `"state_value"`.

    Args:
        obs_dim: observation size.
        action_dim: action size (the filter's `GainCodec.action_dim`).
        backbone: a registered backbone (`backbone_names()`).
        hidden_size: sequence-model size, matched across backbones.
        mlp_cells: feature-extractor layer sizes.
        backbone_kwargs: backbone-specific options.
        init_scale: initial policy std (before tanh): one for every action dimension, or
            one per dimension (e.g. explore the CLF gain, which cannot make the QP
            infeasible, wider than the class-K gains).
        init_action: `(action_dim,)` action the untrained policy's mean starts at (e.g.
            the fixed-gain baseline); `None` starts at the centre of the gain ranges.
        critic_obs_dim: size of [`CRITIC_OBS`][safe_metarl.keys.CRITIC_OBS]; given, the critic
            reads that privileged input instead of the observation (asymmetric
            actor-critic, see `SafeControlEnv.critic_observe`).
        max_scale: upper bound of the policy std ([`BoundedNormalParams`][safe_metarl.modules.backbones.BoundedNormalParams]); `None`
            leaves it unbounded (a biased softplus).

    Returns:
        `(actor, critic)`.

    Examples:
        >>> actor, critic = make_actor_critic(2, 4, "gru", hidden_size=16, mlp_cells=(16,))
        >>> print(" > ".join(type(m).__name__ for m in actor.module[0]))
        TensorDictModule > GRUModule > TensorDictModule > TensorDictModule
    """
    a_feat, c_feat = "actor_features", "critic_features"
    actor_trunk = _trunk(
        obs_dim,
        backbone,
        hidden_size,
        mlp_cells,
        keys.RS_ACTOR,
        keys.EMBED_ACTOR,
        a_feat,
        backbone_kwargs,
    )
    scales = torch.as_tensor(init_scale, dtype=torch.float64).flatten()
    if scales.numel() not in (1, action_dim) or not bool((scales > 1e-3).all()):
        raise ValueError(
            f"algo.init_scale must be one std > 0.001 or one per action dimension "
            f"({action_dim}), got {init_scale}"
        )
    base = float(scales.max())
    head = nn.Linear(hidden_size, 2 * action_dim)
    with torch.no_grad():  # start at init_action (or the range centres) with std init_scale
        head.weight.mul_(0.01)
        head.bias.zero_()
        if init_action is not None:
            a = torch.as_tensor(init_action, dtype=head.bias.dtype)
            a = a.clamp(-INIT_ACTION_LIMIT, INIT_ACTION_LIMIT)
            head.bias[:action_dim] = torch.atanh(a)
        if scales.numel() > 1:  # per-dimension stds: offsets of the scale outputs
            head.bias[action_dim:] = _scale_offsets(scales, base, max_scale).to(head.bias.dtype)
    actor_head = TensorDictModule(head, in_keys=[a_feat], out_keys=["_params"])
    extractor = (
        NormalParamExtractor(scale_mapping=f"biased_softplus_{base}_1e-3")
        if max_scale is None
        else BoundedNormalParams(base, max_scale)
    )
    split = TensorDictModule(
        extractor,
        in_keys=["_params"],
        out_keys=[keys.LOC, keys.SCALE],
    )
    actor = ProbabilisticActor(
        TensorDictSequential(*actor_trunk, actor_head, split),
        in_keys=[keys.LOC, keys.SCALE],
        out_keys=[keys.ACTION],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
        log_prob_key=keys.SAMPLE_LOG_PROB,
    )
    critic_trunk = _trunk(
        obs_dim if critic_obs_dim is None else critic_obs_dim,
        backbone,
        hidden_size,
        mlp_cells,
        keys.RS_CRITIC,
        keys.EMBED_CRITIC,
        c_feat,
        backbone_kwargs,
        obs_key=keys.OBS if critic_obs_dim is None else keys.CRITIC_OBS,
    )
    critic = TensorDictSequential(
        *critic_trunk,
        ValueOperator(nn.Linear(hidden_size, 1), in_keys=[c_feat], out_keys=[keys.STATE_VALUE]),
    )
    return actor, critic


def make_qcritic(
    obs_dim: int,
    action_dim: int,
    backbone: str = "gru",
    hidden_size: int = 64,
    mlp_cells: Sequence[int] = (64, 64),
    backbone_kwargs: dict | None = None,
    prev_action_key: str = "prev_action",
    critic_obs_dim: int | None = None,
) -> TensorDictSequential:
    """A recurrent Q critic `Q(h_t, a_t)`: history trunk, then a head over the action.

    The feature extractor reads `[observation_t, prev_action_t]` (`prev_action_t` is the
    action actually taken at `t - 1`, zero at an episode start), the sequence module turns
    it into the history features `h_t`, and a one-hidden-layer head maps
    `[h_t, action_t]` to `"state_action_value"`. The action being scored enters only
    the head, never the recurrent state: a SAC loss replaces `"action"` with fresh policy
    samples at every step of a sequence, and a trunk that read `action_t` would then carry
    a history of actions that were never taken (the observations came from the stored
    ones). The history stays the replayed one, as in Algorithm 2's `Q(s, a, C)`.

    Args:
        obs_dim: observation size.
        action_dim: action size.
        backbone: a registered backbone (`backbone_names()`).
        hidden_size: sequence-model size.
        mlp_cells: feature-extractor layer sizes; the head's hidden layer has
            `mlp_cells[-1]` units.
        backbone_kwargs: backbone-specific options.
        prev_action_key: key of the previous action, `(..., action_dim)`.
        critic_obs_dim: size of [`CRITIC_OBS`][safe_metarl.keys.CRITIC_OBS]; given, the trunk
            reads that privileged input instead of the observation.

    Returns:
        A module reading `observation`, `prev_action_key`, `action`, `is_init` and the
        `critic_rs_*` states, writing `"state_action_value"` `(..., 1)`.

    Examples:
        >>> q = make_qcritic(2, 4, "gru", hidden_size=16, mlp_cells=(16,))
        >>> [type(m).__name__ for m in q]
        ['TensorDictModule', 'GRUModule', 'ValueOperator']
    """
    cells = list(mlp_cells)
    feat = "qvalue_features"
    obs_key = keys.OBS if critic_obs_dim is None else keys.CRITIC_OBS
    extractor = MLP(
        in_features=(obs_dim if critic_obs_dim is None else critic_obs_dim) + action_dim,
        out_features=cells[-1],
        num_cells=cells[:-1],
        activation_class=nn.Tanh,
        activate_last_layer=True,
    )
    head = MLP(
        in_features=hidden_size + action_dim,
        out_features=1,
        num_cells=[cells[-1]],
        activation_class=nn.Tanh,
    )
    return TensorDictSequential(
        TensorDictModule(extractor, in_keys=[obs_key, prev_action_key], out_keys=["qvalue_embed"]),
        make_backbone(
            backbone,
            cells[-1],
            hidden_size,
            "qvalue_embed",
            feat,
            keys.RS_CRITIC,
            **(backbone_kwargs or {}),
        ),
        ValueOperator(head, in_keys=[feat, keys.ACTION], out_keys=["state_action_value"]),
    )
