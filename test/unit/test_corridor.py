"""Sphere corridor: free spheres, overlap, coverage of the A* path, the D matrix, guards."""

from __future__ import annotations

import numpy as np
import pytest

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.planning.astar import plan_astar
from underground_ros.core.planning.corridor import Corridor, CorridorError, sphere_corridor

RES = 0.1
RADIUS = 0.12


def _field(occupied: np.ndarray) -> SignedDistanceField:
    return SignedDistanceField.from_grid(VoxelGrid(occupied=occupied, origin=np.zeros(3), resolution=RES))


def _wall_with_gap() -> np.ndarray:
    occupied = np.zeros((40, 30, 10), dtype=bool)
    occupied[19:21, :, :] = True
    occupied[19:21, 20:25, 2:8] = False
    return occupied


def _pillar_room() -> np.ndarray:
    occupied = np.zeros((40, 40, 12), dtype=bool)
    x, y = np.meshgrid(np.arange(40), np.arange(40), indexing="ij")
    occupied[(x - 20) ** 2 + (y - 19) ** 2 < 36, :] = True
    return occupied


def _l_corridor() -> np.ndarray:
    occupied = np.ones((40, 40, 10), dtype=bool)
    occupied[2:10, 2:38, 2:8] = False  # along y
    occupied[2:38, 30:38, 2:8] = False  # then along x
    return occupied


WORLDS = {
    "wall_with_gap": (_wall_with_gap, [0.5, 0.5, 0.45], [3.5, 0.5, 0.45]),
    "pillar": (_pillar_room, [0.5, 1.9, 0.55], [3.5, 1.95, 0.6]),
    "l_corridor": (_l_corridor, [0.55, 0.4, 0.45], [3.5, 3.4, 0.5]),
}


def _dense(path: np.ndarray, per_segment: int = 25) -> np.ndarray:
    fractions = np.linspace(0.0, 1.0, per_segment)[:, None, None]
    return (path[:-1] + fractions * (path[1:] - path[:-1])).reshape(-1, 3)


@pytest.fixture(params=sorted(WORLDS))
def planned(request):
    world, start, goal = WORLDS[request.param]
    sdf = _field(world())
    path = plan_astar(sdf, start, goal, RADIUS).positions
    return sdf, path, sphere_corridor(sdf, path, RADIUS)


def test_spheres_are_free_of_the_dilated_map(planned):
    sdf, _, corridor = planned
    minimum = 0.5 * RES
    grown = corridor.radii > minimum + 1e-12
    clearance = sdf.query(corridor.centers) - RADIUS
    assert np.all(corridor.radii >= minimum)
    np.testing.assert_allclose(corridor.radii[grown], clearance[grown], atol=1e-12)
    assert np.all(corridor.radii <= np.maximum(clearance, minimum) + 1e-12)
    assert grown.sum() >= 3
    # No blocked voxel centre lies in a grown sphere (a tenth of a voxel for interpolation error).
    blocked_centres = sdf.origin + np.argwhere(sdf.dilated_occupancy(RADIUS)) * RES
    inside = Corridor(corridor.centers[grown], corridor.radii[grown]).max_inside(blocked_centres)
    assert inside.max() <= 0.1 * RES
    # On every sphere's surface the field clears the margin: up to the interpolation error on a
    # grown sphere, up to the minimum radius on a minimum one (which never reaches rock).
    directions = np.random.default_rng(0).normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    surfaces = sdf.query(corridor.centers[:, None] + directions * corridor.radii[:, None, None])
    assert surfaces[grown].min() > RADIUS - 0.1 * RES
    assert surfaces.min() > RADIUS - minimum


