"""Chamber: a large domed cavern with rubble, two mineshafts and a ramp to an elevated area.

Stands in for SubT Final Event Sections 4 and 5 (the paper's Figure 2d): "a large cavernous
space with piles of rubble, two mineshafts (geometrically similar to the Tunnels environment),
and a ramp leading to an elevated area", extents 41 x 62 x 11 m, internal volume 11492 m^3.

The geometry is an implicit field in the map frame (z up), negative in free space:

* the main cavern: a superelliptic footprint whose walls rise vertically to a spring line and
  then close in an elliptic dome, standing on an undulating floor (z = 0 on average);
* the elevated area: a smaller domed gallery at the north end whose floor is a shelf several
  metres above the cavern floor, blended into the cavern with a smooth union;
* a ramp: a rock wedge with sloping flanks that rises from the cavern floor to the shelf;
* rock-surface noise at two scales on cavern, gallery and ramp: a large-scale displacement that
  makes the cavern outline and dome irregular, and a fine, jagged roughness (bounded where it
  narrows free space); rubble piles (lumpy half-ellipsoids) lie on the cavern floor;
* two mineshafts built like the tunnels' drifts (:class:`~underground_ros.core.worlds.tunnels.Drifts`
  with the recipe's ``shaft_*`` section, by default the Tunnels values: 2.5 to 2.9 m wide, 2.6 m
  high, alternating concrete and natural-rock sections with the same wall noise), standing on
  the cavern's floor. Each leaves the cavern floor through its wall, turns in the rock and
  ends blind; by default the south shaft runs along x and the west one along y (like the tunnels'
  cross-cut and main shaft), each with more than 12 m of its length farther than 3 m from the
  cavern, so that a 6 m patch around a vehicle there sees only the shaft. They are joined to the
  cavern after its roughness, so their walls keep only their own noise.

The cavern's noise lattices are anchored on the cavern's own box and drawn first, so the shafts'
layout does not reshape the cavern (only its floor noise, which also covers the shafts, moves).

Everything is evaluated slab by slab in float32 so that 0.1 m (about 43 M voxels) stays small.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.voxels import VoxelGrid, map_frame_axes
from underground_ros.core.worlds.noise import (
    NoiseField,
    enclose,
    keep_largest_free_component,
    sample_in_slabs,
    smooth_min,
)
from underground_ros.core.worlds.tunnels import (
    Drifts,
    DriftSection,
    as_polylines,
    distance_to_segments,
    polyline_segments,
    stamp_rubble,
)

__all__ = ["ChamberRecipe", "build", "in_shafts"]


def _pair(value: object, name: str) -> tuple[float, float]:
    pair = tuple(float(v) for v in value)  # type: ignore[union-attr]
    if len(pair) != 2:
        raise InputError(f"chamber: {name} needs two numbers, got {value!r}")
    return pair  # type: ignore[return-value]


@dataclasses.dataclass(frozen=True)
class ChamberRecipe:
    """How to build the chamber world (map frame, metres)."""

    seed: int = 52
    """Seed of every random choice (noise lattices, rubble placement)."""
    cavern_centre_m: tuple = (23.5, 30.5)
    """Centre (x, y) of the main cavern's footprint [m]."""
    cavern_radii_m: tuple = (17.5, 21.5)
    """Semi-axes (x, y) of the main cavern's footprint [m]."""
    footprint_exponent: float = 3.0
    """Superellipse exponent of the cavern and gallery footprints (2: ellipse, larger: squarer)."""
    cavern_wall_height_m: float = 5.0
    """Height at which the cavern's walls spring into the dome [m above its floor]."""
    cavern_dome_rise_m: float = 4.3
    """Rise of the dome above the spring line [m]."""
    gallery_centre_m: tuple = (21.0, 52.0)
    """Centre (x, y) of the elevated area's footprint [m]."""
    gallery_radii_m: tuple = (13.0, 8.5)
    """Semi-axes (x, y) of the elevated area's footprint [m]."""
    gallery_floor_m: float = 3.5
    """Height of the elevated area's floor (the shelf) above the cavern floor [m]."""
    gallery_wall_height_m: float = 2.5
    """Spring-line height of the elevated area's dome above its floor [m]."""
    gallery_dome_rise_m: float = 3.6
    """Rise of the elevated area's dome [m]."""
    blend_m: float = 2.5
    """Radius of the smooth union between cavern and elevated area [m]."""
    ramp_start_m: tuple = (29.5, 23.0)
    """Foot of the ramp (x, y) on the cavern floor [m]."""
    ramp_end_m: tuple = (26.0, 50.0)
    """Top of the ramp (x, y) [m]; it reaches the shelf height gallery_floor_m at this point."""
    ramp_width_m: float = 4.0
    """Width of the ramp's flat top [m]."""
    ramp_flank_slope: float = 0.8
    """Slope of the ramp's side flanks (rise per run)."""
    shaft_points: tuple = (3, 4)
    """Number of vertices of each mineshaft's centre line."""
    shaft_xy_m: tuple = (17.0, 14.0, 17.3, 1.6, 3.0, 1.3, 11.0, 28.0, 2.0, 28.4, 1.6, 42.0, 2.1, 54.0)
    """Centre-line vertices (x, y) [m] of the mineshafts, concatenated; each starts inside the
    cavern (the mouth), leads off through its wall and ends blind in the rock (a shaft is free
    out to about its half width plus wall noise around the line, and rounded at its ends). Keep
    the lines at least 6 m from the cavern wall where a shaft should look like a tunnel drift."""
    shaft_width_m: float = 2.5
    """Wall-to-wall width of a concrete (smooth) mineshaft section [m] (tunnels: width_m)."""
    shaft_jagged_extra_width_m: float = 0.4
    """Natural (jagged) mineshaft sections are this much wider, before their noise [m]."""
    shaft_height_m: float = 2.6
    """Nominal floor-to-ceiling height of a mineshaft [m]."""
    shaft_smooth_corner_m: float = 0.15
    """Corner radius of the concrete mineshaft cross-section [m] (square profile)."""
    shaft_jagged_corner_m: float = 1.0
    """Corner radius of the natural mineshaft cross-section [m] (arched profile)."""
    shaft_jagged_amplitude_m: float = 0.22
    """Typical rock-surface displacement in natural mineshaft sections [m]; 3x it bounds it."""
    shaft_jagged_max_narrowing_m: float = 0.25
    """Rock may bulge into a mineshaft by at most this much per surface [m]."""
    shaft_jagged_cell_m: float = 2.4
    """Feature length of the coarsest mineshaft rock-surface octave [m] (four octaves)."""
    shaft_roughness_cell_m: float = 10.0
    """Length scale over which mineshaft sections alternate between jagged and concrete [m]."""
    shaft_jagged_fraction: float = 0.55
    """Rough share of the mineshafts' centre lines with natural (jagged) walls, 0..1."""
    floor_undulation_m: float = 0.15
    """Typical floor height variation [m] (2-D noise)."""
    floor_undulation_cell_m: float = 8.0
    """Feature length of the floor variation [m]."""
    shape_amplitude_m: float = 1.4
    """Typical large-scale displacement of the cavern walls [m]."""
    dome_shape_fraction: float = 0.4
    """Share of the large-scale displacement left at the top of a dome (it fades linearly from
    the spring line), so the ceiling height stays close to the design."""
    shape_cell_m: float = 9.0
    """Feature length of the large-scale displacement [m] (two octaves)."""
    rough_amplitude_m: float = 0.25
    """Typical jagged roughness of every rock surface [m] (three octaves)."""
    rough_cell_m: float = 2.2
    """Feature length of the coarsest roughness octave [m]."""
    rough_max_narrowing_m: float = 0.3
    """Roughness may bulge into free space by at most this much [m]."""
    rubble_piles: int = 6
    """Number of rubble piles on the cavern floor."""
    rubble_spacing_m: float = 6.0
    """Minimum distance between rubble pile centres [m]."""
    margin_m: float = 1.0
    """Solid rock kept around the free region inside the grid [m]."""

    def __post_init__(self) -> None:
        for name in (
            "cavern_centre_m",
            "cavern_radii_m",
            "gallery_centre_m",
            "gallery_radii_m",
            "ramp_start_m",
            "ramp_end_m",
        ):
            object.__setattr__(self, name, _pair(getattr(self, name), name))
        self.shafts  # noqa: B018 - validates the polylines
        try:
            self.shaft_section  # noqa: B018 - validates the cross-section
        except InputError as error:
            raise InputError(f"chamber: the shaft_* fields give a bad {error}") from None
        if min(*self.cavern_radii_m, *self.gallery_radii_m) <= 0:
            raise InputError("chamber: cavern and gallery radii must be positive")
        if self.margin_m < 0.5:
            raise InputError("chamber: margin_m must be at least 0.5 m")
        if min(self.cavern_dome_rise_m, self.gallery_dome_rise_m) <= 0:
            raise InputError("chamber: cavern_dome_rise_m and gallery_dome_rise_m must be positive")
        if self.ramp_start_m == self.ramp_end_m:
            raise InputError("chamber: ramp_start_m and ramp_end_m must differ")
        if self.rubble_piles < 0:
            raise InputError("chamber: rubble_piles must be >= 0")

    @property
    def shafts(self) -> tuple[tuple[tuple[float, float], ...], ...]:
        """The mineshafts' centre lines as polylines of (x, y) [m]."""
        return as_polylines(self.shaft_points, self.shaft_xy_m, "chamber shafts")

    @property
    def shaft_section(self) -> DriftSection:
        """The mineshafts' cross-section and wall character (the recipe's shaft_* section fields)."""
        return DriftSection(
            width_m=self.shaft_width_m,
            jagged_extra_width_m=self.shaft_jagged_extra_width_m,
            height_m=self.shaft_height_m,
            smooth_corner_m=self.shaft_smooth_corner_m,
            jagged_corner_m=self.shaft_jagged_corner_m,
            jagged_amplitude_m=self.shaft_jagged_amplitude_m,
            jagged_max_narrowing_m=self.shaft_jagged_max_narrowing_m,
            jagged_cell_m=self.shaft_jagged_cell_m,
            roughness_cell_m=self.shaft_roughness_cell_m,
            jagged_fraction=self.shaft_jagged_fraction,
        )


