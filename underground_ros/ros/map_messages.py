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
    """x, y, z (N, 3) of a ``PointCloud2`` (also a rosbags message) with float32 x, y, z fields at
    any offsets, either byte order, other fields ignored; points with a non-finite coordinate
    (a sensor's "no return") are dropped.

    Raises:
        ValueError: no float32 x, y and z fields, or data shorter than the header says.
    """
    fields = {field.name: field for field in msg.fields}
    if any(name not in fields or int(fields[name].datatype) != PointField.FLOAT32 for name in _FIELDS):
        raise ValueError(f"cloud needs float32 fields x, y, z, got {[(f.name, int(f.datatype)) for f in msg.fields]}")
    step = int(msg.point_step)
    count = int(msg.width) * int(msg.height)
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    if step <= 0 or len(data) < count * step or any(int(fields[name].offset) + 4 > step for name in _FIELDS):
        raise ValueError(f"cloud data of {len(data)} bytes is short of {count} points of {step} bytes")
    rows = data[: count * step].reshape(count, step)
    dtype = ">f4" if msg.is_bigendian else "<f4"
    points = np.stack([np.ascontiguousarray(rows[:, int(fields[name].offset):int(fields[name].offset) + 4])
                       .view(dtype).reshape(count) for name in _FIELDS], axis=1).astype(np.float32)
    return points[np.all(np.isfinite(points), axis=1)]
