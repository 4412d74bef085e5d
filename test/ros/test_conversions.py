"""Message <-> core conversions, tested without starting rclpy (messages need no context)."""

from __future__ import annotations

import array
import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import JointState

from underground_ros.core.mapping.frames import map_to_core_points
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.ros import conversions as cv

STAMP = cv.seconds_to_stamp(12.345)


def random_state(rng: np.random.Generator) -> np.ndarray:
    state = rng.normal(size=12) * 3.0
    state[3] = rng.uniform(-math.pi, math.pi)
    state[4] = rng.uniform(-1.4, 1.4)
    state[5] = rng.uniform(-math.pi, math.pi)
    return state


def quaternion(msg) -> np.ndarray:
    q = msg.pose.pose.orientation
    return np.array([q.x, q.y, q.z, q.w])


def test_state_odometry_round_trip_random():
    rng = np.random.default_rng(0)
    for _ in range(500):
        state = random_state(rng)
        msg = cv.state_to_odometry(state, STAMP)
        assert msg.header.frame_id == "map" and msg.child_frame_id == "base_link"
        assert np.linalg.norm(quaternion(msg)) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(cv.odometry_to_state(msg), state, atol=1e-9, rtol=0)


def test_euler_matrix_quaternion_helpers_invert():
    rng = np.random.default_rng(1)
    for _ in range(200):
        yaw, pitch, roll = (
            rng.uniform(-math.pi, math.pi),
            rng.uniform(-1.5, 1.5),
            rng.uniform(-math.pi, math.pi),
        )
        rotation = cv.euler_zyx_to_matrix(yaw, pitch, roll)
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(cv.matrix_to_euler_zyx(rotation), (yaw, pitch, roll), atol=1e-9)
        np.testing.assert_allclose(
            cv.quaternion_to_matrix(cv.matrix_to_quaternion(rotation)), rotation, atol=1e-12
        )


def test_gimbal_lock_keeps_the_rotation():
    for pitch in (math.pi / 2, -math.pi / 2):
        rotation = cv.euler_zyx_to_matrix(0.7, pitch, 0.3)
        yaw, pitch_back, roll = cv.matrix_to_euler_zyx(rotation)
        assert roll == 0.0 and pitch_back == pytest.approx(pitch, abs=1e-6)
        np.testing.assert_allclose(cv.euler_zyx_to_matrix(yaw, pitch_back, roll), rotation, atol=1e-6)


