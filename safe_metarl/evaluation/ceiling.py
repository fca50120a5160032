r"""What any controller could do on a docking bank: the physics' ceiling, by convex optimisation.

For one bank case (its initial state and its true hidden parameters), with the env's
sampling period $\Delta t$ and thrust held over each period, the question "can the chaser
dock within $N$ steps and stay in the cone at every sample?" is a second-order cone
feasibility problem, solved here with Clarabel:

$$
\begin{aligned}
& x_{k+1} = A x_k + B u_k, \quad x_0 \text{ given} && \text{(exact zero-order-hold CW, } x = [p, v]) \\
& \|u_k\|_2 \le u_{max} && k = 0 .. N-1 \\
& \|\bar r_k\|_2 \le \bar r_k \cdot \hat e_k / \cos\gamma, \quad \bar r_k = p_k - \rho \hat e_k
  && k = 1 .. N \text{ (the cone at each sample)} \\
& \|\bar r_N\|_2 \le R, \quad \|v_N - v_{port}(\phi_N)\|_2 \le S && \text{(docked at step } N)
\end{aligned}
$$

with $\hat e_k = [\cos\phi_k, \sin\phi_k]$, $\phi_k = \phi_0 + \omega k \Delta t$ (the port's
spin is known in advance on cooperative docking) and $R, S$ the env's `dock_radius` and
`dock_speed`. The cone $\{\bar r: \bar r\cdot\hat e \ge \|\bar r\|\cos\gamma\}$ is a
second-order cone for $\gamma < 90°$, and everything else is linear or a norm bound, so the
problem is convex and its answer exact (to the solver's tolerance).

Feasibility is taken to be monotone in $N$ (an assumption, not a theorem: a chaser docked
at step $N$ can stay in the capture set, since the port moves at $\rho\omega \approx 2.5$
cm/s and holding there needs a small fraction of $u_{max}$, unless it arrives at the
apex too fast to stay in the cone), so a bisection gives the minimum time to dock (the
tests check that $N$ docks, $N - 1$ does not, and $N + 1$ and later dock); minimising $\sum_k \|u_k\| \Delta t / m$ at
$N$ = the horizon gives the least fuel of any docking within it (a docking earlier than
the horizon is counted with the thrust that holds it there until the end).

What this bounds: a controller that knows the true state and parameters, sees no noise,
and needs no certificate. Every number our protocol scores (docked within the horizon,
inside the cone at every sample) is at most this one, for any filter or policy. It is the
reference against which the learned and scheduled policies' docking rates and fuel are read
on the Results page.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from safe_metarl.systems.docking import MU_EARTH

#: what `docking_plan` returns as `status`: "solved" (docks), "infeasible", or a solver
#: status name otherwise (the case is then reported as not decided)
SOLVED, INFEASIBLE = "solved", "infeasible"


@dataclass
class DockingPlan:
    """One case's answer.

    Attributes:
        status: `"solved"` (a docking plan exists), `"infeasible"` or the solver's status.
        x: `(N + 1, 4)` planned `[p_x, p_y, v_x, v_y]` (m, m/s), or `None`.
        u: `(N, 2)` planned thrust (N), or `None`.
        fuel: `sum_k ||u_k|| dt / m` (m/s) of the plan, or `None`.
    """

    status: str
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    fuel: float | None = None

    @property
    def docks(self) -> bool:
        return self.status == SOLVED


def cw_zoh(n: float, mass: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation `(A (4, 4), B (4, 2))` of the planar CW
    equations with thrust `u / m` over a period `dt` (mean motion `n`, rad/s)."""
    ac = np.array(
        [[0, 0, 1, 0], [0, 0, 0, 1], [3 * n * n, 0, 0, 2 * n], [0, 0, -2 * n, 0]], dtype=float
    )
    bc = np.array([[0, 0], [0, 0], [1 / mass, 0], [0, 1 / mass]], dtype=float)
    m = np.zeros((6, 6))
    m[:4, :4], m[:4, 4:] = ac, bc
    e = sla.expm(m * dt)
    return e[:4, :4], e[:4, 4:]


