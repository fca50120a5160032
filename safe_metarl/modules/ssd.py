"""Mamba2's maths in pure PyTorch: the SSD chunked scan and the Mamba2 block.

Mamba2 (Dao & Gu, 2024, "Transformers are SSMs") replaces the GRU/LSTM cell with a
selective state space model whose per-head transition is a *scalar* decay
`exp(dt * A)`. That makes two execution paths available from the same parameters:

* a single-step recurrence ([`Mamba2Block.step`][safe_metarl.modules.ssd.Mamba2Block.step]), used by collectors, and
* a chunked parallel scan ("state space duality", [`Mamba2Block.forward_sequence`][safe_metarl.modules.ssd.Mamba2Block.forward_sequence]),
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

The TorchRL recurrent module built from a stack of these blocks is
[`Mamba2Module`][safe_metarl.modules.mamba2.Mamba2Module]; the scan-versus-step timing is
`safe_metarl.bench.mamba2`.

If the optional `mamba_ssm` package imports and the inputs live on CUDA, the SSM part of
the sequence path runs in its fused Triton kernel (`mamba_chunk_scan_combined`); everything
else, and every CPU run, uses the pure-PyTorch code in this file.
"""

from __future__ import annotations

import importlib.util
import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Mamba2Block", "RMSNorm", "ssd_chunked_scan"]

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
        is discarded, conv window included). Equals looping [`step`][safe_metarl.modules.ssd.Mamba2Block.step] (with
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
        """Alias of [`forward_sequence`][safe_metarl.modules.ssd.Mamba2Block.forward_sequence] (final states)."""
        return self.forward_sequence(x, conv_state, ssm_state, is_init)