def test_known_case_yaw_east_and_altitude():
    state = np.zeros(12)
    state[2] = -5.0  # 5 m up in NED
    state[3] = math.pi / 2  # heading east
    msg = cv.state_to_odometry(state, STAMP)
    assert msg.pose.pose.position.z == pytest.approx(5.0)
    # map yaw -90 deg about z: q = (0, 0, -sin(45), cos(45))
    np.testing.assert_allclose(quaternion(msg), [0.0, 0.0, -math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)
    # the body x axis (forward) points along map -y (east in NED is -y in map)
    rotation = cv.quaternion_to_matrix(quaternion(msg))
    np.testing.assert_allclose(rotation[:, 0], [0.0, -1.0, 0.0], atol=1e-12)


def test_yaw_rate_flips_sign():
    state = np.zeros(12)
    state[11] = 0.8  # yaw right about FRD z
    state[9] = 0.3  # roll rate about the shared forward axis
    msg = cv.state_to_odometry(state, STAMP)
    assert msg.twist.twist.angular.z == pytest.approx(-0.8)
    assert msg.twist.twist.angular.x == pytest.approx(0.3)


def test_twist_is_in_base_link_and_rotates_to_flipped_core_velocity():
    rng = np.random.default_rng(2)
    for _ in range(100):
        state = random_state(rng)
        msg = cv.state_to_odometry(state, STAMP)
        rotation_map_flu = cv.quaternion_to_matrix(quaternion(msg))
        twist = msg.twist.twist
        velocity_map = rotation_map_flu @ np.array([twist.linear.x, twist.linear.y, twist.linear.z])
        np.testing.assert_allclose(velocity_map, state[6:9] * [1.0, -1.0, -1.0], atol=1e-9)
        position = msg.pose.pose.position
        np.testing.assert_allclose([position.x, position.y, position.z], state[0:3] * [1.0, -1.0, -1.0])


def test_odometry_rejects_bad_values():
    with pytest.raises(ValueError, match="state"):
        cv.state_to_odometry(np.zeros(11), STAMP)
    msg = cv.state_to_odometry(np.zeros(12), STAMP)
    msg.pose.pose.orientation.w = 0.0
    with pytest.raises(ValueError, match="quaternion"):
        cv.odometry_to_state(msg)


def test_joint_state_round_trip_and_errors():
    u = np.array([2.4, 2.5, 0.0, 4.0])
    msg = cv.controls_to_joint_state(u, STAMP)
    assert list(msg.name) == ["rotor_1", "rotor_2", "rotor_3", "rotor_4"]
    assert msg.header.stamp == STAMP
    np.testing.assert_array_equal(cv.joint_state_to_controls(msg), u)

    shuffled = JointState(name=["rotor_3", "rotor_1", "rotor_4", "rotor_2"], velocity=[3.0, 1.0, 4.0, 2.0])
    np.testing.assert_array_equal(cv.joint_state_to_controls(shuffled), [1.0, 2.0, 3.0, 4.0])

    for bad in (
        JointState(name=["rotor_1", "rotor_2", "rotor_3"], velocity=[1.0, 1.0, 1.0]),
        JointState(name=["rotor_1", "rotor_2", "rotor_3", "motor_4"], velocity=[1.0] * 4),
        JointState(name=list(cv.ROTOR_NAMES), velocity=[1.0] * 3),
        JointState(name=list(cv.ROTOR_NAMES), velocity=[1.0, math.nan, 1.0, 1.0]),
    ):
        with pytest.raises(ValueError) as error:
            cv.joint_state_to_controls(bad)
        assert "\n" not in str(error.value)
    with pytest.raises(ValueError):
        cv.controls_to_joint_state([1.0, 2.0], STAMP)


def test_goal_pose_round_trip_and_frame_check():
    goal = np.array([10.0, -3.5, -2.0])
    msg = cv.goal_to_pose(goal, STAMP)
    assert msg.header.frame_id == "map"
    assert msg.pose.position.z == pytest.approx(2.0) and msg.pose.position.y == pytest.approx(3.5)
    np.testing.assert_array_equal(cv.pose_to_goal(msg), goal)

    other = PoseStamped()
    other.header.frame_id = "odom"
    with pytest.raises(ValueError, match="frame 'map'"):
        cv.pose_to_goal(other)
    msg.pose.position.x = math.inf
    with pytest.raises(ValueError, match="finite"):
        cv.pose_to_goal(msg)


@pytest.mark.parametrize("orientation, reason", [((0.0, 0.0, 0.0, 0.0), "unit quaternion"),
                                                 ((0.0, 0.0, 0.0, 2.0), "unit quaternion"),
                                                 ((math.nan, 0.0, 0.0, 1.0), "finite"),
                                                 ((0.0, 0.0, math.inf, 1.0), "finite")])
def test_a_goal_with_a_malformed_orientation_is_refused(orientation, reason):
    msg = cv.goal_to_pose(np.array([1.0, 2.0, -3.0]), STAMP)
    o = msg.pose.orientation
    o.x, o.y, o.z, o.w = orientation
    with pytest.raises(ValueError, match=reason):
        cv.pose_to_goal(msg)
    half = math.sqrt(0.5)
    o.x, o.y, o.z, o.w = 0.0, 0.0, half, half  # any unit quaternion is fine
    np.testing.assert_allclose(cv.pose_to_goal(msg), [1.0, 2.0, -3.0])


def test_stamp_conversions():
    for seconds in (0.0, 1.5, 12.345, 1e6 + 0.123456789, -0.25):
        stamp = cv.seconds_to_stamp(seconds)
        assert 0 <= stamp.nanosec < 1_000_000_000
        assert cv.stamp_to_seconds(stamp) == pytest.approx(seconds, abs=1e-9)
    assert cv.seconds_to_stamp(0.9999999999).sec == 1
    with pytest.raises(ValueError):
        cv.seconds_to_stamp(math.nan)


def make_field() -> SignedDistanceField:
    rng = np.random.default_rng(3)
    values = rng.normal(size=(7, 5, 3)).astype(np.float32)
    return SignedDistanceField(values=values, origin=np.array([-12.3, 4.1, -7.7]), resolution=0.2)


def test_sdf_message_round_trip_is_exact():
    field = make_field()
    msg = cv.sdf_to_message(field)
    assert msg.header.frame_id == "map"
    assert (msg.size_x, msg.size_y, msg.size_z) == (7, 5, 3) and len(msg.data) == 105
    assert isinstance(msg.data, array.array) and msg.data.typecode == "f"
    back = cv.message_to_sdf(msg)
    np.testing.assert_array_equal(back.values, field.values)
    assert back.values.dtype == np.float32 and back.values.flags.writeable
    np.testing.assert_array_equal(back.origin, field.origin)  # decimal origin recovered exactly
    assert back.resolution == 0.2


def test_sdf_message_is_the_grid_in_the_map_frame():
    """Every voxel of the message sits where the core voxel of the same distance sits, in map."""
    field = make_field()
    msg = cv.sdf_to_message(field)
    data = np.frombuffer(msg.data, dtype=np.float32)
    origin_map = np.array([msg.origin.x, msg.origin.y, msg.origin.z])
    for i, j, k in np.ndindex(msg.size_x, msg.size_y, msg.size_z):
        centre_map = origin_map + msg.resolution * np.array([i, j, k])
        core_index = np.round((map_to_core_points(centre_map) - field.origin) / field.resolution).astype(int)
        assert data[i + msg.size_x * (j + msg.size_y * k)] == field.values[tuple(core_index)]
    # z up: the map grid's first layer is the core grid's deepest (largest z) layer
    assert msg.origin.z == pytest.approx(-(field.origin[2] + 2 * field.resolution))


def test_sdf_message_survives_serialization():
    from rclpy.serialization import deserialize_message, serialize_message
    from underground_ros_interfaces.msg import SignedDistanceField as SdfMessage

    field = make_field()
    msg = deserialize_message(serialize_message(cv.sdf_to_message(field)), SdfMessage)
    back = cv.message_to_sdf(msg)
    np.testing.assert_array_equal(back.values, field.values)
    np.testing.assert_array_equal(back.origin, field.origin)


def test_sdf_message_validation():
    field = make_field()
    for mutate, pattern in (
        (lambda m: setattr(m, "data", m.data[:-1]), "holds"),
        (lambda m: setattr(m, "size_x", 0), "empty"),
        (lambda m: setattr(m.header, "frame_id", "odom"), "frame"),
        (lambda m: setattr(m, "resolution", -0.2), "resolution"),
        (lambda m: setattr(m.origin, "x", math.nan), "origin"),
    ):
        msg = cv.sdf_to_message(field)
        mutate(msg)
        with pytest.raises(ValueError, match=pattern):
            cv.message_to_sdf(msg)


def test_batched_pose_twist_conversion_equals_the_matrix_helpers():
    """pose_twist_to_states against the scalar helpers (quaternion -> matrix -> Z-Y-X angles), gimbal lock included."""
    rng = np.random.default_rng(8)
    count = 300
    quaternions = rng.normal(size=(count, 4)) * rng.uniform(0.2, 5.0, (count, 1))  # not normalised
    quaternions[0] = (0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4))  # pitch +pi/2 in map
    positions, linear, angular = rng.normal(size=(count, 3)), rng.normal(size=(count, 3)), rng.normal(size=(count, 3))
    states = cv.pose_twist_to_states(positions, quaternions, linear, angular)
    flip = np.array([1.0, -1.0, -1.0])
    for index in range(count):
        rotation = np.diag(flip) @ cv.quaternion_to_matrix(quaternions[index]) @ np.diag(flip)  # R_ned_frd
        np.testing.assert_allclose(states[index, 0:3], flip * positions[index], rtol=0, atol=0)
        np.testing.assert_allclose(states[index, 3:6], cv.matrix_to_euler_zyx(rotation), atol=1e-12, rtol=0)
        np.testing.assert_allclose(states[index, 6:9], rotation @ (flip * linear[index]), atol=1e-12, rtol=0)
        np.testing.assert_array_equal(states[index, 9:12], flip * angular[index])
    assert states[0, 5] == 0.0 and abs(states[0, 4]) == pytest.approx(math.pi / 2)
    with pytest.raises(ValueError, match="quaternion"):
        cv.pose_twist_to_states(positions[:2], np.zeros((2, 4)), linear[:2], angular[:2])
    with pytest.raises(ValueError, match="position"):
        cv.pose_twist_to_states(np.full((1, 3), np.nan), quaternions[:1], linear[:1], angular[:1])
