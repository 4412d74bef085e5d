"""``plan.py --world W --task I [--out traj.npz] --json``: plan one stored task with A* + SCP."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from underground_ros.cli.common import EXIT_FAILED, EXIT_OK, add_world_arguments, emit, load_world_from_args

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Plan and print the plan's figures; exit 1 when SCP did not converge."""
    from underground_ros.cli.fly import add_task_arguments, task_from_args
    from underground_ros.core.params import QuadrotorParams, ScpParams, load_params
    from underground_ros.core.paths import CONFIG_DIR
    from underground_ros.core.planning.planner import SafetyPlanner
    from underground_ros.core.vehicle import dynamics

    parser = argparse.ArgumentParser(prog="plan.py", description=__doc__)
    add_world_arguments(parser)
    add_task_arguments(parser)
    parser.add_argument("--out", type=Path, help="write states (T,12), controls (T-1,4), dt to this .npz")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    world = load_world_from_args(args)
    task = task_from_args(args, world.name)
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    scp = load_params(ScpParams, "scp", CONFIG_DIR / "planner.yaml")
    plan = SafetyPlanner(world.sdf, quadrotor, scp).plan(dynamics.hover_state(task.start), task.goal)
    figures = {"world": world.name, "task": task.index, **plan.figures()}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        np.savez(args.out, states=plan.states, controls=plan.controls, dt=np.array(plan.dt),
                 knot_states=plan.scp.states, knot_controls=plan.scp.controls, astar=plan.astar.positions,
                 sphere_centers=plan.corridor.centers, sphere_radii=plan.corridor.radii)
        figures["out"] = str(args.out)
    emit(figures, args.json)
    return EXIT_OK if plan.converged else EXIT_FAILED


def run() -> None:
    """``scripts/plan.py``, ``python -m underground_ros.cli.plan`` and the installed
    ``underground_ros_plan``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
