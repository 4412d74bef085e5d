"""``render_world.py --world W --out F.png``: top and side views with the task starts and goals."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from underground_ros.cli.common import EXIT_OK, add_world_arguments, emit, load_world_from_args
from underground_ros.core.errors import InputError

__all__ = ["main"]
LOG = logging.getLogger(__name__)


def main(argv: Sequence[str] | None = None) -> int:
    """Render a world to PNG, marking its stored tasks' starts (green) and goals (red)."""
    from underground_ros.core.evaluation.tasks import load_tasks
    from underground_ros.core.mapping.render import render_world

    parser = argparse.ArgumentParser(prog="render_world.py", description=__doc__)
    add_world_arguments(parser)
    parser.add_argument("--out", required=True, type=Path, help="PNG file to write")
    parser.add_argument("--no-tasks", action="store_true", help="do not mark task starts and goals")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    world = load_world_from_args(args)
    starts = goals = None
    if not args.no_tasks:
        try:
            tasks = load_tasks(world.name)
            starts = np.array([task.start for task in tasks])
            goals = np.array([task.goal for task in tasks])
        except InputError as error:
            LOG.info("no tasks drawn: %s", error)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    render_world(world.grid, args.out, title=f"{world.name} ({world.resolution:g} m voxels)",
                 starts_core=starts, goals_core=goals)
    emit({"world": world.name, "out": str(args.out), "tasks": 0 if starts is None else len(starts)}, args.json)
    return EXIT_OK


def run() -> None:
    """``scripts/render_world.py``, ``python -m underground_ros.cli.render_world`` and the installed
    ``underground_ros_render_world``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
