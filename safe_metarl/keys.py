"""The tensordict key vocabulary. Every module takes its keys from here.

Root entries (time `t`) and their `("next", ...)` counterparts (time `t+1`) follow
TorchRL's conventions. The policy reads only [`OBS`][safe_metarl.keys.OBS] (and its recurrent state); the
safety filter reads [`STATE_MEASURED`][safe_metarl.keys.STATE_MEASURED] and [`PARAMS`][safe_metarl.keys.PARAMS]; metrics read [`STATE`][safe_metarl.keys.STATE]
and [`BARRIER_TRUE`][safe_metarl.keys.BARRIER_TRUE].
"""

# --- environment outputs -------------------------------------------------------------
OBS = "observation"
"""float32, min-max scaled noisy observation in [-1, 1]."""
STATE = "state"
"""float64, true physical state (never seen by the policy)."""
STATE_MEASURED = "state_measured"
"""float64, noisy state the filter acts on."""
PARAMS = "params"
"""nested: hidden physical parameters of the episode, float64 (as told to the filter)."""
TRUE_PARAMS = "true_params"
"""nested, float64: the parameters the dynamics use over the next step, recorded only by
envs that tell the filter others (`SafeControlEnv.tells_stale_params`: the adversarial
chief's spin rate); the dense re-integration reads them."""
BARRIER_TRUE = "h"
"""float64 (n_barriers,), barrier values of the true state."""
BARRIER_INTERSAMPLE = "h_intersample"
"""float64 (n_barriers,), min of h over the substeps."""
CLF_TRUE = "clf"
"""float64 (1,), CLF value of the true state (0 where no CLF)."""
STEP_COUNT = "step_count"
"""int64 (1,)."""
THRUST = "thrust"
"""float64 (m,), control actually executed (after actuation noise)."""
THRUST_NORM = "thrust_norm"
"""float64 (1,), mean of `||thrust||` over the step: with filter substeps the thrust
changes within a step, so fuel integrates this rather than the norm of the mean thrust."""
THRUST_SUBSTEPS = "thrust_substeps"
"""float64 (k, m), the executed thrust of each of the `k` filter substeps of the step
(`filter.substeps = k > 1` only; `THRUST` is then their mean), for dense re-integration."""
CRITIC_OBS = "critic_observation"
"""float32, the privileged critic's input (`EnvSettings.critic_observation`): the policy's
observation map of the *true* state, the normalised hidden parameters, the time left.
"""

# --- reset inputs -----------------------------------------------------------------------
INIT_STATE = "init_state"
"""float64 (n,), given to `env.reset(td)`: the initial state of the episodes that reset
(an evaluation bank's cases); not an output, so a partial reset never re-reads a state."""
INIT_PARAMS = "init_params"
"""nested, given to `env.reset(td)`: the hidden parameters of the episodes that reset."""

# --- agent / filter ----------------------------------------------------------------------
ACTION = "action"
"""float32, the policy's raw output in [-1, 1] (PPO ratios need it)."""
CONTROL = "control"
"""float64 (m,), the QP's commanded control u*, what the env applies."""
QP_STATUS = "qp_status"
"""int64 (1,): see safe_metarl.safety.qp.QPStatus."""
GAINS = "gains"
"""float32, the class-K gains theta (and c_V) decoded from the action."""
ICCBF = "iccbf"
"""float64 (n_barriers, N+1), b_0..b_N at the measured state."""
MARGIN = "margin"
"""float64 (n_barriers,), time-sampled margin nu_k (0 for margin=none)."""
U_NOM = "u_nominal"
"""float64 (m,), nominal control the QP minimally modifies."""

# --- TorchRL standard -----------------------------------------------------------------------
REWARD = "reward"
DONE = "done"
TERMINATED = "terminated"
TRUNCATED = "truncated"
IS_INIT = "is_init"
LOC = "loc"
SCALE = "scale"
SAMPLE_LOG_PROB = "action_log_prob"
STATE_VALUE = "state_value"
ADVANTAGE = "advantage"
VALUE_TARGET = "value_target"
EMBED_ACTOR = "actor_embed"
EMBED_CRITIC = "critic_embed"
RS_ACTOR = "actor_rs"
"""prefix of the actor's recurrent-state keys."""
RS_CRITIC = "critic_rs"
"""prefix of the critic's recurrent-state keys."""
