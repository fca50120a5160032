"""A batched TorchRL environment over any [`ControlAffineSystem`][safe_metarl.systems.base.ControlAffineSystem].

Everything a scenario shares lives here: hidden-parameter sampling (the paper's Eq. for
`p_i ~ U[(1-δ)p̄, (1+δ)p̄]`), initial-state sampling, evaluation banks, state noise
(additive Gaussian) and thrust noise (magnitude and direction errors, then saturation),
float64 RK4 integration with substeps under a zero-order hold, min-max scaled observations,
the paper's reward and termination, and partial resets through the `"_reset"` mask.
Initial states and hidden parameters may be supplied to `env.reset(td)` (keys
[`INIT_STATE`][safe_metarl.keys.INIT_STATE], [`INIT_PARAMS`][safe_metarl.keys.INIT_PARAMS]),
TorchRL's convention for stateful envs: an evaluation bank is data handed to the reset, not
a constructor argument.

The env's action is the *control* `u` (key [`safe_metarl.keys.CONTROL`][safe_metarl.keys.CONTROL]); the
[`SafetyFilter`][safe_metarl.transforms.safety_filter.SafetyFilter] transform maps the policy's
class-K gains to it. When the filter reports a QP failure (key `qp_status`) the episode
terminates with the failure penalty, as the paper's `P_fail`.

All per-step work is batched over environments: no Python loop over envs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from safe_metarl import keys
from safe_metarl.maths.sets import Ball
from safe_metarl.systems.base import ControlAffineSystem


@dataclass
class RewardWeights:
    """Weights of the paper's reward `r_k = -w_u||u*|| - w_fail P_fail - w_h max(0, -h)`.

    `w_V` scales the terminal CLF penalty `P_V = min_j V(x_j)` if that exceeds `rho_V`;
    `w_cov` rewards each newly inspected point (inspection only).

    Two training aids that are not the paper's (both 0 by default): `w_goal` is paid once
    when the task's goal is reached (docking: docked), and `w_progress` per unit of
    decrease of the task's distance to its goal, `w_progress (d(x_k) - d(x_{k+1}))`
    (`SafeControlEnv.goal_distance`; a potential-based shaping term, so it changes the
    return by `w_progress (d(x_0) - d(x_T))` only and not which policies are optimal
    for a fixed start and end).
    """

    w_u: float = 1.0
    w_fail: float = 100.0
    w_h: float = 10.0
    w_V: float = 1.0
    rho_V: float = 1.0
    w_cov: float = 0.0
    w_goal: float = 0.0
    w_progress: float = 0.0


@dataclass
class NoiseModel:
    """Standard deviations of the paper's Table 2. `enabled=False` switches all noise off."""

    sigma_state: tuple[float, ...] = ()
    sigma_u: float = 0.0  # relative thrust-magnitude error
    sigma_gamma: float = 0.0  # in-plane thrust-direction error (rad)
    sigma_beta: float = 0.0  # out-of-plane thrust-direction error (rad)
    enabled: bool = True


#: `EnvSettings.qp_failure`: whether a QP failure ends the episode
QP_FAILURE_RULES = ("terminate", "continue")


@dataclass
class EnvSettings:
    """Settings shared by every scenario; scenario classes provide the defaults."""

    dt: float
    horizon: int  # steps per episode
    substeps: int = 10  # RK4 substeps per control step
    track_intersample: bool = True  # record min_j h_j over the substeps (continuous safety)
    obs_low: tuple[float, ...] = ()
    obs_high: tuple[float, ...] = ()
    init_low: tuple[float, ...] = ()
    init_high: tuple[float, ...] = ()
    randomize_params: bool = True
    #: the executed command after the thrust noise: ``"ball"`` rescales it into the 2-norm
    #: ball of radius ``u_max`` (the paper's ``u <- u_max / max(u_max, ||u||_2) u``, every
    #: task); ``"input_set"`` projects onto the filter's own input set (a box clips per axis)
    saturation: str = "ball"
    #: what a QP failure does to the episode: ``"terminate"`` (the default: nothing
    #: certifies the rest of it, the paper's failure flag) or ``"continue"`` (the
    #: reference code's protocol: the filter's best-effort control is applied, the failure
    #: is recorded and penalised, and only a violated barrier or the goal ends the episode)
    qp_failure: Literal[QP_FAILURE_RULES] = "terminate"
    #: also emit `safe_metarl.keys.CRITIC_OBS` for an asymmetric (privileged) critic
    critic_observation: bool = False
    noise: NoiseModel = field(default_factory=NoiseModel)
    reward: RewardWeights = field(default_factory=RewardWeights)