def _smooth_max(a: NDArray[np.float32], b: NDArray[np.float32], blend_m: float) -> NDArray[np.float32]:
    return -smooth_min(-a, -b, blend_m)


class _Dome:
    """A vertical-walled room on a superelliptic footprint, closed by a dome.

    With u = dx / a, v = dy / b and w = max(z - spring, 0) / rise, the footprint radius is
    r = (|u|^p + |v|^p)^(1/p) (p = 2: an ellipse; larger p: squarer) and the room is
    rho = sqrt(r^2 + w^2) < 1, so the ceiling is spring + rise * sqrt(1 - r^2). The field
    (rho - 1) / |grad rho| is negative inside and close to the distance [m] near the surface.
    """

    def __init__(
        self,
        x: NDArray[np.float64],
        y: NDArray[np.float64],
        centre: tuple[float, float],
        radii: tuple[float, float],
        spring_m: float,
        rise_m: float,
        exponent: float = 2.0,
    ) -> None:
        u = np.abs((x - centre[0]) / radii[0])[:, None]
        v = np.abs((y - centre[1]) / radii[1])[None, :]
        r = np.maximum((u**exponent + v**exponent) ** (1.0 / exponent), 1e-9)
        # r * grad r = r^(2 - p) (u^(p-1) / a, v^(p-1) / b).
        scale = r ** (2.0 - exponent)
        gx = scale * u ** (exponent - 1.0) / radii[0]
        gy = scale * v ** (exponent - 1.0) / radii[1]
        self.rho2 = (r * r).astype(np.float32)[:, :, None]
        self.grad2 = (gx * gx + gy * gy).astype(np.float32)[:, :, None]
        self.spring = np.float32(spring_m)
        self.rise = np.float32(rise_m)
        # Below the spring line the field does not depend on z.
        self.wall_field = ((r - 1.0) * r / np.sqrt(np.maximum(gx * gx + gy * gy, 1e-6))).astype(np.float32)[
            :, :, None
        ]

    def field(self, z: NDArray[np.float32]) -> NDArray[np.float32]:
        """(rho - 1) rho / |rho grad rho| at heights z above the room's floor [m]."""
        if float(np.max(z)) <= self.spring:
            return self.wall_field
        w = np.maximum(z - self.spring, 0.0) / self.rise
        rho2 = self.rho2 + w * w
        grad2 = self.grad2 + (w / self.rise) ** 2
        rho = np.sqrt(rho2)
        return (rho - 1.0) * rho / np.sqrt(np.maximum(grad2, 1e-6))


