"""Block: an enclosed cubic space with a solid cube suspended at its centre (paper Fig. 2a).

"The Block environment features a block obstacle with 14 meter side lengths suspended in the
center of an enclosed 30 x 30 x 30 cubic meter space." The free cube spans [0, size]^3 in the map
frame (z up), so its floor is at z = 0; a solid rock margin surrounds it inside the grid.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.voxels import VoxelGrid, map_frame_axes
from underground_ros.core.worlds.noise import sample_in_slabs

__all__ = ["BlockRecipe", "build"]


@dataclasses.dataclass(frozen=True)
class BlockRecipe:
    """How to build the block world (map frame, metres)."""

    size_m: float = 30.0
    """Edge of the enclosed free cube [m]; it spans [0, size_m] along x, y and z."""
    obstacle_m: float = 14.0
    """Edge of the solid cube suspended at the centre [m]."""
    margin_m: float = 1.0
    """Solid rock kept around the free cube inside the grid [m]."""

    def __post_init__(self) -> None:
        if not 0.0 < self.obstacle_m < self.size_m:
            raise InputError(f"block: need 0 < obstacle_m < size_m, got {self.obstacle_m} and {self.size_m}")
        if self.margin_m < 0.5:
            raise InputError("block: margin_m must be at least 0.5 m")


def build(recipe: BlockRecipe, resolution: float) -> VoxelGrid:
    """Voxelise the block world: free where a voxel centre lies in the cube but not the obstacle."""
    size = np.float32(recipe.size_m)
    lower = np.full(3, -recipe.margin_m)
    upper = np.full(3, recipe.size_m + recipe.margin_m)
    axes = map_frame_axes(lower, upper, resolution)
    low_face = np.float32(0.5 * (recipe.size_m - recipe.obstacle_m))
    high_face = np.float32(0.5 * (recipe.size_m + recipe.obstacle_m))

    def rock(x: NDArray[np.float32], y: NDArray[np.float32], z: NDArray[np.float32]) -> NDArray[np.bool_]:
        inside_room = (x > 0) & (x < size) & (y > 0) & (y < size) & (z > 0) & (z < size)
        inside_block = (
            (x > low_face)
            & (x < high_face)
            & (y > low_face)
            & (y < high_face)
            & (z > low_face)
            & (z < high_face)
        )
        return ~inside_room | inside_block

    occupied = sample_in_slabs(axes, rock)
    origin = np.array([axis[0] for axis in axes])
    return VoxelGrid.from_map_frame(occupied, origin, resolution)
