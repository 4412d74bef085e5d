"""The four procedural worlds (paper Fig. 2), their noise and the renderer."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import edt
import numpy as np
import pytest
import yaml
from scipy import ndimage

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.frames import map_to_core_points
from underground_ros.core.mapping.render import render_world
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.worlds import (
    WORLD_NAMES,
    WORLDS_CONFIG,
    chamber,
    generate_world,
    pillars,
    tunnels,
    world_recipe,
)
from underground_ros.core.worlds.noise import NoiseField, keep_largest_free_component

# Paper targets: extents (x, y, z) [m] and free volume [m^3], with the tolerance each must meet.
TARGETS = {
    "block": ((30.0, 30.0, 30.0), 27000.0 - 14.0**3, 0.0),
    "pillars": ((30.0, 30.0, 30.0), 27000.0 - 23 * np.pi * 30.0, 0.0),
    "tunnels": ((31.0, 59.0, 4.0), 536.0, 0.15),
    "chamber": ((41.0, 62.0, 11.0), 11492.0, 0.15),
}
PROCEDURAL = ("pillars", "tunnels", "chamber")


@pytest.fixture(scope="module")
def grids_02() -> dict[str, VoxelGrid]:
    """Every world at 0.2 m, built once for the module."""
    return {name: generate_world(name, 0.2) for name in WORLD_NAMES}


@pytest.fixture(scope="module")
def grids_04() -> dict[str, VoxelGrid]:
    """Every world at 0.4 m."""
    return {name: generate_world(name, 0.4) for name in WORLD_NAMES}


# --------------------------------------------------------------------------- registry


def test_unknown_world_is_an_input_error_listing_the_valid_names() -> None:
    with pytest.raises(InputError) as caught:
        generate_world("mines_of_moria", 0.2)
    message = str(caught.value)
    assert "\n" not in message
    assert all(name in message for name in WORLD_NAMES)


def test_bad_resolution_and_bad_override_are_input_errors() -> None:
    with pytest.raises(InputError):
        generate_world("block", 0.0)
    with pytest.raises(InputError, match="unknown"):
        generate_world("block", 1.0, {"no_such_field": 1})
    with pytest.raises(InputError):
        generate_world("tunnels", 1.0, {"drift_points": [3]})  # 3 points but 20 coordinates


def test_yaml_recipes_are_ros_parameters_and_parse(tmp_path: Path) -> None:
    document = yaml.safe_load(WORLDS_CONFIG.read_text())
    worlds = document["/**"]["ros__parameters"]["worlds"]
    assert set(worlds) == set(WORLD_NAMES)
    for name, values in worlds.items():
        for key, value in values.items():
            # ROS 2 parameters: scalars or flat homogeneous arrays, never nested lists.
            if isinstance(value, list):
                assert value and len({type(item) for item in value}) == 1, (name, key)
                assert not isinstance(value[0], (list, dict)), (name, key)
            else:
                assert isinstance(value, (bool, int, float, str)), (name, key)
        recipe = world_recipe(name)
        assert type(recipe).__name__.lower().startswith(name)


def test_overrides_change_the_recipe() -> None:
    assert world_recipe("pillars", {"seed": 9}).seed == 9
    assert world_recipe("pillars").seed != 9


# --------------------------------------------------------------------------- geometry contract


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_extents_and_free_volume_match_the_paper(grids_02: dict[str, VoxelGrid], name: str) -> None:
    grid = grids_02[name]
    extents, volume, tolerance = TARGETS[name]
    measured = grid.free_extents_m()
    if tolerance == 0.0:  # handcrafted worlds: exact to within a voxel
        np.testing.assert_allclose(measured, extents, atol=grid.resolution + 1e-9)
    else:
        np.testing.assert_allclose(measured, extents, rtol=tolerance)
    if name == "block":
        assert grid.free_volume_m3 == pytest.approx(volume, abs=1e-6)
    elif name == "pillars":  # voxelised circles: within a percent
        assert grid.free_volume_m3 == pytest.approx(volume, rel=0.01)
    else:
        assert grid.free_volume_m3 == pytest.approx(volume, rel=tolerance)


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_worlds_are_enclosed_with_a_rock_margin(grids_02: dict[str, VoxelGrid], name: str) -> None:
    grid = grids_02[name]
    occupied = grid.occupied
    for axis in range(3):
        assert np.take(occupied, 0, axis=axis).all() and np.take(occupied, -1, axis=axis).all()
        free_along = np.flatnonzero((~occupied).any(axis=tuple(b for b in range(3) if b != axis)))
        margin_voxels = int(round(0.9 / grid.resolution))
        assert free_along[0] >= margin_voxels
        assert free_along[-1] <= occupied.shape[axis] - 1 - margin_voxels
    # Points outside the grid count as rock too.
    assert grid.is_occupied(grid.upper + 1.0)


@pytest.mark.parametrize("name", ("tunnels", "chamber"))
def test_free_space_is_one_connected_component(grids_02: dict[str, VoxelGrid], name: str) -> None:
    _, count = ndimage.label(~grids_02[name].occupied)
    assert count == 1


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_resolutions_agree(grids_02: dict[str, VoxelGrid], grids_04: dict[str, VoxelGrid], name: str) -> None:
    fine, coarse = grids_02[name], grids_04[name]
    assert coarse.free_volume_m3 == pytest.approx(fine.free_volume_m3, rel=0.05)
    np.testing.assert_allclose(coarse.free_extents_m(), fine.free_extents_m(), atol=2 * coarse.resolution)


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_same_seed_same_world(grids_04: dict[str, VoxelGrid], name: str) -> None:
    again = generate_world(name, 0.4)
    np.testing.assert_array_equal(again.occupied, grids_04[name].occupied)
    np.testing.assert_array_equal(again.origin, grids_04[name].origin)


@pytest.mark.parametrize("name", PROCEDURAL)
def test_different_seed_different_world(grids_04: dict[str, VoxelGrid], name: str) -> None:
    seed = world_recipe(name).seed
    other = generate_world(name, 0.4, {"seed": seed + 1})
    assert other.shape != grids_04[name].shape or not np.array_equal(other.occupied, grids_04[name].occupied)


# --------------------------------------------------------------------------- per world


def test_block_hole_is_at_the_centre(grids_02: dict[str, VoxelGrid]) -> None:
    grid = grids_02["block"]
    centre = map_to_core_points([15.0, 15.0, 15.0])
    assert grid.is_occupied(centre)
    inside_block = map_to_core_points([[8.2, 8.2, 8.2], [21.8, 21.8, 21.8], [8.2, 21.8, 15.0]])
    assert grid.is_occupied(inside_block).all()
    corners = np.array([[x, y, z] for x in (0.3, 29.7) for y in (0.3, 29.7) for z in (0.3, 29.7)])
    assert not grid.is_occupied(map_to_core_points(corners)).any()
    just_outside = map_to_core_points([[7.8, 15.0, 15.0], [15.0, 22.2, 15.0], [15.0, 15.0, 7.8]])
    assert not grid.is_occupied(just_outside).any()
    # Map frame z is up: the floor of the free cube is at z = 0, i.e. core z = 0 with +z down.
    assert grid.is_occupied(map_to_core_points([15.0, 15.0, -0.3]))


def test_pillars_are_spaced_and_floor_to_ceiling(grids_02: dict[str, VoxelGrid]) -> None:
    recipe = world_recipe("pillars")
    centres = pillars.pillar_centres(recipe)
    assert centres.shape == (23, 2)
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1) + np.eye(len(centres)) * 1e9
    assert gaps.min() >= recipe.min_spacing_m
    assert centres.min() >= recipe.wall_clearance_m and centres.max() <= 30.0 - recipe.wall_clearance_m
    grid = grids_02["pillars"]
    heights = np.linspace(0.3, 29.7, 7)
    for cx, cy in centres:
        axis_points = map_to_core_points(np.column_stack([np.full(7, cx), np.full(7, cy), heights]))
        assert grid.is_occupied(axis_points).all()
    with pytest.raises(InputError):
        pillars.pillar_centres(dataclasses.replace(recipe, count=200, max_tries=2000))


def test_tunnel_passages_stay_wide(grids_02: dict[str, VoxelGrid]) -> None:
    """Spheres of 0.9 m radius (a 1.8 m passage) still travel the whole network."""
    grid = grids_02["tunnels"]
    clearance = edt.edt(~grid.occupied, anisotropy=(grid.resolution,) * 3)
    labels, _ = ndimage.label(clearance >= 0.9)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    biggest = labels == np.argmax(sizes)
    reach = VoxelGrid(occupied=~biggest, origin=grid.origin, resolution=grid.resolution).free_extents_m()
    # Sphere centres stay >= 0.9 m from the walls, so they span the extents minus ~2 x 1 m.
    assert np.all(reach[:2] >= grid.free_extents_m()[:2] - 2.5)


def test_tunnel_walls_alternate_between_jagged_and_smooth() -> None:
    recipe = dataclasses.replace(world_recipe("tunnels"), rubble_piles=0, barrels=0)

    def surface_per_volume(jagged_fraction: float) -> float:
        grid = tunnels.build(dataclasses.replace(recipe, jagged_fraction=jagged_fraction), 0.25)
        faces = sum(int(np.count_nonzero(np.diff(grid.occupied, axis=a))) for a in range(3))
        return faces * grid.resolution**2 / grid.free_volume_m3

    # Flat concrete has the least surface for its volume, natural rock much more; the recipe's
    # mix of sections lies in between.
    smooth, mixed, rough = (surface_per_volume(f) for f in (0.0, recipe.jagged_fraction, 1.0))
    assert rough > 1.1 * smooth
    assert smooth < mixed < rough


def test_chamber_has_a_ramp_to_an_elevated_area(grids_02: dict[str, VoxelGrid]) -> None:
    recipe = world_recipe("chamber")
    grid = grids_02["chamber"]
    occupied_map, origin = grid.to_map_frame()

    def floor_at(x: float, y: float) -> float:
        i, j = (int(round((v - o) / grid.resolution)) for v, o in zip((x, y), origin[:2], strict=True))
        column = ~occupied_map[i, j]
        assert column.any()
        return float(origin[2] + np.argmax(column) * grid.resolution)

    start, end = np.array(recipe.ramp_start_m), np.array(recipe.ramp_end_m)
    heights = [floor_at(*(start + t * (end - start))) for t in (0.05, 0.5, 0.95)]
    assert heights[0] < 1.0
    assert heights[1] == pytest.approx(0.5 * recipe.gallery_floor_m, abs=0.8)
    assert heights[2] == pytest.approx(recipe.gallery_floor_m, abs=0.8)
    # The elevated area: a shelf of free columns whose floor is at the gallery's height.
    gx, gy = recipe.gallery_centre_m
    assert floor_at(gx, gy + 2.0) == pytest.approx(recipe.gallery_floor_m, abs=0.8)
    # Its mineshafts have the tunnels' section (2.5 to 2.9 m by 2.6 m): a 1 m sphere passes along them.
    clearance = edt.edt(~grid.occupied, anisotropy=(grid.resolution,) * 3)
    core_clearance = VoxelGrid(occupied=clearance < 1.0, origin=grid.origin, resolution=grid.resolution)
    for line in recipe.shafts:
        x, y = line[-1]
        heights = np.arange(0.5, 3.0, 0.2)
        points = map_to_core_points(
            np.column_stack([np.full_like(heights, x), np.full_like(heights, y), heights])
        )
        # Near the far end of the shaft (1.5 m in from its face) some height has 1 m clearance.
        direction = np.subtract(line[-1], line[-2])
        inward = -1.5 * direction / np.linalg.norm(direction)
        points[:, 0] += inward[0]
        points[:, 1] -= inward[1]  # core y = -map y
        assert not core_clearance.is_occupied(points).all()


def test_chamber_shafts_are_tunnels_drifts_clear_of_the_cavern(grids_02: dict[str, VoxelGrid]) -> None:
    """The shafts have the tunnels' section, and a long stretch of each sees nothing but itself."""
    recipe = world_recipe("chamber")
    assert recipe.shaft_section == world_recipe("tunnels").section
    grid = grids_02["chamber"]
    occupied_map, origin = grid.to_map_frame()
    x_axis, y_axis = (origin[a] + grid.resolution * np.arange(occupied_map.shape[a]) for a in range(2))
    free_columns = (~occupied_map).any(axis=2)
    # A shaft is free out to its widest half width plus the wall noise (and a voxel) from its line.
    reach = recipe.shaft_section.max_half_width_m + recipe.shaft_section.noise_bound_m + grid.resolution
    # The 6 x 6 x 6 m neighbourhood of the learned models, around a vehicle anywhere across the shaft.
    half_patch = 3.0 + 0.5 * recipe.shaft_width_m
    for line in recipe.shafts:
        lateral = tunnels.distance_to_segments(x_axis, y_axis, tunnels.polyline_segments([line]))
        assert lateral[free_columns].min() < 0.5 * recipe.shaft_width_m  # the shaft is there
        clear_m = 0.0
        points = np.asarray(line)
        for a, b in zip(points[:-1], points[1:], strict=True):
            length = float(np.linalg.norm(b - a))
            for t in np.arange(0.125, length, 0.25) / length:
                x, y = a + t * (b - a)
                window = np.ix_(np.abs(x_axis - x) <= half_patch, np.abs(y_axis - y) <= half_patch)
                free_here = free_columns[window]
                # No free column in the patch's footprint beyond this shaft: no cavern, no other shaft.
                if free_here.any() and lateral[window][free_here].max() <= reach:
                    clear_m += 0.25
        assert clear_m >= 12.0, (line, clear_m)


