"""Flights read back from bags that a realtime run or a stopped node leaves: gaps in commands or odometry."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosbags.typesys import Stores, get_typestore

from underground_ros.core.control.failsafe import FailsafeParams, HoverHold
from underground_ros.core.params import QuadrotorParams, load_params
from underground_ros.core.vehicle import dynamics
from underground_ros.ros import topics
from underground_ros.ros.bag import BagWriter
from underground_ros.ros.conversions import (
    flight_status_message,
    goal_to_pose,
    seconds_to_stamp,
    state_to_odometry,
)
from underground_ros.ros.flight_log import read_flights

QUAD = QuadrotorParams()
FAILSAFE = load_params(FailsafeParams, "failsafe")
DT_NS = 25_000_000
STEPS = 40


def joint_state_bytes(command: np.ndarray, stamp_ns: int) -> bytes:
    """A rotor command as CDR bytes, serialised by rosbags: rclpy's serialize_message pads a
    JointState with 4 bytes that rosbags' strict size check refuses (bytes from DDS carry no such padding)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    types = store.types
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    header = types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id="")
    message = types["sensor_msgs/msg/JointState"](header=header, name=["rotor_1", "rotor_2", "rotor_3", "rotor_4"],
                                                  position=np.zeros(0), velocity=np.asarray(command, dtype=np.float64),
                                                  effort=np.zeros(0))
    return bytes(store.serialize_cdr(message, "sensor_msgs/msg/JointState"))


def command_of(step: int) -> np.ndarray:
    return np.full(4, QUAD.hover_command) + 0.01 * step


def write_flight(path, command_steps, odometry_steps, timeout_s=0.5):
    """A flight of STEPS steps whose commands exist only for ``command_steps`` and odometry for ``odometry_steps``."""
    writer = BagWriter(path, compression="none")
    for name, msgtype in ((topics.TASK_GOAL, "geometry_msgs/msg/PoseStamped"), (topics.ODOM, "nav_msgs/msg/Odometry"),
                          (topics.CMD, "sensor_msgs/msg/JointState"), (topics.TASK_STATUS, "underground_ros_interfaces/msg/FlightStatus")):
        writer.add_topic(name, msgtype, [topics.publisher_qos(name)])
    writer.write(topics.TASK_GOAL, 0, serialize_message(goal_to_pose(np.array([3.0, 0.0, -2.0]), seconds_to_stamp(0.0))))
    for step in range(STEPS + 1):
        stamp = seconds_to_stamp(step * DT_NS * 1e-9)
        if step in odometry_steps:
            state = dynamics.hover_state([0.05 * step, 0.0, -2.0])
            writer.write(topics.ODOM, step * DT_NS, serialize_message(state_to_odometry(state, stamp)))
        if step < STEPS and step in command_steps:
            writer.write(topics.CMD, step * DT_NS + 1, joint_state_bytes(command_of(step), step * DT_NS))
    status = flight_status_message("succeeded", {"flight": 1, "steps": STEPS, "stale_steps": STEPS - len(command_steps),
                                                 "command_timeout_s": timeout_s}, seconds_to_stamp(STEPS * DT_NS * 1e-9))
    writer.write(topics.TASK_STATUS, STEPS * DT_NS + 2, serialize_message(status))
    writer.close()


def test_a_lock_step_flight_reads_every_command_of_its_own_step(tmp_path):
    write_flight(tmp_path / "bag", set(range(STEPS)), set(range(STEPS + 1)))
    flight = read_flights(tmp_path / "bag").flights[0]
    assert flight.steps_without_command == 0 and flight.missing_odometry == 0
    np.testing.assert_allclose(flight.controls, [command_of(step) for step in range(STEPS)])


def test_a_realtime_flight_holds_the_latest_command_then_hovers_as_the_simulator_does(tmp_path):
    # Commands only every 5th step (a slow controller), and none after step 20 (it died).
    command_steps = set(range(0, 21, 5))
    write_flight(tmp_path / "bag", command_steps, set(range(STEPS + 1)), timeout_s=0.2)
    flight = read_flights(tmp_path / "bag").flights[0]
    assert len(flight.controls) == STEPS
    assert flight.steps_without_command == STEPS - len(command_steps)
    failsafe = HoverHold(QUAD, FAILSAFE)
    for step in range(STEPS):
        latest = max(s for s in command_steps if s <= step)
        if (step - latest) * DT_NS <= 0.2e9:
            expected = command_of(latest)
        else:  # the simulator's failsafe, engaged at the first step past the timeout
            expected = failsafe.command(flight.states[step])
        np.testing.assert_allclose(flight.controls[step], expected, err_msg=f"step {step}")
    assert failsafe.engaged and np.allclose(failsafe.reference[0:3], flight.states[29][0:3])


@pytest.mark.parametrize("lost", [1, 7])
def test_a_flight_whose_last_odometry_is_missing_is_read_up_to_its_last_state(tmp_path, lost):
    write_flight(tmp_path / "bag", set(range(STEPS)), set(range(STEPS + 1 - lost)))
    flight = read_flights(tmp_path / "bag").flights[0]
    assert flight.missing_odometry == lost
    assert len(flight.states) == STEPS + 1 - lost and len(flight.controls) == STEPS - lost
    assert flight.metrics(QUAD)["missing_odometry"] == lost
