"""Euclidean signed distance field over a voxel grid, with trilinear queries in numpy and compiled code.

Sign convention: positive in free space, negative inside rock, zero on the surface, which is
taken to lie half a voxel from the centre of each boundary voxel. Distances are metres in the
core (NED) frame. Points outside the grid are treated as rock: the field there is the value at
the nearest grid point minus the distance to the grid, so it keeps falling away from the map.
The same field as a torch tensor is :class:`underground_ros.core.mapping.sdf_torch.TorchSdf` (this
module does not import torch).
"""

from __future__ import annotations

import dataclasses
import math
import os

import edt
import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.mapping.voxels import VoxelGrid

__all__ = ["SignedDistanceField", "signed_distance_transform", "patch_offsets", "distance_at"]


def signed_distance_transform(occupied: NDArray[np.bool_], resolution: float) -> NDArray[np.float32]:
    """Signed distance [m] of every voxel centre to the rock surface.

    Args:
        occupied: (nx, ny, nz) bool, True where rock. Outside the array counts as rock.
        resolution: voxel edge [m].

    Returns:
        (nx, ny, nz) float32: distance to the nearest rock voxel centre minus half a voxel in
        free space (positive), minus the distance to the nearest free voxel centre plus half a
        voxel inside rock (negative).
    """
    threads = max(os.cpu_count() or 1, 1)
    spacing = (resolution, resolution, resolution)
    half = np.float32(0.5 * resolution)
    border_is_rock = all(
        face.all()
        for face in (occupied[0], occupied[-1], occupied[:, 0], occupied[:, -1], occupied[:, :, 0], occupied[:, :, -1])
    )
    if border_is_rock:
        # One multi-label pass (labels 1 = free, 2 = rock) gives every voxel its distance to the
        # other label: the free side's distance to rock and the rock side's distance to free
        # space at once. Exact here because the array's border is rock (every world is enclosed).
        labels = np.ascontiguousarray(occupied, dtype=np.uint8)
        labels += 1
        distance = edt.edt(labels, anisotropy=spacing, black_border=False, parallel=threads)
    else:
        # black_border=True: the outside of the array is rock, so free space next to the border
        # measures its distance to the border too.
        free = np.ascontiguousarray(~occupied, dtype=np.uint8)
        distance = edt.edt(free, anisotropy=spacing, black_border=True, parallel=threads)
        inside = edt.edt(np.ascontiguousarray(occupied, dtype=np.uint8), anisotropy=spacing, black_border=False,
                         parallel=threads)
        distance[occupied] = inside[occupied]
    distance = distance.astype(np.float32, copy=False)
    distance -= half
    np.negative(distance, out=distance, where=occupied)
    return distance


def patch_offsets(size_m: float, points_per_axis: int) -> NDArray[np.float64]:
    """Offsets (n, n, n, 3) [m] of a cubic patch's sample points about its centre.

    The n points per axis are the centres of n equal cells spanning ``size_m``.
    """
    cell = size_m / points_per_axis
    axis = (np.arange(points_per_axis) + 0.5) * cell - 0.5 * size_m
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1)
    return grid


@numba.njit(cache=True, inline="always")
def _cell_along(value: float, low: float, count: int, inverse_resolution: float) -> tuple[int, float, float]:  # pragma: no cover - compiled
    """Cell index, fraction in the cell and distance outside the grid [m] of one coordinate."""
    high = low + (count - 1) / inverse_resolution
    clamped = min(max(value, low), high)
    coordinate = (clamped - low) * inverse_resolution
    cell = min(max(int(math.floor(coordinate)), 0), max(count - 2, 0))
    return cell, coordinate - cell, value - clamped


@numba.njit(cache=True, inline="always")
def trilinear_at(values: NDArray[np.float32], origin: NDArray[np.float64], inverse_resolution: float,
                 x: float, y: float, z: float) -> tuple[float, float]:  # pragma: no cover - compiled
    """Trilinear value of a node grid at (x, y, z) [m] clamped to the grid's box, and the distance outside it [m].

    ``values`` (nx, ny, nz), ``origin`` (3,) the position of node (0, 0, 0). The point must be finite.
    """
    nx, ny, nz = values.shape
    i0, fx, ex = _cell_along(x, origin[0], nx, inverse_resolution)
    j0, fy, ey = _cell_along(y, origin[1], ny, inverse_resolution)
    k0, fz, ez = _cell_along(z, origin[2], nz, inverse_resolution)
    i1, j1, k1 = min(i0 + 1, nx - 1), min(j0 + 1, ny - 1), min(k0 + 1, nz - 1)
    c00 = values[i0, j0, k0] + fz * (values[i0, j0, k1] - values[i0, j0, k0])
    c01 = values[i0, j1, k0] + fz * (values[i0, j1, k1] - values[i0, j1, k0])
    c10 = values[i1, j0, k0] + fz * (values[i1, j0, k1] - values[i1, j0, k0])
    c11 = values[i1, j1, k0] + fz * (values[i1, j1, k1] - values[i1, j1, k0])
    c0 = c00 + fy * (c01 - c00)
    c1 = c10 + fy * (c11 - c10)
    return c0 + fx * (c1 - c0), math.sqrt(ex * ex + ey * ey + ez * ez)


