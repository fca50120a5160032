r"""Inspection of a spherical chief: 3-D Clohessy-Wiltshire motion, keep-out, keep-in and Sun
exclusion.

A deputy of mass $m$ moves in the chief's LVLH frame ($x$ radial, $y$
along-track, $z$ orbit normal) under the Clohessy-Wiltshire equations, with a thrust
$u$ (N) bounded per axis:

$$
\ddot x = 3 n^2 x + 2 n \dot y + \frac{u_x}{m},\qquad
\ddot y = -2 n \dot x + \frac{u_y}{m},\qquad
\ddot z = -n^2 z + \frac{u_z}{m},\qquad \|u\|_\infty \le u_{\max},
$$

$n = \sqrt{\mu / r^3}$. The Sun lies in the chief's orbital plane and, seen from the
rotating LVLH frame, turns at $-n$ about $z$: its direction is
$\hat s = [\cos\theta_S, \sin\theta_S, 0]$ with $\dot\theta_S = -n$. The Sun
angle $\theta_S$ is the seventh state component, so the state is
$[x, y, z, v_x, v_y, v_z, \theta_S]$: the Sun-exclusion barrier then depends on the
state only, and the ICCBF's Lie derivatives include the Sun's motion (a barrier that
depended on time through a frozen parameter would miss $\partial h/\partial t$, which
is of the same order as the deputy's own contribution).

Barriers (relative degree 2 each), with $r = \|\mathbf r\|$:

$$
h_1 = r - (R_C + R_D) \ \text{(keep-out)},\qquad
h_2 = R_{\max} - r \ \text{(keep-in)},\qquad
h_3 = \theta_b - \alpha_{\mathrm{FOV}}/2 \ \text{(Sun exclusion)},
$$

where $\theta_b$ is the angle between the sensor boresight, which points from the
deputy at the chief ($\hat b = -\mathbf r / r$), and the Sun direction $\hat s$,
written smoothly as $\theta_b = \operatorname{atan2}(\|\hat b \times \hat s\|,\ \hat b \cdot \hat s)$ (well conditioned near 0 and $\pi$; not differentiable only where the
boresight is exactly parallel to the Sun line). $\alpha_{\mathrm{FOV}} = 60$ deg is
the sensor's full field of view.

Hidden parameters (Table 1 of the paper, all ±10 %): mass 12 kg, $u_{\max}$ 1 N,
deputy radius $R_D$ 5 m, chief radius $R_C$ 10 m, orbit radius 6771 km
($n \approx 1.13 \times 10^{-3}$ rad/s; the reference code used 1.027e-3, the mean
motion of a 7227 km orbit), keep-in radius $R_{\max}$ 800 m.

Surface points (`fibonacci_sphere`) and their inspection (`visible_points`) live
here too: they are geometry, not RL.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from safe_metarl.maths.sets import Box
from safe_metarl.systems import ops
from safe_metarl.systems.base import ControlAffineSystem, HiddenParam, Num
from safe_metarl.systems.docking import MU_EARTH, mean_motion

#: the Sun exclusion's barrier functions (`Inspection(sun_barrier=...)`)
SUN_BARRIER_FORMS = ("angle", "cosine")


class Inspection(ControlAffineSystem):
    """3-D CW inspection: state `[x, y, z, vx, vy, vz, theta_s]`, per-axis thrust box,
    barriers keep-out, keep-in and Sun exclusion; no CLF.

    Args:
        fov: the sensor's full field of view `alpha_FOV` (rad).
        mu: gravitational parameter (m^3/s^2).
        sun_barrier: the Sun exclusion's barrier function: `"angle"` (the paper's,
            $h_3 = \theta_b - \alpha_{FOV}/2$, rad) or `"cosine"` ($h_3 = \\cos(\alpha_{FOV}/2)
            - \\cos\theta_b$, the same safe set; a departure: the angle is not differentiable
            where the boresight points straight away from the Sun, $\theta_b = \\pi$, and
            its derivatives, hence the margin's bounds, blow up near there; see
            `docs/scenarios/inspection.md`, "The Sun barrier's kink").

    Examples:
        >>> import math, torch
        >>> from safe_metarl.systems.inspection import Inspection
        >>> sys = Inspection()
        >>> p = sys.nominal_params(1)
        >>> x = torch.tensor([[100.0, 0, 0, 0, 0, 0, 0.0]], dtype=torch.float64)  # Sun behind
        >>> h = sys.barriers(x, p)[0]
        >>> [round(v, 4) for v in h.tolist()] == [85.0, 700.0, round(math.pi - math.pi / 6, 4)]
        True
    """

    name = "inspection"
    state_names = ("x", "y", "z", "vx", "vy", "vz", "theta_s")
    control_dim = 3
    input_set = Box()
    barrier_names = ("keep_out", "keep_in", "sun")
    relative_degrees = (2, 2, 2)
    params = {
        "mass": HiddenParam(12.0, 0.1),
        "u_max": HiddenParam(1.0, 0.1),
        "deputy_radius": HiddenParam(5.0, 0.1),
        "chief_radius": HiddenParam(10.0, 0.1),
        "orbit_radius": HiddenParam(6.771e6, 0.1),
        "keep_in_radius": HiddenParam(800.0, 0.1),
    }

    def __init__(
        self, fov: float = math.radians(60.0), mu: float = MU_EARTH, sun_barrier: str = "angle"
    ):
        if not 0 < fov < math.pi:
            raise ValueError(f"fov must be in (0, pi) rad, got {fov}")
        if sun_barrier not in SUN_BARRIER_FORMS:
            raise ValueError(f"sun_barrier must be one of {SUN_BARRIER_FORMS}, got {sun_barrier!r}")
        self.fov = float(fov)
        self.mu = float(mu)
        self.sun_barrier = sun_barrier
        if sun_barrier == "cosine":  # another quantity (dimensionless): another name
            self.barrier_names = ("keep_out", "keep_in", "sun_cos")

    def mean_motion(self, p: Mapping[str, Tensor]) -> Tensor:
        """`n` (rad/s) of each environment: `(B,)`."""
        return mean_motion(p["orbit_radius"], self.mu)

    @staticmethod
    def sun_direction(theta_s):
        """`s = [cos θ_S, sin θ_S, 0]` as a tuple of components (tensor or DA)."""
        return ops.cos(theta_s), ops.sin(theta_s), 0.0

    @staticmethod
    def boresight_sun_angle(x: Num) -> Num:
        """`θ_b`: angle between the boresight `-r` and the Sun direction, `(B,)`."""
        px, py, pz = x[..., 0], x[..., 1], x[..., 2]
        c, s = ops.cos(x[..., 6]), ops.sin(x[..., 6])
        # b = -r; b x s = (z s, -z c, y c - x s); b . s = -(x c + y s)
        cross = ops.stack((pz * s, -pz * c, py * c - px * s), dim=-1)
        return ops.atan2(ops.norm(cross), -(px * c + py * s))

    # Written once with safe_metarl.systems.ops: runs on tensors and on DA states.
    def f(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        px, pz = x[..., 0], x[..., 2]
        vx, vy, vz = x[..., 3], x[..., 4], x[..., 5]
        n = self.mean_motion(p)
        return ops.stack(
            (vx, vy, vz, 3.0 * n * n * px + 2.0 * n * vy, -2.0 * n * vx, -n * n * pz, -n),
            dim=-1,
        )

    def g(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        # a cached constant pattern times 1/m: a tensor on both paths, and cheap
        pattern = ops.matrix(
            [[0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]],
            like=x[..., 0],
        )
        return pattern * (1.0 / p["mass"])[:, None, None]

    def barriers(self, x: Num, p: Mapping[str, Tensor]) -> Num:
        r = ops.norm(ops.stack((x[..., 0], x[..., 1], x[..., 2]), dim=-1))
        if self.sun_barrier == "cosine":
            # cos(fov/2) - cos(theta_b), cos(theta_b) = b.s / |b| = -(x c + y s) / |r|:
            # smooth wherever r != 0 (the keep-out zone keeps r away from 0)
            c, s = ops.cos(x[..., 6]), ops.sin(x[..., 6])
            sun = math.cos(0.5 * self.fov) + (x[..., 0] * c + x[..., 1] * s) / r
        else:
            sun = self.boresight_sun_angle(x) - 0.5 * self.fov
        return ops.stack(
            (r - (p["chief_radius"] + p["deputy_radius"]), p["keep_in_radius"] - r, sun),
            dim=-1,
        )

    def u_max(self, p: Mapping[str, Tensor]) -> Tensor:
        return p["u_max"].unsqueeze(-1).expand(-1, self.control_dim)


class InspectionAdversarial(Inspection):
    """`Inspection` with the adversary's per-episode push budget as a hidden parameter.

    `push_dv_total ~ U(0.5, 5) m/s` (the paper's `Δv_total`); the maths are those of
    `Inspection` (the safety filter does not model the push).
    """

    name = "inspection_adversarial"
    params = {
        **Inspection.params,
        "push_dv_total": HiddenParam(2.75, 2.25 / 2.75),
    }


# ------------------------------------------------------------------------------- surface
def fibonacci_sphere(n_points: int, dtype=torch.float64, device=None) -> Tensor:
    """`n_points` nearly evenly spread unit vectors (Fibonacci lattice): `(N, 3)`.

    Point `i` has `z_i = 1 - (2 i + 1) / N` and longitude `i` times the golden angle
    `π (3 - √5)`.
    """
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    i = torch.arange(n_points, dtype=dtype, device=device)
    z = 1.0 - (2.0 * i + 1.0) / n_points
    rxy = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    lon = math.pi * (3.0 - math.sqrt(5.0)) * i
    return torch.stack((rxy * torch.cos(lon), rxy * torch.sin(lon), z), dim=-1)


def visible_points(
    r: Tensor,
    theta_s: Tensor,
    normals: Tensor,
    chief_radius: Tensor,
    fov: float,
) -> Tensor:
    """Which surface points the deputy's sensor inspects now: `(B, N)` bool.

    A point `p = R_C n` (unit normal `n`) is inspected when it is

    * in the field of view: the angle between the boresight `-r` and the line of sight
      `p - r` is at most `fov / 2`;
    * facing the deputy: `n · (r - p) > 0`;
    * lit: `n · s > 0` for the Sun direction `s = [cos θ_S, sin θ_S, 0]`.

    Args:
        r: `(B, 3)` deputy position (m).
        theta_s: `(B,)` Sun angle (rad).
        normals: `(N, 3)` unit normals of the surface points.
        chief_radius: `(B,)` chief radius (m).
        fov: full field of view (rad).
    """
    pts = chief_radius[:, None, None] * normals[None]  # (B, N, 3)
    los = pts - r[:, None, :]  # deputy -> point
    bore = -r / r.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    cos_off = (los * bore[:, None, :]).sum(-1) / los.norm(dim=-1).clamp_min(1e-300)
    in_fov = cos_off >= math.cos(0.5 * fov)
    facing = (normals[None] * r[:, None, :]).sum(-1) > chief_radius[:, None]  # n.(r - p) > 0
    sun = torch.stack((torch.cos(theta_s), torch.sin(theta_s), torch.zeros_like(theta_s)), -1)
    lit = (normals[None] * sun[:, None, :]).sum(-1) > 0
    return in_fov & facing & lit


def largest_cluster_centroid(
    remaining: Tensor, normals: Tensor, n_clusters: int = 4, iters: int = 10
) -> Tensor:
    """Centroid of the largest cluster of uninspected points, by batched K-means (Lloyd) on
    the unit normals: `(B, 3)`, on the unit sphere's scale (multiply by the chief radius).

    Initialisation is deterministic (no random draw, so the result depends on the inputs
    only): the first centroid is the lowest-index uninspected point, each further one the
    uninspected point farthest from the centroids chosen so far (maximin, the deterministic
    cousin of k-means++). An empty cluster keeps its centroid; ties in size go to the lowest
    cluster index. Lloyd's iterations stop early once no assignment changes. Rows without
    any uninspected point give an arbitrary centroid (mask them with `remaining.any(-1)`).

    Args:
        remaining: `(B, N)` bool, points not yet inspected.
        normals: `(N, 3)` unit normals.
        n_clusters: `K`.
        iters: at most this many Lloyd iterations.
    """
    B = remaining.shape[0]
    w = remaining.to(normals.dtype)  # (B, N)
    # maximin initialisation, masked to the uninspected points
    first = remaining.to(torch.int8).argmax(-1)  # lowest-index uninspected point
    chosen = [normals[first]]  # K x (B, 3)
    far = torch.full(w.shape, float("inf"), dtype=w.dtype, device=w.device)
    for _ in range(n_clusters - 1):
        far = torch.minimum(far, ((normals[None] - chosen[-1][:, None, :]) ** 2).sum(-1))
        chosen.append(normals[torch.where(remaining, far, -1.0).argmax(-1)])
    cent = torch.stack(chosen, 1)  # (B, K, 3)
    ks = torch.arange(n_clusters, device=normals.device)
    counts = torch.zeros(B, n_clusters, dtype=w.dtype, device=w.device)
    labels = None
    for _ in range(iters):
        # ||n - c||^2 = 1 - 2 n.c + ||c||^2 for unit n: argmin of ||c||^2 - 2 n.c
        score = (cent * cent).sum(-1)[:, None, :] - 2.0 * torch.einsum("nd,bkd->bnk", normals, cent)
        new = torch.where(remaining, score.argmin(-1), -1)  # (B, N)
        if labels is not None and torch.equal(new, labels):
            break  # converged everywhere: more iterations would change nothing
        labels = new
        onehot = (labels[..., None] == ks).to(w.dtype)  # (B, N, K), zero where inspected
        counts = onehot.sum(1)  # (B, K)
        sums = torch.einsum("bnk,nd->bkd", onehot, normals)
        cent = torch.where(counts[..., None] > 0, sums / counts.clamp_min(1.0)[..., None], cent)
    return cent[torch.arange(B, device=cent.device), counts.argmax(-1)]


def cluster_direction(
    r: Tensor, centroid: Tensor, chief_radius: Tensor, any_remaining: Tensor
) -> Tensor:
    """Unit vector `(B, 3)` from the deputy at `r` to `chief_radius * centroid`; zero
    where `any_remaining (B,)` is false."""
    v = centroid * chief_radius[:, None] - r
    unit = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    return torch.where(any_remaining[:, None], unit, torch.zeros_like(unit))


def largest_cluster_direction(
    r: Tensor,
    remaining: Tensor,
    normals: Tensor,
    chief_radius: Tensor,
    n_clusters: int = 4,
    iters: int = 10,
) -> Tensor:
    """Unit vector from the deputy to the centroid of the largest cluster of uninspected
    points (`largest_cluster_centroid`): `(B, 3)`, zero where none remain.

    Args:
        r: `(B, 3)` deputy position (m).
        remaining: `(B, N)` bool, points not yet inspected.
        normals: `(N, 3)` unit normals.
        chief_radius: `(B,)` (m).
        n_clusters: `K`.
        iters: at most this many Lloyd iterations.
    """
    c = largest_cluster_centroid(remaining, normals, n_clusters, iters)
    return cluster_direction(r, c, chief_radius, remaining.any(-1))
