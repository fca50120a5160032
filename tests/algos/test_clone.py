"""Starting from a teacher (`algo.clone`): the docking schedule's gains, the returns the
critic is fitted to, cloning that brings the policy to the teacher, and the errors."""

import json
import math
import subprocess
import sys

import pytest
import torch
from omegaconf import OmegaConf

from safe_metarl import keys
from safe_metarl.algos.clone import (
    TEACHER_ACTION,
    _agreement,
    clone_teacher,
    discounted_returns,
    teacher_rollout,
)
from safe_metarl.algos.common import make_codec, make_env, make_models
from safe_metarl.algos.ppo import RecurrentPPO
from safe_metarl.algos.sequences import SequenceWindows, zero_first_states
from safe_metarl.algos.settings import EvalConfig, PPOSettings, defaults, load_option
from safe_metarl.algos.teachers import DockingScheduleOptions, make_teacher
from safe_metarl.errors import ConfigError
from safe_metarl.modules.registry import recurrent_state_keys


def _cfg(**over):
    cfg = OmegaConf.create(
        {
            "algo": load_option("algo", "ppo"),
            "backbone": load_option("backbone", "lstm"),
            "task": load_option("task", "docking"),
            "filter": load_option("filter", "default"),
            "logger": {"backend": "none", "project": "x"},
            "seed": 0,
            "device": "cpu",
            "num_envs": 4,
            "total_frames": 400,
            "eval": defaults(EvalConfig),
        }
    )
    cfg.filter.margin = "none"
    cfg.filter.slack_weight = 1e6
    cfg.backbone.hidden_size = 16
    cfg.backbone.mlp_cells = [16]
    cfg.task.settings = {"horizon": 60}
    cfg.algo.rollout_len = 20
    cfg.algo.chunk_len = 10
    cfg.algo.burn_in = 5
    cfg.algo.clone.teacher = "docking_schedule"
    return OmegaConf.merge(cfg, OmegaConf.create(over))


def _ppo(cfg):
    actor, critic = make_models(cfg)
    env = make_env(cfg, cfg.num_envs, 0, modules=(actor, critic))
    return RecurrentPPO(env, actor, critic, PPOSettings.from_cfg(cfg.algo), cfg.total_frames)


def test_discounted_returns_over_several_episodes():
    r = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0], [1.0, 1.0, 1.0, 1.0, 1.0]], dtype=torch.float64)
    d = torch.tensor([[False, False, True, False, True], [False, False, False, False, False]])
    g, known = discounted_returns(r, d, 0.9)
    want0 = [1 + 0.9 * 2 + 0.81 * 3, 2 + 0.9 * 3, 3, 4 + 0.9 * 5, 5]
    assert torch.allclose(g[0], torch.tensor(want0, dtype=torch.float64))
    assert known[0].all() and not known[1].any()  # the second env's episode never ends
    assert math.isclose(float(g[1, 0]), sum(0.9**k for k in range(5)))


def test_docking_schedule_gains_follow_distance_and_speed():
    cfg = _cfg()
    codec = make_codec(cfg.task)
    o = dict(far=[1.0, 0.3, 0.2], near=[3.0, 2.0, 0.5], d_far=60.0, d_near=20.0, cv_hi=3.0)
    o.update(cv_lo=0.05, v_cap=1.5, vt_max=0.8, d_final=5.0, cv_final=4.0)
    t = make_teacher("docking_schedule", "docking", codec, o)
    x = torch.tensor(
        [
            [100.0, 0.0, 0.0, 0.0, 0.0],  # far, at rest: far gains, accelerate (cv_hi)
            [40.0, 0.0, -2.0, 0.0, 0.0],  # halfway (log-mean), 2 m/s < r/10 = 4: coast
            [10.0, 0.0, -2.0, 0.0, 0.0],  # near, faster than the law (1 m/s): cv_hi
            [30.0, 0.0, -2.0, 1.0, 0.0],  # crossing the line of sight at 1 m/s > vt_max
            [4.0, 0.0, -0.2, 0.0, 0.0],  # inside d_final
        ],
        dtype=torch.float64,
    )
    td = t(_td(x))
    thetas, cv, _ = codec.decode(td.get(keys.ACTION))
    theta = thetas[0]
    half = [math.sqrt(a * b) for a, b in zip(o["far"], o["near"])]
    want = torch.tensor([o["far"], half, o["near"], _interp(o, 30.0), o["near"]])
    assert torch.allclose(theta, want.double(), rtol=1e-5)
    assert torch.allclose(
        cv, torch.tensor([3.0, 0.05, 3.0, 3.0, 4.0], dtype=torch.float64), rtol=1e-5
    )