@numba.njit(cache=True, inline="always")
def distance_at(values: NDArray[np.float32], origin: NDArray[np.float64], inverse_resolution: float,
                x: float, y: float, z: float) -> float:  # pragma: no cover - compiled
    """Trilinear signed distance [m] at one point (x, y, z) [m; core NED], compiled for fused kernels.

    The same interpolant as :meth:`SignedDistanceField.query` and :meth:`TorchSdf.query`: the
    point is clamped to the box of voxel centres, interpolated, and the distance from the point
    to the box is subtracted (outside the grid is rock). ``values`` (nx, ny, nz), ``origin`` (3,)
    the centre of voxel (0, 0, 0). The point must be finite.
    """
    value, outside = trilinear_at(values, origin, inverse_resolution, x, y, z)
    return value - outside


@numba.njit(cache=True, inline="always")
def distance_and_gradient_at(values: NDArray[np.float32], origin: NDArray[np.float64], inverse_resolution: float,
                             x: float, y: float, z: float) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """Trilinear signed distance [m] and its gradient (3 floats) [-] at (x, y, z) [m; core NED].

    The same interpolant and gradient as :meth:`SignedDistanceField.query_with_gradient`
    (outside the grid: the clamped axes' derivative is replaced by the direction away from the box).
    """
    nx, ny, nz = values.shape
    i0, fx, ex = _cell_along(x, origin[0], nx, inverse_resolution)
    j0, fy, ey = _cell_along(y, origin[1], ny, inverse_resolution)
    k0, fz, ez = _cell_along(z, origin[2], nz, inverse_resolution)
    i1, j1, k1 = min(i0 + 1, nx - 1), min(j0 + 1, ny - 1), min(k0 + 1, nz - 1)
    v000, v001 = values[i0, j0, k0], values[i0, j0, k1]
    v010, v011 = values[i0, j1, k0], values[i0, j1, k1]
    v100, v101 = values[i1, j0, k0], values[i1, j0, k1]
    v110, v111 = values[i1, j1, k0], values[i1, j1, k1]
    c00 = v000 + fz * (v001 - v000)
    c01 = v010 + fz * (v011 - v010)
    c10 = v100 + fz * (v101 - v100)
    c11 = v110 + fz * (v111 - v110)
    c0 = c00 + fy * (c01 - c00)
    c1 = c10 + fy * (c11 - c10)
    grad_x = (c1 - c0) * inverse_resolution
    grad_y = ((c01 - c00) + fx * ((c11 - c10) - (c01 - c00))) * inverse_resolution
    dz00, dz01, dz10, dz11 = v001 - v000, v011 - v010, v101 - v100, v111 - v110
    dz0 = dz00 + fy * (dz01 - dz00)
    dz1 = dz10 + fy * (dz11 - dz10)
    grad_z = (dz0 + fx * (dz1 - dz0)) * inverse_resolution
    outside = math.sqrt(ex * ex + ey * ey + ez * ez)
    if outside > 0.0:
        grad_x = -ex / outside if ex != 0.0 else grad_x
        grad_y = -ey / outside if ey != 0.0 else grad_y
        grad_z = -ez / outside if ez != 0.0 else grad_z
    return c0 + fx * (c1 - c0) - outside, grad_x, grad_y, grad_z


