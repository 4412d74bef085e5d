"""A sampling controller's sampled rollouts as a ``visualization_msgs/MarkerArray`` (for viewers).

One ``LINE_LIST`` marker (namespace ``rollouts``, id 0, frame ``map``) holds every segment of n
rollouts of P positions; each vertex has its rollout's colour, from dim blue (no weight) to
orange (the largest weight of the n), so the samples that steer the vehicle stand out. The
marker lives ``lifetime_s``: the rollouts fade once the controller stops flying (the safety
controller took over).

rclpy converts a message's points one by one in Python: the 800 points of 16 rollouts of 50
steps took about 5 ms to build and 8 ms to serialise (measured on the 2-core machine). Here the
message is serialised once per shape with sentinel values, and each publication writes the
stamp, the points and the colours into a copy of those bytes with numpy (about 0.3 ms);
``Publisher.publish`` takes the bytes as they are.
"""

from __future__ import annotations

import struct

import numpy as np
from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import Point
from numpy.typing import ArrayLike
from rclpy.serialization import serialize_message
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from underground_ros.ros.conversions import MAP_FRAME

__all__ = ["RolloutMarkers", "rollout_colors"]

_STAMP = (0x5A17C0DE, 0x3C3C3C3C)
_POINT = (1.2345e300, -2.3456e300, 3.4567e300)
_COLOR = (0.123, 0.234, 0.345, 0.456)
_LOW = np.array([0.25, 0.45, 0.85, 0.25], dtype=np.float32)
"""RGBA of a rollout without weight."""
_HIGH = np.array([1.0, 0.55, 0.1, 0.95], dtype=np.float32)
"""RGBA of the rollout with the largest weight."""


def rollout_colors(weights: ArrayLike) -> np.ndarray:
    """RGBA (n, 4) float32 of rollouts with MPPI weights (n,): ``_LOW`` to ``_HIGH`` with w / max w."""
    weights = np.nan_to_num(np.asarray(weights, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    top = weights.max(initial=0.0)
    share = (weights / top if top > 0.0 else np.zeros_like(weights)).astype(np.float32)
    return _LOW + share[:, None] * (_HIGH - _LOW)


def _find(data: bytes, pattern: bytes, what: str) -> int:
    """Where the sentinel ``pattern`` sits in the template (exactly once)."""
    if data.count(pattern) != 1:  # pragma: no cover - a platform whose CDR is not little-endian
        raise RuntimeError(f"MarkerArray template: the {what} sentinel is not found exactly once")
    return data.find(pattern)


class RolloutMarkers:
    """Serialised MarkerArrays of ``rollouts`` rollouts of ``positions`` positions each.

    Args:
        rollouts: n, the rollouts per message.
        positions: P, the positions per rollout (H + 1 for a horizon of H steps; at least 2).
        width_m: line width [m].
        lifetime_s: how long a viewer keeps the marker [s].
    """

    def __init__(self, rollouts: int, positions: int, width_m: float = 0.02, lifetime_s: float = 1.0):
        if rollouts < 1 or positions < 2:
            raise ValueError(f"need at least one rollout of two positions, got {rollouts} x {positions}")
        self.shape = (int(rollouts), int(positions))
        self._vertices = 2 * rollouts * (positions - 1)
        marker = Marker()
        marker.header.frame_id = MAP_FRAME
        marker.header.stamp = Time(sec=_STAMP[0], nanosec=_STAMP[1])
        marker.ns = "rollouts"
        marker.id = 0
        marker.type = Marker.LINE_LIST
        marker.action = Marker.ADD
        marker.pose.orientation.w = 1.0
        marker.scale.x = float(width_m)
        marker.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
        seconds = int(lifetime_s)
        marker.lifetime = Duration(sec=seconds, nanosec=int(round((lifetime_s - seconds) * 1e9)))
        marker.points = [Point(x=_POINT[0], y=_POINT[1], z=_POINT[2])] * self._vertices
        marker.colors = [ColorRGBA(r=_COLOR[0], g=_COLOR[1], b=_COLOR[2], a=_COLOR[3])] * self._vertices
        self._template = serialize_message(MarkerArray(markers=[marker]))
        point = struct.pack("<3d", *_POINT)
        color = struct.pack("<4f", *_COLOR)
        self._stamp_at = _find(self._template, struct.pack("<iI", *_STAMP), "stamp")
        self._points_at = _find(self._template, point * self._vertices, "points")
        self._colors_at = _find(self._template, color * self._vertices, "colours")

    def serialize(self, positions: ArrayLike, weights: ArrayLike, stamp: Time) -> bytes:
        """The CDR bytes of the MarkerArray.

        Args:
            positions: (n, P, 3) [m; map frame]. A rollout with a non-finite position is drawn
                as a point at its start, without weight.
            weights: (n,) the rollouts' MPPI weights (colours).
            stamp: the header stamp (the step the rollouts start from).

        Raises:
            ValueError: ``positions`` is not of the shape this instance serialises.
        """
        positions = np.array(positions, dtype="<f8")
        weights = np.array(weights, dtype=np.float64).reshape(-1)
        if positions.shape != (*self.shape, 3) or weights.shape != (self.shape[0],):
            raise ValueError(f"expected positions {(*self.shape, 3)} and weights ({self.shape[0]},), "
                             f"got {positions.shape} and {weights.shape}")
        broken = ~np.isfinite(positions).all(axis=(1, 2))
        if broken.any():
            start = np.nan_to_num(positions[broken, :1])
            positions[broken] = start
            weights[broken] = 0.0
        segments = np.stack((positions[:, :-1], positions[:, 1:]), axis=2)  # (n, P - 1, 2, 3)
        colors = np.repeat(rollout_colors(weights), 2 * (self.shape[1] - 1), axis=0).astype("<f4")
        data = bytearray(self._template)
        struct.pack_into("<iI", data, self._stamp_at, int(stamp.sec), int(stamp.nanosec))
        data[self._points_at:self._points_at + 24 * self._vertices] = segments.tobytes()
        data[self._colors_at:self._colors_at + 16 * self._vertices] = colors.tobytes()
        return bytes(data)
