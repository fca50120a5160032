r"""Planar docking with a spinning chief: Clohessy-Wiltshire motion and a rotating approach cone.

A chaser of mass $m$ moves in the chief's orbital plane (LVLH frame, $x$ radial,
$y$ along-track) towards a docking port at distance $\rho$ from the chief's
centre; the chief spins at $\omega$, so the port's direction
$\hat e = [\cos\phi, \sin\phi]$ turns with $\dot\phi = \omega$. State
$x = [p_x, p_y, v_x, v_y, \phi]$ (m, m/s, rad), thrust $u$ (N) in a 2-norm ball:

$$
\dot p_x = v_x,\quad \dot p_y = v_y,\quad
\dot v_x = 3 n^2 p_x + 2 n v_y + \frac{u_x}{m},\quad
\dot v_y = -2 n v_x + \frac{u_y}{m},\quad \dot\phi = \omega,
\qquad \|u\|_2 \le u_{\max},
$$

with the mean motion $n = \sqrt{\mu / r^3}$ of the chief's circular orbit of radius
$r$. The chaser must stay inside the line-of-sight cone of half-angle $\gamma$
whose apex is the port,

$$
h(x) = \frac{\bar r_{cp} \cdot \hat e}{\|\bar r_{cp}\|} - \cos\gamma \ge 0, \qquad
\bar r_{cp} = [p_x - \rho\cos\phi,\ p_y - \rho\sin\phi],
$$

(relative degree 2: the thrust enters through the velocities). `barrier="scaled"` uses
$\|\bar r_{cp}\|\, h = \bar r_{cp} \cdot \hat e - \|\bar r_{cp}\| \cos\gamma$ (m) instead: the
same safe set wherever $\bar r_{cp} \ne 0$, but a gradient
$\hat e - \hat r \cos\gamma$ of norm between $1 - \cos\gamma$ and $\sin\gamma$ inside the
cone, where the paper's $h$ has a gradient $(\hat e - \hat r (\hat r \cdot \hat e)) /
\|\bar r_{cp}\|$ that vanishes on the axis (so the input term of $b_1$ vanishes there
and the smoothed infimum kinks; see `docs/scenarios/docking.md`, "The scaled barrier").
`barrier="wedge"` writes the same cone (a planar cone of half-angle $\gamma < 90°$ is the
intersection of two half-planes through its apex) as two barriers, one per edge (m):

$$
h_{lead} = \bar r_{cp} \cdot [\sin(\phi + \gamma), -\cos(\phi + \gamma)], \qquad
h_{trail} = \bar r_{cp} \cdot [-\sin(\phi - \gamma), \cos(\phi - \gamma)],
$$

the distances to the edge that turns ahead ($\phi + \gamma$) and the one that trails. Each is
linear in the position, with a unit gradient $\hat n$: $L_g L_f h = \hat n / m$ never
vanishes, and the infimum $-u_{max}\|L_g b_1\|_2 = -u_{max}/m$ has no kink anywhere (see "The wedge
barrier" in `docs/scenarios/docking.md`).
The CLF of the paper
asks the velocity to follow the guidance law $v = -\bar r_{cp} / \tau$ (`tau`
$= 10$ s), which brings the chaser to the port exponentially:

$$
V(x) = \Big\|v + \frac{\bar r_{cp}}{\tau}\Big\|_2^2 .
$$

Hidden parameters (Table 1 of the paper, all ±10 %): mass 1000 kg, $u_{\max}$
0.25 kN = 250 N, port offset $\rho$ 2.4 m (Table 1 calls it the chief radius),
spin rate 0.6 deg/s, orbit radius 6771 km ($n \approx 1.13 \times 10^{-3}$ rad/s at
the nominal radius), cone half-angle 10 deg. Units are SI throughout (the reference code
worked in km).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from safe_metarl.maths.sets import Ball
from safe_metarl.systems import ops
from safe_metarl.systems.base import ControlAffineSystem, HiddenParam, Num

#: Earth's gravitational parameter, m^3/s^2 (398600 km^3/s^2)
MU_EARTH = 3.986e14
#: `Docking(barrier=...)`: the paper's cosine form, the same cone times `||r_cp||`, or the
#: cone as two half-planes (two barriers, one per edge)
BARRIER_FORMS = ("cosine", "scaled", "wedge")


def mean_motion(orbit_radius: Tensor, mu: float = MU_EARTH) -> Tensor:
    """Mean motion `n = sqrt(mu / r^3)` (rad/s) of a circular orbit of radius `r` (m)."""
    return torch.sqrt(mu / orbit_radius**3)


class Docking(ControlAffineSystem):
    """Planar CW docking: state `[px, py, vx, vy, phi]`, 2-norm thrust ball, the cone
    barrier (two with `barrier="wedge"`), the paper's CLF.

    Args:
        approach_time: `tau` (s) of the CLF's guidance law `v = -r_cp / tau`.
        mu: gravitational parameter (m^3/s^2).
        barrier: `"cosine"` (the paper's `h`, dimensionless), `"scaled"`
            (`||r_cp|| h`, in m: the same cone, a gradient that does not vanish inside it)
            or `"wedge"` (the same cone as two half-planes, barriers `los_lead` and
            `los_trail`, in m, each with a unit gradient).

    Examples:
        >>> import torch
        >>> from safe_metarl.systems.docking import Docking
        >>> sys = Docking()
        >>> p = sys.nominal_params(2)
        >>> x = torch.tensor([[100.0, 0.0, 0.0, 0.0, 0.0],
        ...                   [100.0, 50.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
        >>> (sys.barriers(x, p)[:, 0] > 0).tolist()   # on the axis / far outside the cone
        [True, False]
    """

    name = "docking"
    state_names = ("px", "py", "vx", "vy", "phi")
    control_dim = 2
    input_set = Ball()
    barrier_names = ("los_cone",)
    relative_degrees = (2,)
    params = {
        "mass": HiddenParam(1000.0, 0.1),
        "u_max": HiddenParam(250.0, 0.1),
        "rho": HiddenParam(2.4, 0.1),
        "omega": HiddenParam(math.radians(0.6), 0.1),
        "orbit_radius": HiddenParam(6.771e6, 0.1),
        "gamma": HiddenParam(math.radians(10.0), 0.1),
    }

    def __init__(self, approach_time: float = 10.0, mu: float = MU_EARTH, barrier: str = "cosine"):
        if not approach_time > 0:
            raise ValueError(f"approach_time must be > 0 (s), got {approach_time}")
        if barrier not in BARRIER_FORMS:
            raise ValueError(f"docking barrier must be one of {BARRIER_FORMS}, got {barrier!r}")
        self.approach_time = float(approach_time)
        self.mu = float(mu)
        self.barrier = barrier
        if barrier == "wedge":  # the cone as two half-planes: two barriers (m), per instance
            self.barrier_names = ("los_lead", "los_trail")
            self.relative_degrees = (2, 2)

    def mean_motion(self, p: Mapping[str, Tensor]) -> Tensor:
        """`n` (rad/s) of each environment: `(B,)`."""
        return mean_motion(p["orbit_radius"], self.mu)

    @staticmethod
    def port_vector(x: Num, p: Mapping[str, Tensor]):
        """`(r_cp, e)`: port-to-chaser vector and cone axis, each `(B, 2)` (tensor or DA)."""
        phi = x[..., 4]
        c, s = ops.cos(phi), ops.sin(phi)
        rho = p["rho"]
        r_cp = ops.stack((x[..., 0] - rho * c, x[..., 1] - rho * s), dim=-1)
        return r_cp, ops.stack((c, s), dim=-1)

    # Written once with safe_metarl.systems.ops: runs on tensors and on DA states.
    def f(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        px, vx, vy = x[..., 0], x[..., 2], x[..., 3]
        n = self.mean_motion(p)
        return ops.stack(
            (vx, vy, 3.0 * n * n * px + 2.0 * n * vy, -2.0 * n * vx, p["omega"]), dim=-1
        )

    def g(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        # a cached constant pattern times 1/m: a tensor on both paths, and cheap
        pattern = ops.matrix([[0, 0], [0, 0], [1, 0], [0, 1], [0, 0]], like=x[..., 0])
        return pattern * (1.0 / p["mass"])[:, None, None]

    def barriers(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        r_cp, e = self.port_vector(x, p)
        if self.barrier == "wedge":
            # inward normals of the edges at phi + gamma (leading) and phi - gamma (trailing)
            phi, g = x[..., 4], p["gamma"]
            lead = r_cp[..., 0] * ops.sin(phi + g) - r_cp[..., 1] * ops.cos(phi + g)
            trail = -r_cp[..., 0] * ops.sin(phi - g) + r_cp[..., 1] * ops.cos(phi - g)
            return ops.stack((lead, trail), dim=-1)
        if self.barrier == "scaled":
            h = ops.dot(r_cp, e) - ops.norm(r_cp) * torch.cos(p["gamma"])
        else:
            # dot(r, e) / |r| with one composition on a DA: |r|^-1 = (r . r)^-1/2
            h = ops.dot(r_cp, e) * ops.rsqrt(ops.dot(r_cp, r_cp)) - torch.cos(p["gamma"])
        return ops.stack((h,), dim=-1)

    def clf(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        r_cp, _ = self.port_vector(x, p)
        ex = x[..., 2] + r_cp[..., 0] / self.approach_time
        ey = x[..., 3] + r_cp[..., 1] / self.approach_time
        return ex * ex + ey * ey

    def u_max(self, p: Mapping[str, Tensor]) -> Tensor:
        return p["u_max"].unsqueeze(-1)

    # ------------------------------------------------------------------ tensor-side helpers
    def docking_errors(self, x: Tensor, p: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Distance to the port `||r_cp||` (m), speed relative to the port (m/s) and the
        approach-angle error `angle(r_cp, e)` (rad), each `(B,)` (tensors only)."""
        r_cp, e = self.port_vector(x, p)
        dist = r_cp.norm(dim=-1)
        # the port moves with velocity rho * omega * [-sin(phi), cos(phi)]
        port_v = (p["rho"] * p["omega"])[:, None] * torch.stack((-e[:, 1], e[:, 0]), -1)
        rel_speed = (x[:, 2:4] - port_v).norm(dim=-1)
        cosang = (r_cp * e).sum(-1) / dist.clamp_min(1e-300)
        return dist, rel_speed, torch.acos(cosang.clamp(-1.0, 1.0))