@dataclasses.dataclass(frozen=True, eq=False)
class SignedDistanceField:
    """Signed distances sampled at voxel centres [m; core NED].

    Attributes:
        values: (nx, ny, nz) float32 signed distance [m].
        origin: (3,) centre of voxel (0, 0, 0) [m; core NED].
        resolution: voxel edge [m].
    """

    values: NDArray[np.float32]
    origin: NDArray[np.float64]
    resolution: float

    @classmethod
    def from_grid(cls, grid: VoxelGrid) -> SignedDistanceField:
        """Build the field of an occupancy grid (same origin and resolution)."""
        values = signed_distance_transform(grid.occupied, grid.resolution)
        return cls(values=values, origin=grid.origin.copy(), resolution=grid.resolution)

    @property
    def shape(self) -> tuple[int, int, int]:
        """Voxel counts (nx, ny, nz)."""
        return tuple(int(n) for n in self.values.shape)  # type: ignore[return-value]

    @property
    def lower(self) -> NDArray[np.float64]:
        """Centre of the first voxel [m; core NED]: queries are clamped to [lower, upper]."""
        return self.origin

    @property
    def upper(self) -> NDArray[np.float64]:
        """Centre of the last voxel [m; core NED]."""
        return self.origin + (np.array(self.shape) - 1) * self.resolution

    def query(self, points: ArrayLike) -> NDArray[np.float64]:
        """Trilinearly interpolated signed distance [m] at positions (..., 3) [m; core NED]."""
        return self.query_with_gradient(points)[0]

    def query_with_gradient(self, points: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Distance (...) [m] and its gradient (..., 3) [-] at positions (..., 3) [m; core NED].

        The gradient is the exact derivative of the trilinear interpolant (piecewise smooth).
        """
        points = np.asarray(points, dtype=np.float64)
        flat = points.reshape(-1, 3)
        clamped = np.clip(flat, self.lower, self.upper)
        coords = (clamped - self.origin) / self.resolution
        shape = np.array(self.shape)
        base = np.clip(np.floor(coords).astype(np.int64), 0, np.maximum(shape - 2, 0))
        frac = coords - base
        upper_index = np.minimum(base + 1, shape - 1)
        ix = (base[:, 0], upper_index[:, 0])
        iy = (base[:, 1], upper_index[:, 1])
        iz = (base[:, 2], upper_index[:, 2])
        corner = np.empty((2, 2, 2, len(flat)), dtype=np.float64)
        for a in range(2):
            for b in range(2):
                for c in range(2):
                    corner[a, b, c] = self.values[ix[a], iy[b], iz[c]]
        fx, fy, fz = frac[:, 0], frac[:, 1], frac[:, 2]
        along_z = corner[:, :, 0] * (1 - fz) + corner[:, :, 1] * fz  # (2, 2, N)
        along_yz = along_z[:, 0] * (1 - fy) + along_z[:, 1] * fy  # (2, N)
        distance = along_yz[0] * (1 - fx) + along_yz[1] * fx
        grad_x = along_yz[1] - along_yz[0]
        grad_y_at_x = along_z[:, 1] - along_z[:, 0]  # (2, N)
        grad_y = grad_y_at_x[0] * (1 - fx) + grad_y_at_x[1] * fx
        d_dz = corner[:, :, 1] - corner[:, :, 0]  # (2, 2, N)
        grad_z_at_x = d_dz[:, 0] * (1 - fy) + d_dz[:, 1] * fy
        grad_z = grad_z_at_x[0] * (1 - fx) + grad_z_at_x[1] * fx
        gradient = np.stack([grad_x, grad_y, grad_z], axis=-1) / self.resolution
        # Outside the sampled box: subtract the distance to the box, so the field keeps falling.
        excess = flat - clamped
        outside = np.linalg.norm(excess, axis=-1)
        is_outside = outside > 0
        if np.any(is_outside):
            distance = distance - outside
            clamped_axes = excess != 0
            gradient = np.where(clamped_axes, 0.0, gradient)
            direction = np.divide(excess, outside[:, None], out=np.zeros_like(excess), where=is_outside[:, None])
            gradient = gradient - direction
        return distance.reshape(points.shape[:-1]), gradient.reshape(points.shape)

    def local_patch(self, center: ArrayLike, size_m: float, points_per_axis: int) -> NDArray[np.float32]:
        """Signed distances (n, n, n) [m] on a cubic patch of edge ``size_m`` centred at ``center``.

        Axes follow the core frame (x, y, z NED); see :func:`patch_offsets` for the sample points.
        """
        offsets = patch_offsets(size_m, points_per_axis)
        return self.query(np.asarray(center, dtype=np.float64) + offsets).astype(np.float32)

    def dilated_occupancy(self, radius: float) -> NDArray[np.bool_]:
        """Voxels whose centre is within ``radius`` [m] of rock: where a vehicle centre may not go."""
        return self.values <= radius
