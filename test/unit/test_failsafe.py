"""The failsafe hold brings a disturbed vehicle to rest at its hold point; constant hover thrust does not."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from underground_ros.core.control.failsafe import FailsafeParams, HoverHold
from underground_ros.core.params import QuadrotorParams, load_params
from underground_ros.core.vehicle import dynamics

QUAD = QuadrotorParams()
FAILSAFE = load_params(FailsafeParams, "failsafe")


def disturbed_state(rng: np.random.Generator) -> np.ndarray:
    """A vehicle caught mid-manoeuvre: tilted up to 0.4 rad, moving up to 3 m/s, turning up to 1 rad/s."""
    state = dynamics.hover_state(rng.uniform(-5.0, 5.0, 3), yaw=rng.uniform(-np.pi, np.pi))
    state[4:6] = rng.uniform(-0.4, 0.4, 2)
    velocity = rng.normal(size=3)
    state[6:9] = velocity / np.linalg.norm(velocity) * rng.uniform(0.0, 3.0)
    state[9:12] = rng.uniform(-1.0, 1.0, 3)
    return state


def fly(hold_command, state: np.ndarray, seconds: float) -> np.ndarray:
    states = [state]
    for _ in range(int(round(seconds / QUAD.dt))):
        states.append(dynamics.step(states[-1], hold_command(states[-1]), QUAD))
    return np.array(states)


@pytest.mark.parametrize("seed", range(12))
def test_the_hold_brings_a_disturbed_vehicle_to_rest_near_where_it_engaged(seed):
    state = disturbed_state(np.random.default_rng(seed))
    hold = HoverHold(QUAD, FAILSAFE)
    hold.engage(state)
    states = fly(hold.command, state, 12.0)
    final = states[-1]
    assert np.abs(states[:, 4:6]).max() < 0.8, "tilted too far on the way"
    assert np.linalg.norm(final[0:3] - state[0:3]) < 4.0  # it stops within braking distance
    assert np.linalg.norm(final[6:9]) < 0.05 and np.abs(final[4:6]).max() < 0.01 and np.abs(final[9:12]).max() < 0.02
    wrapped = (final[3] - state[3] + np.pi) % (2 * np.pi) - np.pi
    assert abs(wrapped) < 0.05
    settled = fly(hold.command, final, 5.0)
    assert np.linalg.norm(settled[-1][0:3] - hold.reference[0:3]) < 0.05


def test_constant_hover_thrust_flips_the_same_vehicles():
    """Why the failsafe exists: the old fallback keeps pushing along a tilted body axis."""
    flipped = 0
    for seed in range(12):
        states = fly(lambda _s: dynamics.hover_control(QUAD), disturbed_state(np.random.default_rng(seed)), 12.0)
        flipped += np.abs(states[:, 4:6]).max() > 0.8 or np.linalg.norm(states[-1, 6:9]) > 1.0
    assert flipped >= 10


def test_commands_stay_within_the_rotor_bounds_and_release_reengages():
    hold = HoverHold(QUAD, FAILSAFE)
    state = dynamics.hover_state([0.0, 0.0, 0.0])
    state[5] = 1.0  # a hard roll
    command = hold.command(state)
    assert np.all(command >= QUAD.u_min) and np.all(command <= QUAD.u_max)
    np.testing.assert_allclose(hold.reference[0:3], 0.0)
    hold.release()
    hold.command(dynamics.hover_state([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(hold.reference[0:3], [1.0, 2.0, 3.0])


@pytest.mark.parametrize("seed", range(4))
def test_a_vehicle_that_looped_is_held_as_the_same_attitude_named_canonically(seed):
    """The simulated angles are not wrapped: upright after a loop reads roll = pitch = -pi (with
    the heading a half turn off), or roll = 2 pi. The hold sees the same attitude either way."""
    state = disturbed_state(np.random.default_rng(seed))
    rolled_once, looped = state.copy(), state.copy()
    rolled_once[5] += 2 * np.pi
    looped[3:6] = state[3] - np.pi, np.pi - state[4] - 2 * np.pi, state[5] - np.pi  # the other Z-Y-X triple
    commands = []
    for start in (state, rolled_once, looped):
        hold = HoverHold(QUAD, FAILSAFE)
        commands.append(hold.command(start))
    np.testing.assert_allclose(commands[1], commands[0], atol=1e-9)
    np.testing.assert_allclose(commands[2], commands[0], atol=1e-9)
    hold = HoverHold(QUAD, FAILSAFE)
    final = fly(hold.command, looped, 12.0)[-1]
    assert np.linalg.norm(final[6:9]) < 0.05 and np.abs(final[9:12]).max() < 0.02
    assert np.linalg.norm(final[0:3] - looped[0:3]) < 4.0


def test_a_hold_engaged_at_speed_stops_ahead_upright():
    """Engaged at 7 m/s in open space, the hold brakes to rest v^2 / 2a ahead with moderate tilt and
    a small loss of height; holding the engage point itself (brake_deceleration 0) turns the
    vehicle back through 91 degrees of tilt and loses 5.7 m."""
    state = dynamics.hover_state(np.zeros(3), yaw=0.3)
    state[6:9] = 7.0 * np.array([np.cos(0.3), np.sin(0.3), 0.0])
    hold = HoverHold(QUAD, FAILSAFE)
    states = fly(hold.command, state, 8.0)
    tilt = np.arccos(np.clip(np.cos(states[:, 4]) * np.cos(states[:, 5]), -1.0, 1.0))
    stop = state[0:3] + 49.0 / (2.0 * FAILSAFE.brake_deceleration) * state[6:9] / 7.0
    assert tilt.max() < 1.0 and np.abs(states[:, 2]).max() < 2.0
    assert np.linalg.norm(states[-1, 0:3] - stop) < 0.5 and np.linalg.norm(states[-1, 6:9]) < 0.3
    old = HoverHold(QUAD, dataclasses.replace(FAILSAFE, brake_deceleration=0.0))
    turned_back = fly(old.command, state, 8.0)
    np.testing.assert_allclose(old.reference[0:3], 0.0)
    old_tilt = np.arccos(np.clip(np.cos(turned_back[:, 4]) * np.cos(turned_back[:, 5]), -1.0, 1.0))
    assert old_tilt.max() > 1.4
