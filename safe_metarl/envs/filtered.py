"""`FilteredEnv`: the `TransformedEnv` that training, evaluation and `safe_metarl.make_env`
build (a scenario, the `SafetyFilter`, `InitTracker`, any primers).

It differs from `TransformedEnv` in two things. `env.reset(td)` hands the base env the
initial states and hidden parameters given in `td` (keys `INIT_STATE`, `INIT_PARAMS`:
an evaluation bank's cases), which `TransformedEnv` would drop: it passes a reset only the
keys of its state spec, and these are inputs of a reset, not state carried between steps
(a state would be read again at every partial reset). And a rollout that
a failed QP cut short says so. A random policy draws random class-K gains, the QP is
often infeasible for them at the first steps, and a QP failure terminates the episode
(the paper's $P_{fail}$), so `env.rollout(50)` returns after a few steps. When that
happens and the caller left `break_when_any_done` at its default, `FilteredEnv.rollout`
warns (`QPFailureWarning`, once per calling line as Python's warnings do) with
`qp_status` and what to do. The check runs once after the rollout, never inside a step.
"""

from __future__ import annotations

import sys
import warnings

from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv

from safe_metarl import keys


class QPFailureWarning(UserWarning):
    """A rollout ended early because the safety filter's QP failed."""


class FilteredEnv(TransformedEnv):
    """A `TransformedEnv` whose `rollout` explains an episode cut short by a failed QP.

    Examples:
        >>> import warnings
        >>> from safe_metarl import make_env
        >>> env = make_env("cruise", num_envs=2)
        >>> with warnings.catch_warnings(record=True):
        ...     td = env.rollout(50)  # random gains: often stops early, with a hint
    """

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is not None:
            given = tensordict.select(keys.INIT_STATE, keys.INIT_PARAMS, strict=False)
            if not given.is_empty():
                kwargs["initial"] = given  # to SafeControlEnv._reset
        return super()._reset(tensordict, **kwargs)

    def rollout(self, max_steps: int, *args, **kwargs) -> TensorDictBase:
        out = super().rollout(max_steps, *args, **kwargs)
        if kwargs.get("break_when_any_done") is not None or kwargs.get("break_when_all_done"):
            return out  # the caller chose how a done ends the rollout
        if sys._getframe(1).f_globals.get("__name__", "").startswith("torchrl."):
            return out  # TorchRL's own random rollouts (check_env_specs): not the user's
        if not isinstance(out, TensorDictBase) or out.shape[-1] >= max_steps:
            return out
        status = out.get(("next", keys.QP_STATUS), None)
        if status is None:
            return out
        last = status[..., -1, :].reshape(-1)
        failed = last != 0
        if bool(failed.any()):
            from safe_metarl.safety.qp import QPStatus

            code = int(last[failed][0])
            try:
                name = QPStatus(code).name
            except ValueError:
                name = str(code)
            warnings.warn(
                f"rollout stopped early: an env reported qp_status={code} ({name}): the safety filter's QP found no safe "
                f"control for the gains the policy gave, which terminates the episode (the paper's "
                f"P_fail). Random actions are random class-K gains and often do this. Pass "
                f"break_when_any_done=False to keep rolling (done envs are reset), or use "
                f"safe_metarl.fixed_gain_policy(task) for gains that keep the QP feasible; "
                f"see docs/using-torchrl.md",
                QPFailureWarning,
                stacklevel=2,
            )
        return out