def test_the_shaft_region_holds_free_shaft_points_and_no_cavern(grids_02: dict[str, VoxelGrid]) -> None:
    """``chamber.in_shafts`` (the OOD report's region): free points it selects lie in a narrow drift."""
    from underground_ros.core.mapping.sdf import SignedDistanceField

    recipe = world_recipe("chamber")
    field = SignedDistanceField.from_grid(grids_02["chamber"])
    rng = np.random.default_rng(0)
    lower, upper = field.lower, field.upper
    points = rng.uniform(lower, upper, (40000, 3))
    points = points[field.query(points) > 0.25]
    inside = chamber.in_shafts(recipe, points)
    assert inside.sum() > 50
    # A shaft is at most 2.9 m wide plus noise: nothing in it is 1.6 m from rock; the cavern is mostly farther.
    assert field.query(points[inside]).max() < 1.6
    assert np.mean(field.query(points[~inside]) > 1.6) > 0.3
    cavern_centre = map_to_core_points([[*recipe.cavern_centre_m, 2.0]])
    assert not chamber.in_shafts(recipe, cavern_centre)[0]


def test_chamber_recipe_validates() -> None:
    with pytest.raises(InputError):
        chamber.ChamberRecipe(shaft_width_m=1.0)
    with pytest.raises(InputError, match="shaft_"):
        chamber.ChamberRecipe(shaft_jagged_corner_m=2.0)
    with pytest.raises(InputError):
        chamber.ChamberRecipe(cavern_centre_m=(1.0, 2.0, 3.0))