def test_corridor_chains_from_start_to_goal_and_covers_the_path(planned):
    _, path, corridor = planned
    np.testing.assert_array_equal(corridor.centers[0], path[0])
    assert corridor.contains(path[0])
    assert corridor.signed_distance(path[-1])[-1] >= 0  # the last sphere holds the goal
    gaps = np.linalg.norm(np.diff(corridor.centers, axis=0), axis=1)
    assert np.all(gaps < corridor.radii[:-1] + corridor.radii[1:])  # consecutive spheres overlap
    np.testing.assert_allclose(gaps, corridor.radii[:-1], atol=1e-9)  # each centre on the last surface
    assert np.all(corridor.max_inside(_dense(path)) >= -1e-9)


def test_signed_distance_matrix_matches_direct_formula(planned):
    _, path, corridor = planned
    points = np.random.default_rng(1).uniform(0, 4, size=(7, 5, 3))
    matrix = corridor.signed_distance(points)
    assert matrix.shape == (7, 5, len(corridor))
    expected = np.empty_like(matrix)
    for a in range(7):
        for b in range(5):
            for v in range(len(corridor)):
                expected[a, b, v] = corridor.radii[v] - np.sqrt(np.sum((points[a, b] - corridor.centers[v]) ** 2))
    np.testing.assert_allclose(matrix, expected, atol=1e-12)
    np.testing.assert_allclose(corridor.max_inside(points), expected.max(axis=-1), atol=1e-12)
    np.testing.assert_array_equal(corridor.contains(points), expected.max(axis=-1) >= 0)


def test_narrow_passage_uses_minimum_spheres_and_terminates():
    occupied = np.ones((40, 9, 9), dtype=bool)
    occupied[2:38, 3:6, 3:6] = False  # a 3-voxel tube: only its axis is free of a 0.149 m margin
    sdf = _field(occupied)
    radius = 0.149  # the axis voxels have distance 0.15 m: clearance 0.001 m
    start, goal = [0.3, 0.4, 0.4], [3.6, 0.4, 0.4]
    path = plan_astar(sdf, start, goal, radius).positions
    minimum = 0.04
    corridor = sphere_corridor(sdf, path, radius, min_radius=minimum)
    assert np.allclose(corridor.radii, minimum)
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    assert len(corridor) <= length / minimum + 1
    assert np.all(corridor.max_inside(_dense(path)) >= -1e-9)
    with pytest.raises(CorridorError, match="more than 10 spheres"):
        sphere_corridor(sdf, path, radius, min_radius=minimum, max_spheres=10)


def test_single_sphere_when_goal_is_in_view():
    sdf = _field(np.zeros((30, 30, 30), dtype=bool))
    path = plan_astar(sdf, [1.4, 1.5, 1.5], [1.6, 1.5, 1.5], RADIUS).positions
    corridor = sphere_corridor(sdf, path, RADIUS)
    assert len(corridor) == 1
    assert corridor.radii[0] == pytest.approx(float(sdf.query([1.4, 1.5, 1.5])) - RADIUS)
    single = sphere_corridor(sdf, np.array([[1.5, 1.5, 1.5]]), RADIUS)
    assert len(single) == 1


@pytest.mark.parametrize("path", [np.zeros((0, 3)), np.zeros((4, 2)), np.array([[0.5, np.nan, 0.5]])])
def test_bad_path_raises_input_error(path):
    with pytest.raises(InputError):
        sphere_corridor(_field(np.zeros((10, 10, 10), dtype=bool)), path, RADIUS)


def test_bad_minimum_radius_raises_input_error():
    sdf = _field(np.zeros((10, 10, 10), dtype=bool))
    with pytest.raises(InputError, match="min_radius"):
        sphere_corridor(sdf, np.full((2, 3), 0.5), RADIUS, min_radius=0.0)


@pytest.mark.parametrize("radius", [float("nan"), -0.1])
def test_bad_vehicle_radius_raises_input_error(radius):
    sdf = _field(np.zeros((10, 10, 10), dtype=bool))
    with pytest.raises(InputError, match="vehicle radius"):
        sphere_corridor(sdf, np.full((2, 3), 0.5), radius)
