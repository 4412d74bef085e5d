"""A* on the dilated voxel map: optimality against a reference Dijkstra, validity, input errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.planning.astar import AstarPlanner, NoPathError, plan_astar

RES = 0.1
RADIUS = 0.12  # blocks rock plus a one-voxel margin at 0.1 m


def _field(occupied: np.ndarray, resolution: float = RES) -> SignedDistanceField:
    return SignedDistanceField.from_grid(VoxelGrid(occupied=occupied, origin=np.zeros(3), resolution=resolution))


def _reference_distances(blocked: np.ndarray, source: tuple[int, int, int]) -> np.ndarray:
    """Dijkstra (scipy) on the 26-connected graph of free voxels, edge = step length [voxel]."""
    shape = blocked.shape
    flat_index = np.arange(blocked.size).reshape(shape)
    rows, cols, weights = [], [], []
    for di in range(-1, 2):
        for dj in range(-1, 2):
            for dk in range(-1, 2):
                if (di, dj, dk) <= (0, 0, 0):
                    continue  # each undirected edge once
                here = tuple(slice(max(-d, 0), n - max(d, 0)) for d, n in zip((di, dj, dk), shape, strict=True))
                there = tuple(slice(max(d, 0), n - max(-d, 0)) for d, n in zip((di, dj, dk), shape, strict=True))
                both_free = ~blocked[here] & ~blocked[there]
                rows.append(flat_index[here][both_free])
                cols.append(flat_index[there][both_free])
                weights.append(np.full(both_free.sum(), np.sqrt(di * di + dj * dj + dk * dk)))
    graph = coo_matrix(
        (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(blocked.size, blocked.size)
    ).tocsr()
    source_flat = int(np.ravel_multi_index(source, shape))
    return dijkstra(graph, directed=False, indices=source_flat).reshape(shape)


def _check_valid(result, planner: AstarPlanner, start, goal) -> None:
    indices = result.indices
    assert not planner.blocked[indices[:, 0], indices[:, 1], indices[:, 2]].any()
    steps = np.abs(np.diff(indices, axis=0))
    assert np.all(steps.max(axis=1) == 1)  # 26-neighbours, never standing still
    np.testing.assert_array_equal(result.positions[0], start)
    np.testing.assert_array_equal(result.positions[-1], goal)
    polyline = np.linalg.norm(np.diff(result.positions, axis=0), axis=1).sum()
    assert result.length_m == pytest.approx(polyline, abs=1e-12)


def _random_maze() -> np.ndarray:
    rng = np.random.default_rng(7)
    return rng.random((16, 13, 9)) < 0.3


def _pillar_room() -> np.ndarray:
    occupied = np.zeros((30, 24, 10), dtype=bool)
    occupied[8:12, 5:19, :] = True
    occupied[18:22, 0:10, 2:] = True
    occupied[18:22, 14:24, :8] = True
    occupied[14:16, 10:14, 3:7] = True
    return occupied


@pytest.mark.parametrize(("world", "radius"), [(_random_maze, 0.0), (_pillar_room, RADIUS)])
def test_length_matches_reference_dijkstra(world, radius):
    sdf = _field(world())
    planner = AstarPlanner(sdf, radius)
    free = np.argwhere(~planner.blocked)
    rng = np.random.default_rng(0)
    checked = 0
    for source in free[rng.choice(len(free), size=4, replace=False)]:
        reference = _reference_distances(planner.blocked, tuple(source))
        reachable = np.argwhere(np.isfinite(reference) & (reference > 0))
        for target in reachable[rng.choice(len(reachable), size=6, replace=False)]:
            start, goal = sdf.origin + source * RES, sdf.origin + target * RES
            result = planner.plan(start, goal)
            assert result.length_m == pytest.approx(reference[tuple(target)] * RES, abs=1e-9)
            _check_valid(result, planner, start, goal)
            assert result.expanded >= len(result.indices)
            checked += 1
    assert checked == 24


def test_off_centre_endpoints_are_kept_exactly():
    sdf = _field(_pillar_room())
    planner = AstarPlanner(sdf, RADIUS)
    start, goal = np.array([0.43, 0.57, 0.44]), np.array([2.66, 1.21, 0.52])
    result = planner.plan(start, goal)
    _check_valid(result, planner, start, goal)
    np.testing.assert_allclose(result.positions[1:-1], sdf.origin + result.indices * RES)
    assert result.seconds > 0


def test_path_through_wall_goes_through_the_gap():
    occupied = np.zeros((40, 30, 8), dtype=bool)
    occupied[19:21, :, :] = True
    occupied[19:21, 20:25, :] = False  # the only gap: y in [2.0, 2.4] m
    sdf = _field(occupied)
    planner = AstarPlanner(sdf, RADIUS)
    result = planner.plan([0.5, 0.5, 0.35], [3.5, 0.5, 0.35])
    in_wall = result.positions[(result.positions[:, 0] > 1.85) & (result.positions[:, 0] < 2.15)]
    assert len(in_wall) > 0
    assert np.all((in_wall[:, 1] > 1.95) & (in_wall[:, 1] < 2.45))
    _check_valid(result, planner, np.array([0.5, 0.5, 0.35]), np.array([3.5, 0.5, 0.35]))
    # Any path through the gap (x in [1.9, 2.1], y >= 2.0) is at least 2 * hypot(1.4, 1.5) long.
    assert result.length_m > 2 * np.hypot(1.4, 1.5)


def test_straight_line_in_open_space_is_exact():
    sdf = _field(np.zeros((30, 12, 12), dtype=bool))
    result = plan_astar(sdf, [0.5, 0.6, 0.6], [2.5, 0.6, 0.6], RADIUS)
    assert result.length_m == pytest.approx(2.0, abs=1e-12)
    assert len(result.indices) == 21
    assert result.expanded == 21  # the tie-break towards the goal walks straight there
    same = plan_astar(sdf, [0.5, 0.6, 0.6], [0.52, 0.6, 0.6], RADIUS)
    assert len(same.indices) == 1
    assert same.length_m == pytest.approx(0.02, abs=1e-12)


@pytest.mark.parametrize(
    ("start", "goal", "words"),
    [
        ([2.0, 0.5, 0.35], [3.5, 0.5, 0.35], ("start", "inside rock")),
        ([0.5, 0.5, 0.35], [2.0, 2.9, 0.35], ("goal", "inside rock")),
        ([1.78, 0.5, 0.35], [3.5, 0.5, 0.35], ("start", "within the vehicle radius")),
        ([0.5, 0.5, 0.35], [0.5, 0.5, -0.2], ("goal", "outside the map")),
        ([9.0, 0.5, 0.35], [0.5, 0.5, 0.35], ("start", "outside the map")),
        ([np.nan, 0.5, 0.35], [0.5, 0.5, 0.35], ("start", "finite")),
    ],
)
def test_bad_start_or_goal_raises_input_error(start, goal, words):
    occupied = np.zeros((40, 30, 8), dtype=bool)
    occupied[19:21, :, :] = True
    planner = AstarPlanner(_field(occupied), RADIUS)
    with pytest.raises(InputError) as caught:
        planner.plan(start, goal)
    message = str(caught.value)
    assert not isinstance(caught.value, NoPathError)
    assert "\n" not in message
    for word in words:
        assert word in message


def test_sealed_room_raises_no_path():
    occupied = np.zeros((30, 20, 8), dtype=bool)
    occupied[14:16, :, :] = True  # a full wall: two sealed halves
    with pytest.raises(NoPathError, match="no collision-free path from start"):
        plan_astar(_field(occupied), [0.5, 0.5, 0.35], [2.5, 0.5, 0.35], RADIUS)
    assert issubclass(NoPathError, InputError)


def test_free_point_in_a_blocked_voxel_snaps_to_a_free_neighbour():
    occupied = np.zeros((20, 20, 8), dtype=bool)
    occupied[10:, :, :] = True  # rock from x = 0.95 m; centre x = 0.9 has distance 0.05 m
    sdf = _field(occupied)
    radius = 0.09  # blocks the x = 0.9 m voxels, frees x = 0.8 m ones (0.15 m)
    planner = AstarPlanner(sdf, radius)
    start = np.array([0.855, 1.0, 0.35])  # in the x = 0.9 m voxel, interpolated distance 0.095 m
    assert planner.blocked[tuple(np.floor((start - sdf.origin + RES / 2) / RES).astype(int))]
    assert float(sdf.query(start)) > radius
    result = planner.plan(start, [0.2, 1.0, 0.35])
    np.testing.assert_array_equal(result.indices[0], [8, 10, 3])
    _check_valid(result, planner, start, np.array([0.2, 1.0, 0.35]))
