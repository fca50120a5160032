"""The trained actor as a plain `nn.Module` for onboard use: no TensorDict, no TorchRL.

A flight computer runs the deterministic policy once per control period at batch 1. The
TorchRL actor pays for its generality there (key lookups, spec checks, distribution
objects): most of its per-step time is bookkeeping, not arithmetic (see
`python -m safe_metarl.bench inference`). [`OnboardPolicy`][safe_metarl.modules.onboard.OnboardPolicy] runs the *same
parameters* (shared, not copied) as a plain module:

```
policy = OnboardPolicy(actor)
state = policy.initial_state(batch=1)
action, state = policy(obs, state)          # obs (1, n_obs) -> action (1, n_a)
```

Its action is the actor's deterministic one, `tanh(loc)` of the TanhNormal, so it decodes
to the same gains through [`GainCodec`][safe_metarl.transforms.safety_filter.GainCodec].
Recurrent states are tuples of tensors: GRU `(h,)` and LSTM `(h, c)` in `nn.GRU` /
`nn.LSTM` layout `(num_layers, b, hidden)`; Mamba2 `(conv, ssm)` in
[`Mamba2Module`][safe_metarl.modules.mamba2.Mamba2Module]'s layout; the MLP `()`. `is_init`
(`(b,)` bool) zeroes the state first, as an episode start does in the env.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from safe_metarl.modules.registry import backbone_of


class OnboardPolicy(nn.Module):
    """The deterministic actor of [`make_actor_critic`][safe_metarl.modules.backbones.make_actor_critic].

    The backbone's plain step comes from its registry entry
    ([`BackboneSpec.onboard`][safe_metarl.modules.registry.BackboneSpec]).

    Args:
        actor: the `ProbabilisticActor` (trained or not); its parameters are shared.

    Examples:
        >>> from safe_metarl.modules.backbones import make_actor_critic
        >>> actor, _ = make_actor_critic(3, 2, "gru", hidden_size=8, mlp_cells=(8,))
        >>> policy = OnboardPolicy(actor)
        >>> a, s = policy(torch.zeros(1, 3), policy.initial_state(1))
        >>> a.shape, s[0].shape
        (torch.Size([1, 2]), torch.Size([1, 1, 8]))
    """

    def __init__(self, actor):
        super().__init__()
        trunk = list(actor.module[0])  # extractor, backbone, head, loc/scale split
        if len(trunk) < 3:
            raise ValueError(
                "not an actor of make_actor_critic: expected extractor, backbone, head"
            )
        self.extractor = trunk[0].module
        spec = backbone_of(trunk[1])
        self.kind = spec.name
        self.backbone = spec.onboard(trunk[1])
        self.head = trunk[2].module
        self.action_dim = self.head.out_features // 2

    def initial_state(self, batch: int = 1) -> tuple[Tensor, ...]:
        """Zero recurrent state for `batch` environments."""
        w = self.head.weight
        return self.backbone.initial_state(batch, dtype=w.dtype, device=w.device)

    @torch.no_grad()
    def forward(
        self, obs: Tensor, state: tuple[Tensor, ...], is_init: Tensor | None = None
    ) -> tuple[Tensor, tuple[Tensor, ...]]:
        """One control step: `obs (b, n_obs)` -> `(action (b, n_a), next state)`."""
        feat, state = self.backbone(self.extractor(obs), state, is_init)
        return torch.tanh(self.head(feat)[:, : self.action_dim]), state
