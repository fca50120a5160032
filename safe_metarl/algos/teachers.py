"""Teachers: hand-written gain schedules a policy can start from (`algo.clone`).

A teacher is a module of what the deployed policy also has (the measured state,
[`STATE_MEASURED`][safe_metarl.keys.STATE_MEASURED]) that writes the filter's action
([`ACTION`][safe_metarl.keys.ACTION], in `[-1, 1]`, through the task's
[`GainCodec`][safe_metarl.transforms.safety_filter.GainCodec]). It never reads the true
state or the hidden parameters, so a policy cloned from it can reproduce it exactly.

[`clone_teacher`][safe_metarl.algos.clone.clone_teacher] rolls the teacher out on the
training envs and fits the policy (and the critic) to it before reinforcement learning
starts (`algo.clone.teacher=<name>`). A teacher can instead be the filter's prior
(`task.prior=<name>`, [`SafetyFilter`][safe_metarl.transforms.safety_filter.SafetyFilter]):
the policy's action is then a residual added to the teacher's, so the untrained policy
(zero residual) is the teacher exactly. A teacher's `action(x)` maps measured states
`(B, n)` to actions `(B, n_a)`; add one with
[`register_teacher`][safe_metarl.algos.teachers.register_teacher].
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import torch
from tensordict.nn import TensorDictModuleBase

from safe_metarl import keys
from safe_metarl.errors import ConfigError
from safe_metarl.transforms.safety_filter import GainCodec

#: name -> (options dataclass, factory(codec, options) -> module, tasks it applies to)
TEACHERS: dict[str, tuple[type, Callable, tuple[str, ...]]] = {}


def register_teacher(name: str, options: type, factory: Callable, tasks: tuple[str, ...]):
    """Make `algo.clone.teacher=name` build `factory(codec, options(**algo.clone.options))`
    on the tasks `tasks` (the teacher reads their state layout)."""
    TEACHERS[name] = (options, factory, tuple(tasks))


def teacher_names() -> list[str]:
    return sorted(TEACHERS)


def make_teacher(
    name: str,
    task: str,
    codec: GainCodec,
    options: Mapping | None = None,
    key: str = "algo.clone.teacher",
    options_key: str = "algo.clone.options",
):
    """The teacher `name` for `task`; unknown names and options are `ConfigError`s naming
    the config keys that chose them (`key`, `options_key`: e.g. `task.prior`)."""
    if name not in TEACHERS:
        raise ConfigError(f"{key}={name!r} is not a teacher; choose one of {teacher_names()}")
    opt_cls, factory, tasks = TEACHERS[name]
    if task not in tasks:
        raise ConfigError(f"{key}={name} is written for the tasks {list(tasks)}, not {task!r}")
    options = dict(options or {})
    valid = [f.name for f in dataclasses.fields(opt_cls)]
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise ConfigError(
            f"{options_key} has no key {unknown} for the teacher {name}; valid: {valid}"
        )
    return factory(codec, opt_cls(**options))


# ---------------------------------------------------------------------------- docking
@dataclass
class DockingScheduleOptions:
    """The docking schedule's options (distances from the chief in m, speeds in m/s).

    The defaults are the hand schedule of docs/results.md; a search over these options
    under the study's filter (noise on, margin on) found nothing better (Results page,
    "Docking from a teacher").
    """

    # class-K gains (theta_0, theta_1, theta_2) beyond d_far and inside d_near,
    # log-interpolated in between
    far: list[float] = field(default_factory=lambda: [1.0, 0.3, 0.3])
    near: list[float] = field(default_factory=lambda: [3.0, 3.0, 0.3])
    d_far: float = 60.0
    d_near: float = 20.0
    # CLF gain: cv_hi while slower than v_cap, faster than the guidance law (r / 10 s)
    # or moving across the line of sight faster than vt_max; cv_lo otherwise (coast)
    cv_hi: float = 3.0
    cv_lo: float = 0.01
    v_cap: float = 3.5
    vt_max: float = 1.0e9
    # inside d_final the CLF gain is cv_final (the last metres to the port)
    d_final: float = 0.0
    cv_final: float = 3.0

    def __post_init__(self):
        if len(self.far) != 3 or len(self.near) != 3:
            raise ConfigError(
                f"the docking schedule's far and near hold 3 gains (theta_0..theta_2), got "
                f"{self.far} and {self.near}"
            )
        if not self.d_near < self.d_far:
            raise ConfigError(f"the docking schedule needs d_near < d_far, got {self}")


class StateTeacher(TensorDictModuleBase):
    """A teacher that reads one state key and writes the action: subclasses give
    `action(x) -> (B, n_a)` for states `x` `(B, n)`; any leading batch shape is flattened
    around it."""

    def __init__(self, codec: GainCodec, state_key=keys.STATE_MEASURED):
        super().__init__()
        # the measured state (what the policy has); the true state only for probes of the filter
        self.state_key = state_key
        self.in_keys, self.out_keys = [state_key], [keys.ACTION]
        self.codec = codec

    def action(self, x: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, td):
        x = td.get(self.state_key)
        a = self.action(x.reshape(-1, x.shape[-1]))
        td.set(keys.ACTION, a.reshape(*x.shape[:-1], -1))
        return td


class DockingSchedule(StateTeacher):
    """Gains from the measured distance to the chief, speed and cross-line-of-sight speed.

    Each step, with `r` the chaser's position and `v` its velocity (measured):

    - `theta = exp(log far + w (log near - log far))`, `w = clip((d_far - |r|) /
      (d_far - d_near), 0, 1)`;
    - `c_V = cv_hi` if `|v| < v_cap`, `|v| > |r| / 10 s` or `|r x v| / |r| > vt_max`,
      else `cv_lo`; `c_V = cv_final` inside `d_final`.
    """

    def __init__(self, codec: GainCodec, o: DockingScheduleOptions, state_key=keys.STATE_MEASURED):
        if set(codec.orders) != {2} or not codec.has_clf or codec.nominal_control:
            raise ConfigError(
                "the docking schedule writes 3 class-K gains and a CLF gain: it needs "
                f"task.iccbf_order=2 with the CLF, got a codec of {codec.gain_dim} gains"
            )
        super().__init__(codec, state_key)
        self.o = o
        self.register_buffer("log_far", torch.tensor(o.far, dtype=torch.float64).log())
        self.register_buffer("log_near", torch.tensor(o.near, dtype=torch.float64).log())

    def gains(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`(theta (B, 3), c_V (B,))` for measured states `x` `(B, 5)`."""
        o = self.o
        r, v = x[:, :2].double(), x[:, 2:4].double()
        dist, speed = r.norm(dim=-1), v.norm(dim=-1)
        w = ((o.d_far - dist) / (o.d_far - o.d_near)).clamp(0, 1).unsqueeze(-1)
        theta = torch.exp(self.log_far + (self.log_near - self.log_far) * w)
        v_t = (r[:, 0] * v[:, 1] - r[:, 1] * v[:, 0]).abs() / dist.clamp_min(1e-9)
        hi = (speed < o.v_cap) | (speed > dist / 10.0) | (v_t > o.vt_max)
        cv = torch.where(hi, o.cv_hi, o.cv_lo).to(torch.float64)
        cv = torch.where(dist < o.d_final, torch.full_like(cv, o.cv_final), cv)
        return theta, cv

    def action(self, x: torch.Tensor) -> torch.Tensor:
        """The action `(B, n_a)` float32 at measured states `x` `(B, 5)`."""
        theta, cv = self.gains(x)
        theta = theta.repeat(1, len(self.codec.orders))  # the same schedule on every barrier
        return self.codec.encode_batch(theta, cv)


