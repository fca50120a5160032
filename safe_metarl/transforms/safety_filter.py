r"""The ICCBF-QP safety filter as a TorchRL transform on the action path.

The policy emits an action $a \in [-1, 1]^{n_a}$; the filter decodes it into positive
gains (log-uniformly over configured ranges), builds every barrier's ICCBF hierarchy at the
*measured* state ([`safe_metarl.safety.iccbf`][safe_metarl.safety.iccbf]), and solves one QP per environment
([`safe_metarl.safety.qp`][safe_metarl.safety.qp]) for the control the base environment applies.

Action layout, in order:

1. for each barrier `j`: `θ_{j,0} .. θ_{j,N_j}` (`N_j` recursion gains, then the
   gain of the final condition `L_f b_N + L_g b_N u + θ_N b_N >= ν`);
2. `c_V` if the system has a CLF;
3. a nominal control `u_nom = a * u_max` (`m` entries) if `nominal_control` is on
   (inspection, where a learned nominal thrust replaces the CLF).

With a prior (`prior=`, `task.prior=<teacher>`: residual learning), the policy's action
is a residual: the filter acts on `clip(a_prior(x) + s * a, -1, 1)`, where `a_prior(x)` is
a teacher's action ([`safe_metarl.algos.teachers`][safe_metarl.algos.teachers]) at the
state the filter acts on and `s` is `prior_scale` (per dimension or one for all). A zero
residual is the teacher exactly; the residual moves the gains in their log coordinate and
the nominal thrust in fractions of `u_max`.

What is stored: the raw `"action"` stays as the policy produced it (PPO's ratios need it).
Next to it, under `("next", ...)` of each step, the filter writes the commanded control
`"control"`, `"qp_status"` ([`QPStatus`][safe_metarl.safety.qp.QPStatus]), the decoded
`"gains"`, the hierarchy values `"iccbf"` (`b_0..b_N` of every barrier, flattened) and
the margin `"margin"`. A QP failure is a recorded status, never an exception; the env
then terminates the episode with the failure penalty.

`margin="none"` enforces the plain sampled condition (`ν = 0`): no guarantee between
samples. `margin="da"` adds the DA time-sampled margin of
`safe_metarl.safety.margin`, computed per environment at the measured state with the
filter's parameters and gains; where no finite margin can be certified (the step is too
long for the model, a non-smooth infimum in the reachable box, non-finite data) the step
records `qp_status = FAILED` and `margin = +inf` (the QP still returns its `ν = 0`
control for that step, and the env terminates the episode).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Transform

from safe_metarl import keys
from safe_metarl.safety.iccbf import clf_lie_derivatives, iccbf_hierarchy
from safe_metarl.safety.margin import TimeSampledMargin, Uncertainty, smoothing_floors
from safe_metarl.safety.qp import QPProblem, QPStatus
from safe_metarl.safety.qp_backends import make_qp_backend
from safe_metarl.systems.base import ControlAffineSystem

MARGINS = ("none", "da")
PARAM_SOURCES = ("true", "nominal")
#: `SafetyFilter(state_source=...)`: the state the filter is computed at
STATE_SOURCES = ("measured", "true")


class GainCodec:
    """Maps actions in `[-1, 1]` to gains and back (log-uniform over `[lo, hi]`).

    Args:
        system: the system (barrier count, CLF, control size).
        orders: recursion depth `N_j` per barrier (an int applies to all barriers);
            `None`: each barrier's relative degree, the lowest order at which the input
            bound enters the hierarchy (the input-aware default).
        theta_range: `(lo, hi)` of every class-K gain `θ`.
        cv_range: `(lo, hi)` of the CLF gain `c_V`.
        nominal_control: whether the action ends with a nominal control.
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        orders: int | Sequence[int] | None = None,
        theta_range: Sequence[float] = (0.01, 10.0),
        cv_range: Sequence[float] = (0.01, 10.0),
        nominal_control: bool = False,
    ):
        nb = system.n_barriers
        if orders is None:
            orders = system.barrier_relative_degrees()
        self.orders = [int(orders)] * nb if isinstance(orders, int) else [int(o) for o in orders]
        if len(self.orders) != nb or min(self.orders) < 0:
            raise ValueError(
                f"{system.name}: iccbf order must be an int >= 0 or a list of {nb} such ints "
                f"(one per barrier {system.barrier_names}), got {orders}"
            )
        for name, rng in (("theta_range", theta_range), ("cv_range", cv_range)):
            if len(rng) != 2 or not 0 < rng[0] < rng[1]:
                raise ValueError(f"{name} must be (lo, hi) with 0 < lo < hi, got {rng}")
        self.theta_log = (math.log(theta_range[0]), math.log(theta_range[1]))
        self.cv_log = (math.log(cv_range[0]), math.log(cv_range[1]))
        self.system = system
        self.has_clf = system.has_clf
        self.nominal_control = nominal_control
        self.m = system.control_dim
        self.n_theta = sum(o + 1 for o in self.orders)

    @property
    def action_dim(self) -> int:
        return self.n_theta + int(self.has_clf) + (self.m if self.nominal_control else 0)

    @property
    def gain_dim(self) -> int:
        return self.n_theta + int(self.has_clf)

    @staticmethod
    def _to_log(a, lo_hi):
        lo, hi = lo_hi
        return torch.exp(lo + 0.5 * (a.clamp(-1.0, 1.0) + 1.0) * (hi - lo))

    @staticmethod
    def _from_log(g, lo_hi):
        lo, hi = lo_hi
        return 2.0 * (torch.log(g) - lo) / (hi - lo) - 1.0

    def decode(self, action: torch.Tensor):
        """`action (B, n_a)` -> (per-barrier `(B, N_j+1)` gains, `c_V (B,)` or None,
        `u_nom` fraction `(B, m)` or None), float64."""
        a = action.to(torch.float64)
        a = torch.where(torch.isfinite(a), a, torch.zeros_like(a))
        thetas, i = [], 0
        for o in self.orders:
            thetas.append(self._to_log(a[:, i : i + o + 1], self.theta_log))
            i += o + 1
        cv = None
        if self.has_clf:
            cv = self._to_log(a[:, i], self.cv_log)
            i += 1
        u_frac = a[:, i : i + self.m].clamp(-1.0, 1.0) if self.nominal_control else None
        return thetas, cv, u_frac

    def encode_batch(
        self, theta: torch.Tensor, cv: torch.Tensor | None, u_frac: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Gains `theta (B, n_theta)` (every barrier's, in order), `c_V (B,)` and the nominal
        control fraction `(B, m)` -> the action `(B, n_a)` float32 that decodes to them,
        clipped to `[-1, 1]` (a gain outside its range decodes to the range's end)."""
        parts = [self._from_log(theta.to(torch.float64), self.theta_log)]
        if self.has_clf:
            parts.append(self._from_log(cv.to(torch.float64), self.cv_log).unsqueeze(-1))
        if self.nominal_control:
            parts.append(u_frac.to(torch.float64))
        return torch.cat(parts, -1).clamp(-1, 1).to(torch.float32)

    def encode(self, thetas: Sequence[Sequence[float]], cv: float | None = None) -> torch.Tensor:
        """Fixed gains -> the action that decodes to them: `(n_a,)` float32 (zero u_nom)."""
        if len(thetas) != len(self.orders) or any(
            len(t) != o + 1 for t, o in zip(thetas, self.orders)
        ):
            raise ValueError(
                f"fixed gains need {[o + 1 for o in self.orders]} values per barrier, got {thetas}"
            )
        parts = [
            self._from_log(torch.tensor(t, dtype=torch.float64), self.theta_log) for t in thetas
        ]
        if self.has_clf:
            if cv is None:
                raise ValueError("this system has a CLF: give the fixed c_V gain")
            parts.append(self._from_log(torch.tensor([cv], dtype=torch.float64), self.cv_log))
        if self.nominal_control:
            parts.append(torch.zeros(self.m, dtype=torch.float64))
        a = torch.cat(parts)
        if (a.abs() > 1 + 1e-9).any():
            raise ValueError(f"fixed gains {thetas}, c_V={cv} lie outside the configured ranges")
        return a.to(torch.float32)


def prior_scales(scale, action_dim: int) -> torch.Tensor:
    """`prior_scale` as a float64 tensor (one entry, or one per action dimension); a
    `ValueError` unless each lies in `(0, 2]` and there are 1 or `action_dim` of them."""
    s = torch.as_tensor(scale, dtype=torch.float64).flatten()
    if s.numel() not in (1, action_dim) or not bool(((s > 0) & (s <= 2)).all()):
        raise ValueError(
            f"prior_scale must be one number in (0, 2] or one per action dimension "
            f"({action_dim}), got {scale}"
        )
    return s


def reuse_in_effect(margin_reuse: int, substeps: int, margin: str, robust, prior) -> int:
    """The substeps one margin expansion serves: `min(margin_reuse, substeps)` for the
    paper's DA margin with held gains, else 1 (`margin="none"` has no expansion; the
    robust margin and a prior's state-dependent gains are not reused)."""
    if margin != "da" or robust is not None or prior is not None:
        return 1
    return max(1, min(int(margin_reuse), int(substeps)))


class SafetyFilter(Transform):
    """Class-K gains in, safe control out: the ICCBF-QP filter on the inverse path.

    Args:
        system: the scenario's [`ControlAffineSystem`][safe_metarl.systems.base.ControlAffineSystem].
        orders: ICCBF recursion depth `N` per barrier.
        theta_range, cv_range: gain ranges (see [`GainCodec`][safe_metarl.transforms.safety_filter.GainCodec]).
        nominal_control: the action carries a nominal control (inspection).
        qp: QP backend name (`"clarabel"`).
        margin: `"none"` (plain sampled condition, `ν = 0`: no guarantee between
            samples) or `"da"` (the DA time-sampled margin, `safe_metarl.safety.margin`;
            the default of the packaged config, `conf/filter/default.yaml`).
        slack_weight: `p` of the CLF slack.
        param_source: `"true"` (the episode's parameters, as the reference) or
            `"nominal"` (the nominal parameters, for robustness studies).
        state_source: `"measured"` (the default: the noisy state the policy observes;
            the margin's guarantee is for it, not for the true state) or `"true"` (the
            reference code's filter, which read the simulator's state: the state noise
            reaches the policy only).
        robust: `k >= 0`: the noise-robust margin (`safe_metarl.safety.margin.Uncertainty`,
            `docs/robust.md`): the box covers the true state within `k` standard deviations
            of the state noise (none with `state_source="true"`), the thrust errors within
            `k` standard deviations, the executed command's saturation and the task's
            known disturbance (`SafeControlEnv.disturbance_bound`) and the error of the
            parameters it is told (`SafeControlEnv.model_error_bound`: the adversarial
            chief's spin; `robust_model_error=False` leaves it out, an ablation), all read
            from the base env; needs `margin="da"`. `None` (default): the paper's margin.
        sample_time: control period `T` (s) for `margin="da"`; `None` reads
            `settings.dt` of the base env this transform is attached to. The margin is
            computed for `T / substeps`.
        margin_gradient_degree: `q` of `TimeSampledMargin`
            (DA order `max N + 2 + q`).
        margin_max_iter: iterations allowed for the reachable box to close.
        margin_growth: inflation `γ` of each reachable-box iterate.
        smoothing: per barrier the smoothing $arepsilon$ of the infima (a number for
            all; `None`/`0`: exact). Without the margin it is used as it is; with the
            margin it is the floor of the per-step $arepsilon_k$ sized from the
            reachable box (`TimeSampledMargin`). Needed wherever `L_g b_i` can vanish
            (the relative-degree-2 barriers of docking and inspection at `N = 2`).
        substeps: `k`: the filter re-solves the QP every `dt / k` (with the margin of
            `dt / k`) while the policy's gains and nominal control are held for the
            whole `dt`; the base env calls back into the filter (see
            `SafeControlEnv.set_controller`).
        margin_reuse: `r >= 1`: one DA expansion of the margin serves `r` substeps
            (its box covers the `r` periods; the substeps in between take its bounds for
            their own sub-box and the hierarchy at their fresh measurement,
            [`TimeSampledMargin.reuse`][safe_metarl.safety.margin.TimeSampledMargin.reuse]):
            about `r` times fewer expansions for a margin that is larger by what the
            bounds over the larger box add. It applies to the paper's margin with gains
            held over the policy step: with `margin="none"`, `robust` or a prior (whose
            gains follow the state) every substep expands its own, as with `1` (the
            default); it is capped at `substeps` ([`reuse_in_effect`][safe_metarl.transforms.safety_filter.reuse_in_effect]).
        prior: a module with `action(x (B, n)) -> (B, n_a)` (a teacher of
            `safe_metarl.algos.teachers`, built for this filter's action layout); the
            policy's action is then a residual on it (see the module doc). It is evaluated
            at every filter call, at the state the filter acts on.
        prior_scale: `s`, the residual's scale: one number, or one per action dimension
            (each in `(0, 2]`).

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from safe_metarl.envs.cruise import CruiseEnv
        >>> base = CruiseEnv(num_envs=2, seed=0)
        >>> env = TransformedEnv(base, SafetyFilter(base.system, orders=2))
        >>> td = env.rollout(3)
        >>> td["next", "qp_status"].shape
        torch.Size([2, 3, 1])
    """

    def __init__(
        self,
        system: ControlAffineSystem,
        orders: int | Sequence[int] | None = None,
        theta_range: Sequence[float] = (0.01, 10.0),
        cv_range: Sequence[float] = (0.01, 10.0),
        nominal_control: bool = False,
        qp: str = "clarabel",
        margin: str = "none",
        slack_weight: float = 100.0,
        param_source: str = "true",
        state_source: str = "measured",
        robust: float | None = None,
        robust_model_error: bool = True,
        sample_time: float | None = None,
        margin_gradient_degree: int = 1,
        margin_max_iter: int = 10,
        margin_growth: float = 0.1,
        smoothing: float | Sequence[float | None] | None = None,
        substeps: int = 1,
        prior: torch.nn.Module | None = None,
        prior_scale: float | Sequence[float] = 0.1,
        margin_reuse: int = 1,
    ):
        if margin not in MARGINS:
            raise ValueError(f"unknown margin {margin!r}; valid choices: {list(MARGINS)}")
        if sample_time is not None and not sample_time > 0:
            raise ValueError(f"sample_time must be > 0 (s), got {sample_time}")
        if param_source not in PARAM_SOURCES:
            raise ValueError(f"param_source must be one of {PARAM_SOURCES}, got {param_source!r}")
        if state_source not in STATE_SOURCES:
            raise ValueError(f"state_source must be one of {STATE_SOURCES}, got {state_source!r}")
        if robust is not None and not (float(robust) >= 0 and margin == "da"):
            raise ValueError(f"robust needs k >= 0 and margin='da', got {robust!r}, {margin!r}")
        if int(substeps) != substeps or int(substeps) < 1:
            raise ValueError(f"substeps must be an int >= 1, got {substeps}")
        if int(margin_reuse) != margin_reuse or int(margin_reuse) < 1:
            raise ValueError(f"margin_reuse must be an int >= 1, got {margin_reuse}")
        super().__init__(
            in_keys=[],
            out_keys=[],
            in_keys_inv=[keys.CONTROL],
            out_keys_inv=[keys.ACTION],
        )
        self.system = system
        self.codec = GainCodec(system, orders, theta_range, cv_range, nominal_control)
        self.qp = make_qp_backend(qp)
        self.margin = margin
        self.sample_time = None if sample_time is None else float(sample_time)
        self.margin_fn = (
            TimeSampledMargin(
                system,
                self.codec.orders,
                gradient_degree=margin_gradient_degree,
                max_iter=margin_max_iter,
                growth=margin_growth,
                smoothing=smoothing,
            )
            if margin == "da"
            else None
        )
        self.smoothing = smoothing_floors(system, smoothing)
        self.substeps = int(substeps)
        self.margin_reuse = reuse_in_effect(margin_reuse, substeps, margin, robust, prior)
        # the window's expansion (state, MarginResult) and the substep the env calls back
        # for: state of one policy step only (rebuilt at its first substep)
        self._window = None
        self._substep = 0
        self.slack_weight = float(slack_weight)
        self.param_source = param_source
        self.state_source = state_source
        self.robust = None if robust is None else float(robust)
        self.robust_model_error = bool(robust_model_error)
        self._recorded = [keys.CONTROL, keys.QP_STATUS, keys.GAINS, keys.ICCBF, keys.MARGIN]
        self.prior = prior
        scale = prior_scales(prior_scale, self.codec.action_dim)
        if prior is not None and not callable(getattr(prior, "action", None)):
            raise ValueError(
                f"prior must have action(x) -> (B, {self.codec.action_dim}) (a teacher of "
                f"safe_metarl.algos.teachers), got {type(prior).__name__}"
            )
        self.register_buffer("prior_scale", scale)

    def filter_action(self, action: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The action the filter decodes, `(B, n_a)` float64: the policy's, or with a prior
        `clip(a_prior(x) + s * a, -1, 1)` (a non-finite residual entry counts as 0)."""
        a = action.to(torch.float64)
        if self.prior is None:
            return a
        a = torch.where(torch.isfinite(a), a.clamp(-1.0, 1.0), torch.zeros_like(a))
        base = self.prior.action(x).to(torch.float64)
        return (base + self.prior_scale * a).clamp(-1.0, 1.0)

    # ----------------------------------------------------------------------- the filter
    def _sample_time(self) -> float:
        """`T` for the margin: the constructor's, else the base env's `settings.dt`."""
        if self.sample_time is not None:
            return self.sample_time / self.substeps
        dt = getattr(getattr(self._base_env(), "settings", None), "dt", None)
        if dt is None:
            raise ValueError(
                "margin='da' needs the control period: pass SafetyFilter(sample_time=...) "
                "or attach the filter to an env whose settings have a dt"
            )
        return float(dt) / self.substeps

    def _uncertainty(self, params) -> Uncertainty:
        """`filter.robust`'s bounds from the base env's noise model and disturbance."""
        base = self._base_env()
        settings = getattr(base, "settings", None)
        if settings is None or not hasattr(base, "disturbance_bound"):
            raise ValueError(
                "robust=k reads the noise model of the env: attach the filter to a SafeControlEnv"
            )
        k, nz = self.robust, settings.noise
        on = nz.enabled
        sigma = torch.as_tensor(nz.sigma_state if on else (), dtype=torch.float64)
        n = self.system.state_dim
        if sigma.numel() == 0 or self.state_source == "true":
            sigma = torch.zeros(n, dtype=torch.float64)
        u_max = self.system.u_max(params)
        return Uncertainty(
            state=k * sigma.to(u_max.device),
            thrust_rel=k * nz.sigma_u if on else 0.0,
            thrust_angle=k * (nz.sigma_gamma + nz.sigma_beta) if on else 0.0,
            saturation_radius=u_max.amax(-1) if settings.saturation == "ball" else None,
            force=base.disturbance_bound(),
            drift=base.model_error_bound()
            if self.robust_model_error and hasattr(base, "model_error_bound")
            else None,
        )

    def _base_env(self):
        try:
            parent = self.parent  # TorchRL caches it
        except AttributeError:
            parent = None
        return getattr(parent, "base_env", parent)

    def filter(
        self,
        action: torch.Tensor,
        x_meas: torch.Tensor,
        params,
        sample_time: float | None = None,
        substep: int = 0,
    ) -> dict[str, torch.Tensor]:
        """Compute the safe control for a batch: all tensors `(B, ...)`.

        Args:
            action: `(B, n_a)` raw policy output in `[-1, 1]` (a residual with a prior).
            x_meas: `(B, n)` float64 measured state.
            params: mapping of `(B,)` float64 physical parameters.
            sample_time: `T` for `margin="da"` (default: see the constructor).
            substep: which of the policy step's `substeps` this call is (0: the first).
                With `margin_reuse = r > 1` the substeps `0, r, 2r, ...` expand the
                margin for the window of the next `r` (or fewer, at the step's end) and
                the others reuse it ([`TimeSampledMargin.reuse`][safe_metarl.safety.margin.TimeSampledMargin.reuse]);
                the calls of a policy step must then come in order, with its action.

        Returns:
            `{"control": (B, m), "qp_status": (B, 1), "gains": (B, n_g), "iccbf": (B, n_b),
            "margin": (B, n_barriers)}`.
        """
        B = x_meas.shape[0]
        if self.param_source == "nominal":
            params = self.system.nominal_params(B, device=x_meas.device)
        thetas, cv, u_frac = self.codec.decode(self.filter_action(action, x_meas))
        inner = [t[:, :-1] for t in thetas]
        theta_N = torch.stack([t[:, -1] for t in thetas], dim=-1)  # (B, n_barriers)
        margin_ok = None
        if self.margin_fn is not None:
            # one DA pass gives the margin and, in its constant parts, the QP row's values
            # with this step's smoothing: no separate autograd pass
            T = self._sample_time() if sample_time is None else float(sample_time)
            unc = None if self.robust is None else self._uncertainty(params)
            r = self.margin_reuse
            if r == 1:
                mres = self.margin_fn(x_meas, params, inner, theta_N, T, uncertainty=unc)
            elif substep % r == 0 or self._window is None or self._window[0].shape != x_meas.shape:
                span = max(1, min(r, self.substeps - substep))  # the window's periods
                big = self.margin_fn(x_meas, params, inner, theta_N, span * T)
                self._window = (x_meas, big, {k: v for k, v in params.items()})
                mres = self.margin_fn.within(big, theta_N, T)
            else:
                x0, big, p0 = self._window
                mres = self.margin_fn.reuse(big, x0, x_meas, params, inner, theta_N, T, p0)
            res = mres.hierarchy
            margin_ok = mres.ok
            margin_out = mres.nu  # +inf where nothing is certified
            nu = torch.where(margin_ok[:, None], mres.nu, torch.zeros_like(mres.nu))
        else:
            res = iccbf_hierarchy(self.system, x_meas, params, inner, eps=self.smoothing)
            nu = torch.zeros_like(res.b_N)
            margin_out = nu
        u_max = self.system.u_max(params)
        u_nom = torch.zeros(B, self.system.control_dim, dtype=torch.float64, device=x_meas.device)
        if u_frac is not None:
            u_nom = u_frac * u_max
        clf_a = clf_c = None
        if cv is not None:
            V, LfV, LgV = clf_lie_derivatives(self.system, x_meas, params)
            clf_a, clf_c = LgV, -LfV - cv * V
        problem = QPProblem(
            G=res.Lg_bN,
            lb=nu - res.Lf_bN - theta_N * res.b_N,
            u_max=u_max,
            input_set=self.system.input_set,
            u_nom=u_nom,
            clf_a=clf_a,
            clf_c=clf_c,
            slack_weight=self.slack_weight,
        )
        sol = self.qp.solve(problem)
        status = sol.status
        if margin_ok is not None:  # an uncertified margin is a recorded failure, not a raise
            status = torch.where(margin_ok, status, torch.full_like(status, QPStatus.FAILED))
        gains = torch.cat([*thetas, *([cv[:, None]] if cv is not None else [])], dim=-1)
        return {
            keys.CONTROL: sol.u,
            keys.QP_STATUS: status.unsqueeze(-1),
            keys.GAINS: gains.to(torch.float32),
            keys.ICCBF: res.flat_values(),
            keys.MARGIN: margin_out,
        }

    # ------------------------------------------------------------------ TorchRL protocol
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.substeps > 1:
            base = self._base_env()
            if not hasattr(base, "set_controller"):
                raise ValueError(
                    f"substeps={self.substeps} needs the filter attached to a SafeControlEnv "
                    f"(which calls it back between samples), got {type(base).__name__}"
                )
            base.set_controller(self._next_substep, self.substeps, state=self.state_source)
        self._substep, self._window = 0, None
        out = self.filter(
            tensordict.get(keys.ACTION),
            tensordict.get(keys.STATE if self.state_source == "true" else keys.STATE_MEASURED),
            tensordict.get(keys.PARAMS),
        )
        tensordict.update(out)
        return tensordict

    def _next_substep(self, action, x, params, sample_time) -> dict[str, torch.Tensor]:
        """The base env's call back between samples (`SafeControlEnv.set_controller`):
        the policy step's next substep, in order."""
        self._substep += 1
        return self.filter(action, x, params, sample_time, substep=self._substep)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        present = next_tensordict.keys()
        for k in self._recorded:
            if k not in present:  # with substeps the env records what the step did
                next_tensordict.set(k, tensordict.get(k))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        specs = self._extra_specs(tensordict_reset.batch_size, tensordict_reset.device)
        for k, spec in specs.items():
            tensordict_reset.set(k, spec.zero())
        return tensordict_reset

    def _extra_specs(self, batch, device) -> dict:
        f64 = dict(dtype=torch.float64, device=device)
        n_b = sum(o + 1 for o in self.codec.orders)
        return {
            keys.CONTROL: Unbounded(shape=(*batch, self.system.control_dim), **f64),
            keys.QP_STATUS: Unbounded(shape=(*batch, 1), dtype=torch.int64, device=device),
            keys.GAINS: Unbounded(
                shape=(*batch, self.codec.gain_dim), dtype=torch.float32, device=device
            ),
            keys.ICCBF: Unbounded(shape=(*batch, n_b), **f64),
            keys.MARGIN: Unbounded(shape=(*batch, self.system.n_barriers), **f64),
            **(
                {}
                if self.substeps == 1
                else {  # the env records each substep's thrust (dense re-integration)
                    keys.THRUST_SUBSTEPS: Unbounded(
                        shape=(*batch, self.substeps, self.system.control_dim), **f64
                    )
                }
            ),
        }

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_spec = input_spec["full_action_spec"]
        ctrl = action_spec[keys.CONTROL]
        batch = action_spec.shape
        del action_spec[keys.CONTROL]
        action_spec[keys.ACTION] = Bounded(
            -1.0,
            1.0,
            shape=(*batch, self.codec.action_dim),
            dtype=torch.float32,
            device=ctrl.device,
        )
        return input_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for k, spec in self._extra_specs(observation_spec.shape, observation_spec.device).items():
            observation_spec[k] = spec
        return observation_spec
