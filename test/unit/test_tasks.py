"""Stored task sets: valid by docs/DESIGN.md's definition, and regenerated identically from their seed."""

from __future__ import annotations

import numpy as np
import pytest

from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.tasks import generate_tasks, load_tasks, reachable_mask, save_tasks
from underground_ros.core.mapping.world import load_world
from underground_ros.core.params import QuadrotorParams, TaskSetParams, load_params
from underground_ros.core.worlds import WORLD_NAMES

QUAD = QuadrotorParams()
TASK_PARAMS = load_params(TaskSetParams, "tasks")


@pytest.mark.parametrize("name", WORLD_NAMES)
def test_stored_tasks_are_valid_and_regenerate_identically(name):
    world = load_world(name, resolution=TASK_PARAMS.resolution)
    stored = load_tasks(name)
    assert len(stored) == TASK_PARAMS.count == 100
    regenerated = generate_tasks(name, world.sdf, TASK_PARAMS, QUAD)
    for a, b in zip(stored, regenerated, strict=True):
        np.testing.assert_allclose(a.start, b.start, atol=1e-9)
        np.testing.assert_allclose(a.goal, b.goal, atol=1e-9)
    starts = np.array([t.start for t in stored])
    goals = np.array([t.goal for t in stored])
    assert np.all(np.linalg.norm(goals - starts, axis=1) > TASK_PARAMS.min_separation_m)
    clearance = TASK_PARAMS.clearance_radii * QUAD.radius
    assert np.all(world.sdf.query(starts) >= clearance - 1e-6)
    assert np.all(world.sdf.query(goals) >= clearance - 1e-6)
    reachable = reachable_mask(world.sdf, QUAD.radius)
    for points in (starts, goals):
        index = world.grid.index_of(points)
        assert reachable[index[:, 0], index[:, 1], index[:, 2]].all()
    assert len({tuple(t.start) for t in stored}) > 90  # not one pair repeated


def test_round_trip_through_the_map_frame_file(tmp_path):
    world = load_world("block", resolution=0.5)
    params = TaskSetParams(count=5, resolution=0.5)
    tasks = generate_tasks("block", world.sdf, params, QUAD)
    path = tmp_path / "block.json"
    save_tasks(path, "block", tasks, params)
    loaded = load_tasks("block", path)
    for a, b in zip(tasks, loaded, strict=True):
        np.testing.assert_allclose(a.start, b.start)
        np.testing.assert_allclose(a.goal, b.goal)
    assert '"frame": "map"' in path.read_text()


def test_damaged_or_missing_task_files_are_refused(tmp_path):
    with pytest.raises(InputError, match="no stored task set"):
        load_tasks("nowhere", tmp_path / "nowhere.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"frame": "map", "tasks": [{"index": 0}]}')
    with pytest.raises(InputError, match="damaged"):
        load_tasks("bad", bad)