register_teacher(
    "docking_schedule",
    DockingScheduleOptions,
    DockingSchedule,
    tasks=("docking", "docking_adversarial"),
)


@dataclass
class DockingGuidanceOptions:
    """The guidance teacher's options (SI units; see `DockingGuidance`).

    The defaults were chosen on 20 tuning cases (bank 777, noise and margin on) and docked
    39 of the 40 tuning cases (Results page, session 12, "A nominal thrust that docks").
    """

    # constant class-K gains (theta_0, theta_1, theta_2) on every barrier, and the CLF gain
    theta: list[float] = field(default_factory=lambda: [3.0, 3.0, 0.3])
    cv: float = 0.01
    # the closing-speed profile along the cone's axis: s = sqrt(2 a_brake (d - d_final)) +
    # s_final, at most v_max (d: distance from the port along the axis)
    a_brake: float = 0.1
    d_final: float = 4.5
    s_final: float = 0.25
    v_max: float = 4.5
    # velocity-tracking gain (1/s) and cross-axis position gain (1/s)
    k_v: float = 1.0
    k_lat: float = 0.2
    # the parameters the law assumes (None: the system's nominal values, Table 1); the
    # teacher never sees the episode's own
    rho: float | None = None
    omega: float | None = None
    mass: float | None = None
    u_max: float | None = None
    orbit_radius: float | None = None

    def __post_init__(self):
        if len(self.theta) != 3:
            raise ConfigError(
                f"the docking guidance holds 3 gains (theta_0..theta_2), got {self.theta}"
            )
        bad = [
            k
            for k in ("a_brake", "k_v", "mass", "u_max", "orbit_radius", "v_max")
            if getattr(self, k) is not None and not getattr(self, k) > 0
        ]
        if bad or self.s_final < 0 or self.d_final < 0:
            raise ConfigError(f"the docking guidance needs positive {bad or 's_final, d_final'}")