class SafeControlEnv(EnvBase):
    """Batched environment of a control-affine system with hidden parameters.

    Subclasses set `system` and the default `EnvSettings`; they may override
    [`sample_initial_state`][safe_metarl.envs.base.SafeControlEnv.sample_initial_state], [`observe`][safe_metarl.envs.base.SafeControlEnv.observe] (with [`observation_size`][safe_metarl.envs.base.SafeControlEnv.observation_size]),
    [`extra_reward`][safe_metarl.envs.base.SafeControlEnv.extra_reward] and the scenario hooks [`goal_reached`][safe_metarl.envs.base.SafeControlEnv.goal_reached]
    (terminal success), [`external_force`][safe_metarl.envs.base.SafeControlEnv.external_force] (disturbances), [`observed_params`][safe_metarl.envs.base.SafeControlEnv.observed_params]
    (what the filter is told), `_on_reset` and `_on_step` (scenario state such as
    coverage or an adversary). How a task is evaluated and reported (completion, extra
    metrics, fuel unit, trajectory arrays) is its registry entry's
    ([`TaskSpec`][safe_metarl.envs.registry.TaskSpec]).

    Args:
        num_envs: batch size.
        settings: scenario settings (see the subclass for defaults).
        device: torch device.
        seed: seed of the env's generator.
    """

    system: ControlAffineSystem
    _batch_locked = True
    #: `observed_params` differs from the true parameters: the env then also records
    #: the true ones ([`TRUE_PARAMS`][safe_metarl.keys.TRUE_PARAMS])
    tells_stale_params: bool = False

    def __init__(
        self,
        num_envs: int,
        settings: EnvSettings,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        system = self.system_for(settings)
        if system is not type(self).system:  # a setting picked another barrier form
            self.system = system
        self.settings = settings
        n, m = self.system.state_dim, self.system.control_dim
        for name, val, want in (
            ("obs_low", settings.obs_low, self.obs_dim),
            ("obs_high", settings.obs_high, self.obs_dim),
            ("init_low", settings.init_low, n),
            ("init_high", settings.init_high, n),
        ):
            if len(val) != want:
                raise ValueError(f"{self.system.name}: {name} needs {want} entries, got {val}")
        if settings.saturation not in ("ball", "input_set"):
            raise ValueError(
                f"saturation must be 'ball' or 'input_set', got {settings.saturation!r}"
            )
        if settings.qp_failure not in QP_FAILURE_RULES:
            raise ValueError(
                f"task.settings.qp_failure must be one of {QP_FAILURE_RULES}, got "
                f"{settings.qp_failure!r}"
            )
        if settings.noise.enabled and len(settings.noise.sigma_state) != n:
            raise ValueError(f"{self.system.name}: sigma_state needs {n} entries")
        f64 = dict(dtype=torch.float64, device=self.device)
        self._obs_low = torch.tensor(settings.obs_low, **f64)
        self._obs_high = torch.tensor(settings.obs_high, **f64)
        self._init_low = torch.tensor(settings.init_low, **f64)
        self._init_high = torch.tensor(settings.init_high, **f64)
        self._sigma_x = torch.tensor(settings.noise.sigma_state or [0.0] * n, **f64)
        self.rng = torch.Generator(device=self.device)
        self.rng.manual_seed(0 if seed is None else seed)
        B = num_envs
        self._x = torch.zeros(B, n, **f64)
        self._params = {
            k: torch.full((B,), v.nominal, **f64) for k, v in self.system.params.items()
        }
        self._steps = torch.zeros(B, dtype=torch.int64, device=self.device)
        self._min_V = torch.zeros(B, **f64)
        self._controller = None
        self._controller_substeps = 1
        self._controller_state = "measured"
        self._make_specs(n, m)

    # ---------------------------------------------------------------------------- specs
    @classmethod
    def system_for(cls, settings: EnvSettings) -> ControlAffineSystem:
        """The system an env of this class runs under `settings`.

        The class's `system`, unless a setting selects another form of a barrier
        (docking's `barrier`, inspection's `sun_barrier`); the number of barriers, and so
        the action's size, may then differ. The env, the gain codec and `validate` all read
        it from here. Bad settings raise a `ValueError` naming the choices.
        """
        return cls.system

    @classmethod
    def observation_size(cls) -> int:
        """Size of the policy's observation (the noisy state unless a scenario adds to it)."""
        return cls.system.state_dim

    @property
    def obs_dim(self) -> int:
        return self.observation_size()

    @classmethod
    def critic_observation_size(cls) -> int:
        """Size of [`CRITIC_OBS`][safe_metarl.keys.CRITIC_OBS]: observation, hidden params, time
        left and (with a CLF) the running minimum of the CLF."""
        return cls.observation_size() + len(cls.system.params) + 1 + int(cls.system.has_clf)

    def critic_observe(self) -> torch.Tensor:
        """The privileged critic's input `(B, critic_observation_size)` (float32).

        `[observe(x_true), (p - p̄) / (δ p̄) per hidden parameter, 1 - 2 k / horizon,
        log(1 + min_j V(x_j))]`: what the simulator knows and the policy must infer. A
        critic is only used in training, so it may see it (asymmetric actor-critic); the
        policy still reads only [`OBS`][safe_metarl.keys.OBS]. The time left and the
        running CLF minimum (tasks with a CLF) make the reward Markov in this input: the
        terminal penalty `w_V P_V` depends on both, and on nothing else of the past.
        """
        cols = [self.observe(self._x)]
        for k, hp in self.system.params.items():
            scale = hp.delta * abs(hp.nominal) or abs(hp.nominal) or 1.0
            z = ((self._params[k] - hp.nominal) / scale).clamp(-10.0, 10.0)  # (adversaries)
            cols.append(z.to(torch.float32)[:, None])
        left = 1.0 - 2.0 * self._steps.to(torch.float32) / float(self.settings.horizon)
        cols.append(left[:, None])
        if self.system.has_clf:
            cols.append(torch.log1p(self._min_V.clamp(min=0.0)).to(torch.float32)[:, None])
        return torch.cat(cols, -1)

    def _make_specs(self, n: int, m: int) -> None:
        B = self.batch_size
        f64 = dict(dtype=torch.float64, device=self.device)
        nb = self.system.n_barriers
        params = Composite(
            {k: Unbounded(shape=B, **f64) for k in self.system.params}, shape=B, device=self.device
        )
        self.observation_spec = Composite(
            {
                keys.OBS: Unbounded(
                    shape=(*B, self.obs_dim), dtype=torch.float32, device=self.device
                ),
                keys.STATE: Unbounded(shape=(*B, n), **f64),
                keys.STATE_MEASURED: Unbounded(shape=(*B, n), **f64),
                keys.PARAMS: params,
                **({keys.TRUE_PARAMS: params.clone()} if self.tells_stale_params else {}),
                keys.BARRIER_TRUE: Unbounded(shape=(*B, nb), **f64),
                keys.BARRIER_INTERSAMPLE: Unbounded(shape=(*B, nb), **f64),
                keys.CLF_TRUE: Unbounded(shape=(*B, 1), **f64),
                keys.THRUST: Unbounded(shape=(*B, m), **f64),
                keys.THRUST_NORM: Unbounded(shape=(*B, 1), **f64),
                keys.STEP_COUNT: Unbounded(shape=(*B, 1), dtype=torch.int64, device=self.device),
            },
            shape=B,
        )
        if self.settings.critic_observation:
            self.observation_spec[keys.CRITIC_OBS] = Unbounded(
                shape=(*B, self.critic_observation_size()), dtype=torch.float32, device=self.device
            )
        umax_hi = max(p.high for k, p in self.system.params.items() if k == "u_max")
        self.full_action_spec = Composite(
            {keys.CONTROL: Bounded(-umax_hi, umax_hi, shape=(*B, m), **f64)}, shape=B
        )
        self.reward_spec = Unbounded(shape=(*B, 1), dtype=torch.float32, device=self.device)
        flag = dict(shape=(*B, 1), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(
            {k: Categorical(2, **flag) for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)},
            shape=B,
        )

    # -------------------------------------------------------------------------- sampling
    def _uniform(self, shape, low, high) -> torch.Tensor:
        r = torch.rand(shape, generator=self.rng, dtype=torch.float64, device=self.device)
        return low + (high - low) * r

    def sample_params(self, n: int) -> dict[str, torch.Tensor]:
        """Draw hidden parameters for `n` episodes: `{name: (n,)}`."""
        out = {}
        for k, hp in self.system.params.items():
            if self.settings.randomize_params and hp.delta > 0:
                out[k] = self._uniform((n,), hp.low, hp.high)
            else:
                out[k] = torch.full((n,), hp.nominal, dtype=torch.float64, device=self.device)
        return out

    def sample_initial_state(self, n: int, params: dict[str, torch.Tensor]) -> torch.Tensor:
        """Draw `(n, state_dim)` initial states, uniform over the `init_low/high` box."""
        return self._uniform((n, self.system.state_dim), self._init_low, self._init_high)

    # ----------------------------------------------------------------------------- noise
    def measure(self, x: torch.Tensor) -> torch.Tensor:
        """The noisy state `x^E = x + N(0, σ_x²)`: `(B, n)`."""
        if not self.settings.noise.enabled:
            return x.clone()
        noise = torch.randn(x.shape, generator=self.rng, dtype=x.dtype, device=x.device)
        return x + noise * self._sigma_x

    def actuate(self, u: torch.Tensor, params: dict[str, torch.Tensor]) -> torch.Tensor:
        """Executed thrust: magnitude and direction errors of the paper, then saturation.

        For `m = 1` only the magnitude error applies; for `m = 2` the in-plane angle
        `γ = atan2(u_x, u_y)`; for `m = 3` also the out-of-plane angle
        `β = asin(u_z / ||u||)`.
        """
        nz = self.settings.noise
        if nz.enabled and (nz.sigma_u > 0 or nz.sigma_gamma > 0 or nz.sigma_beta > 0):
            B, m = u.shape
            mag = u.norm(dim=-1, keepdim=True)
            du = torch.randn((B, 1), generator=self.rng, dtype=u.dtype, device=u.device)
            if m == 1:
                u = u * (1.0 + nz.sigma_u * du)
            else:
                dg = torch.randn((B,), generator=self.rng, dtype=u.dtype, device=u.device)
                gamma = torch.atan2(u[:, 0], u[:, 1]) + nz.sigma_gamma * dg
                mag_e = (mag * (1.0 + nz.sigma_u * du)).squeeze(-1)
                if m == 2:
                    u = mag_e[:, None] * torch.stack((torch.sin(gamma), torch.cos(gamma)), -1)
                else:
                    db = torch.randn((B,), generator=self.rng, dtype=u.dtype, device=u.device)
                    ratio = (u[:, 2] / mag.squeeze(-1).clamp_min(1e-300)).clamp(-1.0, 1.0)
                    beta = torch.asin(ratio) + nz.sigma_beta * db
                    u = mag_e[:, None] * torch.stack(
                        (
                            torch.cos(beta) * torch.sin(gamma),
                            torch.cos(beta) * torch.cos(gamma),
                            torch.sin(beta),
                        ),
                        -1,
                    )
        return self.saturate(u, params)

    def saturate(self, u: torch.Tensor, params: dict[str, torch.Tensor]) -> torch.Tensor:
        r"""The executed command's saturation (`settings.saturation`): `(B, m) -> (B, m)`.

        `"ball"`: $u \leftarrow \bar u\, u / \max(\bar u, \|u\|_2)$ with $\bar u$ the
        largest per-axis bound (the paper's executed-command equation); for `m = 1` and
        for a ball input set it is the projection onto $U$. `"input_set"`: the projection
        onto the system's input set.
        """
        if self.settings.saturation == "input_set":
            return self.system.project_input(u, params)
        umax = self.system.u_max(params).to(u.dtype).amax(-1, keepdim=True)  # (B, 1)
        return Ball().project(u, umax)

    def disturbance_bound(self) -> torch.Tensor | None:
        """`(B,)` bound of the 2-norm of `external_force` over a step (N), or `None`
        without one: what `filter.robust` adds for the task's known disturbance."""
        return None

    def model_error_bound(self) -> torch.Tensor | None:
        """`(n,)` or `(B, n)` componentwise bound of the error of the filter's model of the
        state's derivative over a step, from parameters it is told other than the true
        ones (`observed_params`), or `None` where it is told the true ones: what
        `filter.robust` adds for it (`Uncertainty.drift`)."""
        return None

    # ---------------------------------------------------------------- filter substeps
    def set_controller(self, controller, substeps: int, state: str = "measured") -> None:
        """Let a safety filter re-solve between samples (`SafetyFilter(substeps=k)`).

        Args:
            controller: `controller(action, x, params, sample_time) -> dict` with
                the filter's outputs (`SafetyFilter.filter`).
            substeps: `k`: each step integrates `k` sub-intervals of `dt / k`; the
                first uses the control in the step's input, each later one the controller's
                answer at a fresh measurement (gains and nominal control held).
            state: what `x` is: `"measured"` (a fresh noisy measurement) or `"true"`.
        """
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        if state not in ("measured", "true"):
            raise ValueError(f"state must be 'measured' or 'true', got {state!r}")
        self._controller = controller
        self._controller_substeps = int(substeps)
        self._controller_state = state

    # -------------------------------------------------------------------------- physics
    def integrate(
        self,
        x: torch.Tensor,
        u: torch.Tensor,
        params,
        dt: float | None = None,
        track: bool = False,
        n_sub: int | None = None,
    ):
        """RK4 over one control step under a zero-order hold, `substeps` stages.

        Returns the state `(B, n)`; with `track=True` also the minimum of each barrier
        over the substep states (`(B, n_barriers)`), the between-samples safety check.
        `n_sub` overrides the number of RK4 stages (default `settings.substeps`).
        """
        dt = self.settings.dt if dt is None else dt
        n_sub = self.settings.substeps if n_sub is None else int(n_sub)
        h = dt / n_sub
        dyn = self.system.dynamics
        h_min = None
        for _ in range(n_sub):
            k1 = dyn(x, u, params)
            k2 = dyn(x + 0.5 * h * k1, u, params)
            k3 = dyn(x + 0.5 * h * k2, u, params)
            k4 = dyn(x + h * k3, u, params)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            if track:
                hb = self.system.barriers(x, params)
                h_min = hb if h_min is None else torch.minimum(h_min, hb)
        return (x, h_min) if track else x

    # ----------------------------------------------------------------------- observation
    def observe(self, x_meas: torch.Tensor) -> torch.Tensor:
        """Min-max scaled observation `2 (S - S_min) / (S_max - S_min) - 1` (float32)."""
        s = 2.0 * (x_meas - self._obs_low) / (self._obs_high - self._obs_low) - 1.0
        return s.to(torch.float32)

    def extra_reward(self, x_prev, x_next) -> torch.Tensor | None:
        """Scenario-specific reward term (e.g. inspection coverage); `(B,)` or `None`."""
        return None

    def goal_reached(self, x: torch.Tensor) -> torch.Tensor | None:
        """`(B,)` bool: the task's goal is reached at `x` (e.g. docked); the episode then
        terminates without penalty. `None`: the task has no terminal goal."""
        return None

    def goal_distance(self, x: torch.Tensor) -> torch.Tensor | None:
        """`(B,)` distance from `x` to the task's goal, for the `w_progress` shaping term
        (`RewardWeights`); `None`: the task has no goal distance."""
        return None

    def external_force(self, x: torch.Tensor) -> torch.Tensor | None:
        """A disturbance `(B, m)` in control units (e.g. an adversary's push), added to the
        executed thrust for the integration only (not counted as fuel); `None`: none."""
        return None

    def observed_params(self) -> dict[str, torch.Tensor]:
        """The parameters written to the tensordict, which the safety filter reads (default:
        the episode's true parameters; an adversarial task may report stale values)."""
        return self._params

    def _clf(self, x: torch.Tensor) -> torch.Tensor:
        if not self.system.has_clf:
            return torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)
        return self.system.clf(x, self._params)

    def _observation_td(
        self,
        x_meas: torch.Tensor,
        thrust: torch.Tensor,
        h: torch.Tensor,
        V: torch.Tensor,
        thrust_norm: torch.Tensor | None = None,
    ) -> dict:
        """The outputs of a reset or a step; `h` `(B, n_barriers)` and `V` `(B,)` are the
        barriers and the CLF of the true state, computed once by the caller."""
        x = self._x
        if thrust_norm is None:
            thrust_norm = thrust.norm(dim=-1)
        out = {
            keys.OBS: self.observe(x_meas),
            keys.STATE: x.clone(),
            keys.STATE_MEASURED: x_meas,
            keys.PARAMS: TensorDict(
                {k: v.clone() for k, v in self.observed_params().items()},
                batch_size=self.batch_size,
            ),
            keys.BARRIER_TRUE: h,
            keys.CLF_TRUE: V.unsqueeze(-1),
            keys.THRUST: thrust,
            keys.THRUST_NORM: thrust_norm.unsqueeze(-1),
            keys.STEP_COUNT: self._steps.unsqueeze(-1).clone(),
        }
        if self.tells_stale_params:  # the parameters the dynamics use over the next step
            out[keys.TRUE_PARAMS] = TensorDict(
                {k: v.clone() for k, v in self._params.items()}, batch_size=self.batch_size
            )
        if self.settings.critic_observation:
            out[keys.CRITIC_OBS] = self.critic_observe()
        return out

    # ----------------------------------------------------------------- EnvBase protocol
    def _reset(
        self,
        tensordict: TensorDictBase | None = None,
        initial: TensorDictBase | None = None,
        **kwargs,
    ) -> TensorDictBase:
        """A (partial) reset; the episodes that reset start from the `INIT_STATE` and
        `INIT_PARAMS` given in `tensordict` (or in `initial`, where a `FilteredEnv`
        passes them), else from fresh draws."""
        B = self.batch_size[0]
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(B)
        given = initial if initial is not None else tensordict
        given = {} if given is None else given
        if keys.INIT_PARAMS in given.keys():  # supplied (an evaluation bank): no draw
            p = given.get(keys.INIT_PARAMS)
            new_p = {k: p.get(k).to(self.device, torch.float64) for k in self.system.params}
        else:
            new_p = self.sample_params(B)
        if keys.INIT_STATE in given.keys():
            new_x = given.get(keys.INIT_STATE).to(self.device, torch.float64)
        else:
            new_x = self.sample_initial_state(B, new_p)
        if mask is None:
            self._params = new_p
            self._x = new_x
            self._steps = torch.zeros_like(self._steps)
        else:
            self._params = {k: torch.where(mask, new_p[k], v) for k, v in self._params.items()}
            self._x = torch.where(mask[:, None], new_x, self._x)
            self._steps = torch.where(mask, torch.zeros_like(self._steps), self._steps)
        V = self._clf(self._x)
        self._min_V = V if mask is None else torch.where(mask, V, self._min_V)
        self._on_reset(mask)
        x_meas = self.measure(self._x)
        thrust = torch.zeros(B, self.system.control_dim, dtype=torch.float64, device=self.device)
        h = self.system.barriers(self._x, self._params)
        out = self._observation_td(x_meas, thrust, h, self._clf(self._x))
        out[keys.BARRIER_INTERSAMPLE] = out[keys.BARRIER_TRUE].clone()
        done = torch.zeros(B, 1, dtype=torch.bool, device=self.device)
        out.update({keys.DONE: done, keys.TERMINATED: done.clone(), keys.TRUNCATED: done.clone()})
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _on_reset(self, mask: torch.Tensor | None) -> None:
        """Hook for scenario state (coverage, adversary) on (partial) resets."""

    def _on_step(self, x_prev: torch.Tensor, x_next: torch.Tensor) -> None:
        """Hook for scenario state (coverage, adversary) after each integration step."""

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        rw = self.settings.reward
        u_cmd = tensordict.get(keys.CONTROL).to(torch.float64)
        status = tensordict.get(keys.QP_STATUS, None)
        fail = (
            torch.zeros(self.batch_size, dtype=torch.bool, device=self.device)
            if status is None
            else status.reshape(self.batch_size) != 0
        )
        k = self._controller_substeps if self._controller is not None else 1
        x_prev = self._x
        push = self.external_force(x_prev)
        x, h_between = x_prev, None
        recorded = {}
        u_norm = thrust_norm = thrust_sum = u_sum = 0.0
        held = []  # each substep's executed thrust (k > 1)
        for sub in range(k):  # k = 1 without filter substeps: one zero-order-hold step
            if sub > 0:  # the filter re-solves at a fresh measurement, gains held
                out = self._controller(
                    tensordict.get(keys.ACTION),
                    x if self._controller_state == "true" else self.measure(x),
                    self.observed_params(),
                    self.settings.dt / k,
                )
                u_cmd = out[keys.CONTROL].to(torch.float64)
                st = out[keys.QP_STATUS]
                fail = fail | (st.reshape(self.batch_size) != 0)
                recorded[keys.QP_STATUS] = torch.maximum(recorded[keys.QP_STATUS], st)
                recorded[keys.MARGIN] = torch.maximum(recorded[keys.MARGIN], out[keys.MARGIN])
            elif k > 1:
                recorded[keys.QP_STATUS] = status.reshape(*self.batch_size, 1)
                recorded[keys.MARGIN] = tensordict.get(keys.MARGIN)
            u_cmd = torch.where(torch.isfinite(u_cmd), u_cmd, torch.zeros_like(u_cmd))
            thrust = self.actuate(u_cmd, self._params)
            force = thrust if push is None else thrust + push
            x, hb = self.integrate(
                x,
                force,
                self._params,
                dt=self.settings.dt / k,
                track=True,
                n_sub=-(-self.settings.substeps // k),
            )
            h_between = hb if h_between is None else torch.minimum(h_between, hb)
            u_norm = u_norm + self.system.input_norm(u_cmd) / k
            thrust_norm = thrust_norm + thrust.norm(dim=-1) / k
            thrust_sum = thrust_sum + thrust / k
            held.append(thrust)
            u_sum = u_sum + u_cmd / k
        thrust = thrust_sum
        self._x = x
        if k > 1:
            recorded[keys.CONTROL] = u_sum
            recorded[keys.THRUST_SUBSTEPS] = torch.stack(held, 1)
        self._steps = self._steps + 1
        self._on_step(x_prev, self._x)
        h = self.system.barriers(self._x, self._params)
        V = self._clf(self._x)
        self._min_V = torch.minimum(self._min_V, V)
        nonfinite = ~torch.isfinite(self._x).all(-1)
        unsafe = (h < 0).any(-1) | nonfinite
        terminated = unsafe if self.settings.qp_failure == "continue" else fail | unsafe
        goal = self.goal_reached(self._x)
        if goal is not None:
            terminated = terminated | goal
        truncated = (self._steps >= self.settings.horizon) & ~terminated
        reward = (
            -rw.w_u * u_norm
            - rw.w_fail * fail.to(torch.float64)
            - rw.w_h * torch.clamp(-h, min=0.0).nan_to_num(1e6).sum(-1)
        )
        if self.system.has_clf:
            p_v = torch.where(self._min_V > rw.rho_V, self._min_V, torch.zeros_like(self._min_V))
            reward = reward - rw.w_V * torch.where(truncated, p_v, torch.zeros_like(p_v))
        extra = self.extra_reward(x_prev, self._x)
        if extra is not None:
            reward = reward + extra
        if rw.w_goal != 0.0 and goal is not None:
            reward = reward + rw.w_goal * (goal & ~fail & ~unsafe).to(torch.float64)
        if rw.w_progress != 0.0:
            d_prev, d_next = self.goal_distance(x_prev), self.goal_distance(self._x)
            if d_prev is None:
                raise ValueError(
                    f"task.reward.w_progress={rw.w_progress}: {type(self).__name__} has no "
                    f"goal distance (goal_distance returns None); set it to 0"
                )
            reward = reward + rw.w_progress * (d_prev - d_next).nan_to_num(0.0)
        x_meas = self.measure(self._x)
        out = self._observation_td(x_meas, thrust, h, V, thrust_norm)
        out[keys.BARRIER_INTERSAMPLE] = h_between
        out.update(recorded)
        out.update(
            {
                keys.REWARD: reward.to(torch.float32).unsqueeze(-1),
                keys.DONE: (terminated | truncated).unsqueeze(-1),
                keys.TERMINATED: terminated.unsqueeze(-1),
                keys.TRUNCATED: truncated.unsqueeze(-1),
            }
        )
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(0 if seed is None else int(seed))

    # ------------------------------------------------------------------------ helpers
    @property
    def episode_seconds(self) -> float:
        return self.settings.dt * self.settings.horizon

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(num_envs={self.batch_size[0]}, dt={self.settings.dt}, "
            f"horizon={self.settings.horizon}, noise={self.settings.noise.enabled})"
        )
