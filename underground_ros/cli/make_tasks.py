"""``make_tasks.py --world W|all [--check]``: draw (or verify) the stored task sets in maps/tasks/."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import numpy as np

from underground_ros.cli.common import EXIT_FAILED, EXIT_OK, emit

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Regenerate each world's tasks from the fixed seed; with --check, compare with the stored file."""
    from underground_ros.core.evaluation.tasks import generate_tasks, load_tasks, save_tasks, task_file
    from underground_ros.core.mapping.world import load_world
    from underground_ros.core.params import QuadrotorParams, TaskSetParams, load_params
    from underground_ros.core.worlds import WORLD_NAMES

    parser = argparse.ArgumentParser(prog="make_tasks.py", description=__doc__)
    parser.add_argument("--world", default="all", choices=(*WORLD_NAMES, "all"))
    parser.add_argument("--check", action="store_true", help="verify the stored sets instead of writing them")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    params = load_params(TaskSetParams, "tasks")
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    worlds = WORLD_NAMES if args.world == "all" else (args.world,)
    result: dict[str, dict] = {}
    all_match = True
    for name in worlds:
        world = load_world(name, resolution=params.resolution)
        tasks = generate_tasks(name, world.sdf, params, quadrotor)
        if args.check:
            stored = load_tasks(name)
            match = len(stored) == len(tasks) and all(
                np.allclose(a.start, b.start, atol=1e-6) and np.allclose(a.goal, b.goal, atol=1e-6)
                for a, b in zip(stored, tasks, strict=True)
            )
            all_match &= match
            result[name] = {"tasks": len(tasks), "matches_stored": match}
        else:
            save_tasks(task_file(name), name, tasks, params)
            distances = [task.distance_m for task in tasks]
            result[name] = {"tasks": len(tasks), "file": str(task_file(name).name),
                            "min_distance_m": round(min(distances), 2), "mean_distance_m": round(float(np.mean(distances)), 2)}
    emit(result, args.json)
    return EXIT_OK if all_match else EXIT_FAILED


def run() -> None:
    """``scripts/make_tasks.py``, ``python -m underground_ros.cli.make_tasks`` and the installed
    ``underground_ros_make_tasks``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
