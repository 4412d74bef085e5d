"""Tunnels: interconnecting mineshafts with rubble and barrels (stands in for SubT Final Section 6).

The paper's Figure 2c: mineshafts of about 3 x 3 m cross-section with debris (rubble piles,
barrels), walls varying between naturally jagged and smooth concrete; extents 31 x 59 x 4 m and
an internal volume of 536 m^3. The generator lays drifts along centre-line polylines in the
horizontal plane (a long shaft along y crossed by a cross-cut along x: a four-way junction),
gives them a rounded-rectangle cross-section standing on a gently rising, undulating floor, and
roughens the rock surface with 3-D noise where a slowly varying 2-D "roughness" field says the
section is natural rock; elsewhere the walls stay flat and square like shotcrete.

The drift construction itself (cross-section, concrete / natural-rock alternation, wall noise) is
:class:`Drifts`, built from a :class:`DriftSection`; the chamber lays its mineshafts with the same
class and section values, so they are geometrically like these drifts.

Everything is in the map frame (z up) and in metres. The module also holds the shape helpers the
chamber reuses for its mineshafts and rubble (:func:`distance_to_segments`,
:func:`rounded_rect_sdf`, :func:`stamp_rubble`, :func:`stamp_barrel`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.voxels import VoxelGrid, map_frame_axes
from underground_ros.core.worlds.noise import (
    NoiseField,
    enclose,
    keep_largest_free_component,
    sample_in_slabs,
    smoothstep,
    stamp_box,
)

__all__ = [
    "TunnelsRecipe",
    "DriftSection",
    "Drifts",
    "build",
    "distance_to_segments",
    "polyline_segments",
    "rounded_rect_sdf",
    "stamp_rubble",
    "stamp_barrel",
    "Placement",
    "place_along",
    "as_polylines",
]

Polyline = tuple[tuple[float, float], ...]


def as_polylines(counts: Sequence[int], flat_xy: Sequence[float], what: str) -> tuple[Polyline, ...]:
    """Split a flat coordinate list into polylines.

    ROS 2 parameters cannot hold nested lists, so recipes store polylines as the vertex count of
    each line plus all (x, y) pairs concatenated: counts (2, 3) and 10 numbers make a two-point
    and a three-point line.

    Raises:
        InputError: the counts do not match the coordinates, or a line has fewer than two points.
    """
    counts = [int(count) for count in counts]
    values = [float(value) for value in flat_xy]
    if not counts or any(count < 2 for count in counts):
        raise InputError(f"{what}: every polyline needs at least two points, got counts {counts}")
    if len(values) != 2 * sum(counts):
        raise InputError(
            f"{what}: {sum(counts)} points need {2 * sum(counts)} coordinates, got {len(values)}"
        )
    polylines = []
    start = 0
    for count in counts:
        pairs = values[2 * start : 2 * (start + count)]
        polylines.append(tuple((pairs[2 * i], pairs[2 * i + 1]) for i in range(count)))
        start += count
    return tuple(polylines)


@dataclasses.dataclass(frozen=True)
class DriftSection:
    """Cross-section and wall character of a drift (metres); the defaults are the Tunnels recipe's.

    A drift alternates along its length between smooth concrete (square profile, flat walls) and
    natural rock (wider, arched, jagged walls); :class:`Drifts` lays it out.
    """

    width_m: float = 2.5
    """Wall-to-wall width of a concrete (smooth) section [m]."""
    jagged_extra_width_m: float = 0.4
    """Natural (jagged) sections are this much wider, before their rock-surface noise [m]."""
    height_m: float = 2.6
    """Nominal floor-to-ceiling height [m]."""
    smooth_corner_m: float = 0.15
    """Corner radius of the concrete cross-section [m] (square profile)."""
    jagged_corner_m: float = 1.0
    """Corner radius of the natural cross-section [m] (arched profile)."""
    jagged_amplitude_m: float = 0.22
    """Typical rock-surface displacement in natural sections [m]; three times it bounds it."""
    jagged_max_narrowing_m: float = 0.25
    """Rock may bulge into a drift by at most this much per surface [m] (it may recede by 3x the
    amplitude), so a bare drift keeps at least ``width_m - 2 * jagged_max_narrowing_m``."""
    jagged_cell_m: float = 2.4
    """Feature length of the coarsest rock-surface octave [m] (four octaves)."""
    roughness_cell_m: float = 10.0
    """Length scale over which sections alternate between jagged rock and smooth concrete [m]."""
    jagged_fraction: float = 0.55
    """Rough share of the drifts' centre lines with natural (jagged) walls, 0..1."""

    def __post_init__(self) -> None:
        if min(self.width_m, self.height_m) < 2.0:
            raise InputError("drift section: width_m and height_m must be at least 2 m (vehicle clearance)")
        if not 0.0 <= self.jagged_fraction <= 1.0:
            raise InputError("drift section: jagged_fraction must lie in [0, 1]")
        if min(self.jagged_extra_width_m, self.jagged_amplitude_m, self.jagged_max_narrowing_m) < 0.0:
            raise InputError(
                "drift section: jagged_extra_width_m, jagged_amplitude_m and jagged_max_narrowing_m must be >= 0"
            )
        if min(self.jagged_cell_m, self.roughness_cell_m) <= 0.0:
            raise InputError("drift section: jagged_cell_m and roughness_cell_m must be positive")
        if not 0.0 <= min(self.smooth_corner_m, self.jagged_corner_m):
            raise InputError("drift section: corner radii must be >= 0")
        if max(self.smooth_corner_m, self.jagged_corner_m) > 0.5 * min(self.width_m, self.height_m):
            raise InputError("drift section: corner radii may be at most half of width_m and height_m")

    @property
    def max_half_width_m(self) -> float:
        """Half the width of a natural section before its noise [m] (the widest nominal profile)."""
        return 0.5 * (self.width_m + self.jagged_extra_width_m)

    @property
    def noise_bound_m(self) -> float:
        """Farthest the wall noise can push a rock surface back [m] (3x the amplitude)."""
        return 3.0 * self.jagged_amplitude_m


