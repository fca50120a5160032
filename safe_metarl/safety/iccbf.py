r"""The input-constrained CBF (ICCBF) recursion, batched and generic.

Starting from :math:`b_0 = h`, each barrier's hierarchy is

.. math::

    b_{i+1}(x) = \inf_{u \in U} \big[ L_f b_i(x) + L_g b_i(x)\, u \big] + \theta_i\, b_i(x),
    \qquad i = 0, \dots, N - 1,

with linear class-K functions :math:`\alpha_i(s) = \theta_i s` whose gains the policy
chooses. The infimum has a closed form for the input sets we use:

* box :math:`|u_j| \le \bar u_j`: :math:`\inf_u L_g b\, u = -\sum_j \bar u_j |(L_g b)_j|`;
* 2-norm ball :math:`\|u\|_2 \le \bar u`: :math:`\inf_u L_g b\, u = -\bar u \|L_g b\|_2`.

Lie derivatives come from autograd over the state of the system's own ``barriers``, ``f``
and ``g`` (no hand-derived formulas). Environments are independent, so the gradient of the
batch sum gives every environment's gradient in one backward pass. The final condition the
QP enforces is :math:`L_f b_N + L_g b_N u + \theta_N b_N \ge \nu`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from safe_metarl.systems.base import ControlAffineSystem


@dataclass
class ICCBFResult:
    """Outputs of :func:`iccbf_hierarchy` (detached, float64).

    Attributes:
        values: per barrier ``j`` a ``(B, N_j + 1)`` tensor of ``b_0 .. b_{N_j}``.
        b_N: ``(B, n_barriers)`` last function of each hierarchy.
        Lf_bN: ``(B, n_barriers)``.
        Lg_bN: ``(B, n_barriers, m)``.
    """

    values: list[Tensor]
    b_N: Tensor
    Lf_bN: Tensor
    Lg_bN: Tensor

    def flat_values(self) -> Tensor:
        """All hierarchy values concatenated: ``(B, sum_j (N_j + 1))``."""
        return torch.cat(self.values, dim=-1)


def inf_over_input_set(Lg: Tensor, u_max: Tensor, input_set: str) -> Tensor:
    r"""``inf_{u in U} Lg u`` in closed form.

    Args:
        Lg: ``(B, m)``.
        u_max: ``(B, m)`` for a box, ``(B, 1)`` for a ball.
        input_set: ``"box"`` or ``"ball"``.

    Returns:
        ``(B,)``.
    """
    if input_set == "box":
        return -(u_max * Lg.abs()).sum(-1)
    if input_set == "ball":
        return -u_max[..., 0] * Lg.norm(dim=-1)
    raise ValueError(f"unknown input set {input_set!r}; valid: 'box', 'ball'")


def iccbf_hierarchy(
    system: ControlAffineSystem,
    x: Tensor,
    params: Mapping[str, Tensor],
    thetas: Sequence[Tensor],
) -> ICCBFResult:
    """Build ``b_0 .. b_N`` for every barrier and the Lie derivatives of ``b_N``.

    Args:
        system: the control-affine system.
        x: ``(B, n)`` float64 state (the measured state in the filter).
        params: physical parameters, each ``(B,)``.
        thetas: per barrier ``j`` a ``(B, N_j)`` tensor of the gains ``θ_0 .. θ_{N_j - 1}``
            used inside the recursion (``N_j = 0`` gives a plain CBF).

    Returns:
        An :class:`ICCBFResult`.

    Example:
        >>> import torch
        >>> from safe_metarl.systems.cruise import CruiseControl
        >>> sys = CruiseControl()
        >>> x = torch.tensor([[100.0, 20.0]], dtype=torch.float64)
        >>> r = iccbf_hierarchy(sys, x, sys.nominal_params(1), [torch.tensor([[4.0, 7.0]])])
        >>> r.values[0].shape, r.Lg_bN.shape
        (torch.Size([1, 3]), torch.Size([1, 1, 1]))
    """
    if len(thetas) != system.n_barriers:
        raise ValueError(
            f"{system.name}: got gains for {len(thetas)} barriers, expected {system.n_barriers}"
        )
    u_max = system.u_max(params)
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        f = system.f(xg, params)  # (B, n)
        g = system.g(xg, params)  # (B, n, m)
        h = system.barriers(xg, params)  # (B, n_barriers)
        values, b_N, Lf_N, Lg_N = [], [], [], []
        for j, theta in enumerate(thetas):
            theta = theta.to(x.dtype)
            order = theta.shape[-1]
            b = h[:, j]
            level = [b]
            for i in range(order + 1):
                last = i == order
                # create_graph below the top level: b_{i+1} is differentiated again
                (grad,) = torch.autograd.grad(b.sum(), xg, create_graph=not last)
                Lf = (grad * f).sum(-1)  # (B,)
                Lg = (grad.unsqueeze(-1) * g).sum(-2)  # (B, m)
                if last:
                    break
                b = Lf + inf_over_input_set(Lg, u_max, system.input_set) + theta[:, i] * b
                level.append(b)
            values.append(torch.stack([v.detach() for v in level], dim=-1))
            b_N.append(level[-1].detach())
            Lf_N.append(Lf.detach())
            Lg_N.append(Lg.detach())
    return ICCBFResult(
        values=values,
        b_N=torch.stack(b_N, dim=-1),
        Lf_bN=torch.stack(Lf_N, dim=-1),
        Lg_bN=torch.stack(Lg_N, dim=-2),
    )


def clf_lie_derivatives(
    system: ControlAffineSystem, x: Tensor, params: Mapping[str, Tensor]
) -> tuple[Tensor, Tensor, Tensor]:
    """``V``, ``Lf V`` and ``Lg V`` of the system's CLF: ``(B,)``, ``(B,)``, ``(B, m)``."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        V = system.clf(xg, params)
        (grad,) = torch.autograd.grad(V.sum(), xg)
        f = system.f(xg, params).detach()
        g = system.g(xg, params).detach()
    LfV = (grad * f).sum(-1)
    LgV = (grad.unsqueeze(-1) * g).sum(-2)
    return V.detach(), LfV, LgV
