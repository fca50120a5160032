r"""Adaptive cruise control (Agrawal & Panagou 2021), the paper's 1-D didactic benchmark.

A follower at speed $v$ keeps a headway $d$ to a lead vehicle moving at the
constant speed $v_0$:

$$
\begin{bmatrix}\dot d \\ \dot v\end{bmatrix} =
\begin{bmatrix} v_0 - v \\ -F(v)/m \end{bmatrix} +
\begin{bmatrix} 0 \\ g_0 \end{bmatrix} u,
\qquad F(v) = 0.1 + 5 v + 0.25 v^2, \qquad |u| \le u_{\max},
$$

with $u$ in units of $g_0 = 9.81\,\mathrm{m\,s^{-2}}$. Safety is a two-second-ish
headway rule, $h(x) = d - 1.8 v \ge 0$; the CLF drives the speed to the limit,
$V(x) = (v - v_{\max})^2$.

Hidden parameters (Table 1 of the paper): mass 1650 kg ±20 %, $u_{\max}$ 0.25 ±20 %,
$v_{\max}$ 24 m/s ±20 %, $v_0$ 13.89 m/s ±10 %.
"""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from safe_metarl.maths.sets import Box
from safe_metarl.systems import ops
from safe_metarl.systems.base import ControlAffineSystem, HiddenParam, Num

G0 = 9.81


class CruiseControl(ControlAffineSystem):
    """Cruise control: state `[d, v]`, one control in units of `g0`, one barrier, a CLF.

    Examples:
        >>> import torch
        >>> from safe_metarl.systems.cruise import CruiseControl
        >>> sys = CruiseControl()
        >>> p = sys.nominal_params(batch=2)
        >>> x = torch.tensor([[100.0, 20.0], [50.0, 10.0]], dtype=torch.float64)
        >>> sys.barriers(x, p).squeeze(-1)
        tensor([64., 32.], dtype=torch.float64)
    """

    name = "cruise"
    state_names = ("d", "v")
    control_dim = 1
    input_set = Box()
    barrier_names = ("headway",)
    relative_degrees = (1,)
    params = {
        "mass": HiddenParam(1650.0, 0.2),
        "u_max": HiddenParam(0.25, 0.2),
        "v_max": HiddenParam(24.0, 0.2),
        "v0": HiddenParam(13.89, 0.1),
    }

    def __init__(self, headway_time: float = 1.8, g0: float = G0):
        self.headway_time = headway_time
        self.g0 = g0

    @staticmethod
    def drag(v: Num) -> Num:
        """Resistive force `F(v) = 0.1 + 5 v + 0.25 v^2` (N); `v` a tensor or a DA."""
        return 0.1 + 5.0 * v + 0.25 * v * v

    # Written once with safe_metarl.systems.ops: the same code runs on (B, n) tensors
    # (env steps, autograd ICCBF) and on DA states (DA ICCBF, time-sampled margin).
    def f(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        v = x[..., 1]
        return ops.stack((p["v0"] - v, -self.drag(v) / p["mass"]), dim=-1)

    def g(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        return ops.matrix([[0.0], [self.g0]], like=x[..., 0])

    def barriers(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        return ops.stack((x[..., 0] - self.headway_time * x[..., 1],), dim=-1)

    def clf(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        return (x[..., 1] - p["v_max"]) ** 2

    def u_max(self, p: Mapping[str, Tensor]) -> Tensor:
        return p["u_max"].unsqueeze(-1)
