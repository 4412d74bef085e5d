"""The one rotation between the core's NED world frame and the ROS ``map`` frame (ENU-like, z up).

The map frame is the core frame rotated by pi about x: a point (x, y, z) in the core is
(x, -y, -z) in ``map``, and the same rotation takes the body frame FRD to FLU. The rotation is
its own inverse. Mesh and point-cloud files, task files and everything a viewer shows are in the
map frame; the dynamics, planners and controllers work in the core frame. ``ros/conversions.py``
builds its message conversions on these functions.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["FLIP", "core_to_map_points", "map_to_core_points"]

FLIP = np.array([1.0, -1.0, -1.0])
"""Diagonal of the rotation by pi about x, which maps core <-> map coordinates."""


def core_to_map_points(points: ArrayLike) -> NDArray[np.float64]:
    """Positions [m; core NED] of shape (..., 3) to positions [m; map, z up], same shape."""
    return np.asarray(points, dtype=np.float64) * FLIP


def map_to_core_points(points: ArrayLike) -> NDArray[np.float64]:
    """Positions [m; map, z up] of shape (..., 3) to positions [m; core NED], same shape."""
    return np.asarray(points, dtype=np.float64) * FLIP
