"""The closed-loop runner applies the paper's success, collision and timeout rules."""

from __future__ import annotations

import numpy as np
import pytest

from underground_ros.core.evaluation.episode import EpisodeRules, Outcome, flight_metrics, fly_episode
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.vehicle import dynamics

PARAMS = QuadrotorParams()


@pytest.fixture(scope="module")
def room() -> SignedDistanceField:
    """A 10 m cube of free space centred on the origin, 0.2 m voxels."""
    occupied = np.ones((60, 60, 60), dtype=bool)
    occupied[5:55, 5:55, 5:55] = False
    return SignedDistanceField.from_grid(VoxelGrid(occupied, np.full(3, -5.9), 0.2))


class ConstantController:
    def __init__(self, command):
        self._command = np.asarray(command, dtype=float)
        self.resets = 0

    def reset(self, state, goal):
        self.resets += 1

    def command(self, time_s, state):
        return self._command

    @property
    def mode(self):
        return "constant"


def test_hovering_at_the_goal_succeeds_after_the_three_second_hold(room):
    controller = ConstantController(dynamics.hover_control(PARAMS))
    result = fly_episode(controller, np.zeros(3), np.array([0.1, 0.0, 0.0]), room, PARAMS)
    assert result.outcome == Outcome.SUCCEEDED and controller.resets == 1
    assert result.times[-1] == pytest.approx(3.0)  # states at 0 .. 3 s all inside
    metrics = result.metrics()
    assert metrics["t_done_s"] == pytest.approx(3.0) and metrics["path_length_m"] == pytest.approx(0.0, abs=1e-9)
    assert metrics["mean_thrust_n"] == pytest.approx(PARAMS.hover_command) and metrics["mode_fractions"] == {"constant": 1.0}


def test_falling_into_the_floor_is_a_collision(room):
    result = fly_episode(ConstantController(np.zeros(4)), np.zeros(3), np.array([3.0, 0.0, 0.0]), room, PARAMS)
    assert result.outcome == Outcome.COLLIDED
    # NED: falling increases z; the floor is at z = +4.9, the collision when within r of it
    assert result.states[-1, 2] >= 4.9 - PARAMS.radius - 0.2
    assert result.metrics()["t_done_s"] is None


def test_out_of_range_and_nan_commands_are_clamped_or_replaced(room):
    too_strong = fly_episode(ConstantController(np.full(4, 9.0)), np.zeros(3), np.array([3.0, 0.0, 0.0]), room, PARAMS,
                             EpisodeRules(time_limit_s=0.5))
    assert np.all(too_strong.controls <= PARAMS.u_max)
    nan = fly_episode(ConstantController(np.full(4, np.nan)), np.zeros(3), np.array([3.0, 0.0, 0.0]), room, PARAMS,
                      EpisodeRules(time_limit_s=0.5))
    np.testing.assert_allclose(nan.controls, PARAMS.hover_command)


def test_time_limit(room):
    result = fly_episode(ConstantController(dynamics.hover_control(PARAMS)), np.zeros(3), np.array([3.0, 0.0, 0.0]),
                         room, PARAMS, EpisodeRules(time_limit_s=1.0))
    assert result.outcome == Outcome.TIMED_OUT and result.times[-1] == pytest.approx(1.0)


def test_flight_metrics_of_a_straight_constant_speed_line():
    times = np.arange(11) * 0.1
    states = np.zeros((11, 12))
    states[:, 0] = 2.0 * times
    states[:, 6] = 2.0
    figures = flight_metrics(times, states, np.full((10, 4), 2.0), PARAMS)
    assert figures == {"duration_s": 1.0, "mean_speed": 2.0, "path_length_m": 2.0, "mean_thrust_n": 2.0}
