"""A pure-PyTorch Mamba2 (SSD) recurrent module speaking TorchRL's recurrent protocol.

Mamba2 (Dao & Gu, 2024, "Transformers are SSMs") replaces the GRU/LSTM cell with a
selective state space model whose per-head transition is a *scalar* decay
`exp(dt * A)`. That makes two execution paths available from the same parameters:

* a single-step recurrence ([`Mamba2Block.step`][safe_metarl.modules.mamba2.Mamba2Block.step]), used by collectors, and
* a chunked parallel scan ("state space duality", [`Mamba2Block.forward_sequence`][safe_metarl.modules.mamba2.Mamba2Block.forward_sequence]),
  used on whole `(B, T)` batches in losses / burn-in.

Both paths agree to float32 round-off, including across episode boundaries marked by
`is_init`: a reset at step `t` means the recurrent state carried *into* step `t` is
zero, for the SSM state and for the short causal-convolution window alike.

Letters in the shape comments (mamba2-minimal style):

```
b: batch              l, s: time step (inside a chunk for the chunked tensors)
c: chunk index        z, y: chunk boundary index (c + 1 of them)
h: head               p: head dim           n: state dim (d_state)
g: group (ngroups)    k: conv tap (d_conv)  d: d_model / conv_dim / d_inner
```

[`Mamba2Module`][safe_metarl.modules.mamba2.Mamba2Module] wraps a stack of blocks as a drop-in for
`torchrl.modules.GRUModule` (same key conventions, same `recurrent_mode`
handling, a `make_tensordict_primer` method). Per environment, the recurrent state is two
tensors (not flattened):

* conv state: `(num_layers, conv_dim, d_conv)` with
  `conv_dim = expand * hidden_size + 2 * ngroups * d_state`; the last `d_conv` raw inputs
  of the causal depthwise convolution (oldest first);
* ssm state: `(num_layers, nheads, headdim, d_state)` with
  `nheads = expand * hidden_size // headdim`.

If the optional `mamba_ssm` package imports and the inputs live on CUDA, the SSM part of
the sequence path runs in its fused Triton kernel (`mamba_chunk_scan_combined`); everything
else, and every CPU run, uses the pure-PyTorch code in this file.
"""

from __future__ import annotations

import copy
import importlib.util
import math
import time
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

__all__ = [
    "Mamba2Block",
    "Mamba2Module",
    "RMSNorm",
    "benchmark_scan_vs_step",
    "ssd_chunked_scan",
]

# ``mamba_ssm`` is looked up, not imported: importing it pulls in triton (and on CPU-only
# machines may fail), so the actual import is deferred to the first CUDA call.
_has_mamba_ssm: bool = importlib.util.find_spec("mamba_ssm") is not None
_mamba_chunk_scan_combined = None  # the kernel, once imported
_mamba_import_failed = False


def _load_mamba_kernel():
    """Returns `mamba_ssm`'s `mamba_chunk_scan_combined` or `None` if unusable."""
    global _mamba_chunk_scan_combined, _mamba_import_failed
    if not _has_mamba_ssm or _mamba_import_failed:
        return None
    if _mamba_chunk_scan_combined is None:
        try:
            from mamba_ssm.ops.triton.ssd_combined import mamba_chunk_scan_combined
        except Exception:  # ImportError, triton/CUDA mismatches, ...
            _mamba_import_failed = True
            return None
        _mamba_chunk_scan_combined = mamba_chunk_scan_combined
    return _mamba_chunk_scan_combined


# ---------------------------------------------------------------------------------------
# building blocks
# ---------------------------------------------------------------------------------------
class RMSNorm(nn.Module):
    """RMS normalisation with an optional SiLU gate (Mamba2's `RMSNormGated`).

    With a gate `z` the input is first multiplied by `silu(z)` and then normalised
    ("norm after gate", as in Mamba2).

    Args:
        d: the normalised (last) dimension.
        eps: the variance floor.

    Examples:
        >>> norm = RMSNorm(8)
        >>> norm(torch.randn(2, 8), z=torch.randn(2, 8)).shape
        torch.Size([2, 8])
    """

    def __init__(self, d: int, eps: float = 1e-5, device=None, dtype=None) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(d, device=device, dtype=dtype))  # (d,)

    def forward(self, x: Tensor, z: Tensor | None = None) -> Tensor:
        """Normalises `x` (`(..., d)`), gated by `silu(z)` (`(..., d)`) if given."""
        if z is not None:
            x = x * F.silu(z)  # (..., d)
        rms = torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps)  # (..., 1)
        return x * rms * self.weight  # (..., d)


