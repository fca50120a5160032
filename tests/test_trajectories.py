"""``trajectories.npz`` of ``evaluate save_trajectories=true``: shapes, masking, bank values."""

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module

from safe_metarl.algos.common import make_base_env
from safe_metarl.envs.cruise import CruiseEnv, default_settings
from safe_metarl.envs.registry import get_task
from safe_metarl.evaluate import evaluate
from safe_metarl.evaluation.bank import EvalBank
from safe_metarl.evaluation.npz import trajectory_arrays


def _evaluate(tmp_path, task, episodes, horizon, *extra):
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        cfg = compose(
            config_name="evaluate",
            overrides=[
                "policy=fixed",
                f"task={task}",
                f"eval.episodes={episodes}",
                f"task.settings.horizon={horizon}",
                "progress=false",
                f"output_dir={tmp_path}",
                "save_trajectories=true",
                *extra,
            ],
        )
    summary = evaluate(cfg)
    with np.load(tmp_path / "trajectories.npz", allow_pickle=False) as z:
        arrays = dict(z)
    bank = EvalBank.draw(
        make_base_env(cfg.task, 1, cfg.eval.bank_seed), episodes, cfg.eval.bank_seed
    )
    return summary, arrays, bank


class TestTrajectories:
    def test_off_by_default(self, tmp_path):
        with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
            cfg = compose(
                config_name="evaluate",
                overrides=[
                    "policy=fixed",
                    "eval.episodes=2",
                    "task.settings.horizon=5",
                    "progress=false",
                    f"output_dir={tmp_path}",
                ],
            )
        assert cfg.save_trajectories is False
        evaluate(cfg)
        assert (tmp_path / "eval.json").exists()
        assert not (tmp_path / "trajectories.npz").exists()

    def test_cruise(self, tmp_path):
        E, T = 8, 50
        summary, z, bank = _evaluate(tmp_path, "cruise", E, T)
        assert z["t"].shape == (T + 1,) and float(z["dt"]) == pytest.approx(0.1)
        np.testing.assert_allclose(z["t"], np.arange(T + 1) * 0.1)
        assert z["state"].shape == (E, T + 1, 2) and list(z["state_names"]) == ["d", "v"]
        assert z["control"].shape == (E, T, 1)
        assert z["h"].shape == (E, T + 1, 1) and list(z["barrier_names"]) == ["headway"]
        assert z["clf"].shape == (E, T + 1) and z["gains"].shape == (E, T, 4)
        assert str(z["task"]) == "cruise" and str(z["fuel_unit"]) == "g0*s"
        # every episode runs to the horizon: nothing is masked
        assert np.isfinite(z["state"]).all() and np.isfinite(z["control"]).all()
        np.testing.assert_array_equal(z["state"][:, 0], bank.x0.numpy())
        # h and V are the system's functions of the recorded true state
        d, v = z["state"][..., 0], z["state"][..., 1]
        np.testing.assert_allclose(z["h"][..., 0], d - 1.8 * v, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(z["clf"], (v - z["v_max"][:, None]) ** 2, rtol=1e-12)
        assert (np.abs(z["control"][..., 0]) <= z["u_max"][:, None] + 1e-12).all()
        assert list(z["param_names"]) == ["mass", "u_max", "v_max", "v0"]
        for name in z["param_names"]:
            assert z[name].shape == (E,)
            np.testing.assert_array_equal(z[name], bank.params[name].numpy())
        assert (z["qp_status"] == 0).all()
        # the gains are the fixed ones at every step (theta_0..theta_2 and c_V)
        np.testing.assert_allclose(z["gains"], np.broadcast_to([1.0, 1.0, 0.1, 0.03], (E, T, 4)))
        # the stored per-episode fuel is the summary's
        assert z["episode_fuel"].mean() == pytest.approx(summary["fuel_mean"], rel=1e-12)
        fuel = np.abs(z["control"][..., 0]).sum(-1) * 0.1
        np.testing.assert_allclose(z["episode_fuel"], fuel, rtol=1e-12)

    def test_docking_ends_at_the_goal(self, tmp_path):
        # a capture range that holds at the start: every episode docks at its first step
        E, T = 3, 20
        _, z, bank = _evaluate(
            tmp_path,
            "docking",
            E,
            T,
            "task.settings.dock_radius=500",
            "task.settings.dock_speed=100",
        )
        assert z["state"].shape == (E, T + 1, 5) and z["control"].shape == (E, T, 2)
        assert np.isfinite(z["state"][:, :2]).all() and np.isnan(z["state"][:, 2:]).all()
        assert np.isfinite(z["control"][:, 0]).all() and np.isnan(z["control"][:, 1:]).all()
        assert np.isfinite(z["h"][:, :2]).all() and np.isnan(z["h"][:, 2:]).all()
        assert np.isnan(z["clf"][:, 2:]).all() and np.isnan(z["gains"][:, 1:]).all()
        assert (z["episode_length"] == 1).all() and (z["episode_completion"] == 1).all()
        np.testing.assert_array_equal(z["state"][:, 0], bank.x0.numpy())
        np.testing.assert_array_equal(z["port_angle"], z["state"][..., 4], strict=True)
        norm = np.linalg.norm(z["control"][:, 0], axis=-1)
        assert (norm <= z["u_max"] * (1 + 1e-12)).all()

    def test_adversarial_spin_rate_is_per_step(self, tmp_path):
        E, T = 3, 30
        _, z, bank = _evaluate(tmp_path, "docking_adversarial", E, T)
        assert z["omega"].shape == (E, T)
        # the rate of the first step is the bank's; the adversary then steps it by ±Δω
        # within [0, 0.7] deg/s
        np.testing.assert_array_equal(z["omega"][:, 0], bank.params["omega"].numpy())
        dw, w_max = np.deg2rad(0.02), np.deg2rad(0.7)
        step = np.abs(np.diff(z["omega"], axis=1))
        at_bound = np.isclose(z["omega"][:, 1:], w_max, rtol=1e-12)
        live = np.isfinite(step)  # NaN after an episode's end (a QP failure ends it)
        assert live[:, 0].all()
        ok = np.isclose(step, dw, rtol=1e-9) | (at_bound & (step <= dw * (1 + 1e-9)))
        assert ok[live].all()
        assert np.isclose(step, dw, rtol=1e-9).any()
        # phi integrates the rate: phi_{k+1} = phi_k + omega_k dt
        dphi = np.diff(z["port_angle"], axis=1)
        both = np.isfinite(dphi) & np.isfinite(z["omega"])
        np.testing.assert_allclose(dphi[both], (z["omega"] * 0.1)[both], rtol=1e-9, atol=1e-15)
        for name in ("mass", "u_max", "rho", "orbit_radius", "gamma"):
            assert z[name].shape == (E,)
            np.testing.assert_array_equal(z[name], bank.params[name].numpy())

    def test_inspection(self, tmp_path):
        E, T = 3, 10
        summary, z, bank = _evaluate(tmp_path, "inspection", E, T)
        assert z["state"].shape == (E, T + 1, 6)
        assert list(z["state_names"]) == ["x", "y", "z", "vx", "vy", "vz"]
        assert z["control"].shape == (E, T, 3) and z["h"].shape == (E, T + 1, 3)
        assert "clf" not in z and z["gains"].shape == (E, T, 9)  # N = 2: 3 gains x 3 barriers
        x0 = bank.x0.numpy()
        np.testing.assert_array_equal(z["state"][:, 0], x0[:, :6])
        np.testing.assert_array_equal(z["sun_angle"][:, 0], x0[:, 6])
        assert (np.abs(z["control"]) <= z["u_max"][:, None, None] + 1e-12).all()
        cov = z["coverage"]
        assert cov.shape == (E, T + 1) and (np.diff(cov, axis=1) >= 0).all()
        assert ((cov >= 0) & (cov <= 1)).all()
        assert cov[:, -1].mean() == pytest.approx(summary["completion_rate"], rel=1e-12)
        for name in bank.params:
            np.testing.assert_array_equal(z[name], bank.params[name].numpy())


def test_values_after_the_first_done_are_nan():
    env = CruiseEnv(num_envs=2, settings=default_settings(horizon=8), seed=0)
    ro = env.rollout(6, break_when_any_done=False)  # stopped before the horizon: padded
    done = torch.zeros(2, 6, 1, dtype=torch.bool)
    done[0, 2] = True  # env 0 ends at step 2 (anything after it is another episode)
    done[:, -1] = True
    ro["next", "done"] = done
    z = trajectory_arrays(ro, env, get_task("cruise"))
    assert np.isfinite(z["state"][0, :4]).all() and np.isnan(z["state"][0, 4:]).all()
    assert np.isfinite(z["control"][0, :3]).all() and np.isnan(z["control"][0, 3:]).all()
    assert np.isfinite(z["h"][0, :4]).all() and np.isnan(z["h"][0, 4:]).all()
    assert z["state"].shape == (2, 9, 2) and z["control"].shape == (2, 8, 1)
    assert np.isfinite(z["state"][1, :7]).all() and np.isnan(z["state"][1, 7:]).all()
    assert np.isfinite(z["control"][1, :6]).all() and np.isnan(z["control"][1, 6:]).all()
    # the reset sample, then the state after each step
    np.testing.assert_array_equal(z["state"][:, 0], ro["state"][:, 0].numpy())
    np.testing.assert_array_equal(z["state"][1, 1:7], ro["next", "state"][1].numpy())
    assert "gains" not in z and "qp_status" not in z  # no safety filter on this env


def test_trained_run_writes_them_in_its_run_dir(tmp_path):
    from safe_metarl.train import train
    from tests.tiny import TINY

    tiny = [
        *TINY,
        "eval.episodes=4",
        "eval.at_end=false",
        "task.settings.horizon=30",
        "logger=none",
        f"run_dir={tmp_path}",
    ]
    with initialize_config_module(config_module="safe_metarl.conf", version_base=None):
        train(compose(config_name="config", overrides=tiny))
        ecfg = compose(
            config_name="evaluate",
            overrides=[
                "eval.episodes=4",
                "progress=false",
                "save_trajectories=true",
                f"+run_dir_in={tmp_path}",
            ],
        )
    evaluate(ecfg)
    with np.load(tmp_path / "trajectories.npz", allow_pickle=False) as z:
        # the run's own task settings (horizon 30), not the evaluate config's defaults
        assert z["state"].shape == (4, 31, 2) and z["gains"].shape == (4, 30, 4)
        assert str(z["task"]) == "cruise"
