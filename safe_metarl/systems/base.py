"""The control-affine system abstraction every scenario implements.

A system is the maths of a scenario and nothing else: drift ``f(x, p)``, input matrix
``g(x, p)``, barrier functions ``h_j(x, p)`` (safe where ``h_j >= 0``), an optional control
Lyapunov function ``V(x, p)`` and an input set ``U`` (a box ``|u_i| <= u_max_i`` or a 2-norm
ball ``||u||_2 <= u_max``). Everything is a pure torch function of batched tensors, so the
ICCBF recursion (``safety/iccbf.py``) can differentiate it with autograd and the
environments (``envs/``) can integrate it. Systems know nothing of RL or TorchRL.

Shapes: ``x`` is ``(B, n)``; parameters ``p`` is a mapping from parameter names to ``(B,)``
tensors (a :class:`tensordict.TensorDict` in practice); ``f`` returns ``(B, n)``, ``g``
returns ``(B, n, m)``, ``barriers`` ``(B, n_barriers)``, ``clf`` ``(B,)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

InputSet = Literal["box", "ball"]


@dataclass(frozen=True)
class HiddenParam:
    """A physical parameter randomised per episode as ``U[(1 - delta) p, (1 + delta) p]``.

    Args:
        nominal: nominal value ``p̄`` (SI units unless the system says otherwise).
        delta: relative spread ``δ`` (the paper's Table 1); ``0`` keeps it fixed.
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
    """Base class of a control-affine system ``ẋ = f(x) + g(x) u``, ``u ∈ U``.

    Subclasses set the class attributes and implement :meth:`f`, :meth:`g`,
    :meth:`barriers`, :meth:`u_max` and, where the task has one, :meth:`clf`.

    Attributes:
        name: scenario name.
        state_names: names of the ``n`` state components.
        control_dim: ``m``.
        input_set: ``"box"`` or ``"ball"``.
        barrier_names: names of the barriers ``h_j``.
        has_clf: whether :meth:`clf` is defined.
        params: the hidden parameters and their nominal values and spreads.
    """

    name: str = "system"
    state_names: tuple[str, ...] = ()
    control_dim: int = 1
    input_set: InputSet = "box"
    barrier_names: tuple[str, ...] = ()
    has_clf: bool = False
    params: Mapping[str, HiddenParam] = {}

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def n_barriers(self) -> int:
        return len(self.barrier_names)

    def f(self, x: Tensor, p: Mapping[str, Tensor]) -> Tensor:
        """Drift ``f(x)``: ``(B, n) -> (B, n)``."""
        raise NotImplementedError

    def g(self, x: Tensor, p: Mapping[str, Tensor]) -> Tensor:
        """Input matrix ``g(x)``: ``(B, n) -> (B, n, m)``."""
        raise NotImplementedError

    def barriers(self, x: Tensor, p: Mapping[str, Tensor]) -> Tensor:
        """Barrier values ``h_j(x)``: ``(B, n) -> (B, n_barriers)``; safe where all ``>= 0``."""
        raise NotImplementedError

    def clf(self, x: Tensor, p: Mapping[str, Tensor]) -> Tensor:
        """CLF value ``V(x)``: ``(B, n) -> (B,)``."""
        raise NotImplementedError(f"system {self.name!r} has no CLF")

    def u_max(self, p: Mapping[str, Tensor]) -> Tensor:
        """Input bound: ``(B, m)`` per-axis bounds for a box, ``(B, 1)`` radius for a ball."""
        raise NotImplementedError

    # ----------------------------------------------------------------------------------
    def nominal_params(self, batch: int, dtype=torch.float64, device=None) -> dict[str, Tensor]:
        """Nominal parameters broadcast to a batch (a dict of ``(batch,)`` tensors)."""
        return {
            k: torch.full((batch,), v.nominal, dtype=dtype, device=device)
            for k, v in self.params.items()
        }

    def dynamics(self, x: Tensor, u: Tensor, p: Mapping[str, Tensor]) -> Tensor:
        """``ẋ = f(x) + g(x) u`` for ``x (B, n)`` and ``u (B, m)``."""
        return self.f(x, p) + (self.g(x, p) @ u.unsqueeze(-1)).squeeze(-1)

    def project_input(self, u: Tensor, p: Mapping[str, Tensor]) -> Tensor:
        """Saturate ``u (B, m)`` onto ``U`` (clip for a box, radial scaling for a ball)."""
        umax = self.u_max(p).to(u.dtype)
        if self.input_set == "box":
            return torch.maximum(torch.minimum(u, umax), -umax)
        norm = u.norm(dim=-1, keepdim=True)
        return u * (umax / torch.maximum(norm, umax))

    def input_norm(self, u: Tensor) -> Tensor:
        """The norm fuel is measured in: ``||u||_2`` (``(B, m) -> (B,)``)."""
        return u.norm(dim=-1)