def _segment_frame(
    x: NDArray[np.float64], y: NDArray[np.float64], start: tuple[float, float], end: tuple[float, float]
) -> tuple[NDArray[np.float32], NDArray[np.float32], float]:
    """Along-track distance from ``start`` (unclipped) and |cross-track| distance [m] on the grid."""
    direction = np.subtract(end, start)
    length = float(np.hypot(*direction))
    unit = direction / max(length, 1e-9)
    dx = (x - start[0])[:, None]
    dy = (y - start[1])[None, :]
    along = (dx * unit[0] + dy * unit[1]).astype(np.float32)
    across = np.abs(-dx * unit[1] + dy * unit[0]).astype(np.float32)
    return along, across, length


_MOUTH_BLEND_M = 0.8
"""Radius of the smooth union between the cavern and a mineshaft (rounds the mouth) [m]."""


def build(recipe: ChamberRecipe, resolution: float) -> VoxelGrid:
    """Voxelise the chamber world at ``resolution`` [m]; geometry does not depend on it."""
    rng = np.random.default_rng(recipe.seed)
    section = recipe.shaft_section
    shaft_points = polyline_segments(recipe.shafts).reshape(-1, 2)
    footprints = [
        np.subtract(recipe.cavern_centre_m, recipe.cavern_radii_m),
        np.add(recipe.cavern_centre_m, recipe.cavern_radii_m),
        np.subtract(recipe.gallery_centre_m, recipe.gallery_radii_m),
        np.add(recipe.gallery_centre_m, recipe.gallery_radii_m),
    ]
    top = max(
        recipe.cavern_wall_height_m + recipe.cavern_dome_rise_m,
        recipe.gallery_floor_m + recipe.gallery_wall_height_m + recipe.gallery_dome_rise_m,
    )
    # The free region may not leave this box: beyond it the rock face is flat. Around the cavern
    # the slack is about where the bounded noise could push a surface (the large-scale part
    # rarely exceeds 1 sigma at the extremes of a smooth outline); around the shafts it is the
    # bound of their wall noise.
    rough_bound = 3.0 * recipe.rough_amplitude_m
    slack_xy = recipe.shape_amplitude_m + rough_bound
    cave_lower = np.append(np.min(footprints, axis=0) - slack_xy, -3.0 * recipe.floor_undulation_m - rough_bound)
    cave_upper = np.append(np.max(footprints, axis=0) + slack_xy, top + 0.5 * slack_xy)
    shaft_reach = section.max_half_width_m + section.noise_bound_m
    envelope_lower = np.minimum(cave_lower, np.append(shaft_points.min(axis=0) - shaft_reach, cave_lower[2]))
    envelope_upper = np.maximum(cave_upper, np.append(shaft_points.max(axis=0) + shaft_reach, cave_upper[2]))
    grid_lower = envelope_lower - recipe.margin_m
    grid_upper = envelope_upper + recipe.margin_m
    axes = map_frame_axes(grid_lower, grid_upper, resolution)
    x_axis, y_axis, _ = axes

    # Noise fields, drawn in a fixed order from the seed. The cavern's lattices come first and
    # are anchored on the cavern's own box, so the shafts' layout does not reshape the cavern
    # (only its floor, which the shafts stand on too and so covers the whole grid).
    noise_lower = cave_lower - recipe.margin_m
    noise_upper = cave_upper + recipe.margin_m
    shape_noise = NoiseField(rng, noise_lower, noise_upper, recipe.shape_cell_m, octaves=2)
    rough_noise = NoiseField(rng, noise_lower, noise_upper, recipe.rough_cell_m, octaves=3, persistence=0.55)
    rock_noise = NoiseField(rng, noise_lower, noise_upper, 0.9, octaves=2)
    floor_noise = NoiseField(rng, grid_lower[:2], grid_upper[:2], recipe.floor_undulation_cell_m, octaves=2)
    piles = _rubble_piles(rng, recipe, floor_noise)

    # Column fields over (x, y).
    floor = (recipe.floor_undulation_m * floor_noise.standard_grid(x_axis, y_axis)).astype(np.float32)
    floor3 = floor[:, :, None]
    # The mineshafts: the tunnels' drifts (section, concrete / rock alternation, wall noise) on the
    # cavern's floor; their noise is drawn last, so the rubble does not depend on it either.
    shafts = Drifts(section, recipe.shafts, rng, grid_lower, grid_upper, x_axis, y_axis, floor)
    cavern = _Dome(
        x_axis,
        y_axis,
        recipe.cavern_centre_m,
        recipe.cavern_radii_m,
        recipe.cavern_wall_height_m,
        recipe.cavern_dome_rise_m,
        recipe.footprint_exponent,
    )
    gallery = _Dome(
        x_axis,
        y_axis,
        recipe.gallery_centre_m,
        recipe.gallery_radii_m,
        recipe.gallery_floor_m + recipe.gallery_wall_height_m,
        recipe.gallery_dome_rise_m,
        recipe.footprint_exponent,
    )
    along, across, ramp_length = _segment_frame(x_axis, y_axis, recipe.ramp_start_m, recipe.ramp_end_m)
    ramp_top = np.float32(recipe.gallery_floor_m) * np.minimum(along / np.float32(ramp_length), 1.0)
    ramp_surface = ramp_top - np.float32(recipe.ramp_flank_slope) * np.maximum(
        across - np.float32(0.5 * recipe.ramp_width_m), 0.0
    )
    ramp_surface3 = (ramp_surface + floor)[:, :, None]
    gallery_floor3 = floor3 + np.float32(recipe.gallery_floor_m)
    shape_scale = np.float32(recipe.shape_amplitude_m)
    fade = np.float32(1.0 - recipe.dome_shape_fraction)
    spring = np.float32(recipe.cavern_wall_height_m)
    inverse_rise = np.float32(1.0 / recipe.cavern_dome_rise_m)
    rough_scale = np.float32(recipe.rough_amplitude_m)
    narrowing = np.float32(recipe.rough_max_narrowing_m)

    # Slabs entirely outside these heights skip a primitive that cannot change their sign there
    # (the smooth unions add at most blend / 4 of free space; noise is bounded).
    noise_bound = 3.0 * (recipe.shape_amplitude_m + recipe.rough_amplitude_m)
    floor_bound = 3.0 * recipe.floor_undulation_m
    gallery_from = recipe.gallery_floor_m - floor_bound - 0.25 * recipe.blend_m - 1.0 - noise_bound
    shafts_to = section.height_m + floor_bound + section.noise_bound_m + _MOUTH_BLEND_M + 0.25
    dome_from = recipe.cavern_wall_height_m - floor_bound

    def rock(x: NDArray[np.float32], y: NDArray[np.float32], z: NDArray[np.float32]) -> NDArray[np.bool_]:
        xs, ys, zs = x.ravel(), y.ravel(), z.ravel()
        z_low, z_high = float(zs.min()), float(zs.max())
        shape = shape_noise.standard_grid(xs, ys, zs)
        if z_high > dome_from:  # the displacement fades over the dome
            shape *= shape_scale * (1.0 - fade * np.clip((z - floor3 - spring) * inverse_rise, 0.0, 1.0))
        else:
            shape *= shape_scale
        # Walls and domes get the large-scale displacement, the floors only their undulation;
        # the seam between wall and floor is rounded by 1 m.
        cave = _smooth_max(cavern.field(z - floor3) - shape, floor3 - z, 1.0)
        if z_high > gallery_from:
            high = _smooth_max(gallery.field(z - floor3) - shape, gallery_floor3 - z, 1.0)
            cave = smooth_min(cave, high, recipe.blend_m)
        if z_low < recipe.gallery_floor_m + floor_bound:
            cave = np.maximum(cave, ramp_surface3 - z)  # the ramp is rock below its surface
        # The cavern's jagged roughness; the shafts, joined after it, keep their own wall noise.
        rough = rough_noise.standard_grid(xs, ys, zs)
        rough *= rough_scale
        np.maximum(rough, -narrowing, out=rough)
        cave = cave - rough
        if z_low < shafts_to:
            cave = smooth_min(cave, shafts.field(x, y, z), _MOUTH_BLEND_M)
        return cave >= 0.0

    occupied = sample_in_slabs(axes, rock)

    for centre, radii, yaw in piles:
        stamp_rubble(occupied, axes, centre, radii, yaw, rock_noise, 0.12)

    enclose(occupied, axes, envelope_lower, envelope_upper)
    keep_largest_free_component(occupied)
    origin = np.array([axis[0] for axis in axes])
    return VoxelGrid.from_map_frame(occupied, origin, resolution)


