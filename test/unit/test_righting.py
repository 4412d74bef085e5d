"""The righting law: its model pieces against the dynamics, and the safety controller's recovery from tumbles."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from underground_ros.core.control.righting import (
    AttitudeRighting,
    RightingParams,
    tilt_angle,
)
from underground_ros.core.control.safety import SafetyController, SafetySettings
from underground_ros.core.params import QuadrotorParams, ScpParams, TrackerParams, load_params
from underground_ros.core.paths import CONFIG_DIR
from underground_ros.core.planning.planner import SafetyPlanner
from underground_ros.core.vehicle import dynamics

QUAD = QuadrotorParams()
SCP = load_params(ScpParams, "scp", CONFIG_DIR / "planner.yaml")
TRACKER = load_params(TrackerParams, "tracker")
REPLANNING = load_params(SafetySettings, "replanning", CONFIG_DIR / "tracker.yaml")
RIGHTING = load_params(RightingParams, "righting", CONFIG_DIR / "tracker.yaml")


def _random_attitudes(rng: np.random.Generator, count: int) -> np.ndarray:
    """(count, 3) Euler angles (r_z, r_y, r_x) over every attitude, pitch within the model's +-pi/2."""
    return np.column_stack([rng.uniform(-math.pi, math.pi, count), rng.uniform(-1.5, 1.5, count),
                            rng.uniform(-math.pi, math.pi, count)])


def test_the_rotation_matrix_is_the_models_thrust_direction_and_tilt():
    """R e3 is the direction along which the model's thrust accelerates the vehicle (reversed),
    R is a rotation, and the tilt is the angle of R e3 from the world's down axis."""
    rng = np.random.default_rng(0)
    for euler in _random_attitudes(rng, 50):
        state = dynamics.hover_state(np.zeros(3))
        state[3:6] = euler
        rotation = dynamics.euler_zyx_to_matrix(*euler)
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
        assert np.linalg.det(rotation) == pytest.approx(1.0)
        commands = np.full(4, 2.0)
        acceleration = dynamics.state_derivative(state, commands, QUAD)[6:9]
        thrust = QUAD.thrust_coefficient * commands.sum() / QUAD.mass
        np.testing.assert_allclose(acceleration, np.array([0.0, 0.0, QUAD.gravity]) - thrust * rotation[:, 2], atol=1e-12)
        assert tilt_angle(state) == pytest.approx(math.acos(np.clip(rotation[2, 2], -1.0, 1.0)), abs=1e-9)


def test_the_mixer_gives_the_asked_thrust_and_torque_through_the_model():
    """Against the model's rotor equations: for thrusts and torques the rotors can give, the mixed
    commands reproduce them (the body-rate rows of the dynamics times the inertia, at rest)."""
    law = AttitudeRighting(QUAD, RIGHTING)
    rng = np.random.default_rng(1)
    inertia = np.array([QUAD.inertia_x, QUAD.inertia_y, QUAD.inertia_z])
    checked = 0
    for _ in range(200):
        thrust = rng.uniform(6.0, 10.0)  # above what the torque needs, below where it must give way
        torque = rng.uniform(-1.0, 1.0, 3) * np.array([1.0, 1.0, 0.2])
        commands = law._mix(thrust, torque)
        if np.any(commands <= QUAD.u_min) or np.any(commands >= QUAD.u_max):
            continue  # a bound binds: the torque then comes first, checked below
        checked += 1
        rates = dynamics.state_derivative(dynamics.hover_state(np.zeros(3)), commands, QUAD)[9:12]
        np.testing.assert_allclose(inertia * rates, torque, atol=2e-3)
        assert QUAD.thrust_coefficient * commands.sum() == pytest.approx(thrust, abs=1e-9)
    assert checked > 150
    # Inverted, the desired thrust is negative: the rotors give only what the torque needs.
    commands = law._mix(-5.0, np.array([2.0, 0.0, 0.0]))
    rates = dynamics.state_derivative(dynamics.hover_state(np.zeros(3)), commands, QUAD)[9:12]
    np.testing.assert_allclose(inertia * rates, [2.0, 0.0, 0.0], atol=2e-3)
    assert commands.sum() < 4.0 * QUAD.hover_command


def test_the_law_alone_rights_every_tumble_within_two_seconds():
    """Property over 200 seeded tumbles (any attitude, body rates and velocities of 4 m/s
    sigma, pitch rates of 8 rad/s and more among them): flown with the model, each is righted with its roll and pitch rates under ``release_rate`` within 2 s, with no
    NaN, the gimbal-lock pitch of +-90 degrees included (its thrust axis within ``release_tilt_rad``
    of the law's: level, or tilted back against the velocity while braking)."""
    law = AttitudeRighting(QUAD, RIGHTING)
    rng = np.random.default_rng(2)
    starts = []
    for euler in _random_attitudes(rng, 198):
        state = dynamics.hover_state(np.zeros(3))
        state[3:6] = euler
        state[6:12] = rng.normal(0.0, 4.0, 6)
        starts.append(state)
    for pitch in (0.5 * math.pi, -0.5 * math.pi):
        state = dynamics.hover_state(np.zeros(3))
        state[4], state[10] = pitch, 5.0
        starts.append(state)
    for start in starts:
        state = start
        for _ in range(int(round(2.0 / QUAD.dt))):
            commands = law.command(state)
            assert np.all(np.isfinite(commands))
            assert np.all(commands >= QUAD.u_min) and np.all(commands <= QUAD.u_max)
            state = dynamics.step(state, commands, QUAD)
            if law.axis_error(state) < RIGHTING.release_tilt_rad and np.abs(state[9:11]).max() < RIGHTING.release_rate:
                break
        else:
            pytest.fail(f"not righted within 2 s from {start.round(3).tolist()}")