def docking_plan(
    x0: np.ndarray,
    params: Mapping[str, float],
    steps: int,
    dt: float = 0.1,
    dock_radius: float = 3.0,
    dock_speed: float = 0.5,
    minimize_fuel: bool = False,
    mu: float = MU_EARTH,
) -> DockingPlan:
    """Whether the chaser can dock at step `steps`, and a plan that does.

    Args:
        x0: `(5,)` initial `[p_x, p_y, v_x, v_y, phi]` (m, m/s, rad).
        params: the case's hidden parameters (`mass`, `u_max`, `rho`, `omega`,
            `orbit_radius`, `gamma`), floats.
        steps: `N`, the step at which the plan docks (`>= 1`).
        dt: the sampling period (s).
        dock_radius, dock_speed: the success tolerances (m, m/s).
        minimize_fuel: minimise the fuel (else any feasible plan).
        mu: gravitational parameter (m^3/s^2).
    """
    import clarabel

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if not 0 < params["gamma"] < math.pi / 2:
        raise ValueError(f"the cone's half-angle must lie in (0, pi/2), got {params['gamma']}")
    m, umax, rho, w = params["mass"], params["u_max"], params["rho"], params["omega"]
    n = math.sqrt(mu / params["orbit_radius"] ** 3)
    A, B = cw_zoh(n, m, dt)
    N = int(steps)
    nx, nu = 4 * (N + 1), 2 * N
    nv = nx + nu + N  # states, thrusts, thrust-norm epigraph s_k

    def xi(k):
        return 4 * k

    def ui(k):
        return nx + 2 * k

    def si(k):
        return nx + nu + k

    rows, cols, vals, b, cones = [], [], [], [], []
    r = 0

    def put(c, v):
        rows.append(r)
        cols.append(c)
        vals.append(v)

    # Clarabel's form: A z + s = b, s in the cones, in the order they are listed
    for i in range(4):  # x_0 = x0
        put(xi(0) + i, 1.0)
        b.append(float(x0[i]))
        r += 1
    for k in range(N):  # x_{k+1} - A x_k - B u_k = 0
        for i in range(4):
            put(xi(k + 1) + i, 1.0)
            for j in range(4):
                if A[i, j] != 0.0:
                    put(xi(k) + j, -A[i, j])
            for j in range(2):
                if B[i, j] != 0.0:
                    put(ui(k) + j, -B[i, j])
            b.append(0.0)
            r += 1
    cones.append(clarabel.ZeroConeT(r))
    r0 = r
    for k in range(N):  # s_k <= u_max
        put(si(k), 1.0)
        b.append(umax)
        r += 1
    cones.append(clarabel.NonnegativeConeT(r - r0))

    def soc(t_coef, t_const, z_coefs, z_consts):
        """`||z|| <= t`: the rows `s = b - A z` of `t`, then of each entry of `z`."""
        nonlocal r
        for c, v in t_coef:
            put(c, v)
        b.append(t_const)
        r += 1
        for coef, const in zip(z_coefs, z_consts):
            for c, v in coef:
                put(c, v)
            b.append(const)
            r += 1
        cones.append(clarabel.SecondOrderConeT(1 + len(z_coefs)))

    for k in range(N):  # ||u_k|| <= s_k
        soc([(si(k), -1.0)], 0.0, [[(ui(k), -1.0)], [(ui(k) + 1, -1.0)]], [0.0, 0.0])
    cg = math.cos(params["gamma"])
    phi0 = float(x0[4])
    for k in range(1, N + 1):  # ||p_k - rho e_k|| <= (e_k . p_k - rho) / cos(gamma)
        ph = phi0 + w * k * dt
        e = (math.cos(ph), math.sin(ph))
        soc(
            [(xi(k), -e[0] / cg), (xi(k) + 1, -e[1] / cg)],
            -rho / cg,
            [[(xi(k), -1.0)], [(xi(k) + 1, -1.0)]],
            [-rho * e[0], -rho * e[1]],
        )
    ph = phi0 + w * N * dt
    e = (math.cos(ph), math.sin(ph))
    v_port = (-rho * w * e[1], rho * w * e[0])
    soc([], dock_radius, [[(xi(N), -1.0)], [(xi(N) + 1, -1.0)]], [-rho * e[0], -rho * e[1]])
    soc([], dock_speed, [[(xi(N) + 2, -1.0)], [(xi(N) + 3, -1.0)]], [-v_port[0], -v_port[1]])

    a_mat = sp.csc_matrix((vals, (rows, cols)), shape=(r, nv))
    q = np.zeros(nv)
    if minimize_fuel:
        q[nx + nu :] = 1.0  # sum_k ||u_k|| (N): the fuel over dt / m, better scaled
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    sol = clarabel.DefaultSolver(sp.csc_matrix((nv, nv)), q, a_mat, np.asarray(b), cones, settings)
    out = sol.solve()
    status = str(out.status)
    if status == "Solved":
        z = np.asarray(out.x)
        x = z[:nx].reshape(N + 1, 4)
        u = z[nx : nx + nu].reshape(N, 2)
        fuel = float(np.linalg.norm(u, axis=1).sum() * dt / m)
        return DockingPlan(SOLVED, x, u, fuel)
    if status in ("PrimalInfeasible", "AlmostPrimalInfeasible"):
        return DockingPlan(INFEASIBLE)
    return DockingPlan(status)


class Undecided(RuntimeError):
    """A solve ended neither solved nor infeasible (Clarabel's reduced accuracy, its
    iteration limit): the case is reported as not decided, never as "cannot dock"."""


def min_steps_to_dock(x0, params, horizon: int, **kw) -> int | None:
    """The fewest steps `N <= horizon` at which `docking_plan` docks, or `None` if it
    cannot dock within `horizon`.

    A bisection, on the premise that feasibility is monotone in `N` (see the module doc;
    the tests check it at `N + 1` and beyond on bank cases). `x0` must not be docked
    already (0 steps counts as not docked). Raises `Undecided` when a solve on the way
    is neither solved nor infeasible.
    """

    def docks(n: int) -> bool:
        plan = docking_plan(x0, params, n, **kw)
        if plan.status not in (SOLVED, INFEASIBLE):
            raise Undecided(f"docking_plan at {n} steps ended {plan.status!r}")
        return plan.docks

    if not docks(int(horizon)):
        return None
    lo, hi = 0, int(horizon)  # lo: known not to dock (0 steps: not at the port)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if docks(mid):
            hi = mid
        else:
            lo = mid
    return hi
