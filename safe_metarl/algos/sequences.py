"""Training sequences for recurrent losses: windows cut from the collected stream, burn-in.

Both algorithms replay sequences of `K + L` steps (PPO) or `K + L + 1` steps (SAC: the
next sequence is the root one shifted by a step) whose first `K = burn_in` steps only
rebuild the recurrent state. Two pieces serve both:

- [`SequenceWindows`][safe_metarl.algos.sequences.SequenceWindows] cuts each env's
  contiguous time series into windows of `length` steps whose starts are `stride` apart,
  carrying the tail the next window still needs from one collector batch to the next
  (PPO's context `C` of Algorithm 1, SAC's pending steps).
- [`split_burn_in`][safe_metarl.algos.sequences.split_burn_in] runs the modules over the first `K`
  steps without gradient and hands the recurrent state after step `K - 1` to step `K`,
  zeroed where step `K` starts an episode (TorchRL's GRU/LSTM in recurrent mode take the
  state of the first step as given, even where `is_init` is set there, so a context from
  the previous episode would otherwise leak into the new one).

Why not TorchRL's `BurnInTransform`: it does the first half of `burn_in` but not the reset
at step `K`, and it returns only the last `L` steps, while SAC's burn-in runs inside each
critic (see `safe_metarl.algos.sac`, item 3) and needs every step's output.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from safe_metarl import keys


class SequenceWindows:
    """Cuts each env's time series into windows of `length` steps, `stride` apart.

    Feed it the collector's `(num_envs, T)` batches in order; it prepends the tail left by
    the previous batch and returns the windows completed so far, `(num_envs * n, length)`
    (or `None` when none is complete); `tail` is what the next batch continues from
    (`None` when nothing is left over).

    Args:
        length: steps per window (`K + L` or `K + L + 1`).
        stride: steps between window starts (`L`).
        pad_first: before the first batch (no tail yet), prepend `length - stride` copies
            of its first step marked `is_init` (a context of resets: it carries no
            information), so that every step of the first batch is covered as well.

    Examples:
        >>> from tensordict import TensorDict
        >>> w = SequenceWindows(length=5, stride=3, pad_first=True)
        >>> td = TensorDict({"t": torch.arange(6.0).expand(2, 6),
        ...                  "is_init": torch.zeros(2, 6, 1, dtype=torch.bool)}, [2, 6])
        >>> out = w(td)
        >>> out["t"][0].tolist(), out["is_init"][0, :, 0].tolist()
        ([0.0, 0.0, 0.0, 1.0, 2.0], [True, True, False, False, False])
        >>> w.tail["t"][0].tolist()
        [4.0, 5.0]
    """

    def __init__(self, length: int, stride: int, pad_first: bool = False):
        if not 1 <= stride <= length:
            raise ValueError(
                f"SequenceWindows needs 1 <= stride <= length, got stride={stride}, length={length}"
            )
        self.length, self.stride, self.pad_first = int(length), int(stride), bool(pad_first)
        self.tail: TensorDictBase | None = None

    def reset(self) -> None:
        """Forget the tail (a new collector starts new episodes)."""
        self.tail = None

    def state_dict(self, sparse: Sequence = ()) -> dict | None:
        """The tail for a checkpoint (`None` when there is none).

        The entries `sparse` (recurrent states) are kept only at the tail's steps that can
        start a window, every `stride`-th from its first: a recurrent module reads the
        state of a sequence's first step only (the burn-in replaces the state at step `K`),
        so the others are never read (inspection's Mamba2 actor and critic: 125 MB of
        context down to 1.6 MB). `load_state_dict` writes zeros at the steps left out,
        which gives the same updates to the last bit.
        """
        if self.tail is None:
            return None
        sparse = [k for k in sparse if k in self.tail.keys(True)]
        return {
            "tail": self.tail.exclude(*sparse).to_dict(),
            "steps": self.tail.shape[1],
            "stride": self.stride,
            "starts": [(k, self.tail.get(k)[:, :: self.stride].clone()) for k in sparse],
        }

    def load_state_dict(self, state: dict | None) -> None:
        """Restore `state_dict`'s tail (also a plain `tail.to_dict()`, every step kept)."""
        if state is None:
            self.tail = None
            return
        if "starts" not in state:  # a checkpoint that kept every step
            self.tail = TensorDict.from_dict(state, batch_dims=2)
            return
        tail = TensorDict.from_dict(state["tail"], batch_dims=2)
        steps = int(state["steps"])
        if tail.shape[1] != steps:
            raise ValueError(f"checkpoint context of {tail.shape[1]} steps, expected {steps}")
        # the kept steps are every `stride`-th of the run that saved it (older checkpoints
        # do not say which stride: their kept-step count must match this one's)
        saved = int(state.get("stride", self.stride))
        kept = len(range(0, steps, self.stride))
        for k, starts in state["starts"]:
            if saved != self.stride or starts.shape[1] != kept:
                raise ValueError(
                    f"checkpoint context kept the recurrent state {k!r} every {saved} steps "
                    f"({starts.shape[1]} of {steps}), but these sequences start every "
                    f"{self.stride}: resume with the run's own sequence settings (its "
                    "config.yaml), or start the run afresh"
                )
            full = starts.new_zeros((starts.shape[0], steps, *starts.shape[2:]))
            full[:, :: self.stride] = starts
            tail.set(k, full)
        self.tail = tail

    def _reset_context(self, data: TensorDictBase) -> TensorDictBase:
        ctx = data[:, :1].expand(data.shape[0], self.length - self.stride).clone()
        ctx.set(keys.IS_INIT, torch.ones_like(ctx.get(keys.IS_INIT)))
        return ctx

    def __call__(self, data: TensorDictBase) -> TensorDictBase | None:
        head = self.tail
        if head is None and self.pad_first and self.length > self.stride:
            head = self._reset_context(data)
        pend = data if head is None else torch.cat([head, data], 1)
        steps = pend.shape[1]
        n = (steps - self.length) // self.stride + 1 if steps >= self.length else 0
        if n == 0:
            self.tail = pend
            return None
        starts = range(0, n * self.stride, self.stride)
        windows = torch.stack([pend[:, s : s + self.length] for s in starts], 1)  # (N, n, length)
        self.tail = pend[:, n * self.stride :].clone() if steps > n * self.stride else None
        return windows.reshape(-1, self.length)