def in_shafts(recipe: ChamberRecipe, points: ArrayLike, beyond_cavern_m: float = 3.0) -> NDArray[np.bool_]:
    """Mask (N,) of points (N, 3) [m; core NED] inside a mineshaft, away from its mouth.

    A point is in a shaft when it lies, horizontally, within the shaft's half width (its jagged
    sections' included) of a centre line and more than about ``beyond_cavern_m`` outside the
    design footprints of the cavern and the elevated area (their superellipses before noise, so
    the distance is approximate). ``scripts/ood_report.py`` reports the region.
    """
    from underground_ros.core.mapping.frames import core_to_map_points

    xy = core_to_map_points(np.asarray(points, dtype=np.float64).reshape(-1, 3))[:, 0:2]
    half_width = 0.5 * (recipe.shaft_width_m + recipe.shaft_jagged_extra_width_m)
    segments = polyline_segments(recipe.shafts)
    lateral = np.array([distance_to_segments(point[:1], point[1:], segments)[0, 0] for point in xy])
    outside = np.ones(len(xy), dtype=bool)
    for centre, radii in ((recipe.cavern_centre_m, recipe.cavern_radii_m), (recipe.gallery_centre_m, recipe.gallery_radii_m)):
        u = np.abs(xy[:, 0] - centre[0]) / radii[0]
        v = np.abs(xy[:, 1] - centre[1]) / radii[1]
        radius = (u**recipe.footprint_exponent + v**recipe.footprint_exponent) ** (1.0 / recipe.footprint_exponent)
        outside &= radius > 1.0 + beyond_cavern_m / min(radii)
    return (lateral <= half_width) & outside


