"""Point-to-point tasks: start and goal pairs drawn from a world's free space, stored per world.

A task (docs/DESIGN.md, "Task and metrics") is a start and a goal in free space, more than 25 m apart, each with clearance
of at least 2r, both in the part of free space a vehicle of radius r can actually reach from
the other; the vehicle starts at rest and level
(:func:`underground_ros.core.vehicle.dynamics.hover_state`). One hundred tasks per world are drawn from a
fixed seed and stored in ``maps/tasks/<world>.json`` (positions in the map frame, z up, so the
file reads like the scene in a viewer); :func:`load_tasks` returns them in the core frame.
"""

from __future__ import annotations

import dataclasses
import json
import zlib
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.frames import core_to_map_points, map_to_core_points
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams, TaskSetParams
from underground_ros.core.paths import TASKS_DIR

__all__ = ["Task", "reachable_mask", "generate_tasks", "save_tasks", "load_tasks", "task_file"]

_POSITION_DECIMALS = 3


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """One start/goal pair.

    Attributes:
        index: position in the world's task set.
        start: (3,) start position [m; core NED].
        goal: (3,) goal position [m; core NED].
    """

    index: int
    start: NDArray[np.float64]
    goal: NDArray[np.float64]

    @property
    def distance_m(self) -> float:
        """Straight-line start-goal distance [m]."""
        return float(np.linalg.norm(self.goal - self.start))


def reachable_mask(sdf: SignedDistanceField, radius: float) -> NDArray[np.bool_]:
    """Largest 26-connected region where a vehicle centre keeps more than ``radius`` [m] from rock."""
    allowed = sdf.values > radius
    labels, count = ndimage.label(allowed, structure=np.ones((3, 3, 3), dtype=bool))
    if count == 0:
        raise InputError("the world has no free space wide enough for the vehicle")
    sizes = np.bincount(labels.ravel())[1:]
    return labels == (int(np.argmax(sizes)) + 1)


def _world_seed(world: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(world.encode())])


def generate_tasks(world: str, sdf: SignedDistanceField, params: TaskSetParams, quadrotor: QuadrotorParams) -> list[Task]:
    """Draw ``params.count`` tasks for ``world`` deterministically from ``params.seed``.

    Starts and goals are voxel centres of the reachable region with clearance at least
    ``params.clearance_radii * radius``; pairs closer than ``params.min_separation_m`` are redrawn.

    Raises:
        InputError: the world has no pair of points far enough apart.
    """
    clearance = params.clearance_radii * quadrotor.radius
    candidates = np.argwhere(reachable_mask(sdf, quadrotor.radius) & (sdf.values >= clearance))
    if len(candidates) < 2:
        raise InputError(f"world '{world}' has no free point with {clearance} m clearance")
    positions = sdf.origin + candidates * sdf.resolution
    rng = _world_seed(world, params.seed)
    tasks: list[Task] = []
    attempts = 0
    while len(tasks) < params.count:
        attempts += 1
        if attempts > 1000 * params.count:
            raise InputError(f"world '{world}' has too few start/goal pairs more than {params.min_separation_m} m apart")
        start, goal = positions[rng.integers(len(positions), size=2)]
        if np.linalg.norm(goal - start) > params.min_separation_m:
            tasks.append(Task(len(tasks), np.round(start, _POSITION_DECIMALS), np.round(goal, _POSITION_DECIMALS)))
    return tasks


def task_file(world: str) -> Path:
    """Where the stored task set of ``world`` lives."""
    return TASKS_DIR / f"{world}.json"


def save_tasks(path: Path, world: str, tasks: list[Task], params: TaskSetParams) -> None:
    """Write a task set as JSON, positions in the map frame (z up) [m]."""
    document = {
        "world": world,
        "frame": "map",
        "units": "m",
        "description": "start/goal pairs; positions in the map frame (x forward, y left, z up)",
        "generator": dataclasses.asdict(params),
        "tasks": [
            {
                "index": task.index,
                "start": [round(float(v), _POSITION_DECIMALS) for v in core_to_map_points(task.start)],
                "goal": [round(float(v), _POSITION_DECIMALS) for v in core_to_map_points(task.goal)],
            }
            for task in tasks
        ],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document, indent=1) + "\n")


def load_tasks(world: str, path: Path | None = None) -> list[Task]:
    """Read a stored task set; positions come back in the core frame.

    Raises:
        InputError: no task set for that world, or the file is damaged.
    """
    path = path if path is not None else task_file(world)
    try:
        document = json.loads(Path(path).read_text())
        if document.get("frame") != "map":
            raise ValueError("frame must be 'map'")
        return [
            Task(int(item["index"]), map_to_core_points(item["start"]), map_to_core_points(item["goal"]))
            for item in document["tasks"]
        ]
    except FileNotFoundError:
        raise InputError(f"no stored task set for world '{world}' ({path})") from None
    except (ValueError, KeyError, TypeError) as error:
        raise InputError(f"task file {path} is damaged: {error}") from None