def _open_room():
    """A 20 m room of free space centred on the origin (core frame)."""
    from underground_ros.core.mapping.sdf import SignedDistanceField
    from underground_ros.core.mapping.voxels import VoxelGrid

    occupied = np.ones((100, 100, 100), dtype=bool)
    occupied[5:95, 5:95, 5:95] = False
    return SignedDistanceField.from_grid(VoxelGrid(occupied, np.full(3, -10.0), 0.2))


def _tumbles_taken_over(righting: RightingParams, count: int = 16, seconds: float = 3.0) -> list[np.ndarray]:
    """The safety controller takes over ``count`` seeded tumbles in the open room with a planner whose
    plans never converge (so it holds a hover, as after Table I's refused handovers); the states of each."""
    field = _open_room()
    failing = SafetyPlanner(field, QUAD, dataclasses.replace(SCP, max_iterations=1, min_improvement=0.0))
    rng = np.random.default_rng(5)
    flights = []
    for euler in _random_attitudes(rng, count):
        start = dynamics.hover_state(np.zeros(3))
        start[3:6] = euler
        start[6:9] = rng.normal(0.0, 3.0, 3)
        start[9:12] = rng.normal(0.0, 5.0, 3)
        controller = SafetyController(QUAD, TRACKER, REPLANNING, failing, field=field, righting=righting)
        controller.reset(dynamics.hover_state(np.zeros(3)), np.array([0.0, 6.0, 0.0]))
        states = [start]
        for step in range(int(round(seconds / QUAD.dt))):
            states.append(dynamics.step(states[-1], controller.command(step * QUAD.dt, states[-1]), QUAD))
        flights.append(np.array(states))
    return flights


def _level_at_the_end(states: np.ndarray) -> bool:
    """Finite, and within 20 degrees of level through its last second."""
    return bool(np.all(np.isfinite(states)) and max(tilt_angle(state) for state in states[-40:]) < 0.35)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the tracker's costs overflow in the tumbles it does not right
def test_the_safety_controller_rights_tumbles_that_the_tracker_alone_does_not():
    """Comparison with the tracker alone (``engage_tilt_rad`` 0): of 16 seeded tumbles (tilts up
    to 110 degrees, rates of 5 rad/s sigma, velocities of 3 m/s sigma) taken over in a 20 m room
    with a refused plan, every one flies level through its third second with the righting law,
    and at most one touches rock; without it, three or more are still tilted past 20 degrees and
    three or more hit the room's walls (measured: 3 and 3; with the law, one comes within 0.11 m
    of the floor, falling at 6.7 m/s when righted: the law brakes at 4 m/s^2, blind to the map)."""
    field = _open_room()
    righted = _tumbles_taken_over(RIGHTING)
    alone = _tumbles_taken_over(dataclasses.replace(RIGHTING, engage_tilt_rad=0.0))

    def touches_rock(states: np.ndarray) -> bool:
        return bool(float(field.query(states[:, 0:3]).min()) < QUAD.radius)

    assert all(_level_at_the_end(states) for states in righted)
    assert sum(touches_rock(states) for states in righted) <= 1
    assert sum(not _level_at_the_end(states) for states in alone) >= 3
    assert sum(touches_rock(states) for states in alone) >= 3


def test_a_flight_that_never_tilts_that_far_is_the_trackers_own():
    """Below ``engage_tilt_rad`` the righting law never acts: a hover taken up at 5 m/s flies
    bit for bit as with the law switched off, and a tilt past it hands over, then re-plans once level."""
    field = _open_room()
    planner = SafetyPlanner(field, QUAD, SCP)
    flights = []
    for righting in (RIGHTING, dataclasses.replace(RIGHTING, engage_tilt_rad=0.0)):
        controller = SafetyController(QUAD, TRACKER, REPLANNING, planner, field=field, righting=righting)
        state = dynamics.hover_state(np.array([-6.0, 0.0, 0.0]))
        state[6] = 5.0
        controller.reset(state, np.array([-6.0, 6.0, 0.0]))
        states = [state]
        for step in range(80):
            states.append(dynamics.step(states[-1], controller.command(step * QUAD.dt, states[-1]), QUAD))
            assert not controller.righting
        flights.append(np.array(states))
    np.testing.assert_array_equal(flights[0], flights[1])

    controller = SafetyController(QUAD, TRACKER, REPLANNING, planner, field=field, righting=RIGHTING)
    controller.reset(dynamics.hover_state(np.zeros(3)), np.array([0.0, 6.0, 0.0]))
    plans = len(controller.plans)
    state = dynamics.hover_state(np.zeros(3))
    state[5] = 2.5  # rolled 143 degrees
    engaged = []
    for step in range(80):
        state = dynamics.step(state, controller.command(step * QUAD.dt, state), QUAD)
        engaged.append(controller.righting)
    assert engaged[0] and not engaged[-1]
    assert len(controller.plans) == plans + 1  # one plan, from the righted state
    assert tilt_angle(state) < RIGHTING.release_tilt_rad
