"""``hold_goal.py --world W --tasks I [I ...] [--controller mppi|flowmppi] [--samples K] [--seconds S] [--model DIR] [--set KEY=VALUE ...] --json``.

Starts the vehicle at rest on each stored task's goal and flies MPPI or FlowMPPI there for S
seconds (default 10): how well a sampling controller holds a goal, which is what a task's last
3 s demand (within r/2 of the goal). Stored goals lie as close as 2r to rock, where the cost's
barrier and the spread of the proposal both push a hover off the goal. Prints, per task, the
goal's clearance beyond r, the mean offset from the goal over the second half of the flight
(core NED: z is down) and its mean length, the share of that half within r/2, and whether the
flight held r/2 for 3 s in a row or touched rock (a task's rules, judged by ``TaskJudge``).
``--set`` overrides fields of the controller's parameters (``MppiParams`` or
``FlowMppiParams``, e.g. ``settle_radius=0``) or of the cost (``CostParams``, e.g.
``goal_relative_barrier=false``).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from underground_ros.cli.common import (
    EXIT_OK,
    add_world_arguments,
    emit,
    field_overrides,
    load_world_from_args,
)
from underground_ros.core.errors import InputError

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Hold each goal and print the offsets; exit 0 when the flights were flown (whatever they show)."""
    import torch

    from underground_ros.core.control.costs import CostParams
    from underground_ros.core.control.factory import build_controller, set_samples
    from underground_ros.core.control.flow_mppi import FlowMppiParams
    from underground_ros.core.control.mppi import MppiParams
    from underground_ros.core.control.rollout_kernel import FusedRolloutCost
    from underground_ros.core.evaluation.episode import Outcome, TaskJudge, configured_rules
    from underground_ros.core.evaluation.tasks import load_tasks
    from underground_ros.core.params import QuadrotorParams, load_params
    from underground_ros.core.vehicle import dynamics

    parser = argparse.ArgumentParser(prog="hold_goal.py", description=__doc__)
    add_world_arguments(parser)
    parser.add_argument("--tasks", type=int, nargs="+", required=True, help="indices into maps/tasks/<world>.json")
    parser.add_argument("--controller", choices=("mppi", "flowmppi"), default="mppi")
    parser.add_argument("--samples", type=int, help="K (default: the controller's configured one)")
    parser.add_argument("--seconds", type=float, default=10.0, help="flight time on each goal [s] (default 10)")
    parser.add_argument("--model", type=Path, help="trained model directory for flowmppi (default: the world's shipped one)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="override fields of the controller's parameters or of the cost")
    parser.add_argument("--seed", type=int, default=0, help="seed of the controller's generator")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.threads < 1:
        raise InputError("--seconds must be positive and --threads at least 1")
    if args.model is not None and args.controller != "flowmppi":
        raise InputError("--model applies to flowmppi only")
    params_class = MppiParams if args.controller == "mppi" else FlowMppiParams
    cost_keys = {field.name for field in dataclasses.fields(CostParams)}
    controller_overrides = field_overrides(params_class, [item for item in args.set if item.partition("=")[0] not in cost_keys],
                                           excluded=("samples",))
    cost_overrides = field_overrides(CostParams, [item for item in args.set if item.partition("=")[0] in cost_keys],
                                     excluded=("goal_term", "geodesic_stride"))
    torch.set_num_threads(args.threads)

    world = load_world_from_args(args)
    tasks = load_tasks(world.name)
    if any(not 0 <= index < len(tasks) for index in args.tasks):
        raise InputError(f"--tasks: {world.name} has tasks 0-{len(tasks) - 1}")
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    rules = configured_rules(args.seconds)
    tolerance = rules.goal_tolerance_radii * quadrotor.radius
    steps = int(round(args.seconds / quadrotor.dt))
    started = time.perf_counter()
    held = []
    settings: dict[str, Any] = {}
    for index in args.tasks:
        controller = build_controller(args.controller, world.sdf, quadrotor, world_name=world.name,
                                      model_dir=args.model, seed=args.seed)
        if args.samples is not None:
            set_samples(controller, args.samples)
        controller.params = dataclasses.replace(controller.params, **controller_overrides)
        if args.controller == "mppi":  # its proposal spreads are derived once, at construction
            controller = type(controller)(world.sdf, quadrotor, controller.params,
                                          dataclasses.replace(controller.rollout_cost.cost_params, **cost_overrides),
                                          controller.generator)
        elif cost_overrides:
            controller.rollout_cost = FusedRolloutCost(
                world.sdf, quadrotor, dataclasses.replace(controller.rollout_cost.cost_params, **cost_overrides))
        settings = {"controller": dataclasses.asdict(controller.params), "cost": dataclasses.asdict(controller.rollout_cost.cost_params)}
        goal = tasks[index].goal
        state = dynamics.hover_state(goal)
        controller.reset(state, goal)
        judge = TaskJudge(world.sdf, goal, quadrotor, rules)  # a task's success and collision rules
        outcomes = set()
        offsets = np.empty((steps, 3))
        for step in range(steps):
            state = dynamics.step(state, controller.command(step * quadrotor.dt, state), quadrotor)
            offsets[step] = state[0:3] - goal
            outcomes.add(judge.judge(step + 1, state))
        distances = np.linalg.norm(offsets, axis=1)
        inside = distances <= tolerance
        late = slice(steps // 2, None)
        held.append({
            "task": index, "goal_clearance_m": round(float(world.sdf.query(goal)) - quadrotor.radius, 3),
            "mean_offset_m": np.round(offsets[late].mean(axis=0), 3).tolist(),
            "mean_distance_m": round(float(distances[late].mean()), 3),
            "within_tolerance_share": round(float(inside[late].mean()), 3),
            "held_3s": Outcome.SUCCEEDED in outcomes,
            "collided": Outcome.COLLIDED in outcomes,
        })
    emit({
        "world": world.name, "controller": args.controller, "seconds": args.seconds, "tolerance_m": tolerance,
        "settings": settings, "tasks": held,
        "held_share": round(sum(task["held_3s"] for task in held) / len(held), 4),
        "wall_s": round(time.perf_counter() - started, 1),
    }, args.json)
    return EXIT_OK


def run() -> None:
    """``scripts/hold_goal.py`` and the installed ``underground_ros_hold_goal``: :func:`main` under the
    command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
