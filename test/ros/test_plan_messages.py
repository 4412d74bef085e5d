"""Plan, request, path, corridor and cloud messages: round trips without a ROS context."""

from __future__ import annotations

import numpy as np
import pytest

from underground_ros.core.mapping.frames import core_to_map_points
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.vehicle import dynamics
from underground_ros.ros import plan_messages as pm
from underground_ros.ros.conversions import seconds_to_stamp
from underground_ros.ros.map_messages import cloud_to_points, points_to_cloud, surface_points

STAMP = seconds_to_stamp(3.25)


def flown_plan(steps: int = 40):
    params = QuadrotorParams()
    rng = np.random.default_rng(0)
    controls = params.hover_command + rng.normal(scale=0.05, size=(steps - 1, 4))
    states = dynamics.rollout(dynamics.hover_state([1.0, -2.0, -3.0], yaw=0.4), controls, params)
    return states, controls, params


def test_trajectory_round_trip_keeps_states_and_controls():
    states, controls, params = flown_plan()
    msg = pm.plan_to_trajectory(states, controls, params.dt, params.hover_command, STAMP)
    assert msg.header.frame_id == "map" and msg.header.stamp == STAMP
    assert list(msg.joint_names) == ["base_link", "rotor_1", "rotor_2", "rotor_3", "rotor_4"]
    assert len(msg.points) == len(states)
    last = msg.points[-1]
    assert last.time_from_start.sec * 1e9 + last.time_from_start.nanosec == pytest.approx((len(states) - 1) * 25e6)
    assert [v.angular.z for v in last.velocities[1:]] == [params.hover_command] * 4
    back_states, back_controls = pm.trajectory_to_plan(msg)
    np.testing.assert_allclose(back_states, states, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(back_controls, controls)
    # the pose is the map frame (z up): core z = -3 is 3 m up
    assert msg.points[0].transforms[0].translation.z == pytest.approx(3.0)


def test_trajectory_shape_errors():
    states, controls, params = flown_plan(5)
    with pytest.raises(ValueError, match="states"):
        pm.plan_to_trajectory(states, controls[:-1], params.dt, params.hover_command, STAMP)
    msg = pm.plan_to_trajectory(states, controls, params.dt, params.hover_command, STAMP)
    msg.joint_names = ["base_link"]
    with pytest.raises(ValueError, match="joints"):
        pm.trajectory_to_plan(msg)


def test_request_round_trip():
    states, _, _ = flown_plan(10)
    goal = np.array([5.0, 6.0, -7.0])
    msg = pm.request_message(states[-1], goal, STAMP)
    state, back_goal = pm.request_from_message(msg)
    np.testing.assert_allclose(state, states[-1], atol=1e-9, rtol=0)
    np.testing.assert_allclose(back_goal, goal)
    msg.points = msg.points[:1]
    with pytest.raises(ValueError, match="two points"):
        pm.request_from_message(msg)


def test_path_and_corridor_are_in_the_map_frame():
    states, _, _ = flown_plan(11)
    path = pm.path_message(states, STAMP, stride=4)
    assert [p.pose.position.z for p in path.poses] == pytest.approx(list(-states[[0, 4, 8, 10], 2]))
    markers = pm.corridor_markers(np.array([[1.0, 2.0, -3.0]]), np.array([0.5]), STAMP)
    assert markers.markers[0].action == markers.markers[0].DELETEALL
    sphere = markers.markers[1]
    assert (sphere.pose.position.y, sphere.pose.position.z, sphere.scale.x) == pytest.approx((-2.0, 3.0, 1.0))


def test_cloud_is_the_rock_surface_in_the_map_frame():
    occupied = np.zeros((6, 6, 6), dtype=bool)
    occupied[1:5, 1:5, 1:5] = True  # a 4-voxel cube: 56 surface voxels, 8 inside
    grid = VoxelGrid(occupied, origin=np.array([0.0, 0.0, -1.0]), resolution=0.5)
    points = surface_points(grid)
    assert len(points) == 4**3 - 2**3
    msg = points_to_cloud(points, STAMP)
    assert (msg.width, msg.point_step, msg.is_dense) == (len(points), 12, True)
    back = cloud_to_points(msg)
    np.testing.assert_array_equal(back, points)
    centre = core_to_map_points(grid.origin + 2.5 * 0.5)
    np.testing.assert_allclose(back.mean(axis=0), centre, atol=1e-6)


def test_a_serialized_trajectory_decodes_to_the_plan_as_the_message_does():
    """The tracker reads plans from their bytes: the same states, controls and stamp as from the message."""
    from rclpy.serialization import serialize_message
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from underground_ros.ros.conversions import odometry_to_state

    states, controls, params = flown_plan(60)
    states[:, 3] = np.linspace(-3.0, 3.0, len(states))  # every heading, both signs
    msg = pm.plan_to_trajectory(states, controls, params.dt, params.hover_command, STAMP)
    stamp, back_states, back_controls = pm.serialized_trajectory_to_plan(serialize_message(msg))
    assert stamp == STAMP.sec * 1_000_000_000 + STAMP.nanosec
    np.testing.assert_allclose(back_states, states, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(back_controls, controls)
    for point, state in zip(msg.points, back_states, strict=True):  # each point as odometry would decode it
        from nav_msgs.msg import Odometry

        odometry = Odometry()
        odometry.pose.pose.position.x, odometry.pose.pose.position.y, odometry.pose.pose.position.z = (
            point.transforms[0].translation.x, point.transforms[0].translation.y, point.transforms[0].translation.z)
        odometry.pose.pose.orientation = point.transforms[0].rotation
        odometry.twist.twist = point.velocities[0]
        np.testing.assert_array_equal(odometry_to_state(odometry), state)
    empty = MultiDOFJointTrajectory()
    empty.header.stamp = STAMP
    stamp, no_states, no_controls = pm.serialized_trajectory_to_plan(serialize_message(empty))
    assert no_states.shape == (0, 12) and no_controls.shape == (0, 4)


def test_a_truncated_or_foreign_serialized_trajectory_is_refused():
    from rclpy.serialization import serialize_message

    states, controls, params = flown_plan(5)
    data = serialize_message(pm.plan_to_trajectory(states, controls, params.dt, params.hover_command, STAMP))
    for bad in (data[: len(data) // 2], data[:3], b"\x00\x07" + data[2:]):
        with pytest.raises(ValueError):
            pm.serialized_trajectory_to_plan(bad)
    msg = pm.plan_to_trajectory(states, controls, params.dt, params.hover_command, STAMP)
    msg.joint_names = ["base_link", "a", "b", "c", "d"]
    with pytest.raises(ValueError, match="joints"):
        pm.serialized_trajectory_to_plan(serialize_message(msg))


def test_the_stamp_of_a_serialized_trajectory_reads_without_decoding_it():
    from rclpy.serialization import serialize_message

    from underground_ros.ros.conversions import seconds_to_stamp

    states, controls, params = flown_plan(5)
    for seconds in (0.0, 3.25, 1e6):
        stamp = seconds_to_stamp(seconds)
        msg = pm.plan_to_trajectory(states, controls, params.dt, params.hover_command, stamp)
        data = serialize_message(msg)
        assert pm.serialized_stamp_ns(data) == stamp.sec * 1_000_000_000 + stamp.nanosec
        assert pm.serialized_stamp_ns(data[:12]) == pm.serialized_stamp_ns(data)  # the rest may be broken
    with pytest.raises(ValueError):
        pm.serialized_stamp_ns(b"\x00\x01\x00\x00\x01")
