"""Evaluation metrics on hand-made trajectories with known fuel, safety and failures."""

import pytest
import torch
from tensordict import TensorDict

from safe_metarl.evaluation.metrics import episode_metrics, first_episode_mask, summarize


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
        # the paper's "safe" (no negative barrier) does not count env 2's failed QP
        assert m["h_safe"].tolist() == [True, False, True]
        assert m["qp_failure_steps"].tolist() == [0.0, 0.0, 1.0]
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


class TestMetricsEdgeCases:
    """Cases the tests above leave open: continuous safety after the end and with a QP
    failure, non-finite states, returns, and the completion and continuous rates."""

    def test_intersample_dip_after_the_end_is_ignored(self):
        thrust = torch.zeros(3, 4, 1, dtype=torch.float64)
        h = torch.ones(3, 4, 1, dtype=torch.float64)
        done = torch.tensor([[0, 1, 0, 0], [0, 0, 0, 1], [0, 0, 0, 1]], dtype=torch.bool)
        status = torch.tensor([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0]])
        td = _traj(thrust, h, done, status)
        between = torch.ones(3, 4, 1, dtype=torch.float64)
        between[0, 2] = -1.0  # env 0 dips after its episode ended at step 1: not counted
        between[1, 3] = -1e-6  # env 1 dips between the last two samples of its episode
        td["next", "h_intersample"] = between
        m = episode_metrics(td, dt=1.0)
        assert m["safe"].tolist() == [True, True, False]  # env 2's QP failed
        assert m["safe_continuous"].tolist() == [True, False, False]
        assert m["violation"].tolist() == [False, False, False]  # no sample was negative
        assert m["violation_steps"].tolist() == [0.0, 1.0, 0.0]  # env 1's dip; env 0's is late
        assert m["h_safe_continuous"].tolist() == [True, False, True]  # a failed QP is not a dip
        s = summarize(m)
        assert s["safe_rate"] == pytest.approx(2 / 3)
        assert s["safe_rate_continuous"] == pytest.approx(1 / 3)
        assert s["violation_rate"] == 0.0

    def test_non_finite_state_is_a_violation(self):
        thrust = torch.zeros(2, 3, 1, dtype=torch.float64)
        h = torch.ones(2, 3, 1, dtype=torch.float64)
        done = torch.tensor([[0, 0, 1], [0, 0, 1]], dtype=torch.bool)
        td = _traj(thrust, h, done)
        td["next", "state"][1, 1, 0] = float("nan")  # a diverged integration
        m = episode_metrics(td, dt=1.0)
        assert m["violation"].tolist() == [False, True]
        assert m["safe"].tolist() == [True, False]
        assert m["safe_continuous"].tolist() == [True, False]

    def test_any_barrier_counts(self):
        # two barriers: the second one alone going negative makes the episode unsafe
        thrust = torch.zeros(2, 2, 1, dtype=torch.float64)
        h = torch.ones(2, 2, 2, dtype=torch.float64)
        h[1, 0, 1] = -0.5
        done = torch.tensor([[0, 1], [0, 1]], dtype=torch.bool)
        m = episode_metrics(_traj(thrust, h, done), dt=1.0)
        assert m["safe"].tolist() == [True, False]

    def test_return_sums_rewards_up_to_done(self):
        thrust = torch.zeros(2, 3, 1, dtype=torch.float64)
        h = torch.ones(2, 3, 1, dtype=torch.float64)
        done = torch.tensor([[0, 1, 0], [0, 0, 1]], dtype=torch.bool)
        td = _traj(thrust, h, done)
        td["next", "reward"] = torch.tensor([[[1.0], [2.0], [100.0]], [[-1.0], [-2.0], [-3.0]]])
        m = episode_metrics(td, dt=1.0)
        assert m["return"].tolist() == pytest.approx([3.0, -6.0])
        assert summarize(m)["return_mean"] == pytest.approx(-1.5)

    def test_vector_thrust_fuel_is_the_two_norm(self):
        # docking and inspection thrusts: sum ||u_k||_2 dt (before the mass division)
        thrust = torch.tensor([[[3.0, 4.0], [0.0, 1.0], [6.0, 8.0]]], dtype=torch.float64)
        h = torch.ones(1, 3, 1, dtype=torch.float64)
        done = torch.tensor([[0, 1, 0]], dtype=torch.bool)
        m = episode_metrics(_traj(thrust, h, done), dt=0.1)
        assert m["fuel"].item() == pytest.approx((5.0 + 1.0) * 0.1)

    def test_completion_rate_and_quartiles(self):
        per = {
            "fuel": torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64),
            "safe": torch.tensor([True, True, False, True, True]),
            "safe_continuous": torch.tensor([True, False, False, True, True]),
            "h_safe": torch.tensor([True, True, False, True, True]),
            "h_safe_continuous": torch.tensor([True, False, False, True, True]),
            "violation": torch.tensor([False, False, True, False, False]),
            "qp_failure": torch.zeros(5, dtype=torch.bool),
            "qp_failure_steps": torch.zeros(5, dtype=torch.float64),
            "violation_steps": torch.tensor([0.0, 2.0, 1.0, 0.0, 0.0], dtype=torch.float64),
            "length": torch.tensor([10, 10, 4, 10, 10]),
            "return": torch.zeros(5, dtype=torch.float64),
            # docking success is 0/1 per episode, inspection coverage a fraction
            "completion": torch.tensor([1.0, 0.5, 0.0, 1.0, 0.75], dtype=torch.float64),
        }
        s = summarize(per)
        assert s["completion_rate"] == pytest.approx(0.65)
        assert s["safe_rate"] == pytest.approx(0.8)
        assert s["safe_rate_continuous"] == pytest.approx(0.6)
        assert (s["fuel_q1"], s["fuel_q2"], s["fuel_q3"]) == pytest.approx((2.0, 3.0, 4.0))
        assert s["fuel_std"] == pytest.approx(2.0**0.5)  # population std over the episodes
        assert s["mean_length"] == pytest.approx(8.8)
        assert s["violation_steps_total"] == 3
        assert s["episodes"] == 5
