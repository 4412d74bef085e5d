r"""Sphere corridor along the A* path: the collision-free volume of SCP's navigation constraints
(paper, section "Sequential Convex Programming for Trajectory Optimization").

Construction (path ``p_0 = s_init, ..., p_N = s_goal`` [m; core NED], vehicle radius ``r``)::

    c_1 = p_0
    R_v = max(SDF(c_v) - r, R_min)          # grown until it touches the dilated obstacles
    stop when the rest of the path (so s_goal too) lies in sphere v
    c_{v+1} = the point where the path, followed from c_v, first leaves sphere v
              (the segment from the last vertex inside to the first vertex outside,
              intersected with the sphere's surface)

``SDF(c) - r`` is the distance from ``c`` to the obstacles dilated by ``r``, so a sphere of that
radius is free of them (up to the field's interpolation error, about a voxel). Because each new
centre lies on the previous sphere's surface and the path from the previous centre up to it lies
inside the previous sphere, consecutive spheres overlap and the union contains the whole path.

Zero-progress guard: where the path runs on the dilated surface (narrow passages, or a segment
between two free voxel centres that grazes the margin), ``SDF(c) - r`` is about 0 and the
centres would barely advance. The radius is therefore never below ``R_min`` (default half a
voxel): every sphere moves the centre at least ``R_min`` along the path, so at most
``path length / R_min + 1`` spheres are built; such minimum spheres may reach up to ``R_min``
into the vehicle-radius margin (never into rock when ``R_min < r``). ``max_spheres`` caps the
count regardless.

The signed distance to the corridor used by SCP is the paper's ``D``: ``D[t, v] = R_v - |p_t - c_v|``
(positive inside sphere ``v``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.errors import InputError, format_point
from underground_ros.core.mapping.sdf import SignedDistanceField

__all__ = ["Corridor", "CorridorError", "sphere_corridor", "sphere_signed_distance"]


class CorridorError(RuntimeError):
    """The corridor needed more spheres than allowed."""


@dataclasses.dataclass(frozen=True, eq=False)
class Corridor:
    """A union of ``V`` spheres.

    Attributes:
        centers: (V, 3) sphere centres [m; core NED], in order along the path.
        radii: (V,) sphere radii [m].
    """

    centers: NDArray[np.float64]
    radii: NDArray[np.float64]

    def __post_init__(self) -> None:
        centers = np.asarray(self.centers, dtype=np.float64).reshape(-1, 3)
        radii = np.asarray(self.radii, dtype=np.float64).reshape(-1)
        if len(centers) != len(radii):
            raise ValueError(f"{len(centers)} centres but {len(radii)} radii")
        object.__setattr__(self, "centers", centers)
        object.__setattr__(self, "radii", radii)

    def __len__(self) -> int:
        return len(self.radii)

    def signed_distance(self, points: ArrayLike) -> NDArray[np.float64]:
        """``D`` (..., V) [m]: ``radii[v] - |p - centers[v]|`` for positions (..., 3) [m; core NED]."""
        return sphere_signed_distance(points, self.centers, self.radii)

    def max_inside(self, points: ArrayLike) -> NDArray[np.float64]:
        """(...) [m]: the largest ``D`` over the spheres (positive inside the corridor)."""
        return self.signed_distance(points).max(axis=-1)

    def contains(self, points: ArrayLike) -> NDArray[np.bool_]:
        """(...) bool: whether positions (..., 3) lie in some sphere (boundary included)."""
        return self.max_inside(points) >= 0.0


def sphere_signed_distance(points: ArrayLike, centers: ArrayLike, radii: ArrayLike) -> NDArray[np.float64]:
    """The paper's ``D``: ``radii[v] - |p - centers[v]|`` (..., V) [m] for points (..., 3) [m]."""
    points = np.asarray(points, dtype=np.float64)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    return radii - np.linalg.norm(points[..., None, :] - centers, axis=-1)


def _leave_point(
    path: NDArray[np.float64], segment: int, center: NDArray[np.float64], radius: float
) -> tuple[NDArray[np.float64], int] | None:
    """Where the path, followed from ``center`` on segment ``segment``, first leaves the sphere.

    Returns the crossing point and the index of the segment holding it, or None when the rest of
    the path stays inside.
    """
    distances = np.linalg.norm(path[segment + 1 :] - center, axis=1)
    outside = np.flatnonzero(distances > radius)
    if len(outside) == 0:
        return None
    first_out = segment + 1 + int(outside[0])
    inside_point = center if first_out == segment + 1 else path[first_out - 1]
    outside_point = path[first_out]
    # |a + s (b - a) - c| = R with a inside, b outside: the root in (0, 1].
    direction = outside_point - inside_point
    relative = inside_point - center
    a = float(direction @ direction)
    b = 2.0 * float(direction @ relative)
    c = float(relative @ relative) - radius**2
    s = (-b + np.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
    s = min(max(s, 0.0), 1.0)
    return inside_point + s * direction, first_out - 1


def sphere_corridor(
    sdf: SignedDistanceField,
    path: ArrayLike,
    vehicle_radius: float,
    *,
    min_radius: float | None = None,
    max_spheres: int = 10_000,
) -> Corridor:
    """Spheres along ``path`` from its first point to its last; see the module docstring.

    Args:
        sdf: the map's signed distance field [m; core NED].
        path: (N, 3) the A* path (``AstarResult.positions``): start first, goal last.
        vehicle_radius: ``r`` [m], the margin the map is dilated by.
        min_radius: ``R_min`` [m], the smallest sphere (default: half a voxel); must be > 0.
        max_spheres: cap on ``V``.

    Raises:
        InputError: an empty or malformed path, or a non-positive ``min_radius``.
        CorridorError: more than ``max_spheres`` spheres would be needed.
    """
    points = np.asarray(path, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or not np.all(np.isfinite(points)):
        raise InputError(f"path must be a non-empty (N, 3) array of finite positions, got shape {points.shape}")
    if not (np.isfinite(vehicle_radius) and vehicle_radius >= 0):
        raise InputError(f"vehicle radius must be a finite number >= 0 m, got {vehicle_radius}")
    minimum = 0.5 * sdf.resolution if min_radius is None else float(min_radius)
    if not minimum > 0:
        raise InputError(f"min_radius must be > 0 m, got {minimum}")
    goal = points[-1]
    centers: list[NDArray[np.float64]] = []
    radii: list[float] = []
    center = points[0].copy()
    segment = 0  # the centre lies on the segment points[segment] -> points[segment + 1]
    while True:
        if len(radii) >= max_spheres:
            raise CorridorError(
                f"sphere corridor needs more than {max_spheres} spheres "
                f"(reached {format_point(center)} m, {np.linalg.norm(goal - center):.2f} m short of the goal)"
            )
        radius = max(float(sdf.query(center)) - vehicle_radius, minimum)
        centers.append(center)
        radii.append(radius)
        leave = _leave_point(points, segment, center, radius)
        if leave is None:  # the rest of the path, goal included, lies in this sphere
            break
        center, segment = leave
    return Corridor(centers=np.array(centers), radii=np.array(radii))