def _segsum(a: Tensor) -> Tensor:
    """Segment sums of log-decays, finite everywhere.

    `out[..., i, j] = a[..., j + 1] + ... + a[..., i]` for `j <= i` (0 on the diagonal)
    and 0 above the diagonal. Built from a cumulative sum of *finite* values only: callers
    mask the entries they do not want with `torch.where(valid, out, -inf)` right before
    `exp`, so no `-inf` ever flows through a `cumsum` (that would give NaN gradients).

    Args:
        a: log-decays, shape `(..., T)`.

    Returns:
        Tensor of shape `(..., T, T)`.
    """
    T = a.shape[-1]
    strict_lower = torch.ones(T, T, dtype=torch.bool, device=a.device).tril(-1)  # (T, T)
    a_rep = a[..., :, None].expand(*a.shape, T)  # (..., T, T): a_rep[..., i, j] = a[i]
    a_rep = torch.where(strict_lower, a_rep, 0.0)  # (..., T, T): keep i > j
    return a_rep.cumsum(-2)  # (..., T, T)


def ssd_chunked_scan(
    X: Tensor,
    a: Tensor,
    B: Tensor,
    C: Tensor,
    chunk_size: int,
    initial_state: Tensor | None = None,
    seg_id: Tensor | None = None,
    return_all_states: bool = False,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Chunked SSD scan of `h_t = exp(a_t) h_{t-1} + X_t B_t^T`, `Y_t = h_t C_t`.

    Resets: where `seg_id` (a non-decreasing count of resets up to and including each
    step) changes between a source step `s` and a target step `t`, the contribution of
    `s` to `t` is cut; the initial state only reaches steps with `seg_id == 0`. Cuts
    are applied as masks on the segment-sum matrices right before `exp`.

    Any length `L` is accepted (padded internally to a multiple of `chunk_size` with
    zero inputs and zero log-decays, which leaves outputs and final state untouched).

    Args:
        X: inputs already scaled by `dt`, shape `(b, L, h, p)`.
        a: log-decays `dt * A` (finite, `<= 0`), shape `(b, L, h)`.
        B: input matrices, per head, shape `(b, L, h, n)`.
        C: output matrices, per head, shape `(b, L, h, n)`.
        chunk_size: the chunk length `Q`.
        initial_state: the state before step 0, shape `(b, h, p, n)` (zeros if None).
        seg_id: reset counts, integer, shape `(b, L)` (no resets if None).
        return_all_states: also return the state after every step.

    Returns:
        `(Y, final_state, all_states)` with `Y` of shape `(b, L, h, p)` (without the
        `D` skip), `final_state` `(b, h, p, n)` and `all_states`
        `(b, L, h, p, n)` or `None`.

    Examples:
        >>> b, L, h, p, n = 2, 10, 3, 4, 5
        >>> Y, hT, _ = ssd_chunked_scan(
        ...     torch.randn(b, L, h, p), -torch.rand(b, L, h), torch.randn(b, L, h, n),
        ...     torch.randn(b, L, h, n), chunk_size=4)
        >>> Y.shape, hT.shape
        (torch.Size([2, 10, 3, 4]), torch.Size([2, 3, 4, 5]))
    """
    b, L, h, p = X.shape
    n = B.shape[-1]
    Q = chunk_size
    pad = (-L) % Q
    if initial_state is None:
        initial_state = X.new_zeros(b, h, p, n)  # (b, h, p, n)
    if pad:
        X = F.pad(X, (0, 0, 0, 0, 0, pad))  # (b, Lp, h, p)
        a = F.pad(a, (0, 0, 0, pad))  # (b, Lp, h)
        B = F.pad(B, (0, 0, 0, 0, 0, pad))  # (b, Lp, h, n)
        C = F.pad(C, (0, 0, 0, 0, 0, pad))  # (b, Lp, h, n)
        if seg_id is not None:
            seg_id = torch.cat([seg_id, seg_id[:, -1:].expand(b, pad)], 1)  # (b, Lp)
    Lp = L + pad
    nc = Lp // Q

    Xc = X.reshape(b, nc, Q, h, p)  # (b, c, l, h, p)
    Bc = B.reshape(b, nc, Q, h, n)  # (b, c, l, h, n)
    Cc = C.reshape(b, nc, Q, h, n)  # (b, c, l, h, n)
    ac = a.reshape(b, nc, Q, h).permute(0, 3, 1, 2)  # (b, h, c, l)
    a_cs = ac.cumsum(-1)  # (b, h, c, l)

    causal = torch.ones(Q, Q, dtype=torch.bool, device=X.device).tril()  # (l, s)
    causal_chunks = torch.ones(nc + 1, nc + 1, dtype=torch.bool, device=X.device).tril()  # (z, y)
    if seg_id is not None:
        sc = seg_id.reshape(b, nc, Q)  # (b, c, l)
        # segment id in force at the end of chunk z - 1 (z = 0: before the sequence)
        seg_bound = torch.cat([sc.new_zeros(b, 1), sc[:, :, -1]], 1)  # (b, c + 1)
        intra_valid = causal & (sc[..., :, None] == sc[..., None, :])  # (b, c, l, s)
        intra_valid = intra_valid[:, None]  # (b, 1, c, l, s)
        out_valid = (sc == seg_bound[:, :-1, None])[:, None]  # (b, 1, c, l)
        chunk_valid = causal_chunks & (seg_bound[:, :, None] == seg_bound[:, None, :])  # (b, z, y)
        chunk_valid = chunk_valid[:, None]  # (b, 1, z, y)
    else:
        intra_valid = causal  # (l, s)
        out_valid = None
        chunk_valid = causal_chunks  # (z, y)

    neg_inf = float("-inf")
    # 1. intra-chunk (diagonal blocks): decays between steps of the same chunk
    Lmat = torch.where(intra_valid, _segsum(ac), neg_inf).exp()  # (b, h, c, l, s)
    CB = torch.einsum("bclhn,bcshn->bhcls", Cc, Bc)  # (b, h, c, l, s)
    Y_diag = torch.einsum("bhcls,bcshp->bclhp", CB * Lmat, Xc)  # (b, c, l, h, p)

    # 2. state at the end of each chunk from that chunk's inputs only
    decay_states = Lmat[..., -1, :]  # (b, h, c, s): exp(a_cs[-1] - a_cs[s]), cut at resets
    states = torch.einsum("bcshn,bhcs,bcshp->bchpn", Bc, decay_states, Xc)  # (b, c, h, p, n)

    # 3. inter-chunk recurrence over chunk boundaries (one more segsum, over chunks)
    states = torch.cat([initial_state[:, None], states], 1)  # (b, c + 1, h, p, n)
    a_chunk = F.pad(a_cs[..., -1], (1, 0))  # (b, h, c + 1): total log-decay of chunk z - 1
    decay_chunk = torch.where(chunk_valid, _segsum(a_chunk), neg_inf).exp()  # (b, h, z, y)
    new_states = torch.einsum("bhzy,byhpn->bzhpn", decay_chunk, states)  # (b, c + 1, h, p, n)
    states_in = new_states[:, :-1]  # (b, c, h, p, n): state entering each chunk
    final_state = new_states[:, -1]  # (b, h, p, n)

    # 4. contribution of the state entering each chunk to that chunk's outputs
    if out_valid is not None:
        state_decay_out = torch.where(out_valid, a_cs, neg_inf).exp()  # (b, h, c, l)
    else:
        state_decay_out = a_cs.exp()  # (b, h, c, l)
    Y_off = torch.einsum(
        "bclhn,bchpn,bhcl->bclhp", Cc, states_in, state_decay_out
    )  # (b, c, l, h, p)

    Y = (Y_diag + Y_off).reshape(b, Lp, h, p)[:, :L]  # (b, L, h, p)

    all_states = None
    if return_all_states:
        intra = torch.einsum("bhcls,bcshn,bcshp->bclhpn", Lmat, Bc, Xc)  # (b, c, l, h, p, n)
        carried = torch.einsum(
            "bhcl,bchpn->bclhpn", state_decay_out, states_in
        )  # (b, c, l, h, p, n)
        all_states = (intra + carried).reshape(b, Lp, h, p, n)[:, :L]  # (b, L, h, p, n)
    return Y, final_state, all_states


# ---------------------------------------------------------------------------------------
# Mamba2 block
# ---------------------------------------------------------------------------------------
class Mamba2Block(nn.Module):
    """One Mamba2 mixer: in-projection, causal depthwise conv, SSD, gated RMSNorm, out-projection.

    `in_proj` maps `d_model` to `[z, x, B, C, dt]`; `x, B, C` go through a causal
    depthwise conv1d of width `d_conv` and SiLU; the SSM has one scalar decay per head
    (`A = -exp(A_log)`, `dt = softplus(dt + dt_bias)`), a `D` skip, output gating
    `y * silu(z)` folded into an RMSNorm, and `out_proj` back to `d_model`.

    Recurrent state (per batch row):

    * `conv_state`: `(conv_dim, d_conv)`, the last `d_conv` conv inputs, oldest first;
      `conv_dim = d_inner + 2 * ngroups * d_state`.
    * `ssm_state`: `(nheads, headdim, d_state)`.

    Args:
        d_model: input/output features.
        d_state: SSM state size `n` per head.
        headdim: head dim `p`; `expand * d_model` must be a multiple of it.
        expand: `d_inner = expand * d_model`.
        d_conv: causal conv width.
        chunk_size: chunk length of the parallel scan.
        ngroups: number of `B`/`C` groups shared by `nheads // ngroups` heads.
        dt_min, dt_max, dt_init_floor: range of the initial `softplus(dt_bias)`.
        A_init_range: range of the initial `-A`.
        norm_eps: RMSNorm epsilon.
        use_fast_path: use `mamba_ssm`'s kernel for the sequence path when it is
            installed and the input is on CUDA (falls back silently otherwise).

    Examples:
        >>> block = Mamba2Block(d_model=16, d_state=8, headdim=8, chunk_size=8)
        >>> x = torch.randn(3, 20, 16)
        >>> conv, ssm = block.initial_state(3)
        >>> y, conv, ssm = block.forward_sequence(x, conv, ssm)
        >>> y.shape, conv.shape, ssm.shape
        (torch.Size([3, 20, 16]), torch.Size([3, 48, 4]), torch.Size([3, 4, 8, 8]))
        >>> y_t, conv, ssm = block.step(x[:, 0], conv, ssm)
        >>> y_t.shape
        torch.Size([3, 16])
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        headdim: int = 32,
        expand: int = 2,
        d_conv: int = 4,
        chunk_size: int = 32,
        ngroups: int = 1,
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
        A_init_range: tuple[float, float] = (1.0, 16.0),
        norm_eps: float = 1e-5,
        use_fast_path: bool = True,
        device=None,
        dtype=None,
    ) -> None:
        super().__init__()
        fk = {"device": device, "dtype": dtype}
        self.d_model = d_model
        self.d_state = d_state
        self.headdim = headdim
        self.expand = expand
        self.d_conv = d_conv
        self.chunk_size = chunk_size
        self.ngroups = ngroups
        self.use_fast_path = use_fast_path
        self.d_inner = expand * d_model
        if self.d_inner % headdim:
            raise ValueError(
                f"expand * d_model = {self.d_inner} is not a multiple of headdim={headdim}."
            )
        self.nheads = self.d_inner // headdim
        if self.nheads % ngroups:
            raise ValueError(f"nheads={self.nheads} is not a multiple of ngroups={ngroups}.")
        if chunk_size < 1 or d_conv < 1:
            raise ValueError("chunk_size and d_conv must be positive.")
        self.conv_dim = self.d_inner + 2 * ngroups * d_state
        d_in_proj = 2 * self.d_inner + 2 * ngroups * d_state + self.nheads  # [z, x, B, C, dt]

        self.in_proj = nn.Linear(d_model, d_in_proj, bias=False, **fk)
        self.conv1d = nn.Conv1d(
            self.conv_dim, self.conv_dim, d_conv, groups=self.conv_dim, bias=True, **fk
        )  # weight (conv_dim, 1, d_conv), bias (conv_dim,)

        # softplus(dt_bias) log-uniform in [dt_min, dt_max] (inverse softplus below)
        u = torch.rand(self.nheads, device=device)  # (h,)
        dt = torch.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))  # (h,)
        dt = dt.clamp(min=dt_init_floor)  # (h,)
        dt_bias = dt + torch.log(-torch.expm1(-dt))  # (h,)
        self.dt_bias = nn.Parameter(dt_bias.to(dtype) if dtype else dt_bias)  # (h,)
        A = torch.empty(self.nheads, device=device).uniform_(*A_init_range)  # (h,)
        A_log = torch.log(A)  # (h,)
        self.A_log = nn.Parameter(A_log.to(dtype) if dtype else A_log)  # (h,)
        self.D = nn.Parameter(torch.ones(self.nheads, **fk))  # (h,)
        self.norm = RMSNorm(self.d_inner, eps=norm_eps, **fk)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False, **fk)
        # head -> group map used to broadcast B and C to heads
        self.register_buffer(
            "_head_group",
            torch.arange(self.nheads, device=device) // (self.nheads // ngroups),
            persistent=False,
        )  # (h,)

    # ---- helpers ------------------------------------------------------------------------
    def initial_state(self, batch: int, device=None, dtype=None) -> tuple[Tensor, Tensor]:
        """Zero states: `conv_state (batch, conv_dim, d_conv)`, `ssm_state (batch, h, p, n)`."""
        p = self.in_proj.weight
        device = p.device if device is None else device
        dtype = p.dtype if dtype is None else dtype
        conv = torch.zeros(batch, self.conv_dim, self.d_conv, device=device, dtype=dtype)
        ssm = torch.zeros(
            batch, self.nheads, self.headdim, self.d_state, device=device, dtype=dtype
        )
        return conv, ssm

    def _split_in_proj(self, zxbcdt: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        # zxbcdt: (..., d_in_proj) -> z (..., d_inner), xBC (..., conv_dim), dt (..., h)
        return torch.split(zxbcdt, [self.d_inner, self.conv_dim, self.nheads], dim=-1)

    def _split_xbc(self, xBC: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        # xBC: (..., conv_dim) -> x (..., h, p), B (..., h, n), C (..., h, n)
        gn = self.ngroups * self.d_state
        x, B, C = torch.split(xBC, [self.d_inner, gn, gn], dim=-1)
        x = x.unflatten(-1, (self.nheads, self.headdim))  # (..., h, p)
        B = B.unflatten(-1, (self.ngroups, self.d_state))  # (..., g, n)
        C = C.unflatten(-1, (self.ngroups, self.d_state))  # (..., g, n)
        if self.ngroups == 1:
            B = B.expand(*B.shape[:-2], self.nheads, self.d_state)  # (..., h, n)
            C = C.expand(*C.shape[:-2], self.nheads, self.d_state)  # (..., h, n)
        else:
            B = B.index_select(-2, self._head_group)  # (..., h, n)
            C = C.index_select(-2, self._head_group)  # (..., h, n)
        return x, B, C

    # ---- single step --------------------------------------------------------------------
    def step(
        self,
        x: Tensor,
        conv_state: Tensor,
        ssm_state: Tensor,
        is_init: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """One recurrent step.

        Args:
            x: input, shape `(b, d_model)`.
            conv_state: shape `(b, conv_dim, d_conv)`.
            ssm_state: shape `(b, nheads, headdim, d_state)`.
            is_init: optional reset flags, shape `(b,)` or `(b, 1)`: where True, both
                states are zeroed before the step.

        Returns:
            `(y, conv_state, ssm_state)`: `y` of shape `(b, d_model)` and the new states
            (same shapes as the inputs).
        """
        bsz = x.shape[0]
        if is_init is not None:
            reset = is_init.reshape(bsz).bool()  # (b,)
            conv_state = torch.where(reset[:, None, None], 0.0, conv_state)  # (b, d, k)
            ssm_state = torch.where(reset[:, None, None, None], 0.0, ssm_state)  # (b, h, p, n)
        zxbcdt = self.in_proj(x)  # (b, d_in_proj)
        z, xBC, dt = self._split_in_proj(zxbcdt)  # (b, d_inner), (b, conv_dim), (b, h)

        conv_state = torch.cat([conv_state[..., 1:], xBC[..., None]], -1)  # (b, conv_dim, k)
        xBC = (conv_state * self.conv1d.weight[:, 0]).sum(-1) + self.conv1d.bias  # (b, conv_dim)
        xBC = F.silu(xBC)  # (b, conv_dim)
        xs, B, C = self._split_xbc(xBC)  # (b, h, p), (b, h, n), (b, h, n)

        A = -torch.exp(self.A_log)  # (h,)
        dt = F.softplus(dt + self.dt_bias)  # (b, h)
        dA = torch.exp(dt * A)  # (b, h)
        dBx = (dt[..., None] * xs)[..., None] * B[:, :, None, :]  # (b, h, p, n)
        ssm_state = ssm_state * dA[..., None, None] + dBx  # (b, h, p, n)
        y = torch.einsum("bhpn,bhn->bhp", ssm_state, C)  # (b, h, p)
        y = y + self.D[:, None] * xs  # (b, h, p)
        y = y.reshape(bsz, self.d_inner)  # (b, d_inner)
        y = self.norm(y, z)  # (b, d_inner)
        return self.out_proj(y), conv_state, ssm_state  # (b, d_model), (b, d, k), (b, h, p, n)

    # ---- whole sequence -----------------------------------------------------------------
    def _conv_sequence(
        self,
        xBC: Tensor,
        conv_state: Tensor,
        is_init: Tensor | None,
        return_all_states: bool,
    ) -> tuple[Tensor, Tensor]:
        """Causal depthwise conv over a sequence, seeded with `conv_state`, cut at resets.

        Returns the (pre-activation) conv output `(b, L, conv_dim)` and either the final
        window `(b, conv_dim, k)` or, with `return_all_states`, every window
        `(b, L, conv_dim, k)`.
        """
        L = xBC.shape[1]
        K = self.d_conv
        weight = self.conv1d.weight  # (conv_dim, 1, k)
        bias = self.conv1d.bias  # (conv_dim,)
        # padded[..., t + j] is tap j of step t, i.e. the input of step t - (k - 1) + j
        padded = torch.cat(
            [conv_state[..., 1:], xBC.transpose(1, 2)], -1
        )  # (b, conv_dim, L + k - 1)
        valid = None
        if is_init is not None:
            pos = torch.arange(L, device=xBC.device)  # (L,)
            start = torch.where(is_init, pos, -K).cummax(1).values  # (b, L): last reset <= t
            src = pos[:, None] - (K - 1) + torch.arange(K, device=xBC.device)  # (L, k)
            valid = src >= start[..., None]  # (b, L, k): tap j comes from the current segment
        if return_all_states:
            windows = padded.unfold(-1, K, 1)  # (b, conv_dim, L, k)
            if valid is not None:
                windows = torch.where(valid[:, None], windows, 0.0)  # (b, conv_dim, L, k)
            out = torch.einsum("bdlk,dk->bld", windows, weight[:, 0]) + bias  # (b, L, conv_dim)
            return out, windows.permute(0, 2, 1, 3)  # (b, L, conv_dim), (b, L, conv_dim, k)
        if valid is None:
            out = F.conv1d(padded, weight, bias, groups=self.conv_dim)  # (b, conv_dim, L)
            return out.transpose(1, 2), padded[..., -K:]  # (b, L, conv_dim), (b, conv_dim, k)
        out = 0.0
        for j in range(K):  # one masked tap at a time: no (b, conv_dim, L, k) buffer
            tap = torch.where(valid[:, None, :, j], padded[..., j : j + L], 0.0)  # (b, conv_dim, L)
            out = out + tap * weight[:, 0, j, None]  # (b, conv_dim, L)
        out = out + bias[:, None]  # (b, conv_dim, L)
        last = torch.where(valid[:, None, -1], padded[..., -K:], 0.0)  # (b, conv_dim, k)
        return out.transpose(1, 2), last  # (b, L, conv_dim), (b, conv_dim, k)

    def forward_sequence(
        self,
        x: Tensor,
        conv_state: Tensor | None = None,
        ssm_state: Tensor | None = None,
        is_init: Tensor | None = None,
        return_all_states: bool = False,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Chunked parallel scan over a whole sequence.

        Starts from the stored `conv_state`/`ssm_state` and, at each step where
        `is_init` is True, restarts from zero states (the state carried *into* that step
        is discarded, conv window included). Equals looping [`step`][safe_metarl.modules.mamba2.Mamba2Block.step] (with
        `is_init`) to float32 round-off.

        Args:
            x: inputs, shape `(b, L, d_model)`, any `L >= 1`.
            conv_state: shape `(b, conv_dim, d_conv)` (zeros if None).
            ssm_state: shape `(b, nheads, headdim, d_state)` (zeros if None).
            is_init: reset flags, bool, shape `(b, L)` or `(b, L, 1)` (no resets if None).
            return_all_states: return the states after *every* step instead of the final
                ones (costs `O(b L nheads headdim d_state)` memory).

        Returns:
            `(y, conv_state, ssm_state)`: `y` of shape `(b, L, d_model)`; the final
            states `(b, conv_dim, d_conv)` and `(b, nheads, headdim, d_state)`, or with
            `return_all_states` `(b, L, conv_dim, d_conv)` and
            `(b, L, nheads, headdim, d_state)`.
        """
        bsz, L, _ = x.shape
        if conv_state is None or ssm_state is None:
            conv0, ssm0 = self.initial_state(bsz, device=x.device, dtype=x.dtype)
            conv_state = conv0 if conv_state is None else conv_state
            ssm_state = ssm0 if ssm_state is None else ssm_state
        if is_init is not None:
            is_init = is_init.reshape(bsz, L).bool()  # (b, L)
            # a reset at step 0 is just a zero initial state ...
            conv_state = torch.where(is_init[:, 0, None, None], 0.0, conv_state)  # (b, d, k)
            ssm_state = torch.where(is_init[:, 0, None, None, None], 0.0, ssm_state)  # (b, h, p, n)
            # ... and without later resets the masking machinery can be skipped
            if not bool(is_init[:, 1:].any()):
                is_init = None

        zxbcdt = self.in_proj(x)  # (b, L, d_in_proj)
        z, xBC, dt = self._split_in_proj(zxbcdt)  # (b, L, d_inner), (b, L, conv_dim), (b, L, h)
        xBC, conv_out = self._conv_sequence(xBC, conv_state, is_init, return_all_states)
        xBC = F.silu(xBC)  # (b, L, conv_dim)
        xs, B, C = self._split_xbc(xBC)  # (b, L, h, p), (b, L, h, n), (b, L, h, n)
        A = -torch.exp(self.A_log)  # (h,)

        kernel = None
        if self.use_fast_path and is_init is None and x.is_cuda and not return_all_states:
            kernel = _load_mamba_kernel()  # no resets after step 0 here
        if kernel is not None:
            y, ssm_out = self._ssd_fast(kernel, xs, dt, A, xBC, ssm_state)
        else:
            dt = F.softplus(dt + self.dt_bias)  # (b, L, h)
            seg_id = None if is_init is None else is_init.long().cumsum(1)  # (b, L)
            y, ssm_out, all_states = ssd_chunked_scan(
                xs * dt[..., None],  # (b, L, h, p)
                dt * A,  # (b, L, h)
                B,
                C,
                self.chunk_size,
                initial_state=ssm_state,
                seg_id=seg_id,
                return_all_states=return_all_states,
            )  # (b, L, h, p), (b, h, p, n), (b, L, h, p, n) | None
            if return_all_states:
                ssm_out = all_states  # (b, L, h, p, n)
            y = y + self.D[:, None] * xs  # (b, L, h, p)
        y = y.reshape(bsz, L, self.d_inner)  # (b, L, d_inner)
        y = self.norm(y, z)  # (b, L, d_inner)
        return self.out_proj(y), conv_out, ssm_out  # (b, L, d_model), conv, ssm

    def _ssd_fast(
        self,
        kernel,
        xs: Tensor,
        dt: Tensor,
        A: Tensor,
        xBC: Tensor,
        ssm_state: Tensor,
    ) -> tuple[Tensor, Tensor]:
        """`mamba_ssm` kernel for the SSD part (no resets: step-0 resets are already applied).

        `xs` `(b, L, h, p)`, raw `dt` `(b, L, h)`, `A` `(h,)`, activated `xBC`
        `(b, L, conv_dim)`; returns `y` `(b, L, h, p)` (`D` skip included) and the
        final ssm state `(b, h, p, n)`.
        """
        gn = self.ngroups * self.d_state
        _, B, C = torch.split(xBC, [self.d_inner, gn, gn], dim=-1)
        B = B.unflatten(-1, (self.ngroups, self.d_state)).contiguous()  # (b, L, g, n)
        C = C.unflatten(-1, (self.ngroups, self.d_state)).contiguous()  # (b, L, g, n)
        y, final = kernel(
            xs.contiguous(),  # (b, L, h, p)
            dt.contiguous(),  # (b, L, h)
            A,  # (h,)
            B,
            C,
            self.chunk_size,
            D=self.D,
            z=None,
            dt_bias=self.dt_bias,
            initial_states=ssm_state.contiguous(),
            dt_softplus=True,
            return_final_states=True,
        )  # (b, L, h, p), (b, h, p, n)
        return y, final.to(xs.dtype)

    def forward(
        self,
        x: Tensor,
        conv_state: Tensor | None = None,
        ssm_state: Tensor | None = None,
        is_init: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Alias of [`forward_sequence`][safe_metarl.modules.mamba2.Mamba2Block.forward_sequence] (final states)."""
        return self.forward_sequence(x, conv_state, ssm_state, is_init)


# ---------------------------------------------------------------------------------------
# TorchRL module
# ---------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------
# benchmark
# ---------------------------------------------------------------------------------------
def benchmark_scan_vs_step(
    L: int = 256,
    batch: int = 16,
    d_model: int = 32,
    d_state: int = 16,
    headdim: int = 32,
    chunk_size: int = 32,
    repeats: int = 5,
    backward: bool = False,
    reset_every: int | None = None,
    num_threads: int | None = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
) -> float:
    """Times the chunked scan against the step loop on one block.

    Args:
        L: sequence length.
        batch: batch size.
        d_model, d_state, headdim, chunk_size: block sizes.
        repeats: timed repetitions (the best is kept), after one warm-up.
        backward: time forward + backward instead of forward under `no_grad`.
        reset_every: also mark `is_init` every that many steps (staggered across the
            batch), which exercises the masked (reset-aware) scan; `None`: only step 0.
        num_threads: temporarily set `torch.set_num_threads` (CPU timings on a loaded
            machine are much steadier with 1).
        device: where to run.
        seed: RNG seed.

    Returns:
        `time(step loop) / time(chunked scan)`: values above 1 mean the scan is faster.

    Examples:
        >>> ratio = benchmark_scan_vs_step(L=64, batch=2, repeats=1)
        >>> ratio > 0
        True
    """
    gen_state = torch.random.get_rng_state()
    prev_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    torch.manual_seed(seed)
    try:
        block = Mamba2Block(
            d_model, d_state=d_state, headdim=headdim, chunk_size=chunk_size, device=device
        )
        x = torch.randn(batch, L, d_model, device=device)  # (b, L, d_model)
        is_init = torch.zeros(batch, L, dtype=torch.bool, device=device)  # (b, L)
        is_init[:, 0] = True
        if reset_every:
            for row in range(batch):
                is_init[row, (row % reset_every) :: reset_every] = True
        conv0, ssm0 = block.initial_state(batch)

        def run_scan():
            y, _, _ = block.forward_sequence(x, conv0, ssm0, is_init)
            return y

        def run_step():
            conv, ssm = conv0, ssm0
            ys = []
            for t in range(L):
                y, conv, ssm = block.step(x[:, t], conv, ssm, is_init[:, t])
                ys.append(y)
            return torch.stack(ys, 1)

        def timed(fn) -> float:
            best = float("inf")
            for i in range(repeats + 1):
                if device != "cpu" and torch.cuda.is_available():
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                if backward:
                    fn().square().mean().backward()
                else:
                    with torch.no_grad():
                        fn()
                if device != "cpu" and torch.cuda.is_available():
                    torch.cuda.synchronize()
                if i:  # the first run is a warm-up
                    best = min(best, time.perf_counter() - t0)
            return best

        return timed(run_step) / timed(run_scan)
    finally:
        torch.random.set_rng_state(gen_state)
        torch.set_num_threads(prev_threads)
