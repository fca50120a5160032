"""Closed loop, noise off, docking and inspection: the DA margin certifies between samples.

Like ``test_margin_closed_loop.py`` (cruise), each case runs a constant action (fixed gains,
and for inspection a constant nominal thrust that drives the deputy at the chief) through
the full env + filter with fine RK4 substeps, and reads ``h(x(t))`` between samples from
``("next", "h_intersample")``. The claim checked is the margin's: on every step whose QP was
solved with the margin, ``h >= 0`` on the whole interval. A step whose QP fails (the margin
can ask for more than the bounded thrust gives) is a recorded failure that ends the
episode; it is not certified and is counted separately.

Measured (bank seed 11; printed by the tests):

* docking, the paper's dt = 0.1 s, fixed gains, starts at 95 % of the cone: no violation
  with or without the margin, one recorded QP failure in 24 with it;
* docking, dt = 1 s, gains (3, 3): without the margin most episodes leave the cone between
  samples on steps the plain QP accepted; with it none does (all end in recorded
  failures: the margin outgrows the thrust near the cone's edge);
* inspection, dt = 1 s, nominal thrust at the chief: no violation either way, the margin
  costs a few recorded failures;
* inspection at its default dt = 10 s: the sound margin (about 1.4 m/s^2 on the KOZ/KIZ
  rows) exceeds what 1 N on 12 kg can change (under 0.15 m/s^2): every first QP is
  infeasible, reported as such. The margin is feasible up to dt of about 1-2 s.
"""

import pytest
import torch
from hydra import compose, initialize_config_module

from safe_metarl.algos.common import fixed_gain_action
from safe_metarl.evaluation.metrics import first_episode_mask
from safe_metarl.evaluation.rollout import FixedGainPolicy, run_bank
from safe_metarl.safety.qp import QPStatus


def _run(task, margin, episodes, overrides, nominal=None):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(
            config_name="config",
            overrides=[
                f"task={task}",
                "task.noise=false",
                f"filter.margin={margin}",
                f"eval.episodes={episodes}",
                "eval.bank_seed=11",
                *overrides,
            ],
        )
    action = fixed_gain_action(cfg).clone()
    if nominal is not None:
        action[-len(nominal) :] = torch.tensor(nominal, dtype=action.dtype)
    _, _, ro = run_bank(cfg, FixedGainPolicy(action), progress=False)
    nxt = ro.get("next")
    valid = first_episode_mask(nxt.get("done"))
    status = nxt.get("qp_status").reshape(valid.shape)
    solved = (status == 0) & valid
    dips = (nxt.get("h_intersample") < 0).flatten(2).any(-1)
    return {
        "certified_violations": int((dips & solved).any(-1).sum()),
        "qp_failures": int(((status != 0) & valid).any(-1).sum()),
        "first_status": status[:, 0],
        "margin": nxt.get("margin")[:, 0],
    }


# these cases pin the high-order CBF (N = 1, gains (theta_0, theta_1)) they were measured at;
# the input-aware default (N = 2) is checked by tests/test_intersample.py
DOCK = [
    "task.iccbf_order=1",
    "task.fixed_gains.theta=[[0.3,0.3]]",
    "task.fixed_gains.cv=0.2",
    "task.settings.substeps=20",
    "task.settings.init_cone_fraction=0.95",
]


def test_docking_at_the_papers_step_no_violation():
    # the margin's side only (the off-side comparison with teeth is the long step's, below)
    on = _run("docking", "da", 24, [*DOCK, "task.settings.horizon=300"])
    print("docking dt=0.1 s: margin on", on["certified_violations"], on["qp_failures"])
    assert on["certified_violations"] == 0 and on["qp_failures"] <= 2


def test_docking_long_step_violates_without_the_margin_never_with_it():
    over = [
        *DOCK,
        "task.settings.dt=1.0",
        "task.settings.horizon=60",
        "task.fixed_gains.theta=[[3.0,3.0]]",
    ]
    off = _run("docking", "none", 32, over)
    on = _run("docking", "da", 32, over)
    print(
        "docking dt=1 s, gains 3: episodes violating on certified steps: margin off",
        off["certified_violations"],
        "/ 32, margin on",
        on["certified_violations"],
        f"(QP failures {on['qp_failures']})",
    )
    assert off["certified_violations"] >= 8  # the comparison keeps its teeth
    assert on["certified_violations"] == 0


INSPECT = [
    "task.iccbf_order=1",
    "task.settings.saturation=input_set",
    "task.settings.substeps=20",
    "task.settings.dt=1.0",
    "task.settings.horizon=150",
    "task.fixed_gains.theta=[[0.01,1.0],[0.01,1.0],[0.01,1.0]]",
]


@pytest.mark.slow  # ~1 min; `make test-slow`
def test_inspection_one_second_step_pushed_at_the_chief():
    on = _run("inspection", "da", 8, INSPECT, nominal=[-0.6, -0.6, 0.0])
    print("inspection dt=1 s: margin on", on["certified_violations"], on["qp_failures"])
    assert on["certified_violations"] == 0
    assert on["qp_failures"] <= 4


@pytest.mark.parametrize("dt,feasible", [(1.0, True), (10.0, False)])
def test_inspection_margin_outgrows_the_thrust_at_ten_seconds(dt, feasible):
    pinned = [  # the single-rate, N = 1 filter this case measures (no filter substeps),
        # with the paper's angle Sun barrier it was measured with (with session 10's cosine
        # default and these N = 1 gains one of the 8 first QPs at 1 s is infeasible; the
        # packaged N = 2 filter is checked elsewhere)
        "filter.substeps=1",
        "task.iccbf_order=1",
        "task.fixed_gains.theta=[[1.0e-3,0.4],[1.0e-3,0.4],[1.0e-3,0.4]]",
        "task.settings.sun_barrier=angle",
    ]
    res = _run(
        "inspection", "da", 8, [*pinned, "task.settings.horizon=2", f"task.settings.dt={dt}"]
    )
    if feasible:
        assert (res["first_status"] == QPStatus.SOLVED).all()
    else:  # recorded, never raised: the episode ends with the failure penalty
        assert (res["first_status"] == QPStatus.INFEASIBLE).all()
        assert (res["margin"][:, :2] > 0.5).all()  # KOZ / KIZ rows, m/s^2
