"""Message <-> numpy conversions; the one module that knows both the core and the ROS frames.

Frames (docs/DESIGN.md, "Frames and units"):

* The core works in NED: world ``x`` north, ``y`` east, ``z`` down; the body frame is FRD
  (forward, right, down). The core state is ``[x, y, z, r_z, r_y, r_x, vx, vy, vz, w_x, w_y, w_z]``:
  position and velocity [m, m/s; world NED], Z-Y-X Euler angles (yaw ``r_z``, pitch ``r_y``,
  roll ``r_x``) [rad] of body FRD with respect to NED, i.e.
  ``R_ned_frd = Rz(r_z) @ Ry(r_y) @ Rx(r_x)``, and body rates [rad/s; body FRD].
* ROS follows REP-103/REP-105: frame ``map`` has z up and the odometry child frame
  ``base_link`` is FLU. The map frame is the core frame rotated by pi about x, and the same
  rotation ``F = diag(1, -1, -1)`` takes FRD to FLU, so ``p_map = F p_ned`` and
  ``R_map_flu = F R_ned_frd F``.
* ``nav_msgs/Odometry`` carries the pose in ``header.frame_id`` (``map``) and the twist in
  ``child_frame_id`` (``base_link``, FLU), as REP-105 and the message definition say: the linear
  velocity is ``v_flu = R_map_flu^T v_map = F R_ned_frd^T v_ned`` and the angular velocity is
  ``w_flu = F w_frd``.

Nothing here starts rclpy: messages are plain Python objects, and every function is tested
without a ROS context.
"""

from __future__ import annotations

import array
import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, TransformStamped
from nav_msgs.msg import Odometry
from numpy.typing import ArrayLike, NDArray
from sensor_msgs.msg import JointState
from underground_ros_interfaces.msg import FlightStatus
from underground_ros_interfaces.msg import SignedDistanceField as SdfMessage

from underground_ros.core.mapping.frames import FLIP, core_to_map_points, map_to_core_points
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.vehicle.dynamics import euler_zyx_to_matrix

__all__ = [
    "stamp_ns",
    "ns_to_stamp",
    "ns_to_seconds",
    "seconds_to_ns",
    "MAP_FRAME",
    "BODY_FRAME",
    "ROTOR_NAMES",
    "ODOM_FRAME",
    "SDF_ORIGIN_DECIMALS",
    "euler_zyx_to_matrix",
    "matrix_to_euler_zyx",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "state_to_odometry",
    "odometry_to_state",
    "pose_twist_to_state",
    "pose_twist_to_states",
    "controls_to_joint_state",
    "joint_state_to_controls",
    "pose_to_goal",
    "goal_to_pose",
    "sdf_to_message",
    "message_to_sdf",
    "state_to_transform",
    "identity_transform",
    "stamp_to_seconds",
    "seconds_to_stamp",
    "flight_status_message",
    "flight_status_values",
]

MAP_FRAME = "map"
"""World frame of every ROS message (z up)."""
BODY_FRAME = "base_link"
"""Odometry child frame (FLU)."""
ODOM_FRAME = "odom"
"""REP-105's odometry frame: ``/tf`` has ``map -> odom`` (static identity) and ``odom -> base_link``."""
ROTOR_NAMES = ("rotor_1", "rotor_2", "rotor_3", "rotor_4")
"""Joint names of ``sensor_msgs/JointState`` commands, in the core's control order."""
_F = np.diag(FLIP)
_NANOSECONDS = 1_000_000_000
_GIMBAL_EPS = 1e-12


# ---------------------------------------------------------------------------------------------
# rotations


def matrix_to_euler_zyx(rotation: ArrayLike) -> tuple[float, float, float]:
    """Z-Y-X Euler angles ``(yaw, pitch, roll)`` [rad] of a (3, 3) rotation matrix.

    Inverse of :func:`euler_zyx_to_matrix` with yaw, roll in (-pi, pi] and pitch in
    [-pi/2, pi/2]. At gimbal lock (|pitch| = pi/2, where only yaw - roll or yaw + roll is
    defined) roll is set to 0 and the whole heading goes into yaw.
    """
    r = np.asarray(rotation, dtype=np.float64)
    horizontal = math.hypot(r[0, 0], r[1, 0])
    pitch = math.atan2(-r[2, 0], horizontal)
    if horizontal > _GIMBAL_EPS:
        yaw = math.atan2(r[1, 0], r[0, 0])
        roll = math.atan2(r[2, 1], r[2, 2])
    else:
        yaw = math.atan2(-r[0, 1], r[1, 1])
        roll = 0.0
    return yaw, pitch, roll


