"""The backbone registry: one entry per sequence model, read by everything that names one.

A [`BackboneSpec`][safe_metarl.modules.registry.BackboneSpec] carries what the rest of the
package needs about a backbone: the factory of its TensorDict module (the recurrent-state
protocol of `safe_metarl.modules.backbones`), the names of its recurrent states, the
options `backbone.kwargs` may set (with their types, the config schema reads them) and
its onboard step (the same parameters as a plain `nn.Module`, for
[`OnboardPolicy`][safe_metarl.modules.onboard.OnboardPolicy]). The model factories,
`algos/`, the config schema and `bench inference` read the registry instead of their own
lists; a new backbone is one `register_backbone` call.

Examples:
    >>> spec = get_backbone("lstm")
    >>> spec.state_keys("actor_rs")
    ['actor_rs_h', 'actor_rs_c']
    >>> m = spec.build(8, 16, in_key="embed", out_key="feat", state_prefix="rs")
    >>> recurrent_state_keys(m)
    ['rs_h', 'rs_c']
    >>> backbone_names()
    ['gru', 'lstm', 'mamba2', 'mlp']
"""

from __future__ import annotations

import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import Tensor, nn
from torchrl.modules import GRUModule, LSTMModule

from safe_metarl import keys
from safe_metarl.modules.mamba2 import Mamba2Module

State = tuple[Tensor, ...]


@dataclass(frozen=True)
class BackboneSpec:
    """What the package knows about one backbone.

    Attributes:
        name: the `backbone.name` that selects it.
        make: `make(input_size, hidden_size, in_key, out_key, state_keys, num_layers,
            **options)` -> the TensorDict module reading `in_key` (`(..., input_size)`)
            and its states `state_keys`, writing `out_key` (`(..., hidden_size)`) and
            `("next", k)` for each state key, zeroing the states where `is_init`.
        state_names: suffixes of its recurrent-state keys (`<prefix>_<name>`); empty
            for a memoryless backbone.
        module_type: the class `make` returns (tells a built backbone's spec).
        onboard: `onboard(module)` -> an `nn.Module` sharing the module's parameters
            with `initial_state(batch, dtype, device) -> state` and
            `forward(e (b, input_size), state, is_init (b,) | None) -> (features, state)`.
        options: `() -> {option: type}`, the keys `backbone.kwargs` may set.
        label: the display name in tables and figures (`name` if empty).
        rank: its place in the report's tables (the paper's order: LSTM, GRU, Mamba2).
    """

    name: str
    make: Callable[..., TensorDictModuleBase]
    state_names: tuple[str, ...]
    module_type: type
    onboard: Callable[[TensorDictModuleBase], nn.Module]
    options: Callable[[], dict[str, Any]]
    label: str = ""
    rank: int = 100

    def state_keys(self, prefix: str) -> list[str]:
        """The recurrent-state keys under `prefix` (e.g. `"actor_rs"` -> `["actor_rs_h"]`)."""
        return [f"{prefix}_{n}" for n in self.state_names]

    def build(
        self,
        input_size: int,
        hidden_size: int,
        in_key: str,
        out_key: str,
        state_prefix: str,
        num_layers: int = 1,
        **options,
    ) -> TensorDictModuleBase:
        """The backbone module, its states named after `state_prefix`."""
        unknown = sorted(set(options) - set(self.options()))
        if unknown:
            raise ValueError(
                f"backbone={self.name} has no option {unknown[0]!r}; valid choices: "
                f"{sorted(self.options()) or 'none'}"
            )
        return self.make(
            input_size,
            hidden_size,
            in_key,
            out_key,
            self.state_keys(state_prefix),
            num_layers,
            **options,
        )


_REGISTRY: dict[str, BackboneSpec] = {}


