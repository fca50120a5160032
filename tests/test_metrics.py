"""Evaluation metrics on hand-made trajectories with known fuel, safety and failures."""

import pytest
import torch
from tensordict import TensorDict

from safe_metarl.metrics import episode_metrics, first_episode_mask, summarize


def _traj(thrust, h, done, status=None, mass=None):
    B, T = thrust.shape[:2]
    nxt = {
        "thrust": thrust,
        "h": h,
        "done": done.unsqueeze(-1),
        "state": torch.zeros(B, T, 2, dtype=torch.float64),
    }
    if status is not None:
        nxt["qp_status"] = status.unsqueeze(-1)
    td = {"next": TensorDict(nxt, [B, T])}
    if mass is not None:
        td["params"] = TensorDict({"mass": mass}, [B, T])
    return TensorDict(td, [B, T])


class TestMetrics:
    def test_first_episode_mask(self):
        done = torch.tensor([[0, 1, 0, 1], [0, 0, 0, 0]], dtype=torch.bool)
        assert first_episode_mask(done).tolist() == [[True, True, False, False], [True] * 4]

    def test_known_fuel_safety_failures(self):
        thrust = torch.tensor(
            [
                [[1.0], [2.0], [3.0], [4.0]],
                [[-1.0], [1.0], [-1.0], [1.0]],
                [[0.5], [0.5], [9.0], [9.0]],
            ],
            dtype=torch.float64,
        )
        h = torch.tensor(
            [
                [[1.0], [1.0], [1.0], [1.0]],
                [[1.0], [-0.1], [1.0], [1.0]],
                [[1.0], [1.0], [-5.0], [1.0]],
            ],
            dtype=torch.float64,
        )
        done = torch.tensor([[0, 0, 0, 1], [0, 1, 0, 0], [0, 1, 0, 0]], dtype=torch.bool)
        status = torch.tensor([[0, 0, 0, 0], [0, 0, 0, 0], [0, 1, 0, 0]])
        m = episode_metrics(_traj(thrust, h, done, status), dt=0.5)
        assert m["fuel"].tolist() == pytest.approx([5.0, 1.0, 0.5])  # sum |u| dt up to done
        assert m["violation"].tolist() == [False, True, False]  # env 2's h<0 is after its end
        assert m["qp_failure"].tolist() == [False, False, True]
        assert m["safe"].tolist() == [True, False, False]
        assert m["length"].tolist() == [4, 2, 2]
        s = summarize(m)
        assert s["safe_rate"] == pytest.approx(1 / 3)
        assert s["qp_failure_rate"] == pytest.approx(1 / 3)
        assert s["fuel_mean"] == pytest.approx(6.5 / 3)
        assert s["fuel_q2"] == pytest.approx(1.0)
        assert s["completion_rate"] is None

    def test_delta_v_uses_mass(self):
        thrust = torch.tensor([[[3.0, 4.0], [0.0, 0.0]]], dtype=torch.float64)  # |u| = 5 N
        h = torch.ones(1, 2, 1, dtype=torch.float64)
        done = torch.tensor([[0, 1]], dtype=torch.bool)
        mass = torch.full((1, 2), 10.0, dtype=torch.float64)
        m = episode_metrics(_traj(thrust, h, done, mass=mass), dt=2.0, mass_normalised=True)
        assert m["fuel"].item() == pytest.approx(5.0 / 10.0 * 2.0)


def test_safe_continuous_sees_between_samples():
    thrust = torch.zeros(2, 3, 1, dtype=torch.float64)
    h = torch.ones(2, 3, 1, dtype=torch.float64)
    done = torch.tensor([[0, 0, 1], [0, 0, 1]], dtype=torch.bool)
    td = _traj(thrust, h, done)
    between = torch.ones(2, 3, 1, dtype=torch.float64)
    between[1, 1] = -0.01  # dipped below zero between two samples
    td["next", "h_intersample"] = between
    m = episode_metrics(td, dt=0.1)
    assert m["safe"].tolist() == [True, True]
    assert m["safe_continuous"].tolist() == [True, False]