@dataclasses.dataclass(frozen=True)
class TunnelsRecipe:
    """How to build the tunnels world (map frame, metres)."""

    seed: int = 6
    """Seed of every random choice (noise lattices, debris placement)."""
    drift_points: tuple = (6, 4)
    """Number of vertices of each drift's centre line (a main shaft along y, a cross-cut)."""
    drift_xy_m: tuple = (
        9.0,
        1.3,
        8.0,
        14.0,
        8.6,
        26.0,
        10.0,
        38.0,
        9.2,
        48.0,
        9.6,
        57.7,
        1.3,
        37.2,
        10.0,
        38.0,
        19.0,
        39.2,
        29.7,
        36.6,
    )
    """Centre-line vertices (x, y) [m] of all drifts, concatenated; where drifts cross they join."""
    width_m: float = 2.5
    """Wall-to-wall width of a concrete (smooth) section [m]."""
    jagged_extra_width_m: float = 0.4
    """Natural (jagged) sections are this much wider, before their rock-surface noise [m]."""
    height_m: float = 2.6
    """Nominal floor-to-ceiling height of a drift [m]."""
    floor_rise_m: float = 0.7
    """The floor rises by this much from the south end (min y) to the north end [m]."""
    floor_undulation_m: float = 0.2
    """Typical (one-sigma) gentle floor height variation [m] (2-D noise)."""
    floor_undulation_cell_m: float = 12.0
    """Feature length of the floor variation [m]."""
    jagged_amplitude_m: float = 0.22
    """Typical rock-surface displacement in natural sections [m]; three times it bounds it."""
    jagged_max_narrowing_m: float = 0.25
    """Rock may bulge into a drift by at most this much per surface [m] (it may recede by 3x the
    amplitude), so a bare drift keeps at least ``width_m - 2 * jagged_max_narrowing_m``."""
    jagged_cell_m: float = 2.4
    """Feature length of the coarsest rock-surface octave [m] (four octaves)."""
    roughness_cell_m: float = 10.0
    """Length scale over which sections alternate between jagged rock and smooth concrete [m]."""
    jagged_fraction: float = 0.55
    """Rough share of the drifts with natural (jagged) walls, 0..1."""
    smooth_corner_m: float = 0.15
    """Corner radius of the concrete cross-section [m] (square profile)."""
    jagged_corner_m: float = 1.0
    """Corner radius of the natural cross-section [m] (arched profile)."""
    rubble_piles: int = 6
    """Number of rubble piles, placed against the walls."""
    barrels: int = 9
    """Number of barrels, standing upright against the walls in groups of one to three."""
    barrel_radius_m: float = 0.3
    """Barrel radius [m]."""
    barrel_height_m: float = 0.9
    """Barrel height [m]."""
    margin_m: float = 1.0
    """Solid rock kept around the free region inside the grid [m]."""

    def __post_init__(self) -> None:
        self.drifts  # noqa: B018 - validates the polylines
        if min(self.width_m, self.height_m) < 2.0:
            raise InputError("tunnels: width_m and height_m must be at least 2 m (vehicle clearance)")
        if not 0.0 <= self.jagged_fraction <= 1.0:
            raise InputError("tunnels: jagged_fraction must lie in [0, 1]")
        if self.margin_m < 0.5:
            raise InputError("tunnels: margin_m must be at least 0.5 m")
        if min(self.rubble_piles, self.barrels) < 0:
            raise InputError("tunnels: rubble_piles and barrels must be >= 0")
        self.section  # noqa: B018 - validates the rest of the cross-section

    @property
    def drifts(self) -> tuple[Polyline, ...]:
        """The drifts' centre lines as polylines of (x, y) [m]."""
        return as_polylines(self.drift_points, self.drift_xy_m, "tunnels drifts")

    @property
    def section(self) -> DriftSection:
        """The drifts' cross-section and wall character (the recipe's section fields)."""
        return DriftSection(
            width_m=self.width_m,
            jagged_extra_width_m=self.jagged_extra_width_m,
            height_m=self.height_m,
            smooth_corner_m=self.smooth_corner_m,
            jagged_corner_m=self.jagged_corner_m,
            jagged_amplitude_m=self.jagged_amplitude_m,
            jagged_max_narrowing_m=self.jagged_max_narrowing_m,
            jagged_cell_m=self.jagged_cell_m,
            roughness_cell_m=self.roughness_cell_m,
            jagged_fraction=self.jagged_fraction,
        )