def register_backbone(spec: BackboneSpec) -> BackboneSpec:
    """Add `spec` under `spec.name` (a name taken by another spec is refused)."""
    old = _REGISTRY.get(spec.name)
    if old is not None and old != spec:
        raise ValueError(f"backbone {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def backbone_names() -> list[str]:
    """The registered backbone names, sorted."""
    return sorted(_REGISTRY)


def backbone_display(name: str) -> tuple[int, str]:
    """`(rank, label)` of backbone `name` for tables and figures; an unregistered name
    (e.g. from an older `eval.json`) sorts last under its own name."""
    spec = _REGISTRY.get(name)
    if spec is None:
        return (10_000, name)
    return (spec.rank, spec.label or spec.name)


def get_backbone(name: str) -> BackboneSpec:
    """The spec of `backbone.name=<name>`."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown backbone {name!r}; valid choices: {backbone_names()}")
    return _REGISTRY[name]


def backbone_of(module: TensorDictModuleBase) -> BackboneSpec:
    """The spec whose factory built `module` (its exact class first, then a subclass)."""
    for exact in (True, False):
        for spec in _REGISTRY.values():
            if type(module) is spec.module_type or (
                not exact and isinstance(module, spec.module_type)
            ):
                return spec
    raise TypeError(
        f"unsupported backbone module {type(module).__name__}; registered backbones: "
        f"{backbone_names()}"
    )


def recurrent_state_keys(module: TensorDictModuleBase) -> list:
    """Keys of the recurrent states a module (a backbone, or a network holding one)
    writes under `"next"`."""
    return [k[1] for k in module.out_keys if isinstance(k, tuple) and k[0] == "next"]


# --------------------------------------------------------------------------- GRU / LSTM
def _make_rnn(cls):
    def make(input_size, hidden_size, in_key, out_key, state_keys, num_layers, **options):
        return cls(
            input_size=input_size,
            hidden_size=hidden_size,
            num_layers=num_layers,
            in_keys=[in_key, *state_keys, keys.IS_INIT],
            out_keys=[out_key, *[("next", k) for k in state_keys]],
            recurrent_backend=options.pop("recurrent_backend", "pad"),
        )

    return make


class RNNStep(nn.Module):
    """One step of TorchRL's GRU/LSTM module as `nn.GRU` / `nn.LSTM`; states in their
    layout `(num_layers, b, hidden)`: GRU `(h,)`, LSTM `(h, c)`."""

    def __init__(self, module: GRUModule | LSTMModule):
        super().__init__()
        self.lstm = isinstance(module, LSTMModule)
        self.rnn = module.lstm if self.lstm else module.gru

    def initial_state(self, batch: int, dtype=None, device=None) -> State:
        shape = (self.rnn.num_layers, batch, self.rnn.hidden_size)
        h = torch.zeros(shape, dtype=dtype, device=device)
        return (h, h.clone()) if self.lstm else (h,)

    def forward(self, e: Tensor, state: State, is_init: Tensor | None = None):
        if is_init is not None:
            keep = (~is_init.reshape(1, -1, 1).bool()).to(e.dtype)
            state = tuple(s * keep for s in state)
        out, hx = self.rnn(e.unsqueeze(1), state if self.lstm else state[0])
        return out.squeeze(1), (tuple(hx) if self.lstm else (hx,))


_RNN_OPTIONS = {"recurrent_backend": str}

register_backbone(
    BackboneSpec(
        name="gru",
        make=_make_rnn(GRUModule),
        state_names=("h",),
        module_type=GRUModule,
        onboard=RNNStep,
        options=lambda: dict(_RNN_OPTIONS),
        label="GRU",
        rank=1,
    )
)
register_backbone(
    BackboneSpec(
        name="lstm",
        make=_make_rnn(LSTMModule),
        state_names=("h", "c"),
        module_type=LSTMModule,
        onboard=RNNStep,
        options=lambda: dict(_RNN_OPTIONS),
        label="LSTM",
        rank=0,
    )
)


# -------------------------------------------------------------------------------- Mamba2
def _make_mamba2(input_size, hidden_size, in_key, out_key, state_keys, num_layers, **options):
    return Mamba2Module(
        input_size=input_size,
        hidden_size=hidden_size,
        num_layers=num_layers,
        in_keys=[in_key, *state_keys],
        out_keys=[out_key, *[("next", k) for k in state_keys]],
        **options,
    )


#: parameters of `Mamba2Module` that the factory fills itself (not `backbone.kwargs`)
_MAMBA2_FILLED = {
    "self",
    "input_size",
    "hidden_size",
    "num_layers",
    "in_key",
    "in_keys",
    "out_key",
    "out_keys",
    "device",
    "return",
}


def _mamba2_options() -> dict[str, Any]:
    hints = typing.get_type_hints(Mamba2Module.__init__)
    return {k: v for k, v in hints.items() if k not in _MAMBA2_FILLED}


class Mamba2Step(nn.Module):
    """One step of [`Mamba2Module`][safe_metarl.modules.mamba2.Mamba2Module]; state
    `(conv, ssm)` in its layout, `(b, *conv_state_shape)` and `(b, *ssm_state_shape)`."""

    def __init__(self, module: Mamba2Module):
        super().__init__()
        self.mamba = module

    def initial_state(self, batch: int, dtype=None, device=None) -> State:
        m = self.mamba
        conv = torch.zeros(batch, *m.conv_state_shape, dtype=dtype, device=device)
        ssm = torch.zeros(batch, *m.ssm_state_shape, dtype=dtype, device=device)
        return conv, ssm

    def forward(self, e: Tensor, state: State, is_init: Tensor | None = None):
        reset = (
            torch.zeros(e.shape[0], dtype=torch.bool, device=e.device)
            if is_init is None
            else is_init.reshape(-1).bool()
        )
        feat, conv, ssm = self.mamba._forward_step(e, state[0], state[1], reset)
        return feat, (conv, ssm)


register_backbone(
    BackboneSpec(
        name="mamba2",
        make=_make_mamba2,
        state_names=("conv", "ssm"),
        module_type=Mamba2Module,
        onboard=Mamba2Step,
        options=_mamba2_options,
        label="Mamba2",
        rank=2,
    )
)


# ----------------------------------------------------------------------------------- MLP
def _make_mlp(input_size, hidden_size, in_key, out_key, state_keys, num_layers, **options):
    net = nn.Sequential(nn.Linear(input_size, hidden_size), nn.Tanh())
    return TensorDictModule(net, in_keys=[in_key], out_keys=[out_key])


class MLPStep(nn.Module):
    """The memoryless baseline: no state (`()`)."""

    def __init__(self, module: TensorDictModule):
        super().__init__()
        self.mlp = module.module

    def initial_state(self, batch: int, dtype=None, device=None) -> State:
        return ()

    def forward(self, e: Tensor, state: State, is_init: Tensor | None = None):
        return self.mlp(e), state


register_backbone(
    BackboneSpec(
        name="mlp",
        make=_make_mlp,
        state_names=(),
        module_type=TensorDictModule,
        onboard=MLPStep,
        options=dict,
        label="MLP",
        rank=3,
    )
)
