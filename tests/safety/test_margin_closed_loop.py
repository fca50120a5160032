"""Closed loop, noise off: the DA margin keeps h(x(t)) >= 0 between samples, margin=none not.

Each case runs a fixed-gain policy through ``FilteredEnv(CruiseEnv, SafetyFilter)`` with
50 RK4 substeps per step, from start states in the inner safe set whose first QP (with the
margin) is feasible; ``h(x(t))`` between samples is the env's ``("next", "h_intersample")``.
The aggressive cases (large gains, long steps, starts near the boundary) are chosen so that
the plain sampled condition (``margin="none"``) is violated: the counts are printed and
asserted non-zero so that the comparison keeps its teeth. With the margin the QP can become
infeasible later in an episode (the margin asks for more than full braking gives: the
ICCBF's input-awareness is not part of the margin); such an episode ends with a recorded
QP failure, which ``safe_continuous`` counts as unsafe, so the test asserts: no ``h < 0``
ever with the margin, ``safe_continuous`` for every episode without a QP failure, and few
failures.
"""

import pytest
import torch

from safe_metarl.envs.base import NoiseModel
from safe_metarl.envs.cruise import CruiseEnv, default_settings
from safe_metarl.envs.filtered import FilteredEnv
from safe_metarl.evaluation.bank import EvalBank
from safe_metarl.evaluation.metrics import episode_metrics, first_episode_mask
from safe_metarl.safety.iccbf import iccbf_hierarchy
from safe_metarl.transforms.safety_filter import SafetyFilter

F64 = torch.float64
THETA_RANGE = (0.01, 100.0)


# (name, gains [theta_0 .. theta_N], c_V, dt, starts near the boundary, episodes)
# (name, gains [theta_0 .. theta_N], c_V, dt, starts near the boundary, episodes, seconds)
CASES = [
    ("reference", [1.0, 1.0, 0.1], 0.03, 0.1, False, 32, 20.0),
    ("cbf_N0", [3.0], 0.03, 0.5, True, 64, 20.0),
    ("iccbf_N1", [20.0, 3.0], 0.03, 0.5, True, 64, 20.0),
    ("iccbf_N2", [50.0, 50.0, 3.0], 0.03, 0.5, True, 64, 20.0),
]


def settings(dt, seconds=20.0):
    noise = NoiseModel(sigma_state=(2.0, 0.5), sigma_u=0.1, enabled=False)
    return default_settings(noise=noise, substeps=50, dt=dt, horizon=round(seconds / dt))


def start_bank(gains, cv, dt, near, size, seed=1):
    """``size`` starts in the inner safe set whose first QP with the DA margin is feasible.

    ``near``: headway ``h = d - 1.8 v`` in [2, 20] m and closing speed ``v - v0`` in
    [-1, 3] m/s; else the env's default initial box.
    """
    env = CruiseEnv(4 * size, settings(dt), seed=seed)
    cand = EvalBank.draw(env, 4 * size, seed)
    x0 = cand.x0
    if near:
        g = torch.Generator().manual_seed(seed)
        v = cand.params["v0"] - 1.0 + 4.0 * torch.rand(4 * size, generator=g, dtype=F64)
        x0 = torch.stack([1.8 * v + 2.0 + 18.0 * torch.rand(4 * size, generator=g), v], -1)
    filt = SafetyFilter(
        env.system, orders=len(gains) - 1, theta_range=THETA_RANGE, margin="da", sample_time=dt
    )
    a = filt.codec.encode([gains], cv).expand(4 * size, -1).clone()
    feasible = filt.filter(a, x0, cand.params)["qp_status"][:, 0] == 0
    th = torch.tensor(gains, dtype=F64).expand(4 * size, -1)
    inner = (iccbf_hierarchy(env.system, x0, cand.params, [th[:, :-1]]).values[0] >= 0).all(-1)
    keep = torch.nonzero(feasible & inner).squeeze(-1)[:size]
    assert keep.numel() == size, f"only {keep.numel()} admissible starts"
    return EvalBank(x0=x0[keep], params={k: v[keep] for k, v in cand.params.items()}, seed=seed)


def closed_loop(margin, gains, cv, dt, bank, seconds=20.0):
    """Per-episode: any h < 0 (at or between samples), QP failures, safe_continuous."""
    B = len(bank)
    s = settings(dt, seconds)
    base = CruiseEnv(B, s, seed=0)
    filt = SafetyFilter(base.system, orders=len(gains) - 1, theta_range=THETA_RANGE, margin=margin)
    env = FilteredEnv(base, filt)  # passes the bank (INIT_STATE, INIT_PARAMS) to the reset
    a = filt.codec.encode([gains], cv).expand(B, -1).clone()
    ro = env.rollout(
        s.horizon,
        policy=lambda td: td.set("action", a.clone()),
        break_when_any_done=False,
        auto_reset=False,
        tensordict=env.reset(bank.reset_td()),  # the bank's cases (later resets: fresh draws)
    )
    valid = first_episode_mask(ro["next", "done"])
    below = (ro["next", "h_intersample"] < 0).any(-1) | (ro["next", "h"] < 0).any(-1)
    m = episode_metrics(ro, dt)
    return (below & valid).any(-1), m["qp_failure"], m["safe_continuous"]


class TestClosedLoopMargin:
    @pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
    def test_da_margin_is_safe_between_samples(self, case):
        name, gains, cv, dt, near, size, seconds = case
        bank = start_bank(gains, cv, dt, near, size)
        unsafe_n, fail_n, _ = closed_loop("none", gains, cv, dt, bank, seconds)
        unsafe_d, fail_d, safe_c_d = closed_loop("da", gains, cv, dt, bank, seconds)
        print(
            f"{name} gains={gains} c_V={cv} dt={dt} near={near}: episodes with h(x(t)) < 0: "
            f"none {int(unsafe_n.sum())}/{size} (QP failures {int(fail_n.sum())}), "
            f"da {int(unsafe_d.sum())}/{size} (QP failures {int(fail_d.sum())})"
        )
        assert not unsafe_d.any()  # never h < 0, at or between samples
        assert (safe_c_d | fail_d).all()  # every episode the QP could finish is safe
        assert fail_d.sum() <= max(1, size // 16)
        if name == "reference":
            assert safe_c_d.all() and not unsafe_n.any()
        else:
            assert unsafe_n.any()  # the setting does provoke violations without the margin