# --------------------------------------------------------------------------- shape helpers


def polyline_segments(polylines: Sequence[Polyline]) -> NDArray[np.float64]:
    """Segments (S, 4) as rows (x0, y0, x1, y1) [m] of a set of polylines."""
    rows = []
    for line in polylines:
        points = np.asarray(line, dtype=np.float64)
        rows.extend(np.concatenate([points[:-1], points[1:]], axis=1))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4)


def distance_to_segments(
    x: NDArray[np.floating], y: NDArray[np.floating], segments: NDArray[np.float64]
) -> NDArray[np.float32]:
    """Horizontal distance [m] from every (x, y) of a grid to the nearest segment.

    Args:
        x: (nx,) x coordinates [m].
        y: (ny,) y coordinates [m].
        segments: (S, 4) rows (x0, y0, x1, y1) [m].

    Returns:
        (nx, ny) float32 distances.
    """
    px = np.asarray(x, dtype=np.float32).reshape(-1, 1)
    py = np.asarray(y, dtype=np.float32).reshape(1, -1)
    best = np.full((px.shape[0], py.shape[1]), np.inf, dtype=np.float32)
    for x0, y0, x1, y1 in segments.astype(np.float32):
        dx, dy = x1 - x0, y1 - y0
        length2 = max(float(dx * dx + dy * dy), 1e-12)
        t = np.clip(((px - x0) * dx + (py - y0) * dy) / np.float32(length2), 0.0, 1.0)
        distance = np.hypot(px - x0 - t * dx, py - y0 - t * dy)
        np.minimum(best, distance, out=best)
    return best


def rounded_rect_sdf(
    u: NDArray[np.floating],
    v: NDArray[np.floating],
    half_u: float,
    half_v: float,
    radius: NDArray[np.floating] | float,
) -> NDArray[np.float32]:
    """Signed distance [m] to a rectangle of half sizes (half_u, half_v) with rounded corners.

    Negative inside. ``radius`` (broadcastable) is the corner radius, at most min(half_u, half_v).
    """
    qu = np.abs(u) - np.float32(half_u) + radius
    qv = np.abs(v) - np.float32(half_v) + radius
    outside = np.hypot(np.maximum(qu, 0.0), np.maximum(qv, 0.0))
    inside = np.minimum(np.maximum(qu, qv), 0.0)
    return (outside + inside - radius).astype(np.float32, copy=False)


