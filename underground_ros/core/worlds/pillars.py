"""Pillars: an enclosed cubic space with vertical cylindrical pillars (paper Fig. 2b).

"The Pillars environment features 23 cylindrical pillar obstacles (each 2 meters in diameter) in
an enclosed 30 x 30 x 30 cubic meter space." The free cube spans [0, size]^3 in the map frame
(z up); every pillar runs from floor to ceiling. Pillar centres are drawn from the seed by
rejection sampling with a minimum centre-to-centre spacing and a minimum distance from the
walls, so that every gap is wide enough to fly through.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.voxels import VoxelGrid, map_frame_axes
from underground_ros.core.worlds.noise import sample_in_slabs

__all__ = ["PillarsRecipe", "build", "pillar_centres"]


@dataclasses.dataclass(frozen=True)
class PillarsRecipe:
    """How to build the pillars world (map frame, metres)."""

    seed: int = 2
    """Seed of the pillar placement."""
    size_m: float = 30.0
    """Edge of the enclosed free cube [m]; it spans [0, size_m] along x, y and z."""
    count: int = 23
    """Number of pillars."""
    diameter_m: float = 2.0
    """Pillar diameter [m]."""
    min_spacing_m: float = 4.0
    """Minimum distance between pillar centres [m] (gap = spacing - diameter)."""
    wall_clearance_m: float = 3.0
    """Minimum distance from a pillar centre to a side wall [m]."""
    margin_m: float = 1.0
    """Solid rock kept around the free cube inside the grid [m]."""
    max_tries: int = 100_000
    """Rejection-sampling budget before the recipe is declared impossible."""

    def __post_init__(self) -> None:
        if self.count < 0 or self.diameter_m <= 0:
            raise InputError("pillars: need count >= 0 and diameter_m > 0")
        if self.min_spacing_m < self.diameter_m:
            raise InputError("pillars: min_spacing_m must be at least diameter_m (pillars may not overlap)")
        if not self.diameter_m / 2 <= self.wall_clearance_m < self.size_m / 2:
            raise InputError("pillars: wall_clearance_m must lie in [diameter_m / 2, size_m / 2)")
        if self.margin_m < 0.5:
            raise InputError("pillars: margin_m must be at least 0.5 m")


def pillar_centres(recipe: PillarsRecipe) -> NDArray[np.float64]:
    """Pillar centres (count, 2) (x, y) [m; map frame], drawn from the recipe's seed.

    Raises:
        InputError: the pillars do not fit with the requested spacing.
    """
    rng = np.random.default_rng(recipe.seed)
    low, high = recipe.wall_clearance_m, recipe.size_m - recipe.wall_clearance_m
    centres: list[NDArray[np.float64]] = []
    for _ in range(recipe.max_tries):
        if len(centres) == recipe.count:
            break
        candidate = rng.uniform(low, high, size=2)
        if all(np.hypot(*(candidate - other)) >= recipe.min_spacing_m for other in centres):
            centres.append(candidate)
    if len(centres) < recipe.count:
        raise InputError(
            f"pillars: only {len(centres)} of {recipe.count} pillars fit with spacing {recipe.min_spacing_m} m"
        )
    return np.asarray(centres, dtype=np.float64).reshape(-1, 2)


def build(recipe: PillarsRecipe, resolution: float) -> VoxelGrid:
    """Voxelise the pillars world: the free cube minus the floor-to-ceiling cylinders."""
    size = np.float32(recipe.size_m)
    lower = np.full(3, -recipe.margin_m)
    upper = np.full(3, recipe.size_m + recipe.margin_m)
    axes = map_frame_axes(lower, upper, resolution)
    radius = 0.5 * recipe.diameter_m
    x_axis = axes[0].astype(np.float32)[:, None]
    y_axis = axes[1].astype(np.float32)[None, :]
    in_pillar = np.zeros((len(axes[0]), len(axes[1])), dtype=np.bool_)
    for cx, cy in pillar_centres(recipe).astype(np.float32):
        in_pillar |= (x_axis - cx) ** 2 + (y_axis - cy) ** 2 < np.float32(radius * radius)
    in_pillar3 = in_pillar[:, :, None]

    def rock(x: NDArray[np.float32], y: NDArray[np.float32], z: NDArray[np.float32]) -> NDArray[np.bool_]:
        inside_room = (x > 0) & (x < size) & (y > 0) & (y < size) & (z > 0) & (z < size)
        return ~inside_room | in_pillar3

    occupied = sample_in_slabs(axes, rock)
    origin = np.array([axis[0] for axis in axes])
    return VoxelGrid.from_map_frame(occupied, origin, resolution)