def zero_first_states(td: TensorDictBase, state_keys: Sequence) -> TensorDictBase:
    """Zero the recurrent states `state_keys` of sequences `td` `(n, S)` at their first
    step, in place (Algorithm 1 runs the burn-in from a zero state)."""
    for k in state_keys:
        td.get(k)[:, 0].zero_()
    return td


def split_burn_in(
    td: TensorDictBase,
    burn_in: int,
    modules: Sequence[TensorDictModuleBase],
    state_keys: Sequence,
) -> tuple[TensorDictBase, TensorDictBase]:
    """Burn the recurrent state in over the first `K = burn_in` steps of `td` `(..., K + L)`.

    Runs `modules` in order over steps `[0, K)` under `torch.no_grad()` (call it inside
    `set_recurrent_mode(True)`), then sets each recurrent state `k` of `state_keys` at the
    first of the remaining `L` steps to `("next", k)` after step `K - 1`, zero where
    `is_init` is set at step `K`; the other `L - 1` steps keep the stored state (zeros
    where `td` has none: a recurrent module reads the state of a sequence's first step only).

    Args:
        td: sequences, the time dim last among the batch dims.
        burn_in: `K` (> 0, < the sequence length).
        modules: the modules whose recurrent states are burnt in (their outputs over the
            burn-in steps are detached).
        state_keys: the states they read (`<prefix>_*`) and write under `"next"`.

    Returns:
        `(warm, rest)`: the first `K` steps with the modules' outputs, and the last `L`
        steps, their states at step 0 burnt in.
    """
    K = int(burn_in)
    if td.ndim < 1 or not 0 < K < td.shape[-1]:
        raise ValueError(
            f"burn_in={K} needs sequences longer than {K} steps along the last batch dim, "
            f"got batch shape {tuple(td.shape)}"
        )
    t = td.ndim - 1  # time dim
    warm, rest = td[..., :K], td[..., K:]
    with torch.no_grad():
        for module in modules:
            warm = module(warm)
    if not state_keys:
        return warm, rest
    reset = rest.get(keys.IS_INIT).select(t, 0)  # (*B, 1)
    stored = rest.keys()
    for k in state_keys:
        state = warm.get(("next", k)).select(t, K - 1)  # (*B, *S)
        state = torch.where(reset.reshape(*reset.shape[:-1], *[1] * (state.ndim - t)), 0.0, state)
        if k in stored:
            later = rest.get(k).narrow(t, 1, rest.shape[-1] - 1)
        else:
            later = state.new_zeros(*state.shape[:t], rest.shape[-1] - 1, *state.shape[t:])
        rest.set(k, torch.cat([state.unsqueeze(t), later], t))  # (*B, L, *S)
    return warm, rest