def matrix_to_quaternion(rotation: ArrayLike) -> NDArray[np.float64]:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of a (3, 3) rotation matrix (Shepperd)."""
    r = np.asarray(rotation, dtype=np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = np.array([(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s])
    elif r[0, 0] >= r[1, 1] and r[0, 0] >= r[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + r[0, 0] - r[1, 1] - r[2, 2], 0.0))
        q = np.array([0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s])
    elif r[1, 1] >= r[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 - r[0, 0] + r[1, 1] - r[2, 2], 0.0))
        q = np.array([(r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s])
    else:
        s = 2.0 * math.sqrt(max(1.0 - r[0, 0] - r[1, 1] + r[2, 2], 0.0))
        q = np.array([(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0.0 else q


def quaternion_to_matrix(quaternion: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix (3, 3) of a quaternion ``(x, y, z, w)``; it is normalised first.

    Raises:
        ValueError: the quaternion is not finite or has (near) zero norm.
    """
    q = np.asarray(quaternion, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.all(np.isfinite(q)) or norm < 1e-9:
        raise ValueError(f"orientation quaternion must be finite and non-zero, got {q.tolist()}")
    x, y, z, w = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


# ---------------------------------------------------------------------------------------------
# time


def stamp_ns(stamp: Time) -> int:
    """A ``builtin_interfaces/Time`` as integer nanoseconds (exact; the graph's step key)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(nanoseconds: int) -> Time:
    """Integer nanoseconds to ``builtin_interfaces/Time`` (exact)."""
    sec, nanosec = divmod(int(nanoseconds), _NANOSECONDS)
    return Time(sec=sec, nanosec=nanosec)


def ns_to_seconds(nanoseconds):
    """Nanoseconds (an int, or an integer array) to seconds [s] (float, or a float array)."""
    return nanoseconds * 1e-9


def seconds_to_ns(seconds: float) -> int:
    """Seconds [s] to integer nanoseconds, rounded to the nearest (a step of dt = 0.025 s is 25 000 000 ns)."""
    return int(round(seconds * 1e9))


def stamp_to_seconds(stamp: Time) -> float:
    """``builtin_interfaces/Time`` to seconds [s] (float)."""
    return stamp.sec + stamp.nanosec * 1e-9


def seconds_to_stamp(seconds: float) -> Time:
    """Seconds [s] to ``builtin_interfaces/Time``, rounded to the nearest nanosecond.

    Negative times are represented as in ROS (negative ``sec``, ``nanosec`` in [0, 1e9)).

    Raises:
        ValueError: ``seconds`` is not finite.
    """
    if not math.isfinite(seconds):
        raise ValueError(f"time must be finite, got {seconds}")
    sec, nanosec = divmod(int(round(seconds * _NANOSECONDS)), _NANOSECONDS)
    return Time(sec=sec, nanosec=nanosec)


def _finite_vector(values: ArrayLike, size: int, what: str) -> NDArray[np.float64]:
    vector = np.asarray(values, dtype=np.float64)
    if vector.shape != (size,):
        raise ValueError(f"{what} must have shape ({size},), got {vector.shape}")
    if not np.all(np.isfinite(vector)):
        raise ValueError(f"{what} must be finite, got {vector.tolist()}")
    return vector


# ---------------------------------------------------------------------------------------------
# odometry


def state_to_odometry(
    state: ArrayLike, stamp: Time, frame_id: str = MAP_FRAME, child_frame_id: str = BODY_FRAME
) -> Odometry:
    """Core state (12,) [core NED / FRD] to ``nav_msgs/Odometry`` [map / base_link FLU].

    * ``pose.pose.position = F p_ned`` [m; map, z up];
    * ``pose.pose.orientation`` = quaternion of ``R_map_flu = F R_ned_frd F``;
    * ``twist.twist.linear = F R_ned_frd^T v_ned`` [m/s; base_link FLU];
    * ``twist.twist.angular = F w_frd`` [rad/s; base_link FLU].

    Covariances are left at zero (the simulator's state is exact).

    Raises:
        ValueError: ``state`` is not 12 finite numbers.
    """
    s = _finite_vector(state, 12, "state")
    rotation_ned_frd = euler_zyx_to_matrix(s[3], s[4], s[5])
    position = core_to_map_points(s[0:3])
    quaternion = matrix_to_quaternion(_F @ rotation_ned_frd @ _F)
    linear = FLIP * (rotation_ned_frd.T @ s[6:9])
    angular = FLIP * s[9:12]

    msg = Odometry()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = (
        float(v) for v in quaternion
    )
    twist = msg.twist.twist
    twist.linear.x, twist.linear.y, twist.linear.z = (float(v) for v in linear)
    twist.angular.x, twist.angular.y, twist.angular.z = (float(v) for v in angular)
    return msg


def odometry_to_state(msg: Odometry) -> NDArray[np.float64]:
    """``nav_msgs/Odometry`` [map / base_link FLU] to the core state (12,) [core NED / FRD].

    Exact inverse of :func:`state_to_odometry` (up to the Euler angles' own ambiguity at
    gimbal lock, see :func:`matrix_to_euler_zyx`). The quaternion is normalised. Frame ids are
    not checked here.

    Raises:
        ValueError: a field is not finite or the quaternion is zero.
    """
    pose, twist = msg.pose.pose, msg.twist.twist
    orientation = pose.orientation
    return pose_twist_to_state((pose.position.x, pose.position.y, pose.position.z),
                               (orientation.x, orientation.y, orientation.z, orientation.w),
                               (twist.linear.x, twist.linear.y, twist.linear.z),
                               (twist.angular.x, twist.angular.y, twist.angular.z))


def pose_twist_to_state(position: ArrayLike, quaternion: ArrayLike, linear: ArrayLike,
                        angular: ArrayLike) -> NDArray[np.float64]:
    """The core state (12,) of one pose and twist; see :func:`pose_twist_to_states`.

    Raises:
        ValueError: a value is not finite or the quaternion is zero.
    """
    shapes = {"position": 3, "quaternion": 4, "linear velocity": 3, "angular velocity": 3}
    vectors = [_finite_vector(value, size, what)[None, :]
               for value, (what, size) in zip((position, quaternion, linear, angular), shapes.items(), strict=True)]
    return pose_twist_to_states(*vectors)[0]


def pose_twist_to_states(positions: NDArray[np.float64], quaternions: NDArray[np.float64], linear: NDArray[np.float64],
                         angular: NDArray[np.float64]) -> NDArray[np.float64]:
    """Core states (N, 12) [core NED / FRD] of poses in ``map`` and twists in base_link (FLU), as in odometry.

    The inverse of :func:`state_to_odometry`, vectorised (a plan's 200 points at once).

    Args:
        positions: (N, 3) [m; map, z up].
        quaternions: (N, 4) orientations of base_link in ``map``, (x, y, z, w); normalised here.
        linear: (N, 3) velocities [m/s; base_link FLU].
        angular: (N, 3) body rates [rad/s; base_link FLU].

    Raises:
        ValueError: a value is not finite or a quaternion is (near) zero.
    """
    for values, what in ((positions, "position"), (linear, "linear velocity"), (angular, "angular velocity")):
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{what} must be finite")
    q = np.asarray(quaternions, dtype=np.float64)
    norms = np.linalg.norm(q, axis=1)
    if not np.all(np.isfinite(q)) or np.any(norms < 1e-9):
        raise ValueError("orientation quaternion must be finite and non-zero")
    x, y, z, w = (q / norms[:, None]).T
    # R_ned_frd = F R_map_flu F with F = diag(1, -1, -1): entry (i, j) of R_map_flu times F_i F_j.
    r00, r01, r02 = 1 - 2 * (y * y + z * z), -(2 * (x * y - z * w)), -(2 * (x * z + y * w))
    r10, r11, r12 = -(2 * (x * y + z * w)), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    r20, r21, r22 = -(2 * (x * z - y * w)), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    horizontal = np.hypot(r00, r10)
    upright = horizontal > _GIMBAL_EPS  # else gimbal lock: roll 0, the whole heading in yaw
    states = np.empty((q.shape[0], 12))
    states[:, 0:3] = map_to_core_points(positions)
    states[:, 3] = np.where(upright, np.arctan2(r10, r00), np.arctan2(-r01, r11))
    states[:, 4] = np.arctan2(-r20, horizontal)
    states[:, 5] = np.where(upright, np.arctan2(r21, r22), 0.0)
    vx, vy, vz = (FLIP * np.asarray(linear, dtype=np.float64)).T
    states[:, 6] = r00 * vx + r01 * vy + r02 * vz
    states[:, 7] = r10 * vx + r11 * vy + r12 * vz
    states[:, 8] = r20 * vx + r21 * vy + r22 * vz
    states[:, 9:12] = FLIP * np.asarray(angular, dtype=np.float64)
    return states


# ---------------------------------------------------------------------------------------------
# rotor commands


def controls_to_joint_state(controls: ArrayLike, stamp: Time) -> JointState:
    """Rotor commands u (4,) [-] to ``sensor_msgs/JointState``: names rotor_1..4, velocity = u.

    ``position`` and ``effort`` stay empty. ``stamp`` should be that of the odometry the
    command answers (lock-step mode).

    Raises:
        ValueError: ``controls`` is not 4 finite numbers.
    """
    u = _finite_vector(controls, 4, "rotor commands")
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(ROTOR_NAMES)
    msg.velocity = [float(v) for v in u]
    return msg


def joint_state_to_controls(msg: JointState) -> NDArray[np.float64]:
    """``sensor_msgs/JointState`` to rotor commands u (4,) [-] in rotor_1..4 order.

    The joints may come in any order; they are sorted by name. Range limits are not applied
    here: the simulator clamps commands to [u_min, u_max] before it applies them (the model
    itself does not).

    Raises:
        ValueError: the names are not exactly rotor_1..rotor_4, the velocity count differs,
            or a value is not finite.
    """
    names = list(msg.name)
    if sorted(names) != list(ROTOR_NAMES):
        raise ValueError(f"rotor command joint names must be {', '.join(ROTOR_NAMES)}, got {names}")
    velocity = np.asarray(msg.velocity, dtype=np.float64)
    if velocity.shape != (len(names),):
        raise ValueError(f"rotor command needs {len(names)} velocities (one per name), got {velocity.size}")
    if not np.all(np.isfinite(velocity)):
        raise ValueError(f"rotor commands must be finite, got {velocity.tolist()}")
    order = [names.index(name) for name in ROTOR_NAMES]
    return velocity[order]


# ---------------------------------------------------------------------------------------------
# goals


QUATERNION_NORM_TOLERANCE = 1e-3
"""How far from 1 a goal orientation's norm may be (float32 round trips stay far inside it)."""


def pose_to_goal(msg: PoseStamped) -> NDArray[np.float64]:
    """``geometry_msgs/PoseStamped`` in frame ``map`` to a goal position (3,) [m; core NED].

    Goals are positions: the orientation is not flown, but it must be a unit quaternion (norm
    within ``QUATERNION_NORM_TOLERANCE`` of 1), so a malformed pose is refused, not half used.

    Raises:
        ValueError: ``header.frame_id`` is not ``map``, the position is not finite, or the
            orientation is not a finite unit quaternion.
    """
    frame = msg.header.frame_id
    if frame != MAP_FRAME:
        raise ValueError(f"goal pose must be in frame '{MAP_FRAME}', got '{frame}'")
    position = msg.pose.position
    goal = map_to_core_points(_finite_vector((position.x, position.y, position.z), 3, "goal position"))
    q = msg.pose.orientation
    norm = float(np.linalg.norm(_finite_vector((q.x, q.y, q.z, q.w), 4, "goal orientation")))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise ValueError(f"goal orientation is not a unit quaternion (norm {norm:.4g})")
    return goal


def goal_to_pose(goal: ArrayLike, stamp: Time) -> PoseStamped:
    """Goal position (3,) [m; core NED] to ``geometry_msgs/PoseStamped`` [map], identity orientation.

    Raises:
        ValueError: ``goal`` is not 3 finite numbers.
    """
    position = core_to_map_points(_finite_vector(goal, 3, "goal position"))
    msg = PoseStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = MAP_FRAME
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in position)
    msg.pose.orientation.w = 1.0
    return msg


# ---------------------------------------------------------------------------------------------
# signed distance field


SDF_ORIGIN_DECIMALS = 9
"""The core origin read back from ``/map/sdf`` is rounded to 1 nm: the map-frame origin is the
core one shifted by ``(n - 1) * resolution`` along the flipped axes, and the rounding undoes
that float64 arithmetic, so a world's decimal origin (-63.6) comes back exactly."""


def sdf_to_message(field: SignedDistanceField, stamp: Time | None = None) -> SdfMessage:
    """Signed distance field [core NED] to the ``/map/sdf`` message [map, z up].

    The message (``underground_ros_interfaces/msg/SignedDistanceField``) holds the grid in the
    map frame: the core grid's y and z axes are reversed (``p_map = F p_ned``), ``origin`` is
    the centre of the map grid's voxel (0, 0, 0), ``data`` runs with x fastest
    (``data[i + size_x * (j + size_y * k)]``).

    The data is handed to the message as an ``array.array('f')``, which the generated setter
    stores without per-element checks: for the chamber at 0.2 m (5.5 M floats) about 12 ms
    against 0.3-0.4 s for a numpy array or a list.
    """
    values = np.asarray(field.values, dtype=np.float32)
    if values.ndim != 3:
        raise ValueError(f"SDF values must be 3-D, got shape {values.shape}")
    nx, ny, nz = (int(n) for n in values.shape)
    resolution = float(field.resolution)
    origin = np.asarray(field.origin, dtype=np.float64)
    # The map-frame voxel (i, j, k) is the core voxel (i, ny-1-j, nz-1-k); x fastest is Fortran order.
    in_map = values[:, ::-1, ::-1]
    data = array.array("f")
    data.frombytes(np.asarray(in_map, order="F").tobytes(order="F"))

    msg = SdfMessage()
    msg.header.frame_id = MAP_FRAME
    if stamp is not None:
        msg.header.stamp = stamp
    corner = origin + np.array([0.0, ny - 1, nz - 1]) * resolution
    msg.origin.x, msg.origin.y, msg.origin.z = (float(v) for v in (origin[0], -corner[1], -corner[2]))
    msg.resolution = resolution
    msg.size_x, msg.size_y, msg.size_z = nx, ny, nz
    msg.data = data
    return msg


def message_to_sdf(msg: SdfMessage) -> SignedDistanceField:
    """The ``/map/sdf`` message [map] back to a :class:`SignedDistanceField` [core NED].

    Inverse of :func:`sdf_to_message` (the origin to :data:`SDF_ORIGIN_DECIMALS`); the values
    are copied out of the message.

    Raises:
        ValueError: not in frame ``map``, an empty size, a data length that is not
            ``size_x * size_y * size_z``, or an invalid origin or resolution.
    """
    if msg.header.frame_id != MAP_FRAME:
        raise ValueError(f"SDF message must be in frame '{MAP_FRAME}', got '{msg.header.frame_id}'")
    shape = (int(msg.size_x), int(msg.size_y), int(msg.size_z))
    if min(shape) < 1:
        raise ValueError(f"SDF message has an empty dimension: {shape}")
    nx, ny, nz = shape
    data = (
        np.frombuffer(msg.data, dtype=np.float32)
        if isinstance(msg.data, array.array)
        else np.asarray(msg.data, dtype=np.float32)
    )
    if data.size != nx * ny * nz:
        raise ValueError(f"SDF message holds {data.size} floats, expected {nx * ny * nz} for shape {shape}")
    resolution = float(msg.resolution)
    origin_map = np.array([msg.origin.x, msg.origin.y, msg.origin.z], dtype=np.float64)
    if not np.all(np.isfinite(origin_map)) or not (math.isfinite(resolution) and resolution > 0.0):
        raise ValueError(f"SDF message origin {origin_map.tolist()} / resolution {resolution} are invalid")
    corner = np.array([origin_map[0], -origin_map[1], -origin_map[2]])
    origin = np.round(corner - np.array([0.0, ny - 1, nz - 1]) * resolution, SDF_ORIGIN_DECIMALS) + 0.0
    in_map = data.reshape(shape, order="F")
    values = np.ascontiguousarray(in_map[:, ::-1, ::-1])
    return SignedDistanceField(values=values, origin=origin, resolution=resolution)


def state_to_transform(state: ArrayLike, stamp: Time, parent: str = ODOM_FRAME,
                       child: str = BODY_FRAME) -> TransformStamped:
    """The vehicle's pose as the ``odom -> base_link`` transform (REP-105) of ``/tf``.

    The translation and rotation are the pose of :func:`state_to_odometry` (the simulator's
    ``map -> odom`` is the identity, so ``odom`` and ``map`` coincide).

    Raises:
        ValueError: ``state`` is not 12 finite numbers.
    """
    pose = state_to_odometry(state, stamp).pose.pose
    msg = TransformStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = parent
    msg.child_frame_id = child
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = (
        pose.position.x, pose.position.y, pose.position.z)
    msg.transform.rotation = pose.orientation
    return msg


def identity_transform(stamp: Time, parent: str = MAP_FRAME, child: str = ODOM_FRAME) -> TransformStamped:
    """The identity transform ``parent -> child`` (the static ``map -> odom`` of ``/tf_static``)."""
    msg = TransformStamped()
    msg.header.stamp = stamp
    msg.header.frame_id = parent
    msg.child_frame_id = child
    msg.transform.rotation.w = 1.0
    return msg


_STATUS_FLOATS = ("duration_s", "mean_speed", "path_length_m", "mean_thrust_n", "command_timeout_s")
_STATUS_COUNTS = ("steps", "stale_steps", "failsafe_steps", "foreign_commands")


def flight_status_message(state: str, values: dict[str, object], stamp: Time) -> FlightStatus:
    """The ``/task/status`` message of a flight's ``state`` and its values.

    Args:
        state: idle, flying, an outcome (succeeded, collided, timed_out, preempted, canceled) or rejected.
        values: ``flight``; ``goal`` (3,) [m; map] or None; ``goal_stamp_ns`` (the goal message's
            stamp; for ``rejected`` the rejected goal's); ``reason``; at a flight's end its figures
            (``flight_figures`` and the simulator's counts). Missing figures are 0, a missing
            ``t_done_s`` NaN.
        stamp: sim time of the step.
    """
    msg = FlightStatus(state=str(state), reason=str(values.get("reason") or ""), flight=int(values.get("flight") or 0))
    msg.header.stamp = stamp
    msg.header.frame_id = MAP_FRAME
    goal = values.get("goal")
    if goal is not None:
        msg.has_goal = True
        msg.goal.x, msg.goal.y, msg.goal.z = (float(v) for v in goal)  # type: ignore[union-attr]
    msg.goal_stamp = ns_to_stamp(int(values.get("goal_stamp_ns") or 0))
    for key in _STATUS_FLOATS:
        setattr(msg, key, float(values.get(key) or 0.0))
    t_done = values.get("t_done_s")
    msg.t_done_s = math.nan if t_done is None else float(t_done)
    for key in _STATUS_COUNTS:
        setattr(msg, key, int(values.get(key) or 0))
    return msg


def flight_status_values(msg) -> dict[str, object]:
    """The values of a ``/task/status`` message (rclpy's or a bag reader's), JSON-ready.

    Returns:
        flight, goal ([x, y, z] [m; map] or None), goal_stamp_ns, t_s (its stamp [s, sim]),
        reason (when there is one) and, for a state that ends a flight, success, collision,
        t_done_s (None unless it succeeded) and the figures of :func:`flight_status_message`.
    """
    from underground_ros.core.evaluation.episode import Outcome

    values: dict[str, object] = {
        "flight": int(msg.flight),
        "goal": [float(msg.goal.x), float(msg.goal.y), float(msg.goal.z)] if msg.has_goal else None,
        "goal_stamp_ns": stamp_ns(msg.goal_stamp),
        "t_s": round(stamp_to_seconds(msg.header.stamp), 4),
    }
    if msg.reason:
        values["reason"] = str(msg.reason)
    if Outcome.ends_flight(msg.state):
        t_done = float(msg.t_done_s)
        values.update(success=msg.state == Outcome.SUCCEEDED, collision=msg.state == Outcome.COLLIDED,
                      t_done_s=None if math.isnan(t_done) else t_done)
        values.update({key: float(getattr(msg, key)) for key in _STATUS_FLOATS})
        values.update({key: int(getattr(msg, key)) for key in _STATUS_COUNTS})
    return values
