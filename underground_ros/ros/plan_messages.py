"""Plans and plan requests as standard messages (``trajectory_msgs``, ``nav_msgs``, markers).

``/planner/trajectory`` (``trajectory_msgs/MultiDOFJointTrajectory``, frame ``map``): one point
per model step (``time_from_start = i * dt``), joints ``base_link, rotor_1..rotor_4``:

* joint ``base_link``: ``transforms[0]`` is the pose of base_link (FLU) in ``map`` and
  ``velocities[0]`` its twist in base_link, exactly as in ``nav_msgs/Odometry``
  (``conversions.state_to_odometry``), so the full core state (12,) comes back;
* joints ``rotor_i``: ``velocities[i].angular.z`` is the rotor command u held from this point to
  the next, the convention of ``/quadrotor/cmd`` (``JointState.velocity = u``); the last point
  carries the hover command, which the tracker applies after the plan ends.

``header.stamp`` is the stamp of the step the plan starts from (the request's). A trajectory
with no points means "no usable plan" (the planner's diagnostics say why).

``/planner/request`` (the same type): two points, the state to plan from and the goal (a pose
with zero twist); ``header.stamp`` is the step of that state.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Duration as DurationMsg
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, Transform, Twist
from nav_msgs.msg import Path
from numpy.typing import ArrayLike, NDArray
from rclpy.serialization import serialize_message
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint
from visualization_msgs.msg import Marker, MarkerArray

from underground_ros.core.mapping.frames import core_to_map_points, map_to_core_points
from underground_ros.ros.conversions import (
    BODY_FRAME,
    MAP_FRAME,
    ROTOR_NAMES,
    pose_twist_to_state,
    pose_twist_to_states,
    seconds_to_ns,
    state_to_odometry,
)

__all__ = [
    "TRAJECTORY_JOINTS",
    "plan_to_trajectory",
    "trajectory_to_plan",
    "serialized_trajectory_to_plan",
    "serialized_stamp_ns",
    "request_message",
    "request_from_message",
    "path_message",
    "corridor_markers",
]

TRAJECTORY_JOINTS = (BODY_FRAME, *ROTOR_NAMES)
"""Joint names of /planner/trajectory."""
_NS = 1_000_000_000


def _duration(nanoseconds: int) -> DurationMsg:
    return DurationMsg(sec=nanoseconds // _NS, nanosec=nanoseconds % _NS)


def _state_point(state: NDArray[np.float64], stamp: Time) -> tuple[Transform, Twist]:
    odometry = state_to_odometry(state, stamp)
    pose = odometry.pose.pose
    transform = Transform()
    transform.translation.x, transform.translation.y, transform.translation.z = (
        pose.position.x, pose.position.y, pose.position.z)
    transform.rotation = pose.orientation
    return transform, odometry.twist.twist


def _point_state(transform: Transform, twist: Twist) -> NDArray[np.float64]:
    t, q = transform.translation, transform.rotation
    return pose_twist_to_state((t.x, t.y, t.z), (q.x, q.y, q.z, q.w), (twist.linear.x, twist.linear.y, twist.linear.z),
                               (twist.angular.x, twist.angular.y, twist.angular.z))


def plan_to_trajectory(states: ArrayLike, controls: ArrayLike, dt: float, hover: float, stamp: Time) -> MultiDOFJointTrajectory:
    """A plan (states (N, 12), controls (N-1, 4), core frame) to /planner/trajectory.

    Raises:
        ValueError: shapes do not match or values are not finite.
    """
    states = np.asarray(states, dtype=np.float64)
    controls = np.asarray(controls, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != 12 or controls.shape != (len(states) - 1, 4):
        raise ValueError(f"plan needs states (N, 12) and controls (N-1, 4), got {states.shape} and {controls.shape}")
    msg = MultiDOFJointTrajectory()
    msg.header.stamp = stamp
    msg.header.frame_id = MAP_FRAME
    msg.joint_names = list(TRAJECTORY_JOINTS)
    dt_ns = seconds_to_ns(dt)
    padded = np.vstack([controls, np.full((1, 4), hover)])
    points = []
    for index, (state, control) in enumerate(zip(states, padded, strict=True)):
        transform, twist = _state_point(state, stamp)
        rotors = [Twist() for _ in ROTOR_NAMES]
        for rotor, value in zip(rotors, control, strict=True):
            rotor.angular.z = float(value)
        points.append(MultiDOFJointTrajectoryPoint(
            transforms=[transform] + [Transform() for _ in ROTOR_NAMES],
            velocities=[twist] + rotors,
            time_from_start=_duration(index * dt_ns)))
    msg.points = points
    return msg


def trajectory_to_plan(msg: MultiDOFJointTrajectory) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """/planner/trajectory back to states (N, 12) and controls (N-1, 4) [core frame].

    Raises:
        ValueError: other joints, or a point without a transform and velocity per joint.
    """
    return serialized_trajectory_to_plan(serialize_message(msg))[1:]


class _CdrReader:
    """Reads the primitives of a serialized ROS 2 message (XCDR1: a 4-byte encapsulation header,
    then fields aligned to their own size, counted from the end of the header)."""

    def __init__(self, data: bytes) -> None:
        if len(data) < 4 or data[1] not in (0, 1):
            raise ValueError("not a CDR-serialized message")
        self.data = data
        self.little = data[1] == 1
        self.offset = 4

    def _take(self, size: int, count: int = 1) -> int:
        self.offset += -(self.offset - 4) % size  # align
        start = self.offset
        self.offset += size * count
        if self.offset > len(self.data):
            raise ValueError("serialized message is truncated")
        return start

    def uint32(self) -> int:
        start = self._take(4)
        return int.from_bytes(self.data[start:start + 4], "little" if self.little else "big")

    def string(self) -> str:
        length = self.uint32()
        start = self._take(1, length)
        return bytes(self.data[start:start + length]).rstrip(b"\x00").decode("utf-8", errors="replace")

    def doubles(self, count: int) -> NDArray[np.float64]:
        if count == 0:
            return np.empty(0)
        start = self._take(8, count)
        return np.frombuffer(self.data, dtype="<f8" if self.little else ">f8", count=count, offset=start)


def _header_stamp(reader: _CdrReader) -> int:
    seconds = reader.uint32()
    seconds -= (seconds >> 31) << 32  # int32
    return seconds * _NS + reader.uint32()


def serialized_stamp_ns(data: bytes) -> int:
    """``header.stamp`` [ns] of a serialized message that starts with a ``std_msgs/Header``.

    Raises:
        ValueError: not a CDR-serialized message, or too short.
    """
    return _header_stamp(_CdrReader(data))


def serialized_trajectory_to_plan(data: bytes) -> tuple[int, NDArray[np.float64], NDArray[np.float64]]:
    """A serialized /planner/trajectory (the bytes of a raw subscription) to (stamp [ns], states
    (N, 12), controls (N-1, 4)) [core frame].

    Read straight from the bytes: a plan is ~200 points of five transforms and five twists, and
    rclpy's message objects for them took 60-80 ms to build, and as long again to convert, inside
    the tracker's 25 ms control period.

    An empty trajectory (the planner's "no usable plan") gives no states and no controls.

    Raises:
        ValueError: not such a message, other joints, or a point without a transform and velocity per joint.
    """
    reader = _CdrReader(data)
    stamp_ns = _header_stamp(reader)
    reader.string()  # frame_id
    joints = tuple(reader.string() for _ in range(reader.uint32()))
    count = reader.uint32()
    if count == 0:  # "no usable plan"
        return stamp_ns, np.empty((0, 12)), np.empty((0, 4))
    if joints != TRAJECTORY_JOINTS:
        raise ValueError(f"trajectory joints must be {', '.join(TRAJECTORY_JOINTS)}, got {list(joints)}")
    if count > len(data):
        raise ValueError("serialized message is truncated")
    poses = np.empty((count, 7))  # base_link's translation x, y, z and rotation x, y, z, w
    twists_flu = np.empty((count, 6))  # base_link's linear x, y, z and angular x, y, z
    commands = np.empty((count, 4))
    for index in range(count):
        transforms = reader.uint32()
        pose = reader.doubles(7 * transforms)  # (translation x, y, z, rotation x, y, z, w) per joint
        twists = reader.uint32()
        velocity = reader.doubles(6 * twists)  # (linear x, y, z, angular x, y, z) per joint
        reader.doubles(6 * reader.uint32())  # accelerations (unused)
        reader.uint32(), reader.uint32()  # time_from_start
        if transforms != len(TRAJECTORY_JOINTS) or twists != len(TRAJECTORY_JOINTS):
            raise ValueError("every trajectory point needs a transform and a velocity per joint")
        poses[index] = pose[0:7]
        twists_flu[index] = velocity[0:6]
        commands[index] = velocity[6 + 5::6]  # angular.z of each rotor joint
    states = pose_twist_to_states(poses[:, 0:3], poses[:, 3:7], twists_flu[:, 0:3], twists_flu[:, 3:6])
    return stamp_ns, states, commands[:-1]


def request_message(state: ArrayLike, goal: ArrayLike, stamp: Time) -> MultiDOFJointTrajectory:
    """/planner/request: plan from ``state`` (12,) to ``goal`` (3,) [core frame], for step ``stamp``."""
    msg = MultiDOFJointTrajectory()
    msg.header.stamp = stamp
    msg.header.frame_id = MAP_FRAME
    msg.joint_names = [BODY_FRAME]
    start_transform, start_twist = _state_point(np.asarray(state, dtype=np.float64), stamp)
    goal_transform = Transform()
    goal_map = core_to_map_points(np.asarray(goal, dtype=np.float64))
    goal_transform.translation.x, goal_transform.translation.y, goal_transform.translation.z = (float(v) for v in goal_map)
    goal_transform.rotation.w = 1.0
    msg.points = [MultiDOFJointTrajectoryPoint(transforms=[start_transform], velocities=[start_twist]),
                  MultiDOFJointTrajectoryPoint(transforms=[goal_transform], velocities=[Twist()])]
    return msg


def request_from_message(msg: MultiDOFJointTrajectory) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """/planner/request to (start state (12,), goal (3,)) [core frame].

    Raises:
        ValueError: not two points with a transform and a velocity each, or not finite.
    """
    if len(msg.points) != 2 or any(len(p.transforms) != 1 or len(p.velocities) != 1 for p in msg.points):
        raise ValueError("a plan request has two points (start state, goal) of one joint")
    state = _point_state(msg.points[0].transforms[0], msg.points[0].velocities[0])
    goal = msg.points[1].transforms[0].translation
    goal_core = map_to_core_points([goal.x, goal.y, goal.z])
    if not np.all(np.isfinite(goal_core)):
        raise ValueError("plan request goal must be finite")
    return state, goal_core


def path_message(states: ArrayLike, stamp: Time, stride: int = 4) -> Path:
    """``nav_msgs/Path`` of a plan's positions [map frame], every ``stride``-th step and the last."""
    states = np.asarray(states, dtype=np.float64)
    keep = list(range(0, len(states), max(int(stride), 1)))
    if keep and keep[-1] != len(states) - 1:
        keep.append(len(states) - 1)
    msg = Path()
    msg.header.stamp = stamp
    msg.header.frame_id = MAP_FRAME
    for position in core_to_map_points(states[keep, :3]) if keep else []:
        pose = PoseStamped()
        pose.header = msg.header
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in position)
        pose.pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def corridor_markers(centers: ArrayLike, radii: ArrayLike, stamp: Time) -> MarkerArray:
    """The sphere corridor (centres (S, 3) [m; core NED], radii (S,) [m]) as translucent spheres in ``map``.

    The first marker deletes the previous corridor (``DELETEALL``).
    """
    centers = core_to_map_points(np.asarray(centers, dtype=np.float64).reshape(-1, 3))
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    clear = Marker(action=Marker.DELETEALL)
    clear.header.frame_id = MAP_FRAME
    clear.header.stamp = stamp
    markers = [clear]
    for index, (center, radius) in enumerate(zip(centers, radii, strict=True)):
        marker = Marker(ns="corridor", id=index, type=Marker.SPHERE, action=Marker.ADD)
        marker.header.frame_id = MAP_FRAME
        marker.header.stamp = stamp
        marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = (float(v) for v in center)
        marker.pose.orientation.w = 1.0
        marker.scale.x = marker.scale.y = marker.scale.z = float(2.0 * radius)
        marker.color.r, marker.color.g, marker.color.b, marker.color.a = 0.2, 0.6, 1.0, 0.25
        markers.append(marker)
    return MarkerArray(markers=markers)
