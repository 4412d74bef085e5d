"""``cost_ablation.py --world W [--tasks N] [--variants ...] [--out DIR] --json``.

Flies MPPI (K = 1024) on the first N stored tasks of a world with each named variant of the
trajectory cost, so that the effect of each term is measured rather than assumed. The variants
differ from ``config/mppi.yaml``'s cost in the fields :data:`COST_VARIANTS` lists. Every flight
is appended to ``DIR/ablation.jsonl`` at once, and a rerun with the same DIR flies only what is
missing. Prints per variant: SR, collisions, timeouts, mean T_done and mean speed of the
successful flights.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from underground_ros.cli.common import (
    EXIT_OK,
    add_time_limit_argument,
    add_world_arguments,
    emit,
    load_world_from_args,
)
from underground_ros.core.errors import InputError

__all__ = ["COST_VARIANTS", "main"]

COST_VARIANTS: dict[str, dict[str, Any]] = {
    "shipped": {},
    "euclidean-goal": {"goal_term": "euclidean"},
    "speed-cap-2": {"brake_weight": 0.0, "max_speed": 2.0},
    "no-braking": {"brake_weight": 0.0},
    "before": {"goal_term": "euclidean", "brake_weight": 0.0, "max_speed": 2.0},
    "yaw-rate-5": {"yaw_rate_weight": 5.0},
    "brake-lookahead": {"brake_lookahead": True},
    "tilt-limit-1": {"tilt_weight": 200.0, "tilt_limit": 1.0},
}
"""Name -> the cost fields that differ from config/mppi.yaml's (``before``: the cost before the
geodesic goal term and the braking term)."""


def _summary(records: list[dict[str, Any]]) -> dict[str, Any]:
    succeeded = [r for r in records if r["success"]]
    return {
        "episodes": len(records),
        "success_rate": round(100.0 * len(succeeded) / max(len(records), 1), 1),
        "collisions": sum(bool(r["collision"]) for r in records),
        "timeouts": sum(not r["success"] and not r["collision"] for r in records),
        "t_done_s": round(float(np.mean([r["t_done_s"] for r in succeeded])), 2) if succeeded else None,
        "mean_speed": round(float(np.mean([r["mean_speed"] for r in succeeded])), 3) if succeeded else None,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Fly every (variant, task) not yet in the record file; print the summary."""
    import torch

    from underground_ros.cli.fly import task_by_index
    from underground_ros.core.control.costs import CostParams
    from underground_ros.core.control.mppi import MppiController, MppiParams
    from underground_ros.core.evaluation.episode import configured_rules, fly_episode
    from underground_ros.core.params import QuadrotorParams, load_params
    from underground_ros.core.paths import CONFIG_DIR

    parser = argparse.ArgumentParser(prog="cost_ablation.py", description=__doc__)
    add_world_arguments(parser)
    parser.add_argument("--tasks", type=int, default=20, help="the first N stored tasks (default 20)")
    parser.add_argument("--variants", nargs="+", default=list(COST_VARIANTS), metavar="NAME",
                        help=f"of {', '.join(COST_VARIANTS)} (default: all)")
    add_time_limit_argument(parser)
    parser.add_argument("--seed", type=int, default=0, help="seed of MPPI's generator")
    parser.add_argument("--out", type=Path, default=Path("out/cost_ablation"), help="record directory")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    unknown = [name for name in args.variants if name not in COST_VARIANTS]
    if unknown:
        raise InputError(f"unknown cost variant {unknown[0]!r}: use {', '.join(COST_VARIANTS)}")
    world = load_world_from_args(args)
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    mppi = load_params(MppiParams, "mppi", CONFIG_DIR / "mppi.yaml")
    shipped = load_params(CostParams, "cost", CONFIG_DIR / "mppi.yaml")
    args.out.mkdir(parents=True, exist_ok=True)
    record_file = args.out / "ablation.jsonl"
    records = [json.loads(line) for line in record_file.read_text().splitlines()] if record_file.exists() else []
    done = {(r["world"], r["variant"], r["task"], r["seed"], r["time_limit_s"]) for r in records}
    rules = configured_rules(args.time_limit)
    for variant in args.variants:
        cost = dataclasses.replace(shipped, **COST_VARIANTS[variant])
        for index in range(args.tasks):
            if (world.name, variant, index, args.seed, args.time_limit) in done:
                continue
            task = task_by_index(world.name, index)
            controller = MppiController(world.sdf, quadrotor, mppi, cost, torch.Generator().manual_seed(args.seed))
            result = fly_episode(controller, task.start, task.goal, world.sdf, quadrotor, rules)
            record = {"world": world.name, "variant": variant, "task": index, "seed": args.seed,
                      "time_limit_s": args.time_limit, "cost": dataclasses.asdict(cost), **result.metrics()}
            records.append(record)
            with record_file.open("a") as stream:
                stream.write(json.dumps(record) + "\n")
            print(f"{variant} task {index}: {result.outcome} t={record['t_done_s']} v={record['mean_speed']}", flush=True,
                  file=sys.stderr)
    summary = {variant: _summary([r for r in records if r["world"] == world.name and r["variant"] == variant
                                  and r["task"] < args.tasks and r["seed"] == args.seed
                                  and r["time_limit_s"] == args.time_limit])
               for variant in args.variants}
    emit({"world": world.name, "tasks": args.tasks, "variants": summary}, args.json)
    return EXIT_OK


def run() -> None:
    """``scripts/cost_ablation.py``, ``python -m underground_ros.cli.cost_ablation`` and the installed
    ``underground_ros_cost_ablation``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