def _rubble_piles(
    rng: np.random.Generator, recipe: ChamberRecipe, floor_noise: NoiseField
) -> list[tuple[NDArray[np.float64], NDArray[np.float64], float]]:
    """Rubble piles (base centre, semi-axes, yaw) on the cavern floor, clear of ramp and shafts."""
    piles: list[tuple[NDArray[np.float64], NDArray[np.float64], float]] = []
    centres: list[NDArray[np.float64]] = []
    ramp_start = np.asarray(recipe.ramp_start_m)
    ramp_end = np.asarray(recipe.ramp_end_m)
    shaft_segments = polyline_segments(recipe.shafts)
    for _ in range(5000):
        if len(piles) == recipe.rubble_piles:
            break
        angle = rng.uniform(0.0, 2.0 * np.pi)
        radius = np.sqrt(rng.uniform(0.0, 1.0)) * 0.72
        point = np.asarray(recipe.cavern_centre_m) + radius * np.array(
            [np.cos(angle) * recipe.cavern_radii_m[0], np.sin(angle) * recipe.cavern_radii_m[1]]
        )
        radii = np.array([rng.uniform(2.4, 4.0), rng.uniform(1.8, 2.8), rng.uniform(1.3, 2.3)])
        yaw = float(rng.uniform(0.0, np.pi))
        if _distance_to_segment(point, ramp_start, ramp_end) < 0.5 * recipe.ramp_width_m + radii[0] + 2.5:
            continue
        if float(distance_to_segments(point[:1], point[1:], shaft_segments)[0, 0]) < radii[0] + 4.0:
            continue
        if any(np.hypot(*(point - other)) < recipe.rubble_spacing_m for other in centres):
            continue
        base = float(recipe.floor_undulation_m * floor_noise.standard_grid(point[:1], point[1:])[0, 0]) - 0.3
        centres.append(point)
        piles.append((np.array([point[0], point[1], base]), radii, yaw))
    if len(piles) < recipe.rubble_piles:
        raise InputError(f"chamber: only {len(piles)} of {recipe.rubble_piles} rubble piles fit")
    return piles


def _distance_to_segment(point: ArrayLike, start: NDArray[np.float64], end: NDArray[np.float64]) -> float:
    point = np.asarray(point, dtype=np.float64)
    direction = end - start
    t = float(np.clip(np.dot(point - start, direction) / max(np.dot(direction, direction), 1e-12), 0.0, 1.0))
    return float(np.hypot(*(point - start - t * direction)))
