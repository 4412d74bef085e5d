"""``bench_speed.py [--only SECTION ...] --json``: time the hot paths side by side, as ratios.

Sections (each a function below): ``esdf`` (chamber ESDF build against the raw ``edt``
transform of the same grid, and the cached load), ``sdf_query`` (trilinear queries for one
control step's K x H rollout points, numpy and torch), ``safety`` (A*, corridor, SCP compile
and solve per iteration, and the AL-iLQR tracker step against the 25 ms control period, on
stored tasks), ``controllers`` (MPPI and FlowMPPI control steps for K x H with the SDF cost,
the flow's sampling time, and pytorch-mppi on the same dynamics, cost, K and H). Medians of
repeated runs in one process:
the machines are noisy, so compare the ratios measured side by side, not absolute times.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from underground_ros.cli.bench_controllers import bench_controllers
from underground_ros.cli.bench_graph import add_graph_arguments, bench_graph
from underground_ros.cli.common import EXIT_OK, emit

__all__ = ["main", "machine_description", "median_seconds", "SECTIONS"]

CONTROL_PERIOD_S = 0.025


def median_seconds(function: Callable[[], Any], repeats: int, warmup: int = 1) -> float:
    """Median wall time of ``function()`` over ``repeats`` calls after ``warmup`` calls [s]."""
    for _ in range(warmup):
        function()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def bench_esdf(args: argparse.Namespace) -> dict[str, Any]:
    """ESDF build for chamber against one raw edt transform of the same grid; cached load."""
    import edt

    from underground_ros.core.mapping.sdf import signed_distance_transform
    from underground_ros.core.mapping.world import load_world
    from underground_ros.core.worlds import generate_world

    resolution = args.esdf_resolution
    started = time.perf_counter()
    grid = generate_world("chamber", resolution)
    generate_s = time.perf_counter() - started
    free = np.ascontiguousarray(~grid.occupied, dtype=np.uint8)
    threads = os.cpu_count() or 1
    spacing = (resolution,) * 3
    raw_s = median_seconds(lambda: edt.edt(free, anisotropy=spacing, black_border=True, parallel=threads), args.repeats)
    ours_s = median_seconds(lambda: signed_distance_transform(grid.occupied, resolution), args.repeats)
    load_world("chamber", resolution=resolution)  # make sure the cache holds it
    cached_s = median_seconds(lambda: load_world("chamber", resolution=resolution), args.repeats, warmup=0)
    return {
        "world": "chamber",
        "resolution_m": resolution,
        "voxels": int(np.prod(grid.shape)),
        "generate_s": round(generate_s, 3),
        "esdf_build_s": round(ours_s, 3),
        "raw_edt_s": round(raw_s, 3),
        "esdf_over_raw_edt": round(ours_s / raw_s, 2),
        "cached_load_s": round(cached_s, 3),
        "cached_load_over_esdf_build": round(cached_s / ours_s, 3),
    }


def bench_sdf_query(args: argparse.Namespace) -> dict[str, Any]:
    """Signed-distance queries of K x H points (one MPPI step's rollout), numpy and torch."""
    import torch

    from underground_ros.core.mapping.sdf_torch import TorchSdf
    from underground_ros.core.mapping.world import load_world

    world = load_world("chamber")
    count = args.samples * args.horizon
    rng = np.random.default_rng(0)
    points = rng.uniform(world.sdf.lower, world.sdf.upper, size=(count, 3))
    numpy_s = median_seconds(lambda: world.sdf.query(points), args.repeats)
    field = TorchSdf(world.sdf, torch.float32)
    tensor = torch.as_tensor(points, dtype=torch.float32)
    with torch.no_grad():
        torch_s = median_seconds(lambda: field.query(tensor), args.repeats * 5)
        torch_grad_s = median_seconds(lambda: field.query_with_gradient(tensor), args.repeats * 5)
    return {
        "points": count,
        "numpy_query_ms": round(numpy_s * 1e3, 3),
        "torch_query_ms": round(torch_s * 1e3, 3),
        "torch_query_with_gradient_ms": round(torch_grad_s * 1e3, 3),
        "torch_query_over_control_period": round(torch_s / CONTROL_PERIOD_S, 3),
        "torch_threads": torch.get_num_threads(),
    }


def bench_safety(args: argparse.Namespace) -> dict[str, Any]:
    """Safety stack on stored tasks: A*, corridor, SCP (compile and per-iteration solve), tracker step."""
    from underground_ros.core.control.factory import build_safety_controller
    from underground_ros.core.evaluation.tasks import load_tasks
    from underground_ros.core.mapping.world import load_world
    from underground_ros.core.params import QuadrotorParams, load_params
    from underground_ros.core.vehicle import dynamics

    quadrotor = load_params(QuadrotorParams, "quadrotor")
    report: dict[str, Any] = {}
    for name in args.safety_worlds:
        world = load_world(name)
        tasks = load_tasks(name)[: args.safety_tasks]
        controller = build_safety_controller(world.sdf, quadrotor)
        figures = []
        step_times: list[float] = []
        for task in tasks:
            state = dynamics.hover_state(task.start)
            controller.reset(state, task.goal)
            figures.append(controller.plans[-1].figures())
            for step_index in range(args.tracker_steps):
                started = time.perf_counter()
                command = controller.command(step_index * quadrotor.dt, state)
                step_times.append(time.perf_counter() - started)
                state = dynamics.step(state, command, quadrotor)

        def median_of(key: str, figures: list[dict[str, Any]] = figures) -> float:
            values = [f[key] for f in figures if f[key] is not None]
            return round(statistics.median(values), 4) if values else float("nan")

        tracker_ms = statistics.median(step_times) * 1e3
        report[name] = {
            "tasks": len(tasks),
            "astar_s": median_of("astar_s"),
            "corridor_s": median_of("corridor_s"),
            "astar_plus_corridor_s": round(statistics.median([f["astar_s"] + f["corridor_s"] for f in figures]), 4),
            "scp_compile_s": median_of("scp_compile_s"),
            "scp_solve_s_per_iteration": median_of("scp_solve_s_per_iteration"),
            "scp_iterations": median_of("scp_iterations"),
            "plan_s": median_of("plan_s"),
            "tracker_step_ms": round(tracker_ms, 3),
            "tracker_step_over_control_period": round(tracker_ms / (CONTROL_PERIOD_S * 1e3), 3),
        }
    return report


SECTIONS: dict[str, Callable[[argparse.Namespace], dict[str, Any]]] = {
    "esdf": bench_esdf,
    "sdf_query": bench_sdf_query,
    "safety": bench_safety,
    "controllers": bench_controllers,
    "graph": bench_graph,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the chosen sections and print their medians and ratios."""
    parser = argparse.ArgumentParser(prog="bench_speed.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", choices=sorted(SECTIONS), help="run only these sections")
    parser.add_argument("--repeats", type=int, default=3, help="timed repetitions per measurement")
    parser.add_argument("--esdf-resolution", type=float, default=0.1, help="chamber resolution for the ESDF section [m]")
    parser.add_argument("--samples", type=int, default=1024, help="K, rollouts per control step")
    parser.add_argument("--horizon", type=int, default=50, help="H, steps per rollout")
    parser.add_argument("--safety-worlds", nargs="+", default=["block", "tunnels", "chamber"],
                        help="worlds for the safety section")
    parser.add_argument("--safety-tasks", type=int, default=3, help="stored tasks per world for the safety section")
    parser.add_argument("--tracker-steps", type=int, default=80, help="timed tracker steps per task")
    add_graph_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    chosen = args.only or list(SECTIONS)
    result: dict[str, Any] = {"machine": machine_description()}
    for name in chosen:
        result[name] = SECTIONS[name](args)
    emit(result, args.json)
    return EXIT_OK


_REPORTED_CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")
"""The vector and matrix extensions that decide the kernels' and the flow's speed."""


def machine_description(cpuinfo: str = "/proc/cpuinfo") -> dict[str, Any]:
    """The CPU count, model name and which of ``_REPORTED_CPU_FLAGS`` it has (Linux; model and
    flags are left out where ``cpuinfo`` cannot be read): the figures depend on them, so a run
    says what it ran on."""
    machine: dict[str, Any] = {"cpus": os.cpu_count()}
    try:
        with open(cpuinfo, encoding="utf-8") as stream:
            text = stream.read()
    except OSError:
        return machine
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    if "model name" in fields:
        machine["cpu_model"] = fields["model name"]
    flags = set(fields.get("flags", "").split())
    machine["cpu_flags"] = {flag: flag in flags for flag in _REPORTED_CPU_FLAGS}
    return machine


def run() -> None:
    """``scripts/bench_speed.py``, ``python -m underground_ros.cli.bench_speed`` and the installed
    ``underground_ros_bench_speed``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