@dataclasses.dataclass(frozen=True)
class Placement:
    """A point on a drift's centre line: position (x, y) [m] and unit direction (dx, dy)."""

    x: float
    y: float
    dx: float
    dy: float


def place_along(
    rng: np.random.Generator,
    polylines: Sequence[Polyline],
    count: int,
    min_spacing_m: float,
    avoid_xy: Sequence[tuple[float, float]] = (),
    avoid_radius_m: float = 0.0,
    end_clearance_m: float = 2.0,
    taken: list[tuple[float, float]] | None = None,
    max_tries: int = 2000,
) -> list[Placement]:
    """Draw ``count`` points on the centre lines, uniformly by arc length, spaced apart.

    Points closer than ``avoid_radius_m`` to any of ``avoid_xy`` (junctions), closer than
    ``end_clearance_m`` (along the line) to a polyline end, or closer than ``min_spacing_m``
    to an already placed point (including ``taken``, which is extended) are rejected.

    Raises:
        InputError: the points do not fit.
    """
    pieces = []
    for line in polylines:
        points = np.asarray(line, dtype=np.float64)
        lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
        starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        total = float(lengths.sum())
        for a, b, length, start in zip(points[:-1], points[1:], lengths, starts, strict=True):
            pieces.append((a, b, float(length), float(start), total))
    weights = np.array([piece[2] for piece in pieces])
    weights = weights / weights.sum()
    taken = taken if taken is not None else []
    placed: list[Placement] = []
    for _ in range(max_tries):
        if len(placed) == count:
            break
        a, b, length, start, total = pieces[int(rng.choice(len(pieces), p=weights))]
        t = float(rng.uniform(0.0, 1.0))
        along = start + t * length
        if along < end_clearance_m or along > total - end_clearance_m:
            continue
        point = a + t * (b - a)
        if any(np.hypot(*(point - np.asarray(q))) < avoid_radius_m for q in avoid_xy):
            continue
        if any(np.hypot(*(point - np.asarray(q))) < min_spacing_m for q in taken):
            continue
        direction = (b - a) / max(length, 1e-9)
        placed.append(Placement(float(point[0]), float(point[1]), float(direction[0]), float(direction[1])))
        taken.append((float(point[0]), float(point[1])))
    if len(placed) < count:
        raise InputError(f"could not place {count} objects along the drifts (placed {len(placed)})")
    return placed


def stamp_rubble(
    occupied: NDArray[np.bool_],
    axes: Sequence[NDArray[np.float64]],
    centre_m: ArrayLike,
    radii_m: ArrayLike,
    yaw: float,
    rock_noise: NoiseField,
    rock_amplitude_m: float,
) -> None:
    """OR a rubble pile into ``occupied``: a half-buried ellipsoid with a lumpy surface.

    Args:
        centre_m: (3,) base centre [m; map frame]; the pile rises ``radii_m[2]`` above it.
        radii_m: (3,) semi-axes along the yaw direction, across it, and up [m].
        yaw: heading of the first semi-axis [rad] from +x.
        rock_noise: 3-D noise covering the pile.
        rock_amplitude_m: typical bump size of the rocks [m].
    """
    centre = np.asarray(centre_m, dtype=np.float64)
    radii = np.asarray(radii_m, dtype=np.float64)
    reach = float(radii.max()) + 3.0 * rock_amplitude_m
    cos_yaw, sin_yaw = np.float32(np.cos(yaw)), np.float32(np.sin(yaw))
    r_along, r_across, r_up = (np.float32(r) for r in radii)
    min_radius = np.float32(radii.min())

    def solid(x: NDArray[np.float32], y: NDArray[np.float32], z: NDArray[np.float32]) -> NDArray[np.bool_]:
        dx, dy, dz = x - np.float32(centre[0]), y - np.float32(centre[1]), z - np.float32(centre[2])
        along = (dx * cos_yaw + dy * sin_yaw) / r_along
        across = (-dx * sin_yaw + dy * cos_yaw) / r_across
        up = dz / r_up
        # Scaled ellipsoid "distance" (exact on the axes of the smallest radius).
        field = (np.sqrt(along * along + across * across + up * up) - 1.0) * min_radius
        bumps = rock_noise.standard_grid(x.ravel(), y.ravel(), z.ravel())
        return field - np.float32(rock_amplitude_m) * bumps < 0.0

    lower = centre - reach
    upper = centre + reach
    lower[2] = centre[2] - 0.5  # buried base; the floor hides the rest
    stamp_box(occupied, axes, lower, upper, solid)


