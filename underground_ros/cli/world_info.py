"""``world_info.py --world W [--resolution R] --json``: a world's figures."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from underground_ros.cli.common import EXIT_OK, add_world_arguments, emit, load_world_from_args

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Build (or load from cache) a world and print its extents, free volume and build time."""
    parser = argparse.ArgumentParser(prog="world_info.py", description=__doc__)
    add_world_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    world = load_world_from_args(args)
    grid = world.grid
    result = {
        "world": world.name,
        "source": world.source,
        "extents_m": [round(float(v), 3) for v in grid.free_extents_m()],
        "free_volume_m3": round(grid.free_volume_m3, 1),
        "resolution_m": grid.resolution,
        "shape": list(grid.shape),
        "grid_extents_m": [round(float(v), 3) for v in grid.upper - grid.lower],
        "max_clearance_m": round(float(world.sdf.values.max()), 3),
        "build_s": round(world.build_s, 3),
        "cached": world.cached,
    }
    emit(result, args.json)
    return EXIT_OK


def run() -> None:
    """``scripts/world_info.py``, ``python -m underground_ros.cli.world_info`` and the installed
    ``underground_ros_world_info``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
