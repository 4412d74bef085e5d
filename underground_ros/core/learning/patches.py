"""The VAE's input: the signed distance field in the 6 x 6 x 6 m neighbourhood of the vehicle.

Table II fixes the neighbourhood (6 x 6 x 6 m^3) and the input size (864). We sample the
field on a 6 x 6 x 6 lattice of cell centres 1 m apart (offsets -2.5, -1.5, ..., 2.5 m on each
core axis, :func:`underground_ros.core.mapping.sdf.patch_offsets`) and keep four channels at each
point: the signed distance and its three gradient components, 4 x 216 = 864 features. The
distance field is smooth, so a 1 m lattice loses little: each sample already says how far the
nearest rock is, and the gradient says in which direction. Channels:

* distance, clipped to [-0.5, 3] m and divided by 3 m (rock more than 3 m away is "far"),
* gradient (x, y, z) of the trilinear field [-; core NED], zero where the distance is clipped
  above (far from rock the direction carries no information).

The patch is axis-aligned with the world (not rotated with the vehicle's yaw): the worlds'
structure (vertical pillars, horizontal tunnels, gravity) is itself axis-aligned.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray

from underground_ros.core.mapping.sdf import SignedDistanceField, patch_offsets
from underground_ros.core.mapping.sdf_torch import TorchSdf

__all__ = [
    "PATCH_SIZE_M",
    "POINTS_PER_AXIS",
    "CHANNELS",
    "PATCH_FEATURES",
    "DISTANCE_RANGE_M",
    "patch_features",
    "sample_free_positions",
]

PATCH_SIZE_M = 6.0
"""Edge of the neighbourhood cube [m] (Table II)."""
POINTS_PER_AXIS = 6
"""Samples per axis (1 m apart)."""
CHANNELS = 4
"""Distance and its gradient (x, y, z)."""
PATCH_FEATURES = CHANNELS * POINTS_PER_AXIS**3
"""864, the VAE input size of Table II."""
DISTANCE_RANGE_M = (-0.5, 3.0)
"""Distances are clipped to this range [m] before scaling by its upper end."""


def patch_features(sdf: TorchSdf, positions: torch.Tensor) -> torch.Tensor:
    """VAE inputs (B, 864) for vehicle positions (B, 3) [m; core NED], in the field's dtype.

    Layout: channel-major, (B, 4, 6, 6, 6) flattened, lattice axes x, y, z of the core frame.
    """
    offsets = torch.as_tensor(patch_offsets(PATCH_SIZE_M, POINTS_PER_AXIS), dtype=sdf.dtype, device=sdf.device)
    points = positions.to(sdf.dtype).reshape(-1, 1, 1, 1, 3) + offsets
    distance, gradient = sdf.query_with_gradient(points)
    low, high = DISTANCE_RANGE_M
    far = distance >= high
    distance = distance.clamp(low, high) / high
    gradient = torch.where(far[..., None], torch.zeros_like(gradient), gradient)
    features = torch.cat((distance[..., None], gradient), dim=-1)  # (B, n, n, n, 4)
    return features.permute(0, 4, 1, 2, 3).reshape(len(points), PATCH_FEATURES)


def sample_free_positions(
    sdf: SignedDistanceField, count: int, rng: np.random.Generator, min_clearance_m: float
) -> NDArray[np.float64]:
    """``count`` positions (count, 3) [m; core NED] uniform over voxels with clearance >= ``min_clearance_m``.

    Each position is a free voxel centre jittered within its voxel; the jittered point is kept
    only if it still has the clearance.

    Raises:
        ValueError: the map has no voxel with that clearance.
    """
    free = np.flatnonzero(sdf.values.reshape(-1) >= min_clearance_m)
    if free.size == 0:
        raise ValueError(f"no free space with {min_clearance_m} m of clearance")
    chosen: list[NDArray[np.float64]] = []
    remaining = count
    while remaining > 0:
        index = rng.choice(free, size=2 * remaining + 8)
        cells = np.stack(np.unravel_index(index, sdf.shape), axis=-1)
        points = sdf.origin + (cells + rng.uniform(-0.5, 0.5, cells.shape)) * sdf.resolution
        points = points[sdf.query(points) >= min_clearance_m][:remaining]
        chosen.append(points)
        remaining -= len(points)
    return np.concatenate(chosen, axis=0)