@pytest.mark.parametrize(
    "bad",
    [{"width_m": 1.5}, {"height_m": 1.9}, {"jagged_fraction": 1.2}, {"jagged_amplitude_m": -0.1},
     {"jagged_corner_m": 1.4}, {"smooth_corner_m": -0.1}, {"roughness_cell_m": 0.0}],
)
def test_drift_section_validates(bad: dict) -> None:
    with pytest.raises(InputError, match="drift section"):
        tunnels.DriftSection(**bad)
    assert tunnels.DriftSection() == world_recipe("tunnels").section


# --------------------------------------------------------------------------- noise


def test_noise_grid_and_scattered_sampling_agree() -> None:
    field = NoiseField(3, [0.0, -2.0, 1.0], [10.0, 8.0, 5.0], 2.0, octaves=3)
    axes = [np.linspace(0.0, 10.0, 17), np.linspace(-2.0, 8.0, 13), np.linspace(1.0, 5.0, 7)]
    on_grid = field.sample_grid(*axes)
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    np.testing.assert_allclose(on_grid, field.sample(points), atol=1e-5)
    assert on_grid.dtype == np.float32


def test_noise_is_bounded_deterministic_and_resolution_free() -> None:
    field = NoiseField(7, [0.0, 0.0], [40.0, 40.0], 3.0, octaves=2)
    rng = np.random.default_rng(0)
    values = field.sample(rng.uniform(0.0, 40.0, size=(20000, 2)))
    assert np.all(np.abs(values) <= 1.0)
    assert float(values.std()) == pytest.approx(field.std, rel=0.15)
    again = NoiseField(7, [0.0, 0.0], [40.0, 40.0], 3.0, octaves=2)
    other = NoiseField(8, [0.0, 0.0], [40.0, 40.0], 3.0, octaves=2)
    point = np.array([[12.3, 4.5]])
    assert again.sample(point) == field.sample(point)
    assert other.sample(point) != field.sample(point)
    # The value at a position does not depend on the grid it is sampled on.
    coarse = field.sample_grid(np.arange(0.0, 40.0, 0.4), np.arange(0.0, 40.0, 0.4))
    fine = field.sample_grid(np.arange(0.0, 40.0, 0.1), np.arange(0.0, 40.0, 0.1))
    np.testing.assert_allclose(coarse, fine[::4, ::4], atol=1e-5)
    # Continuity: neighbouring samples 1 cm apart differ very little.
    nearby = field.sample(np.array([[12.3, 4.5], [12.31, 4.5]]))
    assert abs(float(nearby[1] - nearby[0])) < 0.02


