"""Mamba2 as a TorchRL recurrent module: a stack of SSD blocks behind `GRUModule`'s protocol.

[`Mamba2Module`][safe_metarl.modules.mamba2.Mamba2Module] wraps a stack of
[`Mamba2Block`][safe_metarl.modules.ssd.Mamba2Block]s (the maths:
`safe_metarl.modules.ssd`) as a drop-in for `torchrl.modules.GRUModule` (same key
conventions, same `recurrent_mode` handling, a `make_tensordict_primer` method). Per
environment, the recurrent state is two tensors (not flattened):

* conv state: `(num_layers, conv_dim, d_conv)` with
  `conv_dim = expand * hidden_size + 2 * ngroups * d_state`; the last `d_conv` raw inputs
  of the causal depthwise convolution (oldest first);
* ssm state: `(num_layers, nheads, headdim, d_state)` with
  `nheads = expand * hidden_size // headdim`.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import ClassVar, Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase, unravel_key_list
from tensordict.nn import TensorDictModuleBase, dispatch
from tensordict.utils import NestedKey, set_lazy_legacy
from torch import Tensor, nn
from torchrl.data.tensor_specs import Unbounded
from torchrl.modules.tensordict_module.rnn import recurrent_mode as _global_recurrent_mode

from safe_metarl.modules.ssd import Mamba2Block, RMSNorm

__all__ = ["Mamba2Module"]


class Mamba2Module(TensorDictModuleBase):
    """A stack of Mamba2 blocks behind TorchRL's recurrent-module protocol (like `GRUModule`).

    `input_size -> hidden_size` Linear, then `num_layers` pre-norm residual blocks
    `h = h + block(RMSNorm(h))` and a final RMSNorm; the output has `hidden_size`
    features.

    Keys (mirroring `torchrl.modules.GRUModule`): `in_keys = [input, conv_state,
    ssm_state]` (`"is_init"` is appended and read), `out_keys = [output,
    ("next", conv_state), ("next", ssm_state)]`. Per environment the states are
    `conv_state (num_layers, conv_dim, d_conv)` and
    `ssm_state (num_layers, nheads, headdim, d_state)` with
    `conv_dim = expand * hidden_size + 2 * ngroups * d_state` and
    `nheads = expand * hidden_size // headdim`. Missing states read as zeros.

    Modes (`recurrent_mode` property: the `torchrl.modules.set_recurrent_mode`
    context manager wins, else `default_recurrent_mode`, else False):

    * **step** (default): every tensordict entry is an independent single step (any batch
      shape); states are zeroed where `is_init` and the new states are written under
      `("next", ...)`.
    * **recurrent**: the last tensordict dim is time (leading dims are batch). States are
      read from the first time step only (zeroed where `is_init` there); `is_init`
      inside the sequence restarts from zero states. `("next", state)` is written for
      every step according to `next_states`:

      - `"all"` (default): the true state after every step, i.e. exactly what a step-mode
        rollout writes (GRUModule writes zeros except at trajectory ends; these values
        agree with it there).
      - `"traj_end"`: GRUModule's layout: the state at the last step of each trajectory
        (the step before an `is_init` and the final step), zeros elsewhere.
      - `"last"`: only the final step (zeros elsewhere); cheapest, no per-step state
        materialisation; enough for `BurnInTransform` which reads
        `td["next"][..., -1]`.

    Args:
        input_size: input features.
        hidden_size: `d_model` of the blocks and output features.
        d_state: SSM state size per head.
        headdim: head dim.
        expand: inner expansion factor.
        d_conv: causal conv width.
        chunk_size: chunk length of the parallel scan.
        num_layers: number of stacked blocks.
        ngroups: `B`/`C` groups.

    Keyword Args:
        in_key: input key (the state keys default to `"conv_state"`/`"ssm_state"`);
            exclusive with `in_keys`.
        in_keys: `[input_key, conv_state_key, ssm_state_key]` (optionally `"is_init"`
            last).
        out_key: output key (the state keys default to `("next", "conv_state")` /
            `("next", "ssm_state")`); exclusive with `out_keys`.
        out_keys: `[output_key, ("next", conv_state_key), ("next", ssm_state_key)]`.
        device: parameter device.
        default_recurrent_mode: recurrent mode when no context manager is active.
        next_states: `"all"`, `"traj_end"` or `"last"` (see above).
        use_fast_path: let blocks use `mamba_ssm` kernels on CUDA when available.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import set_recurrent_mode
        >>> m = Mamba2Module(
        ...     input_size=3, hidden_size=16, d_state=8, headdim=8, chunk_size=8,
        ...     in_keys=["obs", "conv", "ssm"],
        ...     out_keys=["embed", ("next", "conv"), ("next", "ssm")])
        >>> td = TensorDict({"obs": torch.randn(4, 3),
        ...                  "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4])
        >>> m(td)["next", "ssm"].shape  # step mode: (B, num_layers, nheads, headdim, d_state)
        torch.Size([4, 1, 4, 8, 8])
        >>> seq = TensorDict({"obs": torch.randn(4, 10, 3),
        ...                   "is_init": torch.zeros(4, 10, 1, dtype=torch.bool)}, [4, 10])
        >>> with set_recurrent_mode(True):
        ...     out = m(seq)
        >>> out["embed"].shape, out["next", "conv"].shape
        (torch.Size([4, 10, 16]), torch.Size([4, 10, 1, 48, 4]))
        >>> primer = m.make_tensordict_primer()  # append to a TransformedEnv
    """

    DEFAULT_IN_KEYS: ClassVar[tuple[NestedKey, ...]] = ("conv_state", "ssm_state")
    DEFAULT_OUT_KEYS: ClassVar[tuple[NestedKey, ...]] = (
        ("next", "conv_state"),
        ("next", "ssm_state"),
    )

    def __init__(
        self,
        input_size: int,
        hidden_size: int,
        d_state: int = 16,
        headdim: int = 32,
        expand: int = 2,
        d_conv: int = 4,
        chunk_size: int = 32,
        num_layers: int = 1,
        ngroups: int = 1,
        *,
        in_key: NestedKey | None = None,
        in_keys: Sequence[NestedKey] | None = None,
        out_key: NestedKey | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        device=None,
        default_recurrent_mode: bool | None = None,
        next_states: Literal["all", "traj_end", "last"] = "all",
        use_fast_path: bool = True,
    ) -> None:
        super().__init__()
        if not ((in_key is None) ^ (in_keys is None)):
            raise ValueError(
                f"Either in_keys or in_key must be specified but not both or none. "
                f"Got {in_keys} and {in_key} respectively."
            )
        if in_key is not None:
            in_keys = [in_key, *self.DEFAULT_IN_KEYS]
        if not ((out_key is None) ^ (out_keys is None)):
            raise ValueError(
                f"Either out_keys or out_key must be specified but not both or none. "
                f"Got {out_keys} and {out_key} respectively."
            )
        if out_key is not None:
            out_keys = [out_key, *self.DEFAULT_OUT_KEYS]
        in_keys = unravel_key_list(list(in_keys))
        out_keys = unravel_key_list(list(out_keys))
        if len(in_keys) != 3 and not (len(in_keys) == 4 and in_keys[-1] == "is_init"):
            raise ValueError(
                "Mamba2Module expects in_keys [input, conv_state, ssm_state] (and potentially "
                f"an 'is_init' marker). Got {in_keys}."
            )
        if len(out_keys) != 3:
            raise ValueError(
                "Mamba2Module expects out_keys [output, ('next', conv_state), "
                f"('next', ssm_state)]. Got {out_keys}."
            )
        if next_states not in ("all", "traj_end", "last"):
            raise ValueError(
                f"next_states must be 'all', 'traj_end' or 'last', got {next_states!r}."
            )
        if "is_init" not in in_keys:
            in_keys = [*in_keys, "is_init"]
        self.in_keys = in_keys
        self.out_keys = out_keys
        self._recurrent_mode = default_recurrent_mode
        self.next_states = next_states

        self.input_size = input_size
        self.hidden_size = hidden_size
        self.num_layers = num_layers
        self.in_proj = nn.Linear(input_size, hidden_size, device=device)
        self.layers = nn.ModuleList(
            Mamba2Block(
                hidden_size,
                d_state=d_state,
                headdim=headdim,
                expand=expand,
                d_conv=d_conv,
                chunk_size=chunk_size,
                ngroups=ngroups,
                use_fast_path=use_fast_path,
                device=device,
            )
            for _ in range(num_layers)
        )
        self.norms = nn.ModuleList(RMSNorm(hidden_size, device=device) for _ in range(num_layers))
        self.norm_f = RMSNorm(hidden_size, device=device)

    # ---- state shapes / primer ----------------------------------------------------------
    @property
    def conv_state_shape(self) -> torch.Size:
        """Per-env conv state shape `(num_layers, conv_dim, d_conv)`."""
        blk = self.layers[0]
        return torch.Size((self.num_layers, blk.conv_dim, blk.d_conv))

    @property
    def ssm_state_shape(self) -> torch.Size:
        """Per-env ssm state shape `(num_layers, nheads, headdim, d_state)`."""
        blk = self.layers[0]
        return torch.Size((self.num_layers, blk.nheads, blk.headdim, blk.d_state))

    def make_tensordict_primer(self):
        """A `TensorDictPrimer` for both recurrent states.

        Requires `out_keys[1:] == [("next", in_keys[1]), ("next", in_keys[2])]`.

        Examples:
            >>> m = Mamba2Module(3, 16, d_state=8, headdim=8, in_key="obs", out_key="embed")
            >>> primer = m.make_tensordict_primer()
            >>> primer.primers["ssm_state"].shape
            torch.Size([1, 4, 8, 8])
        """
        from torchrl.envs import TensorDictPrimer

        def make_tuple(key):
            return key if isinstance(key, tuple) else (key,)

        for i in (1, 2):
            if make_tuple(self.out_keys[i]) != ("next", *make_tuple(self.in_keys[i])):
                raise RuntimeError(
                    "make_tensordict_primer is supposed to work with in_keys/out_keys that "
                    "have compatible names, ie. the out_keys should be named after "
                    f"('next', <in_key>). Got in_keys={self.in_keys} and "
                    f"out_keys={self.out_keys} instead."
                )
        dtype = self.in_proj.weight.dtype
        return TensorDictPrimer(
            {
                self.in_keys[1]: Unbounded(shape=self.conv_state_shape, dtype=dtype),
                self.in_keys[2]: Unbounded(shape=self.ssm_state_shape, dtype=dtype),
            },
            expand_specs=True,
        )

    # ---- recurrent mode -----------------------------------------------------------------
    @property
    def recurrent_mode(self) -> bool:
        """The `set_recurrent_mode` context, else the default."""
        rm = _global_recurrent_mode()
        if rm is None:
            return bool(self._recurrent_mode)
        return rm

    @recurrent_mode.setter
    def recurrent_mode(self, value):
        raise RuntimeError(
            "recurrent_mode cannot be changed in-place. Please use the set_recurrent_mode "
            "context manager."
        )

    def set_recurrent_mode(self, mode: bool = True) -> Mamba2Module:
        """Returns a shallow copy (sharing parameters) whose default recurrent mode is `mode`.

        (`torchrl` 0.15 removed this method from `GRUModule`; it is kept here as a
        convenience. An active `set_recurrent_mode` context manager still wins.)
        """
        if mode is self._recurrent_mode:
            return self
        out = copy.copy(self)
        out._recurrent_mode = mode
        return out

    # ---- forward ------------------------------------------------------------------------
    @dispatch
    @set_lazy_legacy(False)
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reads `in_keys` (+ `"is_init"`), writes `out_keys` in place; see the class doc.

        Step mode: any batch shape `S`; input `(*S, input_size)`, states
        `(*S, *conv_state_shape)` / `(*S, *ssm_state_shape)`. Recurrent mode: batch
        shape `(*S, T)` with time last; only the `t = 0` states are read.
        """
        shape = tensordict.shape
        recurrent = self.recurrent_mode
        if recurrent:
            if tensordict.ndim == 0:
                raise ValueError(
                    "Mamba2Module(recurrent_mode=True) requires the input tensordict to have "
                    "at least one batch dim (time). Got a 0-d tensordict."
                )
            if tensordict.ndim == 1:
                td = tensordict.unsqueeze(0)
            elif tensordict.ndim == 2:
                td = tensordict
            else:
                td = tensordict.flatten(0, -2)
        else:
            td = tensordict.reshape(-1).unsqueeze(-1)
        in_key, conv_key, ssm_key = self.in_keys[:3]
        value = td.get(in_key)  # (N, T, input_size)
        N, T = value.shape[:2]
        conv = td.get(conv_key, None)  # (N, T, nl, conv_dim, k) | None
        ssm = td.get(ssm_key, None)  # (N, T, nl, h, p, n) | None
        is_init = td.get("is_init", None)
        if is_init is None:
            is_init = torch.zeros(N, T, dtype=torch.bool, device=value.device)  # (N, T)
        else:
            is_init = is_init.reshape(N, T).bool()  # (N, T)
        if conv is None:
            conv0 = value.new_zeros(N, *self.conv_state_shape)  # (N, nl, conv_dim, k)
        else:
            conv0 = conv[:, 0]  # (N, nl, conv_dim, k)
        if ssm is None:
            ssm0 = value.new_zeros(N, *self.ssm_state_shape)  # (N, nl, h, p, n)
        else:
            ssm0 = ssm[:, 0]  # (N, nl, h, p, n)

        if recurrent:
            y, conv_out, ssm_out = self._forward_sequence(value, conv0, ssm0, is_init)
        else:
            y, conv_out, ssm_out = self._forward_step(value[:, 0], conv0, ssm0, is_init[:, 0])
            y, conv_out, ssm_out = y[:, None], conv_out[:, None], ssm_out[:, None]
        td.set(self.out_keys[0], y)  # (N, T, hidden)
        td.set(self.out_keys[1], conv_out)  # (N, T, nl, conv_dim, k)
        td.set(self.out_keys[2], ssm_out)  # (N, T, nl, h, p, n)
        if shape != td.shape or td is not tensordict:
            tensordict.update(td.reshape(shape))
        return tensordict

    def _forward_step(
        self, x: Tensor, conv: Tensor, ssm: Tensor, is_init: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        # x (N, input_size), conv (N, nl, conv_dim, k), ssm (N, nl, h, p, n), is_init (N,)
        h = self.in_proj(x)  # (N, hidden)
        convs, ssms = [], []
        for i, (norm, layer) in enumerate(zip(self.norms, self.layers)):
            out, c, s = layer.step(norm(h), conv[:, i], ssm[:, i], is_init)  # (N, hidden), ...
            h = h + out  # (N, hidden)
            convs.append(c)
            ssms.append(s)
        # (N, hidden), (N, nl, conv_dim, k), (N, nl, h, p, n)
        return self.norm_f(h), torch.stack(convs, 1), torch.stack(ssms, 1)

    def _forward_sequence(
        self, x: Tensor, conv: Tensor, ssm: Tensor, is_init: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        # x (N, T, input_size), conv (N, nl, conv_dim, k), ssm (N, nl, h, p, n), is_init (N, T)
        N, T = x.shape[:2]
        all_states = self.next_states != "last"
        h = self.in_proj(x)  # (N, T, hidden)
        convs, ssms = [], []
        for i, (norm, layer) in enumerate(zip(self.norms, self.layers)):
            out, c, s = layer.forward_sequence(
                norm(h), conv[:, i], ssm[:, i], is_init, return_all_states=all_states
            )  # (N, T, hidden), (N, T, conv_dim, k) | (N, conv_dim, k), ...
            h = h + out  # (N, T, hidden)
            convs.append(c)
            ssms.append(s)
        if all_states:
            conv_out = torch.stack(convs, 2)  # (N, T, nl, conv_dim, k)
            ssm_out = torch.stack(ssms, 2)  # (N, T, nl, h, p, n)
            if self.next_states == "traj_end":
                end = torch.cat([is_init[:, 1:], is_init.new_ones(N, 1)], 1)  # (N, T)
                conv_out = torch.where(end[:, :, None, None, None], conv_out, 0.0)
                ssm_out = torch.where(end[:, :, None, None, None, None], ssm_out, 0.0)
        else:
            conv_last = torch.stack(convs, 1)  # (N, nl, conv_dim, k)
            ssm_last = torch.stack(ssms, 1)  # (N, nl, h, p, n)
            conv_out = F.pad(conv_last[:, None], (0,) * 6 + (T - 1, 0))  # (N, T, nl, conv_dim, k)
            ssm_out = F.pad(ssm_last[:, None], (0,) * 8 + (T - 1, 0))  # (N, T, nl, h, p, n)
        return self.norm_f(h), conv_out, ssm_out  # (N, T, hidden), ...
