"""Backbones (GRU, LSTM from TorchRL, our Mamba2, an MLP) and the actor/critic factories.

Examples:
    >>> from safe_metarl.modules import make_actor_critic
    >>> actor, critic = make_actor_critic(obs_dim=2, action_dim=4, backbone="gru")
    >>> primer = actor.module[0][1].make_tensordict_primer()  # the GRU's state primer
"""

from safe_metarl.modules.backbones import (
    BoundedNormalParams,
    make_actor_critic,
    make_backbone,
    make_qcritic,
)
from safe_metarl.modules.exploration import HeldNoise
from safe_metarl.modules.mamba2 import Mamba2Module
from safe_metarl.modules.onboard import OnboardPolicy
from safe_metarl.modules.registry import (
    BackboneSpec,
    backbone_names,
    get_backbone,
    recurrent_state_keys,
    register_backbone,
)
from safe_metarl.modules.ssd import Mamba2Block

__all__ = [
    "BackboneSpec",
    "BoundedNormalParams",
    "HeldNoise",
    "Mamba2Block",
    "Mamba2Module",
    "OnboardPolicy",
    "backbone_names",
    "get_backbone",
    "make_actor_critic",
    "make_backbone",
    "make_qcritic",
    "recurrent_state_keys",
    "register_backbone",
]