def stamp_barrel(
    occupied: NDArray[np.bool_],
    axes: Sequence[NDArray[np.float64]],
    base_m: ArrayLike,
    radius_m: float,
    height_m: float,
) -> None:
    """OR an upright cylinder (a barrel) standing on ``base_m`` (x, y, z of its bottom) [m]."""
    base = np.asarray(base_m, dtype=np.float64)

    def solid(x: NDArray[np.float32], y: NDArray[np.float32], z: NDArray[np.float32]) -> NDArray[np.bool_]:
        inside_disc = np.hypot(x - np.float32(base[0]), y - np.float32(base[1])) < np.float32(radius_m)
        inside_height = (z > np.float32(base[2])) & (z < np.float32(base[2] + height_m))
        return inside_disc & inside_height

    stamp_box(
        occupied,
        axes,
        [base[0] - radius_m, base[1] - radius_m, base[2] - 0.5],
        [base[0] + radius_m, base[1] + radius_m, base[2] + height_m],
        solid,
    )


def _junctions(polylines: Sequence[Polyline]) -> list[tuple[float, float]]:
    """Points where two different polylines cross or touch (shared vertices included)."""
    found: list[tuple[float, float]] = []
    lines = [polyline_segments([line]) for line in polylines]
    for i in range(len(lines)):
        for j in range(i + 1, len(lines)):
            for ax0, ay0, ax1, ay1 in lines[i]:
                for bx0, by0, bx1, by1 in lines[j]:
                    d1 = np.array([ax1 - ax0, ay1 - ay0])
                    d2 = np.array([bx1 - bx0, by1 - by0])
                    matrix = np.array([d1, -d2]).T
                    if abs(np.linalg.det(matrix)) < 1e-12:
                        continue
                    s, t = np.linalg.solve(matrix, np.array([bx0 - ax0, by0 - ay0]))
                    if -1e-6 <= s <= 1 + 1e-6 and -1e-6 <= t <= 1 + 1e-6:
                        found.append((float(ax0 + s * d1[0]), float(ay0 + s * d1[1])))
    return found


# --------------------------------------------------------------------------- drifts


