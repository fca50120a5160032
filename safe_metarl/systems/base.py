"""The control-affine system abstraction every scenario implements.

A system is the maths of a scenario and nothing else: drift `f(x, p)`, input matrix
`g(x, p)`, barrier functions `h_j(x, p)` (safe where `h_j >= 0`), an optional control
Lyapunov function `V(x, p)` and an input set `U`, an
[`InputSet`][safe_metarl.maths.sets.InputSet] object (a [`Box`][safe_metarl.maths.sets.Box]
`|u_i| <= u_max_i` or a 2-norm [`Ball`][safe_metarl.maths.sets.Ball] `||u||_2 <= u_max`)
scaled by the bound [`u_max`][safe_metarl.systems.base.ControlAffineSystem.u_max]. Systems know
nothing of RL or TorchRL.

One definition, two number types
--------------------------------
`f`, `g`, `barriers` and `clf` are written **once** and evaluate both on plain
tensors and on Differential-Algebra (DA) states, so that the environment's integration, the
autograd ICCBF recursion ([`safe_metarl.safety.iccbf.iccbf_hierarchy`][safe_metarl.safety.iccbf.iccbf_hierarchy]), the DA ICCBF
recursion ([`iccbf_hierarchy_da`][safe_metarl.safety.iccbf.iccbf_hierarchy_da]) and the time-sampled margin
(`safe_metarl.safety.margin`) all come from the same formulas. The rules (see
`safe_metarl.systems.ops` for the full list):

* read components as `x[..., i]` (a `(B,)` tensor or a DA of batch `(B,)`); read
  parameters as `p[name]` (`(B,)` tensors on both paths);
* compute with Python operators and the functions of `safe_metarl.systems.ops`
  (`sqrt sin cos exp log atan atan2 asin acos norm dot sum`), never `torch.*` on a
  state-dependent quantity, no in-place writes, nothing non-smooth (`where`, `clamp`,
  `abs`, `max`): the ICCBF differentiates up to `N + 2` times;
* assemble outputs with `ops.stack(..., dim=-1)` (`f`, `barriers`) and
  `ops.matrix(rows, like=x[..., 0])` (`g`); entries may be numbers, tensors or DA, and
  the result is a DA only when some entry depends on the state, so a constant `g` stays
  a tensor (cheap) on the DA path too. Consumers accept either.

Sketch of a planar docking system in this style (state `[px, py, vx, vy, phi]`, 2-norm
ball input, line-of-sight cone barrier):

```
def f(self, x, p):
    px, py, vx, vy = x[..., 0], x[..., 1], x[..., 2], x[..., 3]
    n = p["mean_motion"]
    return ops.stack((vx, vy, 3 * n * n * px + 2 * n * vy, -2 * n * vx,
                      ops.constant(self.omega, like=px)), dim=-1)

def g(self, x, p):
    inv_m = 1.0 / p["mass"]
    return ops.matrix([[0, 0], [0, 0], [inv_m, 0], [0, inv_m], [0, 0]], like=x[..., 0])

def barriers(self, x, p):
    phi = x[..., 4]
    e = ops.stack((ops.cos(phi), ops.sin(phi)), dim=-1)
    r = ops.stack((x[..., 0] - self.rho * ops.cos(phi),
                   x[..., 1] - self.rho * ops.sin(phi)), dim=-1)
    return ops.stack((ops.dot(r, e) / ops.norm(r) - math.cos(self.gamma),), dim=-1)
```

An inspection Sun-angle barrier is written the same way with `ops.acos` (or
`ops.atan2(ops.norm(cross), ops.dot(a, b))`, better conditioned near 0 and pi).

Shapes: `x` is `(B, n)` (a tensor, or a DA of batch shape `(B, n)`); `f` returns
`(B, n)`, `g` `(B, n, m)`, `barriers` `(B, n_barriers)`, `clf` `(B,)`, each a
tensor or a DA of that batch shape. [`ControlAffineSystem.dynamics`][safe_metarl.systems.base.ControlAffineSystem.dynamics],
[`project_input`][safe_metarl.systems.base.ControlAffineSystem.project_input] and [`u_max`][safe_metarl.systems.base.ControlAffineSystem.u_max] are
tensor-only (the environment's side).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

from safe_metarl.maths.da import DA
from safe_metarl.maths.sets import Box, InputSet

#: a state or a state-dependent quantity: a float64 tensor or a DA of the same batch shape
Num = Tensor | DA


@dataclass(frozen=True)
class HiddenParam:
    """A physical parameter randomised per episode as `U[(1 - delta) p, (1 + delta) p]`.

    Args:
        nominal: nominal value `p̄` (SI units unless the system says otherwise).
        delta: relative spread `δ` (the paper's Table 1); `0` keeps it fixed.
    """

    nominal: float
    delta: float = 0.0

    @property
    def low(self) -> float:
        return (1.0 - self.delta) * self.nominal

    @property
    def high(self) -> float:
        return (1.0 + self.delta) * self.nominal


class ControlAffineSystem:
    """Base class of a control-affine system `ẋ = f(x) + g(x) u`, `u ∈ U`.

    Subclasses set the class attributes and implement [`f`][safe_metarl.systems.base.ControlAffineSystem.f], [`g`][safe_metarl.systems.base.ControlAffineSystem.g],
    [`barriers`][safe_metarl.systems.base.ControlAffineSystem.barriers], [`u_max`][safe_metarl.systems.base.ControlAffineSystem.u_max] and, where the task has one, [`clf`][safe_metarl.systems.base.ControlAffineSystem.clf].

    Attributes:
        name: scenario name.
        state_names: names of the `n` state components.
        control_dim: `m`.
        input_set: the input set `U` (an `InputSet`: `Box()`, `Ball()`, ...), scaled by
            `u_max`.
        barrier_names: names of the barriers `h_j`.
        relative_degrees: relative degree `r_j` of each barrier: `L_g L_f^i h_j = 0`
            for `i < r_j - 1`. The ICCBF hierarchy skips the (identically zero) infimum
            of those levels, and `r_j` is the default order `N_j`: the lowest at which
            the input bound enters the hierarchy. Empty: 1 for every barrier.
        params: the hidden parameters and their nominal values and spreads.
    """

    name: str = "system"
    state_names: tuple[str, ...] = ()
    control_dim: int = 1
    input_set: InputSet = Box()
    barrier_names: tuple[str, ...] = ()
    relative_degrees: tuple[int, ...] = ()
    params: Mapping[str, HiddenParam] = {}

    @property
    def has_clf(self) -> bool:
        """Whether the system defines [`clf`][safe_metarl.systems.base.ControlAffineSystem.clf]
        (a subclass that overrides it has a CLF)."""
        return type(self).clf is not ControlAffineSystem.clf

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def n_barriers(self) -> int:
        return len(self.barrier_names)

    def barrier_relative_degrees(self) -> list[int]:
        """`r_j` per barrier (see the class attributes); 1 where none is declared."""
        rd = list(self.relative_degrees) or [1] * self.n_barriers
        if len(rd) != self.n_barriers or min(rd, default=1) < 1:
            raise ValueError(
                f"{self.name}: relative_degrees must hold one int >= 1 per barrier "
                f"{self.barrier_names}, got {self.relative_degrees}"
            )
        return [int(r) for r in rd]

    def f(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        """Drift `f(x)`: `(B, n) -> (B, n)` (tensor or DA, see the module doc)."""
        raise NotImplementedError

    def g(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        """Input matrix `g(x)`: `(B, n) -> (B, n, m)` (tensor or DA)."""
        raise NotImplementedError

    def barriers(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        """Barrier values `h_j(x)`: `(B, n) -> (B, n_barriers)`; safe where all `>= 0`."""
        raise NotImplementedError

    def clf(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        """CLF value `V(x)`: `(B, n) -> (B,)` (tensor or DA)."""
        raise NotImplementedError(f"system {self.name!r} has no CLF")

    def u_max(self, p: Mapping[str, Tensor]) -> Tensor:
        """Input bound: `(B, m)` per-axis bounds for a box, `(B, 1)` radius for a ball."""
        raise NotImplementedError

    # ----------------------------------------------------------------------------------
    def nominal_params(self, batch: int, dtype=torch.float64, device=None) -> dict[str, Tensor]:
        """Nominal parameters broadcast to a batch (a dict of `(batch,)` tensors)."""
        return {
            k: torch.full((batch,), v.nominal, dtype=dtype, device=device)
            for k, v in self.params.items()
        }

    def dynamics(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor]) -> Tensor:
        """`ẋ = f(x) + g(x) u` for `x (B, n)` and `u (B, m)`."""
        return self.f(x, p) + (self.g(x, p) @ u.unsqueeze(-1)).squeeze(-1)

    def project_input(self, u: Tensor, p: Mapping[str, Tensor]) -> Tensor:
        """Saturate `u (B, m)` onto `U`: its projection (`InputSet.project`)."""
        return self.input_set.project(u, self.u_max(p).to(u.dtype))

    def input_norm(self, u: Tensor) -> Tensor:
        """The norm fuel is measured in: `||u||_2` (`(B, m) -> (B,)`)."""
        return u.norm(dim=-1)
