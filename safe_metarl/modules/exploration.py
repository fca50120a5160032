r"""Temporally correlated exploration: the policy's noise held for several steps.

The policy's actions are class-K gains, slow variables whose effect on fuel and safety
builds up over many steps. White noise (a fresh draw every step) perturbs a gain for one
step only: its effect on the return is about `1 / T` of a persistent change, so the
policy-gradient signal on "use a lower gain" is buried in the return's noise (measured on
cruise control: PPO needs millions of frames to move a gain at all). Holding the standard
normal draw for `period` steps,

$$
a_t = \tanh(\mu(h_t) + \sigma(h_t)\,\varepsilon_{\lfloor k_t / P \rfloor}),
\qquad \varepsilon \sim \mathcal N(0, I),
$$

(`k_t` the step in the episode, `P = period`) perturbs the gain schedule over a whole
segment, so the return sees the effect of a persistent change. This is the "sticky" form of
generalized state-dependent exploration (gSDE, Raffin et al. 2022): each step is still
scored with the per-step `TanhNormal(μ, σ)` log-probability, which is what PPO's ratio and
SAC's behaviour data need; `period = 1` is ordinary white noise.

[`HeldNoise`][safe_metarl.modules.exploration.HeldNoise] runs after the actor in the collector's policy and replaces the actor's
sample; the held draw lives in the tensordict (`NOISE`, primed per env like a
recurrent state), so batched envs with different episode clocks each keep their own.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import TensorDictPrimer
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import TanhNormal

from safe_metarl import keys

NOISE = "exploration_noise"  # (A,) float32: the standard normal draw currently held


class HeldNoise(TensorDictModuleBase):
    """Replace the actor's sampled action by one whose noise is held for `period` steps.

    Reads `loc`, `scale`, [`STEP_COUNT`][safe_metarl.keys.STEP_COUNT] and the held draw
    `NOISE`; writes `action`, its `TanhNormal` log-probability and
    `("next", NOISE)`. A fresh draw is taken where `step_count % period == 0` (so at
    every episode start). It acts only under `ExplorationType.RANDOM` (as collectors set
    it); otherwise it leaves the actor's output untouched, so deterministic evaluation is
    unaffected.

    Args:
        action_dim: action size.
        period: steps a draw is held (`>= 1`; `1` is white noise).
        generator: optional `torch.Generator` of the draws (default: torch's global one).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from safe_metarl.modules.exploration import HeldNoise, NOISE
        >>> m = HeldNoise(action_dim=2, period=3)
        >>> td = TensorDict({"loc": torch.zeros(4, 2), "scale": torch.ones(4, 2),
        ...                  "step_count": torch.tensor([[0], [1], [2], [3]]),
        ...                  NOISE: torch.zeros(4, 2)}, [4])
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     out = m(td)
        >>> a = out["action"]
        >>> bool((a[1:3] == 0).all())  # mid-period: the held (zero) draw
        True
    """

    def __init__(self, action_dim: int, period: int, generator: torch.Generator | None = None):
        super().__init__()
        if int(period) < 1:
            raise ValueError(f"algo.noise_period must be >= 1 (1 = white noise), got {period}")
        self.action_dim, self.period, self.generator = int(action_dim), int(period), generator
        self.in_keys = [keys.LOC, keys.SCALE, keys.STEP_COUNT, NOISE]
        self.out_keys = [keys.ACTION, keys.SAMPLE_LOG_PROB, ("next", NOISE)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() != ExplorationType.RANDOM:
            return tensordict
        loc, scale = tensordict.get(keys.LOC), tensordict.get(keys.SCALE)
        held = tensordict.get(NOISE, None)
        if held is None:
            held = torch.zeros_like(loc)
        fresh = torch.randn(loc.shape, generator=self.generator, dtype=loc.dtype, device=loc.device)
        step = tensordict.get(keys.STEP_COUNT)  # (..., 1)
        new = (step % self.period) == 0
        eps = torch.where(new, fresh, held.to(loc.dtype))
        dist = TanhNormal(loc, scale, low=-1.0, high=1.0, event_dims=1)
        # strictly inside (-1, 1): the per-step log-probability stays finite
        action = torch.tanh(loc + scale * eps).clamp(-1.0 + 1e-6, 1.0 - 1e-6)
        tensordict.set(keys.ACTION, action)
        tensordict.set(keys.SAMPLE_LOG_PROB, dist.log_prob(action))
        tensordict.set(("next", NOISE), eps)
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Prime `NOISE` (zeros) in the env, like a recurrent state."""
        spec = Composite({NOISE: Unbounded(shape=(self.action_dim,), dtype=torch.float32)})
        return TensorDictPrimer(spec, expand_specs=True)