class Drifts:
    """Drifts of one cross-section along centre-line polylines: a signed field over a grid.

    The construction: a rounded rectangle ``section.width_m`` wide and ``section.height_m`` high
    stands on ``floor`` around each centre line (lateral distance to the nearest segment, so
    drifts that cross join). A slowly varying 2-D roughness field, thresholded so that
    ``section.jagged_fraction`` of the centre lines is natural rock, blends each column between
    concrete (flat walls, corner radius ``smooth_corner_m``) and natural rock (wider by
    ``jagged_extra_width_m``, corner radius ``jagged_corner_m``, surfaces displaced by four
    octaves of 3-D noise of typical size ``jagged_amplitude_m`` that bulge in by at most
    ``jagged_max_narrowing_m``).

    Args:
        section: cross-section and wall character.
        polylines: centre lines of (x, y) [m; map frame].
        rng: draws the roughness field (2-D over the box's x, y), then the wall noise (3-D over
            the box), and is advanced by both.
        lower_m: (3,) lower corner of the noise box [m; map frame] (the grid's box).
        upper_m: (3,) upper corner [m].
        x_axis: (nx,) voxel-centre x coordinates of the grid [m].
        y_axis: (ny,) voxel-centre y coordinates [m].
        floor: (nx, ny) float32 floor height under each column [m; map z].
    """

    def __init__(
        self,
        section: DriftSection,
        polylines: Sequence[Polyline],
        rng: np.random.Generator,
        lower_m: ArrayLike,
        upper_m: ArrayLike,
        x_axis: NDArray[np.float64],
        y_axis: NDArray[np.float64],
        floor: NDArray[np.float32],
    ) -> None:
        lower = np.asarray(lower_m, dtype=np.float64)
        upper = np.asarray(upper_m, dtype=np.float64)
        self.section = section
        self._roughness_noise = NoiseField(rng, lower[:2], upper[:2], section.roughness_cell_m, octaves=2)
        self._wall_noise = NoiseField(rng, lower, upper, section.jagged_cell_m, octaves=4, persistence=0.55)
        # Threshold the roughness noise at the quantile of its values along the centre lines
        # (sampled every 0.25 m, independent of the grid), so the jagged share is as asked.
        centre_points = _sample_polylines(polylines, 0.25)
        along_lines = self._roughness_noise.sample(centre_points).astype(np.float64) / self._roughness_noise.std
        self._threshold = float(np.quantile(along_lines, 1.0 - section.jagged_fraction))

        # Column fields (x, y): lateral distance to the centre lines, corner radius, mid height.
        lateral = distance_to_segments(x_axis, y_axis, polyline_segments(polylines))
        jagged = self.jaggedness(x_axis, y_axis)
        corner = (section.smooth_corner_m + (section.jagged_corner_m - section.smooth_corner_m) * jagged).astype(
            np.float32
        )
        self._mid_height = (floor + np.float32(0.5 * section.height_m))[:, :, None]
        # Widen natural sections by growing the drift: lateral distance shrinks where jagged.
        lateral -= np.float32(0.5 * section.jagged_extra_width_m) * jagged
        self._lateral3, self._corner3, self._jagged3 = lateral[:, :, None], corner[:, :, None], jagged[:, :, None]

    def jaggedness(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float32]:
        """(nx, ny) float32 on the grid of (x, y) [m]: 0 (concrete) .. 1 (natural rock)."""
        values = self._roughness_noise.standard_grid(np.asarray(x, float), np.asarray(y, float))
        return smoothstep(self._threshold - 0.25, self._threshold + 0.25, values).astype(np.float32)

    def half_width(self, x: float, y: float) -> float:
        """Nominal half width [m] of the section at a centre-line point (x, y) [m], before noise."""
        jagged = float(self.jaggedness([x], [y])[0, 0])
        return 0.5 * self.section.width_m + 0.5 * self.section.jagged_extra_width_m * jagged

    def field(self, x: NDArray[np.float32], y: NDArray[np.float32], z: NDArray[np.float32]) -> NDArray[np.float32]:
        """Signed field [m] on a slab of the grid, negative inside the drifts.

        Args:
            x: (nx, 1, 1) float32 voxel-centre x [m], the grid's full x axis.
            y: (1, ny, 1) float32, the full y axis.
            z: (1, 1, nz) float32 heights of the slab [m].

        Returns:
            (nx, ny, nz) float32: the section's rounded-rectangle distance less the wall noise.
        """
        section = self.section
        field = rounded_rect_sdf(
            self._lateral3, z - self._mid_height, 0.5 * section.width_m, 0.5 * section.height_m, self._corner3
        )
        bumps = self._wall_noise.standard_grid(x.ravel(), y.ravel(), z.ravel())
        bumps *= np.float32(section.jagged_amplitude_m)
        np.maximum(bumps, -np.float32(section.jagged_max_narrowing_m), out=bumps)
        bumps *= self._jagged3
        return field - bumps


# --------------------------------------------------------------------------- the world