class DockingGuidance(StateTeacher):
    r"""A nominal thrust that flies the rotating approach axis, for `task.nominal_control=true`.

    With the port's axis $\hat e = [\cos\phi, \sin\phi]$, its normal $\hat t = [-\sin\phi,
    \cos\phi]$, and the measured $\bar r_{cp} = p - \rho \hat e$ split into the distance
    along the axis $d = \bar r_{cp} \cdot \hat e$ and across it $l = \bar r_{cp} \cdot \hat t$,
    the desired velocity is the axis point's own motion (the port's $\rho\omega\hat t$ plus
    $d\omega\hat t$), a closing speed $s(d) = \min(v_{max}, \sqrt{2 a_b \max(d - d_f, 0)} +
    s_f)$ and a pull onto the axis,

    $$
    v_d = \rho\omega\hat t - s(d)\,\hat e + (\omega d - k_l l)\,\hat t,
    \qquad
    u_{nom} = m\,\big(k_v (v_d - v) - \omega^2 (\rho + d)\hat e - a_{CW}\big),
    $$

    with $a_{CW} = [3n^2 p_x + 2n v_y, -2n v_x]$ cancelled, all at the nominal parameters,
    scaled into the thrust ball. The class-K gains are constant and the CLF gain small:
    the filter keeps the cone, the nominal thrust does the approach. It reads only the
    measured state, so a policy can reproduce it; the action is a departure from the
    paper's docking action (gains only), stated on the Results page.
    """

    def __init__(self, codec: GainCodec, o: DockingGuidanceOptions, state_key=keys.STATE_MEASURED):
        if set(codec.orders) != {2} or not codec.has_clf or not codec.nominal_control:
            raise ConfigError(
                "the docking guidance writes 3 class-K gains per barrier, a CLF gain and a "
                "nominal thrust: it needs task.iccbf_order=2 and task.nominal_control=true"
            )
        super().__init__(codec, state_key)
        self.o = o
        nominal = codec.system.nominal_params(1)
        #: the parameters the law uses: the options', else the system's nominal ones
        self.p = {
            k: float(nominal[k][0]) if getattr(o, k) is None else float(getattr(o, k))
            for k in ("rho", "omega", "mass", "u_max", "orbit_radius")
        }
        self.n = math.sqrt(codec.system.mu / self.p["orbit_radius"] ** 3)
        # the constant gains of every barrier, and c_V: built once (the prior runs per step)
        theta = torch.tensor(o.theta, dtype=torch.float64).repeat(len(codec.orders))
        self.register_buffer("theta", theta)
        self.register_buffer("cv", torch.tensor(o.cv, dtype=torch.float64))

    def thrust(self, x: torch.Tensor) -> torch.Tensor:
        """The nominal thrust `(B, 2)` (N), inside the nominal thrust ball."""
        o, p = self.o, self.p
        rho, omega = p["rho"], p["omega"]
        x = x.double()
        px, vx, vy, phi = x[:, 0], x[:, 2], x[:, 3], x[:, 4]
        e = torch.stack((phi.cos(), phi.sin()), -1)
        t = torch.stack((-phi.sin(), phi.cos()), -1)
        r_cp = x[:, :2] - rho * e
        d, lat = (r_cp * e).sum(-1), (r_cp * t).sum(-1)
        s = (torch.sqrt(2 * o.a_brake * (d - o.d_final).clamp_min(0)) + o.s_final).clamp(
            max=o.v_max
        )
        v_d = -s[:, None] * e + (omega * (rho + d) - o.k_lat * lat)[:, None] * t
        a_cw = torch.stack((3 * self.n**2 * px + 2 * self.n * vy, -2 * self.n * vx), -1)
        acc = o.k_v * (v_d - x[:, 2:4]) - (omega**2 * (rho + d))[:, None] * e - a_cw
        u = p["mass"] * acc
        return u / (u.norm(dim=-1, keepdim=True) / p["u_max"]).clamp_min(1.0)

    def action(self, x: torch.Tensor) -> torch.Tensor:
        """The action `(B, n_a)` float32 at measured states `x` `(B, 5)`."""
        B = x.shape[0]
        # the nominal thrust as the fraction of u_max the filter reads
        return self.codec.encode_batch(
            self.theta.expand(B, -1), self.cv.expand(B), self.thrust(x) / self.p["u_max"]
        )


register_teacher(
    "docking_guidance",
    DockingGuidanceOptions,
    DockingGuidance,
    tasks=("docking", "docking_adversarial"),
)