def test_docking_schedule_writes_its_gains_on_both_edges_of_the_wedge():
    codec = make_codec(_cfg(task={"settings": {"barrier": "wedge"}}).task)
    assert codec.orders == [2, 2] and codec.action_dim == 7
    t = make_teacher("docking_schedule", "docking", codec)
    x = torch.tensor(
        [[100.0, 0.0, 0.0, 0.0, 0.0], [10.0, 0.0, -2.0, 0.0, 0.0]], dtype=torch.float64
    )
    thetas, cv, _ = codec.decode(t(_td(x)).get(keys.ACTION))
    one = make_codec(_cfg().task)
    want, want_cv, _ = one.decode(
        make_teacher("docking_schedule", "docking", one)(_td(x)).get(keys.ACTION)
    )
    assert len(thetas) == 2
    for th in thetas:
        assert torch.allclose(th, want[0], rtol=1e-6)
    assert torch.allclose(cv, want_cv, rtol=1e-6)


def _guidance(**task):
    codec = make_codec(_cfg(task={"nominal_control": True, **task}).task)
    return codec, make_teacher("docking_guidance", "docking", codec)


def test_docking_guidance_flies_the_rotating_axis_with_constant_gains():
    from safe_metarl.systems.docking import MU_EARTH

    codec, t = _guidance()
    assert codec.action_dim == 6  # 3 gains, c_V, 2 thrust fractions
    o, p = t.o, t.p
    # the law's parameters default to the system's nominal ones (Table 1)
    assert p == pytest.approx(
        {"rho": 2.4, "omega": math.radians(0.6), "mass": 1000.0, "u_max": 250.0,
         "orbit_radius": 6771e3}
    )  # fmt: skip
    w, n = p["omega"], math.sqrt(MU_EARTH / p["orbit_radius"] ** 3)
    rho = p["rho"]

    def on_axis(d, phi, speed, lat=0.0):
        """A state at distance d along the axis at angle phi (lat across it), moving with
        the axis point's velocity and closing at `speed`."""
        e = torch.tensor([math.cos(phi), math.sin(phi)], dtype=torch.float64)
        tt = torch.tensor([-math.sin(phi), math.cos(phi)], dtype=torch.float64)
        p = (rho + d) * e + lat * tt
        v = -speed * e + w * (rho + d) * tt
        return torch.cat([p, v, torch.tensor([phi], dtype=torch.float64)])

    def speed_at(d):
        return min(o.v_max, math.sqrt(2 * o.a_brake * max(d - o.d_final, 0.0)) + o.s_final)

    x = torch.stack(
        [
            on_axis(97.6, 0.0, 0.0) * torch.tensor([1, 1, 0, 0, 1.0]),  # at rest, far out
            on_axis(30.0, 0.4, speed_at(30.0)),  # on the profile: only the feedforward
            on_axis(3.0, -0.2, o.s_final),  # inside d_final at s_final
            on_axis(30.0, 0.4, speed_at(30.0), lat=0.5),  # 0.5 m off the axis
        ]
    )
    td = t(_td(x))
    thetas, cv, frac = codec.decode(td.get(keys.ACTION))
    assert torch.allclose(thetas[0], torch.tensor([o.theta] * 4, dtype=torch.float64), rtol=1e-5)
    assert torch.allclose(cv, torch.full((4,), o.cv, dtype=torch.float64), rtol=1e-5)
    u = t.thrust(x)
    assert torch.allclose(frac, (u / p["u_max"]).float().double(), atol=1e-6)
    # far out at rest: full thrust towards the port (the ball's edge), and across with the
    # axis point's co-rotation (omega > 0: towards +y)
    assert math.isclose(float(u[0].norm()), p["u_max"], rel_tol=1e-9)
    assert float(u[0, 0]) < -0.95 * p["u_max"] and float(u[0, 1]) > 0.1 * p["u_max"]
    # on the profile, with the axis point's velocity: the feedforward alone (the rotation's
    # centripetal term, CW cancelled), plus the profile's own deceleration term = 0 here
    for i, phi, d in ((1, 0.4, 30.0), (2, -0.2, 3.0)):
        e = torch.tensor([math.cos(phi), math.sin(phi)], dtype=torch.float64)
        xi = x[i]
        a_cw = torch.stack((3 * n * n * xi[0] + 2 * n * xi[3], -2 * n * xi[2]))
        want = p["mass"] * (-(w**2) * (rho + d) * e - a_cw)
        assert torch.allclose(u[i], want, atol=1e-9)
    # off the axis: pulled back across it (towards -t) with k_v k_lat lat, in N
    tt = torch.tensor([-math.sin(0.4), math.cos(0.4)], dtype=torch.float64)
    assert float(u[3].norm()) < p["u_max"]  # not saturated: the law itself
    pull = float(((u[3] - u[1]) * tt).sum())  # (the CW term moves by < 0.01 N)
    assert math.isclose(pull, -p["mass"] * o.k_v * o.k_lat * 0.5, abs_tol=0.01)


