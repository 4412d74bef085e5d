"""Axis-aligned voxel occupancy grid in the core (NED) frame.

Voxel (i, j, k) is the cube of edge ``resolution`` centred at ``origin + (i, j, k) * resolution``
[m; core NED]. Points outside the grid count as occupied (every world is enclosed).
World generators think in the map frame (z up: floors low, ceilings high); they build an
occupancy array over a map-frame grid and convert it once with :meth:`VoxelGrid.from_map_frame`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.frames import FLIP

__all__ = ["MAX_VOXELS", "VoxelGrid", "checked_resolution", "map_frame_axes"]

MAX_VOXELS = 400_000_000
"""Worlds and scans refuse grids larger than this (about 2 GB of float32 distances)."""


def checked_resolution(resolution: float) -> float:
    """A voxel edge [m] as a float.

    Raises:
        InputError: not a number, not finite, or not positive.
    """
    try:
        resolution = float(resolution)
    except (TypeError, ValueError):
        raise InputError(f"resolution must be a number of metres, got {resolution!r}") from None
    if not math.isfinite(resolution) or resolution <= 0:
        raise InputError(f"resolution must be a positive number of metres, got {resolution}")
    return resolution


def map_frame_axes(
    lower_m: ArrayLike, upper_m: ArrayLike, resolution: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Voxel-centre coordinates along x, y, z [m; map frame] covering the box [lower, upper].

    The first centre sits half a voxel inside ``lower``; the count per axis is
    ``ceil((upper - lower) / resolution)``, so the grid covers the box (rounded up).
    """
    lower = np.asarray(lower_m, dtype=np.float64)
    upper = np.asarray(upper_m, dtype=np.float64)
    counts = np.maximum(np.ceil((upper - lower) / resolution - 1e-9).astype(int), 1)
    axes = tuple(lower[a] + (np.arange(counts[a]) + 0.5) * resolution for a in range(3))
    return axes  # type: ignore[return-value]


@dataclasses.dataclass(frozen=True, eq=False)
class VoxelGrid:
    """Boolean occupancy on a regular grid [core NED frame].

    Attributes:
        occupied: (nx, ny, nz) bool, True where rock.
        origin: (3,) centre of voxel (0, 0, 0) [m; core NED].
        resolution: voxel edge [m].
    """

    occupied: NDArray[np.bool_]
    origin: NDArray[np.float64]
    resolution: float

    def __post_init__(self) -> None:
        if self.occupied.ndim != 3 or self.occupied.dtype != np.bool_:
            raise ValueError("occupied must be a 3-D bool array")
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=np.float64).reshape(3))
        object.__setattr__(self, "resolution", float(self.resolution))

    @classmethod
    def from_map_frame(
        cls, occupied_map: NDArray[np.bool_], origin_map: ArrayLike, resolution: float
    ) -> VoxelGrid:
        """Convert occupancy indexed along map-frame axes (z up) into the core frame.

        Args:
            occupied_map: (nx, ny, nz) bool, index (i, j, k) at ``origin_map + (i, j, k) * res``
                [m; map frame].
            origin_map: (3,) centre of voxel (0, 0, 0) [m; map frame].
            resolution: voxel edge [m].
        """
        origin_map = np.asarray(origin_map, dtype=np.float64)
        far_corner_map = origin_map + (np.array(occupied_map.shape) - 1) * resolution
        # Core y and z run against map y and z, so the core grid starts at the map's far corner.
        origin_core = np.where(FLIP > 0, origin_map, -far_corner_map)
        occupied = np.ascontiguousarray(occupied_map[:, ::-1, ::-1])
        return cls(occupied=occupied, origin=origin_core, resolution=resolution)

    def to_map_frame(self) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
        """The inverse of :meth:`from_map_frame`: (occupied_map, origin_map)."""
        far_corner = self.origin + (np.array(self.shape) - 1) * self.resolution
        origin_map = np.where(FLIP > 0, self.origin, -far_corner)
        return self.occupied[:, ::-1, ::-1], origin_map

    @property
    def shape(self) -> tuple[int, int, int]:
        """Voxel counts (nx, ny, nz)."""
        return tuple(int(n) for n in self.occupied.shape)  # type: ignore[return-value]

    @property
    def lower(self) -> NDArray[np.float64]:
        """Lower corner of the grid's box [m; core NED]."""
        return self.origin - 0.5 * self.resolution

    @property
    def upper(self) -> NDArray[np.float64]:
        """Upper corner of the grid's box [m; core NED]."""
        return self.origin + (np.array(self.shape) - 0.5) * self.resolution

    @property
    def free_volume_m3(self) -> float:
        """Volume of free voxels [m^3]."""
        return float((~self.occupied).sum()) * self.resolution**3

    def free_extents_m(self) -> NDArray[np.float64]:
        """Edge lengths [x, y, z] of the bounding box of free voxels [m] (zeros if none)."""
        free_any = [np.flatnonzero((~self.occupied).any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
        if any(len(indices) == 0 for indices in free_any):
            return np.zeros(3)
        return np.array([(idx[-1] - idx[0] + 1) * self.resolution for idx in free_any])

    def index_of(self, points: ArrayLike) -> NDArray[np.int64]:
        """Nearest voxel index (..., 3) of positions (..., 3) [m; core NED]; may lie outside."""
        points = np.asarray(points, dtype=np.float64)
        return np.floor((points - self.lower) / self.resolution).astype(np.int64)

    def center_of(self, indices: ArrayLike) -> NDArray[np.float64]:
        """Centres (..., 3) [m; core NED] of voxel indices (..., 3)."""
        return self.origin + np.asarray(indices, dtype=np.float64) * self.resolution

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Whether positions (..., 3) [m; core NED] lie inside the grid's box."""
        points = np.asarray(points, dtype=np.float64)
        return np.all((points >= self.lower) & (points < self.upper), axis=-1)

    def is_occupied(self, points: ArrayLike) -> NDArray[np.bool_]:
        """Occupancy of the voxels holding positions (..., 3); outside the grid is occupied."""
        indices = self.index_of(points)
        inside = np.all((indices >= 0) & (indices < np.array(self.shape)), axis=-1)
        clipped = np.clip(indices, 0, np.array(self.shape) - 1)
        hit = self.occupied[clipped[..., 0], clipped[..., 1], clipped[..., 2]]
        return np.where(inside, hit, True)
