"""The obstacle surface as ``sensor_msgs/PointCloud2`` (/map/cloud, for viewers) and back.

The cloud holds the centres of the rock voxels that touch free space, in the ``map`` frame
(z up), as float32 x, y, z (point_step 12, little endian, dense), which RViz and Foxglove draw
as they are.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from numpy.typing import NDArray
from scipy import ndimage
from sensor_msgs.msg import PointCloud2, PointField

from underground_ros.core.mapping.frames import core_to_map_points
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.ros.conversions import MAP_FRAME

__all__ = ["surface_points", "points_to_cloud", "cloud_to_points"]

_FIELDS = ("x", "y", "z")
_POINT_STEP = 12


def surface_points(grid: VoxelGrid, stride: int = 1) -> NDArray[np.float32]:
    """Centres (N, 3) [m; map frame] of rock voxels with a free 6-neighbour.

    Args:
        grid: the occupancy [core NED].
        stride: keep every ``stride``-th point (1 keeps all), for lighter viewers.
    """
    occupied = grid.occupied
    interior = ndimage.binary_erosion(occupied, structure=ndimage.generate_binary_structure(3, 1),
                                      border_value=1)
    index = np.argwhere(occupied & ~interior)[:: max(int(stride), 1)]
    return core_to_map_points(grid.origin + index * grid.resolution).astype(np.float32)


def points_to_cloud(points: NDArray[np.floating], stamp: Time, frame_id: str = MAP_FRAME) -> PointCloud2:
    """Points (N, 3) [m] to an unordered, dense ``PointCloud2`` of float32 x, y, z."""
    xyz = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    msg = PointCloud2()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.height = 1
    msg.width = int(xyz.shape[0])
    msg.fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, name in enumerate(_FIELDS)]
    msg.is_bigendian = False
    msg.point_step = _POINT_STEP
    msg.row_step = _POINT_STEP * msg.width
    msg.is_dense = True
    msg.data = xyz.tobytes()
    return msg


def cloud_to_points(msg) -> NDArray[np.float32]:
    """x, y, z (N, 3) of a cloud written by :func:`points_to_cloud` (also a rosbags message).

    Raises:
        ValueError: the fields are not float32 x, y, z at offsets 0, 4, 8.
    """
    layout = [(field.name, int(field.offset), int(field.datatype)) for field in msg.fields[:3]]
    expected = [(name, 4 * i, PointField.FLOAT32) for i, name in enumerate(_FIELDS)]
    if layout != expected:
        raise ValueError(f"cloud fields must be float32 x, y, z at offsets 0, 4, 8, got {layout}")
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    step = int(msg.point_step)
    count = int(msg.width) * int(msg.height)
    rows = data[: count * step].reshape(count, step)
    return np.ascontiguousarray(rows[:, :12]).view("<f4").reshape(count, 3)