def test_docking_guidance_needs_the_nominal_thrust_and_checks_its_options():
    with pytest.raises(ConfigError, match="nominal_control=true"):
        make_teacher("docking_guidance", "docking", make_codec(_cfg().task))
    codec, _ = _guidance()
    with pytest.raises(ConfigError, match="3 gains"):
        make_teacher("docking_guidance", "docking", codec, {"theta": [1.0, 1.0]})
    with pytest.raises(ConfigError, match="a_brake"):
        make_teacher("docking_guidance", "docking", codec, {"a_brake": 0.0})
    # on the wedge: the same gains on both edges, 3 + 3 + 1 + 2 entries
    codec, t = _guidance(settings={"barrier": "wedge", "horizon": 60})
    assert codec.action_dim == 9
    x = torch.tensor([[60.0, 1.0, -2.0, 0.3, 0.1]], dtype=torch.float64)
    thetas, _, frac = codec.decode(t(_td(x)).get(keys.ACTION))
    assert len(thetas) == 2 and torch.allclose(thetas[0], thetas[1])
    assert frac.shape == (1, 2)


def _interp(o, d):
    w = (o["d_far"] - d) / (o["d_far"] - o["d_near"])
    return [
        math.exp(math.log(a) + w * (math.log(b) - math.log(a))) for a, b in zip(o["far"], o["near"])
    ]


def _td(x):
    from tensordict import TensorDict

    return TensorDict({keys.STATE_MEASURED: x}, [x.shape[0]])


def test_teacher_errors_name_the_key():
    codec = make_codec(_cfg().task)
    with pytest.raises(ConfigError, match="not a teacher; choose one of"):
        make_teacher("oracle", "docking", codec)
    with pytest.raises(ConfigError, match="written for the tasks"):
        make_teacher("docking_schedule", "cruise", codec)
    with pytest.raises(ConfigError, match=r"no key \['speed'\]"):
        make_teacher("docking_schedule", "docking", codec, {"speed": 1.0})
    with pytest.raises(ConfigError, match="3 gains"):
        DockingScheduleOptions(far=[1.0, 2.0])
    first_order = make_codec(_cfg(task={"iccbf_order": 1, "fixed_gains": {"theta": [[1, 1]]}}).task)
    with pytest.raises(ConfigError, match="3 class-K gains and a CLF gain"):
        make_teacher("docking_schedule", "docking", first_order)


def test_cloning_brings_the_policy_to_the_teacher():
    torch.manual_seed(0)
    cfg = _cfg(algo={"clone": {"frames": 480, "epochs": 60, "minibatch_chunks": 16}})
    algo = _ppo(cfg)
    teacher = make_teacher("docking_schedule", "docking", make_codec(cfg.task))
    # the untrained policy's error on the teacher's own sequences
    data = teacher_rollout(algo.env, teacher, 480)
    data.set(TEACHER_ACTION, data.get(keys.ACTION).clone())
    data.set("clone_return", torch.zeros(*data.shape, 1))
    data.set("clone_return_known", torch.zeros(*data.shape, 1, dtype=torch.bool))
    rs = recurrent_state_keys(algo.actor)
    seqs = SequenceWindows(15, 10, pad_first=True)(
        data.select(
            keys.OBS, keys.IS_INIT, TEACHER_ACTION, "clone_return", "clone_return_known", *rs
        )
    )
    before = _agreement(algo.actor, zero_first_states(seqs, rs), 5, rs, None, [])
    m = clone_teacher(algo, cfg)
    after = _agreement(algo.actor, zero_first_states(seqs.clone(), rs), 5, rs, None, [])
    assert after["clone/action_mae"] < 0.3 * before["clone/action_mae"], (before, after)
    assert m["clone/actor_loss_last"] < 0.2 * m["clone/actor_loss_first"]
    assert m["clone/frames"] == 480 and algo.frames == 0  # not counted in the budget
    assert "clone/value_mae" in m  # PPO's critic is fitted too


