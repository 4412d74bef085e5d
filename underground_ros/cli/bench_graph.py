"""The whole graph's speed: real-time factor per controller mode (lock-step, or realtime with its stale steps), and its memory.

Each mode flies the same short block flight with ``bringup.py --exit-on-done`` (no recorder) in
a fresh ROS domain; the real-time factor is the flight's sim time over its wall time (startup
excluded), the memory the total RSS and PSS of the node processes at the end of the flight.
A learned mode without a trained model is reported as unavailable. Used by
``bench_speed.py --only graph`` (section ``graph``); also runnable on its own:
``python -m underground_ros.cli.bench_graph --json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

from underground_ros.cli.bringup import parameter_override
from underground_ros.cli.common import EXIT_OK, emit
from underground_ros.core.errors import InputError
from underground_ros.ros.settings import EXECUTORS

__all__ = ["bench_graph", "add_graph_arguments", "main", "MODES"]

MODES = ("safety", "mppi", "flowmppi", "combined")
_DEFAULT_GOAL = (25.7, 23.5, 2.1)  # 3 m from block's default start


def _parameter(text: str) -> str:
    """A ``NAME:=VALUE`` argument, checked as bringup's -p checks it."""
    try:
        parameter_override(text)
    except InputError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text


def add_graph_arguments(parser: argparse.ArgumentParser) -> None:
    """--graph-world, --graph-goal, --graph-task, --graph-modes, --graph-timeout, --graph-model,
    --graph-realtime, --graph-param, --graph-executors."""
    parser.add_argument("--graph-world", default="block", help="world of the graph section's flight")
    parser.add_argument("--graph-goal", type=float, nargs=3, default=list(_DEFAULT_GOAL), metavar=("X", "Y", "Z"),
                        help="goal of the graph flight [m; map frame] from the world's default start")
    parser.add_argument("--graph-task", type=int, help="fly this stored task instead of --graph-goal")
    parser.add_argument("--graph-modes", nargs="+", choices=MODES, default=list(MODES), help="controller modes to time")
    parser.add_argument("--graph-timeout", type=float, default=1800.0, help="wall seconds per flight")
    parser.add_argument("--graph-model", help="trained model directory for the learned modes (default: the shipped one)")
    parser.add_argument("--graph-realtime", action="store_true",
                        help="fly on the wall clock (bringup --realtime) and report the steps flown with a stale command")
    parser.add_argument("--graph-param", action="append", default=[], type=_parameter, metavar="NAME:=VALUE",
                        help="a parameter for every node of each flight (bringup -p; repeatable), e.g. "
                             "score_all_modes:=true")
    parser.add_argument("--graph-executors", nargs="+", choices=EXECUTORS, default=["events"],
                        help="the nodes' executors to fly each mode with (bringup -p executor:=...); the first is "
                             "reported under the mode's name, each other under MODE_with_EXECUTOR, with the ratio "
                             "of the wall time per step")


def _fly(mode: str, args: argparse.Namespace, domain_id: int, executor: str) -> dict[str, Any]:
    flight = ["--task", str(args.graph_task)] if args.graph_task is not None else ["--goal", *map(str, args.graph_goal)]
    command = [sys.executable, "-m", "underground_ros.cli.bringup", "--world", args.graph_world,
               "--controller", mode, *flight, "--exit-on-done", "--timeout", str(args.graph_timeout),
               "--domain-id", str(domain_id), "-p", f"executor:={executor}"]
    for param in args.graph_param:
        command += ["-p", param]
    if args.graph_realtime:
        command.append("--realtime")
    if args.graph_model and mode in ("flowmppi", "combined"):
        command += ["--model", args.graph_model]
    result = subprocess.run(command, capture_output=True, text=True, timeout=args.graph_timeout + 120)
    if result.returncode == 2:
        error = result.stderr.strip().splitlines()[-1] if result.stderr.strip() else "bad input"
        return {"available": False, "reason": error.removeprefix("error: ")}
    try:
        report = json.loads(result.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        return {"available": True, "success": False, "error": result.stderr.strip()[-500:]}
    keys = ("success", "t_done_s", "steps", "stale_steps", "wall_s", "real_time_factor", "startup_s", "mode_fractions",
            "switches")
    figures = {key: report.get(key) for key in keys}
    figures["memory_rss_mb"] = report.get("memory", {}).get("rss_total_mb")
    figures["memory_pss_mb"] = report.get("memory", {}).get("pss_total_mb")
    if report.get("steps") and report.get("wall_s"):
        figures["wall_ms_per_step"] = round(1e3 * report["wall_s"] / report["steps"], 2)
    return {"available": True, **figures}


def bench_graph(args: argparse.Namespace) -> dict[str, Any]:
    """Real-time factor, stale steps and memory of the graph per mode (lock-step unless --graph-realtime)."""
    flight = (f"task {args.graph_task}" if args.graph_task is not None
              else f"goal {list(args.graph_goal)} from the default start")
    out: dict[str, Any] = {"world": args.graph_world, "flight": flight, "lock_step": not args.graph_realtime,
                           "cpus": os.cpu_count(), "load_average_before": [round(v, 2) for v in os.getloadavg()],
                           "params": list(args.graph_param)}
    first, *others = args.graph_executors
    out["executor"] = first
    for index, (mode, executor) in enumerate(itertools.product(args.graph_modes, args.graph_executors)):
        domain_id = 1 + (os.getpid() * 7 + index) % 100
        out[mode if executor == first else f"{mode}_with_{executor}"] = _fly(mode, args, domain_id, executor)
    for mode, executor in itertools.product(args.graph_modes, others):
        mine, theirs = out[mode].get("wall_ms_per_step"), out[f"{mode}_with_{executor}"].get("wall_ms_per_step")
        if mine and theirs:
            out[mode][f"wall_per_step_over_{executor}"] = round(mine / theirs, 3)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Time the graph per mode and print one JSON object with --json."""
    parser = argparse.ArgumentParser(prog="bench_graph", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_graph_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    emit(bench_graph(args), args.json)
    return EXIT_OK


if __name__ == "__main__":
    from underground_ros.cli.common import run_main

    run_main(main)
