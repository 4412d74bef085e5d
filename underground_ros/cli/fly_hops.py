"""``fly_hops.py --world W [--controller mppi|flowmppi] [--samples K] [--hops N] [--together] [--model DIR] [--set KEY=VALUE ...] --json``.

Flies the first N training episodes that ``train.py --world W`` flies (the same hops of 4 to
12 m to the same goal pool, drawn from the same seed; each episode ends at success, collision
or ``TrainingConfig.episode_steps``), with MPPI or FlowMPPI at K samples. It measures what
decides the training episodes' success rate, a figure every model's manifest reports: for
example FlowMPPI's spread about its warm start (``--set warm_std=0.5``) or its share of flow
samples (``--set proposal_fraction=0``). Prints each hop's outcome, its length, how near it came
to the goal and when it first came within r/2 of it, and a summary. ``--together`` flies the
FlowMPPI hops as training's rounds do, all at once (``training.fly_hops_together``): one flow and
one rollout call per step for all of them, in float32, from one generator.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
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
    """Fly the hops and print their outcomes; exit 0 when they were flown (whatever the outcomes)."""
    import torch

    from underground_ros.core.control.costs import CostParams
    from underground_ros.core.learning.training import (
        TrainingConfig,
        fly_hop,
        fly_hops_together,
        training_draws,
    )
    from underground_ros.core.params import QuadrotorParams, load_params
    from underground_ros.core.paths import CONFIG_DIR

    parser = argparse.ArgumentParser(prog="fly_hops.py", description=__doc__)
    add_world_arguments(parser)
    parser.add_argument("--controller", choices=("mppi", "flowmppi"), default="flowmppi")
    parser.add_argument("--samples", type=int, help="K (default: TrainingConfig.collection_samples, "
                                                    "the K that flies training episodes)")
    parser.add_argument("--hops", type=int, default=16, help="the first N training episodes (default 16)")
    parser.add_argument("--model", type=Path, help="trained model directory for flowmppi (default: the world's shipped one)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="override FlowMppiParams fields (warm_std, proposal_fraction, ...)")
    parser.add_argument("--together", action="store_true",
                        help="flowmppi: fly the hops all at once, as training's rounds do")
    parser.add_argument("--seed", type=int, default=0, help="seed of the controller's generator")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    config = TrainingConfig()
    samples = config.collection_samples if args.samples is None else args.samples
    if samples < 1 or args.hops < 1 or args.threads < 1:
        raise InputError("--samples, --hops and --threads must be at least 1")
    if args.hops > config.episodes:
        raise InputError(f"--hops: training flies {config.episodes} episodes, got {args.hops}")
    if args.controller == "mppi" and (args.set or args.model or args.together):
        raise InputError("--set, --model and --together apply to flowmppi only")
    from underground_ros.core.control.flow_mppi import FlowMppiParams

    overrides = field_overrides(FlowMppiParams, args.set, excluded=("samples",))
    torch.set_num_threads(args.threads)

    world = load_world_from_args(args)
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    cost = load_params(CostParams, "cost", CONFIG_DIR / "mppi.yaml")
    draws = training_draws(world.sdf, quadrotor, cost, config)
    if args.controller == "mppi":
        from underground_ros.core.control.factory import build_controller, set_samples

        controller: Any = build_controller("mppi", world.sdf, quadrotor, seed=args.seed)
        set_samples(controller, samples)
        settings: dict[str, Any] = dataclasses.asdict(controller.params)
    else:
        from underground_ros.core.control.flow_mppi import FlowMppiController
        from underground_ros.core.learning.models import default_model_dir, load_models

        models = load_models(args.model or default_model_dir(world.name), quadrotor)
        params = FlowMppiParams(samples=samples, temperature=config.temperature, **overrides)
        controller = FlowMppiController(world.sdf, quadrotor, params, cost, models, torch.Generator().manual_seed(args.seed))
        controller.rollout_cost = draws.rollout_cost  # the goal pool's detour fields, computed once
        settings = dataclasses.asdict(params)

    started = time.perf_counter()
    tasks = draws.hops[:args.hops]
    if args.together:
        from underground_ros.core.mapping.sdf_torch import TorchSdf

        flights = fly_hops_together(models, TorchSdf(world.sdf, torch.float32), quadrotor, draws.rollout_cost, params,
                                    tasks, config.episode_steps, torch.Generator().manual_seed(args.seed))
    else:
        flights = [fly_hop(controller, start, goal, world.sdf, quadrotor, config.episode_steps) for start, goal in tasks]
    hops = []
    for index, ((_, goal), (states, outcome, flow_weight)) in enumerate(zip(tasks, flights, strict=True)):
        distance = np.linalg.norm(states[:, 0:3] - goal, axis=1)
        inside = np.flatnonzero(distance <= quadrotor.radius / 2)
        hops.append({
            "hop": index, "outcome": str(outcome), "length_m": round(float(distance[0]), 2),
            "nearest_m": round(float(distance.min()), 3),
            "first_within_goal_s": round(float(inside[0] * quadrotor.dt), 3) if len(inside) else None,
            "steps": len(states) - 1, "flow_weight": None if math.isnan(flow_weight) else round(flow_weight, 3),
        })
    outcomes: dict[str, int] = {}
    for hop in hops:
        outcomes[hop["outcome"]] = outcomes.get(hop["outcome"], 0) + 1
    reached = [hop["first_within_goal_s"] for hop in hops if hop["first_within_goal_s"] is not None]
    emit({
        "world": world.name, "controller": args.controller, "samples": samples, "settings": settings,
        "together": args.together, "hops": len(hops), "outcomes": outcomes,
        "success_rate": round(outcomes.get("succeeded", 0) / len(hops), 4),
        "reached_rate": round(len(reached) / len(hops), 4),
        "episode_limit_s": config.episode_steps * quadrotor.dt,
        "wall_s": round(time.perf_counter() - started, 1), "per_hop": hops,
    }, args.json)
    return EXIT_OK


def run() -> None:
    """``scripts/fly_hops.py`` and the installed ``underground_ros_fly_hops``: :func:`main` under the
    command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
