r"""A planar double integrator that must pass a disc: the test tree's own scenario.

State $x = [p_x, p_y, v_x, v_y]$, control an acceleration $u \in \mathbb{R}^2$ in the
2-norm ball $\|u\|_2 \le u_{\max}$:

$$
\dot p = v, \qquad \dot v = u, \qquad
h(x) = \|p - c\|^2 - r^2 \ge 0, \qquad
V(x) = \|p - p_g\|^2 + \|p - p_g + v\|^2,
$$

with the disc's centre $c = 0$, radius $r$ (a hidden parameter, 3 m ±10 %) and the
goal $p_g = (10, 0)$ m. The barrier has relative degree 2 (the input enters $\ddot h$);
$L_g V = 2 (p - p_g + v) \ne 0$ away from the goal, so the CLF row is never empty.
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from safe_metarl.maths.sets import Ball
from safe_metarl.systems import ops
from safe_metarl.systems.base import ControlAffineSystem, HiddenParam, Num

GOAL = (10.0, 0.0)


class DiscAvoidance(ControlAffineSystem):
    """The double integrator and its disc (see the module docstring)."""

    name = "disc"
    state_names = ("px", "py", "vx", "vy")
    control_dim = 2
    input_set = Ball()
    barrier_names = ("disc",)
    relative_degrees = (2,)
    params = {"u_max": HiddenParam(1.0, 0.1), "radius": HiddenParam(3.0, 0.1)}

    def f(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        zero = ops.constant(0.0, like=x[..., 0])
        return ops.stack((x[..., 2], x[..., 3], zero, zero), dim=-1)

    def g(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        return ops.matrix([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], like=x[..., 0])

    def barriers(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        px, py = x[..., 0], x[..., 1]
        return ops.stack((px * px + py * py - p["radius"] * p["radius"],), dim=-1)

    def clf(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        ex, ey = x[..., 0] - GOAL[0], x[..., 1] - GOAL[1]
        sx, sy = ex + x[..., 2], ey + x[..., 3]
        return ex * ex + ey * ey + sx * sx + sy * sy

    def u_max(self, p: Mapping[str, Tensor]) -> Tensor:
        return p["u_max"].unsqueeze(-1)