def test_a_resumed_run_does_not_clone_again(tmp_path):
    args = [
        sys.executable, "-m", "safe_metarl.train", "task=docking", "backbone=lstm",
        "total_frames=80", "num_envs=2", "algo.rollout_len=20", "algo.chunk_len=10",
        "algo.burn_in=5", "backbone.hidden_size=8", "backbone.mlp_cells=[8]",
        "eval.episodes=2", "task.settings.horizon=20", "progress=false", "filter.margin=none",
        "algo.clone.teacher=docking_schedule", "algo.clone.frames=80", "algo.clone.epochs=2",
        "eval.compare_fixed=false", f"hydra.run.dir={tmp_path}",
    ]  # fmt: skip
    first = subprocess.run(args, capture_output=True, text=True)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "cloned docking_schedule" in first.stderr + first.stdout
    clone = json.loads((tmp_path / "clone.json").read_text())
    assert clone["teacher"] == "docking_schedule" and clone["clone/frames"] == 80
    again = subprocess.run([*args, "total_frames=120"], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr[-3000:]
    out = again.stderr + again.stdout
    assert "resumed from" in out and "cloning the teacher" not in out


def test_clone_settings_are_checked():
    from safe_metarl.validate import check_config

    cfg = _cfg(algo={"clone": {"epochs": 0}})
    with pytest.raises(ValueError, match=r"algo.clone.epochs must be >= 1"):
        check_config(cfg)


def test_teacher_outcomes_count_failures_violations_and_goals():
    from tensordict import TensorDict

    from safe_metarl.algos.clone import _teacher_outcomes

    ends = torch.tensor([[False, True, False, True], [False, False, True, False]])
    status = torch.zeros(2, 4, 1, dtype=torch.int64)
    status[0, 1] = 2  # a QP failure ends episode 1 of env 0
    h = torch.full((2, 4, 1), 0.1, dtype=torch.float64)
    h[1, 2] = -0.01  # a violation ends env 1's
    term = ends.clone().unsqueeze(-1)
    nxt = TensorDict({keys.QP_STATUS: status, keys.BARRIER_TRUE: h, keys.TERMINATED: term}, [2, 4])
    out = _teacher_outcomes(TensorDict({"next": nxt}, [2, 4]), ends)
    assert out["clone/teacher_qp_failure_rate"] == pytest.approx(1 / 3)
    assert out["clone/teacher_violation_rate"] == pytest.approx(1 / 3)
    assert out["clone/teacher_goal_rate"] == pytest.approx(1 / 3)  # env 0's second episode


def test_sac_clones_its_actor_only(tmp_path):
    """SAC's critics are Q functions: the actor is cloned, no value is fitted."""
    args = [
        sys.executable, "-m", "safe_metarl.train", "algo=sac", "task=docking", "backbone=lstm",
        "total_frames=40", "num_envs=2", "algo.chunk_len=10", "algo.burn_in=5",
        "backbone.hidden_size=8", "backbone.mlp_cells=[8]", "eval.episodes=2",
        "task.settings.horizon=20", "progress=false", "filter.margin=none",
        "algo.clone.teacher=docking_schedule", "algo.clone.frames=160", "algo.clone.epochs=60", "algo.clone.lr=0.01",
        "eval.compare_fixed=false", f"hydra.run.dir={tmp_path}",
    ]  # fmt: skip
    run = subprocess.run(args, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    clone = json.loads((tmp_path / "clone.json").read_text())
    assert "clone/value_mae" not in clone
    assert clone["clone/actor_loss_last"] < 0.5 * clone["clone/actor_loss_first"]
