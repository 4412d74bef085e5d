"""``fly.py --world W --task I --controller safety|mppi|flowmppi|combined [--model DIR] [--out run.npz] --json``."""

from __future__ import annotations

import argparse
import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from underground_ros.cli.common import (
    EXIT_FAILED,
    EXIT_OK,
    add_time_limit_argument,
    add_world_arguments,
    emit,
    load_world_from_args,
)
from underground_ros.core.control.factory import controller_names, set_samples
from underground_ros.core.errors import InputError

__all__ = ["main"]

def build_controller(name: str, world, quadrotor, model_dir: Path | None = None, seed: int = 0):
    """The controller called ``name`` for ``world`` (see :func:`core.control.factory.build_controller`)."""
    from underground_ros.core.control.factory import build_controller as build

    return build(name, world.sdf, quadrotor, world_name=world.name, model_dir=model_dir, seed=seed)


def add_task_arguments(parser: argparse.ArgumentParser) -> None:
    """--task I, or --start X Y Z --goal X Y Z in the map frame (z up)."""
    parser.add_argument("--task", type=int, help="index into maps/tasks/<world>.json")
    parser.add_argument("--start", type=float, nargs=3, metavar=("X", "Y", "Z"), help="start [m; map frame, z up]")
    parser.add_argument("--goal", type=float, nargs=3, metavar=("X", "Y", "Z"), help="goal [m; map frame, z up]")


def task_from_args(args: argparse.Namespace, world_name: str):
    """The task the options name: a stored one, or --start/--goal (converted to the core frame)."""
    import math

    from underground_ros.core.evaluation.tasks import Task
    from underground_ros.core.mapping.frames import map_to_core_points

    if args.task is not None:
        return task_by_index(world_name, args.task)
    if args.start is None or args.goal is None:
        raise InputError("give --task I, or both --start X Y Z and --goal X Y Z")
    if not all(math.isfinite(v) for v in (*args.start, *args.goal)):
        raise InputError("start and goal must be finite numbers")
    return Task(-1, map_to_core_points(args.start), map_to_core_points(args.goal))


def task_by_index(world_name: str, index: int):
    """Task ``index`` of the world's stored set."""
    from underground_ros.core.evaluation.tasks import load_tasks

    tasks = load_tasks(world_name)
    if not 0 <= index < len(tasks):
        raise InputError(f"task {index} does not exist: {world_name} has tasks 0..{len(tasks) - 1}")
    return tasks[index]


def main(argv: Sequence[str] | None = None) -> int:
    """Fly a task with the true model in the loop; exit 1 when it fails (collision or timeout)."""
    from underground_ros.core.evaluation.episode import configured_rules, fly_episode
    from underground_ros.core.params import QuadrotorParams, load_params

    parser = argparse.ArgumentParser(prog="fly.py", description=__doc__)
    add_world_arguments(parser)
    add_task_arguments(parser)
    parser.add_argument("--controller", choices=controller_names(), default="safety")
    parser.add_argument("--model", type=Path, help="trained model directory (default: the shipped model of the world's pair)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampling controllers' generator")
    parser.add_argument("--samples", type=int, help="K of MPPI or FlowMPPI (also the combined controller's), "
                                                    "instead of config/mppi.yaml's or config/flow_mppi.yaml's")
    add_time_limit_argument(parser)
    parser.add_argument("--out", type=Path, help="write times, states, controls, goal, params_json to this .npz")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    world = load_world_from_args(args)
    task = task_from_args(args, world.name)
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    if args.samples is not None and args.samples < 1:
        raise InputError(f"--samples must be at least 1, got {args.samples}")
    if args.samples is not None and args.controller == "safety":
        raise InputError(f"--samples applies to mppi, flowmppi and the combined controllers, not {args.controller}")
    controller = build_controller(args.controller, world, quadrotor, model_dir=args.model, seed=args.seed)
    if args.samples is not None:
        set_samples(controller, args.samples)
    result = fly_episode(controller, task.start, task.goal, world.sdf, quadrotor, configured_rules(args.time_limit))
    metrics = {"world": world.name, "task": task.index, "controller": args.controller, **result.metrics()}
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        np.savez(args.out, times=result.times, states=result.states, controls=result.controls, goal=result.goal,
                 params_json=np.array(json.dumps(dataclasses.asdict(quadrotor))))
        metrics["out"] = str(args.out)
    emit(metrics, args.json)
    return EXIT_OK if result.success else EXIT_FAILED


def run() -> None:
    """``scripts/fly.py``, ``python -m underground_ros.cli.fly`` and the installed
    ``underground_ros_fly``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
