"""Voxel grid indexing and the core <-> map frame flip."""

from __future__ import annotations

import numpy as np

from underground_ros.core.mapping.frames import core_to_map_points, map_to_core_points
from underground_ros.core.mapping.voxels import VoxelGrid


def test_frame_flip_is_its_own_inverse_and_turns_z_up_into_z_down():
    points = np.random.default_rng(0).normal(size=(100, 3))
    np.testing.assert_allclose(map_to_core_points(core_to_map_points(points)), points)
    assert map_to_core_points([0.0, 0.0, 5.0])[2] == -5.0  # 5 m up is z = -5 in NED
    assert map_to_core_points([0.0, 2.0, 0.0])[1] == -2.0  # left in map is -y (right is +y in NED)


def test_from_map_frame_keeps_every_voxel_at_its_position():
    rng = np.random.default_rng(1)
    occupied_map = rng.random((5, 6, 7)) < 0.3
    origin_map = np.array([1.0, -2.0, 3.0])
    grid = VoxelGrid.from_map_frame(occupied_map, origin_map, 0.5)
    for index in np.argwhere(occupied_map):
        position_core = map_to_core_points(origin_map + index * 0.5)
        assert grid.is_occupied(position_core)
    for index in np.argwhere(~occupied_map):
        assert not grid.is_occupied(map_to_core_points(origin_map + index * 0.5))
    back, back_origin = grid.to_map_frame()
    np.testing.assert_array_equal(back, occupied_map)
    np.testing.assert_allclose(back_origin, origin_map)


def test_outside_is_occupied_and_free_extents():
    occupied = np.ones((10, 10, 10), dtype=bool)
    occupied[2:5, 3:9, 4:6] = False
    grid = VoxelGrid(occupied, np.zeros(3), 0.1)
    np.testing.assert_allclose(grid.free_extents_m(), [0.3, 0.6, 0.2])
    assert abs(grid.free_volume_m3 - 3 * 6 * 2 * 0.1**3) < 1e-12
    assert grid.is_occupied([-5.0, 0.0, 0.0]) and not grid.is_occupied([0.3, 0.5, 0.45])