def test_keep_largest_free_component_fills_pockets() -> None:
    occupied = np.ones((10, 10, 10), dtype=bool)
    occupied[1:6, 1:6, 1:6] = False
    occupied[8, 8, 8] = False
    assert keep_largest_free_component(occupied) == 1
    assert occupied[8, 8, 8] and not occupied[3, 3, 3]


# --------------------------------------------------------------------------- render


def test_render_world_writes_a_png(tmp_path: Path) -> None:
    grid = generate_world("block", 1.0)
    starts = map_to_core_points([[2.0, 2.0, 2.0], [25.0, 3.0, 10.0]])
    goals = map_to_core_points([[28.0, 28.0, 28.0], [4.0, 27.0, 20.0]])
    out = tmp_path / "deep" / "block.png"
    render_world(grid, out, "block", starts_core=starts, goals_core=goals)
    data = out.read_bytes()
    assert len(data) > 5000 and data[:8] == b"\x89PNG\r\n\x1a\n"
    render_world(grid, tmp_path / "plain.png", "block without tasks")
    assert (tmp_path / "plain.png").stat().st_size > 5000


@pytest.mark.parametrize(
    ("name", "overrides"),
    [("chamber", {"cavern_dome_rise_m": 0.0}), ("chamber", {"ramp_end_m": [29.5, 23.0]}),
     ("tunnels", {"rubble_piles": -1}), ("tunnels", {"barrels": -2})],
)
def test_impossible_recipes_are_input_errors(name, overrides):
    from underground_ros.core.errors import InputError
    from underground_ros.core.worlds import generate_world

    with pytest.raises(InputError):
        generate_world(name, 1.0, overrides)


def test_resolution_that_is_not_a_number_is_an_input_error():
    from underground_ros.core.errors import InputError
    from underground_ros.core.worlds import generate_world

    with pytest.raises(InputError, match="number"):
        generate_world("block", "fine")