def build(recipe: TunnelsRecipe, resolution: float) -> VoxelGrid:
    """Voxelise the tunnels world at ``resolution`` [m]; geometry does not depend on it."""
    rng = np.random.default_rng(recipe.seed)
    section = recipe.section
    half_width = section.max_half_width_m
    segments = polyline_segments(recipe.drifts)
    xy_points = segments.reshape(-1, 2)
    xy_min = xy_points.min(axis=0) - half_width
    xy_max = xy_points.max(axis=0) + half_width
    y_span = max(float(xy_max[1] - xy_min[1]), 1e-9)
    slack = section.noise_bound_m
    floor_low = -3.0 * recipe.floor_undulation_m
    ceiling_high = recipe.floor_rise_m + 3.0 * recipe.floor_undulation_m + recipe.height_m
    # The free region may not leave this box (flat rock faces where the noise would push out).
    envelope_lower = np.array([xy_min[0] - slack, xy_min[1] - slack, floor_low - slack])
    envelope_upper = np.array([xy_max[0] + slack, xy_max[1] + slack, ceiling_high + slack])
    grid_lower = envelope_lower - recipe.margin_m
    grid_upper = envelope_upper + recipe.margin_m
    axes = map_frame_axes(grid_lower, grid_upper, resolution)
    x_axis, y_axis, _ = axes

    # Noise fields, drawn in a fixed order from the seed (box in metres, not the grid): the floor,
    # the drifts' roughness and wall noise, the rubble's rock.
    floor_noise = NoiseField(rng, grid_lower[:2], grid_upper[:2], recipe.floor_undulation_cell_m, octaves=2)
    floor = _floor_height(recipe, floor_noise, x_axis, y_axis, xy_min[1], y_span)
    drifts = Drifts(section, recipe.drifts, rng, grid_lower, grid_upper, x_axis, y_axis, floor)
    rock_noise = NoiseField(rng, grid_lower, grid_upper, 0.7, octaves=2)

    def rock(x: NDArray[np.float32], y: NDArray[np.float32], z: NDArray[np.float32]) -> NDArray[np.bool_]:
        return drifts.field(x, y, z) >= 0.0

    occupied = sample_in_slabs(axes, rock)

    # Debris: rubble piles against the walls, then barrels in small groups.
    junctions = _junctions(recipe.drifts)
    taken: list[tuple[float, float]] = []
    piles = place_along(rng, recipe.drifts, recipe.rubble_piles, 6.0, junctions, half_width + 2.5, 2.5, taken)
    for pile in piles:
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        radii = np.array([rng.uniform(1.4, 2.2), rng.uniform(1.0, 1.3), rng.uniform(0.6, 0.9)])
        offset = side * (drifts.half_width(pile.x, pile.y) - 0.45)
        cx, cy = pile.x - pile.dy * offset, pile.y + pile.dx * offset
        base_z = float(_floor_height(recipe, floor_noise, [cx], [cy], xy_min[1], y_span)[0, 0]) - 0.1
        stamp_rubble(
            occupied, axes, [cx, cy, base_z], radii, float(np.arctan2(pile.dy, pile.dx)), rock_noise, 0.07
        )
    remaining = recipe.barrels
    groups = []
    while remaining > 0:
        size = int(min(remaining, rng.integers(1, 4)))
        groups.append(size)
        remaining -= size
    spots = place_along(rng, recipe.drifts, len(groups), 4.0, junctions, half_width + 1.5, 2.0, taken)
    clearance = recipe.barrel_radius_m + 0.12
    for spot, size in zip(spots, groups, strict=True):
        side = 1.0 if rng.uniform() < 0.5 else -1.0
        offset = side * (drifts.half_width(spot.x, spot.y) - clearance)
        for member in range(size):
            shift = (member - 0.5 * (size - 1)) * (2.0 * recipe.barrel_radius_m + 0.08)
            bx = spot.x - spot.dy * offset + spot.dx * shift
            by = spot.y + spot.dx * offset + spot.dy * shift
            base_z = float(_floor_height(recipe, floor_noise, [bx], [by], xy_min[1], y_span)[0, 0]) - 0.1
            stamp_barrel(occupied, axes, [bx, by, base_z], recipe.barrel_radius_m, recipe.barrel_height_m)

    enclose(occupied, axes, envelope_lower, envelope_upper)
    keep_largest_free_component(occupied)
    origin = np.array([axis[0] for axis in axes])
    return VoxelGrid.from_map_frame(occupied, origin, resolution)


def _floor_height(
    recipe: TunnelsRecipe,
    floor_noise: NoiseField,
    x: ArrayLike,
    y: ArrayLike,
    y_start: float,
    y_span: float,
) -> NDArray[np.float32]:
    """Floor height (nx, ny) [m]: a gentle rise along +y plus smooth undulation."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    rise = recipe.floor_rise_m * np.clip((y - y_start) / y_span, 0.0, 1.0)
    undulation = recipe.floor_undulation_m * floor_noise.standard_grid(x, y)
    return (rise[None, :] + undulation).astype(np.float32)


def _sample_polylines(polylines: Sequence[Polyline], spacing_m: float) -> NDArray[np.float64]:
    """Points (N, 2) [m] every ``spacing_m`` along each polyline (ends included)."""
    samples = []
    for line in polylines:
        points = np.asarray(line, dtype=np.float64)
        for a, b in zip(points[:-1], points[1:], strict=True):
            count = max(2, int(np.ceil(np.linalg.norm(b - a) / spacing_m)) + 1)
            samples.append(a + np.linspace(0.0, 1.0, count)[:, None] * (b - a))
    return np.concatenate(samples, axis=0)
