"""``benchmark.py --suite small|large|all [--methods ...] [--episodes N] [--workers W] [--ray ADDRESS] [--out DIR] [--json]``.

Flies the stored tasks of each suite's worlds with each method, in-process with the core classes
the nodes use, and writes the paper's Table I with 95% intervals beside the paper's figures.
Every finished episode goes at once to ``DIR/episodes.jsonl``: a rerun with the same DIR and
settings flies only what is missing. Exit 0 when every requested method ran (whatever its
episodes' outcomes), 1 when a method was unavailable, an episode crashed or a flight through the
graph did not match, 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from underground_ros.cli.common import EXIT_FAILED, EXIT_OK, add_time_limit_argument, emit
from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.methods import METHODS, PAPER_METHODS, SUITES
from underground_ros.core.evaluation.spec import EpisodeSpec
from underground_ros.core.params import DEFAULT_RESOLUTION_M, FLOW_PRECISIONS

__all__ = ["main", "bringup_command"]

LOG = logging.getLogger("benchmark")


def bringup_command() -> list[str]:
    """How ``--through-ros`` starts the graph's launcher (the package's own, installed or not)."""
    return [sys.executable, "-m", "underground_ros.cli.bringup"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="benchmark.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", required=True, choices=(*SUITES, "all"),
                        help="small: block and pillars (trained on block); large: tunnels and chamber (trained on tunnels)")
    parser.add_argument("--methods", nargs="+", default=list(PAPER_METHODS), metavar="METHOD",
                        help=f"methods to fly, of {', '.join(METHODS)} or an installed controller plugin "
                             "(default: the paper's four)")
    parser.add_argument("--worlds", nargs="+", metavar="WORLD",
                        help="fly only these of the suites' worlds (default: all); the table shows the others' "
                             "cells from what is stored")
    parser.add_argument("--episodes", type=int, default=100, help="tasks per world: the first N stored ones (default 100)")
    parser.add_argument("--workers", type=int, default=1, help="local worker processes (default 1: this process)")
    parser.add_argument("--ray", metavar="ADDRESS",
                        help="run episodes as Ray tasks on the cluster at ADDRESS ('auto', host:port, ray://host:port; "
                             "'local' starts a private local instance)")
    parser.add_argument("--out", type=Path, default=Path("out/benchmark"), help="output directory (default out/benchmark)")
    parser.add_argument("--models", type=Path, metavar="ROOT",
                        help="trained models for the learned methods: ROOT/block for the small suite, ROOT/tunnels "
                             "for the large one (default: the shipped models in models/)")
    parser.add_argument("--seed", type=int, default=0, help="base seed the episode seeds derive from (default 0)")
    add_time_limit_argument(parser)
    parser.add_argument("--resolution", type=float, default=DEFAULT_RESOLUTION_M,
                        help=f"map voxel edge [m] (default {DEFAULT_RESOLUTION_M}, as the stored tasks)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per episode (default 1)")
    parser.add_argument("--flow-precision", choices=FLOW_PRECISIONS, default="auto",
                        help="the learned methods' flow products (FlowMPPI's sampling_dtype): auto (default; bfloat16 "
                             "where the CPU multiplies it natively, else float32), float32 or bfloat16")
    parser.add_argument("--through-ros", type=int, default=0, metavar="K",
                        help="also fly K of the episodes through the node graph (bringup) and compare their metrics")
    parser.add_argument("--through-ros-tolerance", type=float, default=1e-3, metavar="REL",
                        help="relative tolerance of the --through-ros comparison (default 1e-3)")
    parser.add_argument("--ros-domain-id", type=int, help="ROS domain for --through-ros (default: the environment's)")
    parser.add_argument("--report-only", action="store_true",
                        help="fly nothing: write the table and plots from the episodes already stored in --out "
                             "(each cell with as many of its first N episodes as are there)")
    parser.add_argument("--no-plots", action="store_true", help="skip the pictures")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def _check_arguments(args: argparse.Namespace) -> None:
    from underground_ros.core.evaluation.methods import get_method

    for name in args.methods:
        get_method(name)
    if args.episodes < 1:
        raise InputError(f"--episodes must be at least 1, got {args.episodes}")
    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    if args.ray is not None and args.workers != 1:
        raise InputError("--ray and --workers exclude each other: Ray schedules the episodes itself")
    if not math.isfinite(args.time_limit) or args.time_limit <= 0:
        raise InputError(f"--time-limit must be a positive number of seconds, got {args.time_limit}")
    if args.report_only and (args.through_ros or args.ray is not None or args.workers != 1):
        raise InputError("--report-only flies nothing: it takes no --workers, --ray or --through-ros")
    if args.through_ros < 0:
        raise InputError(f"--through-ros must be at least 0, got {args.through_ros}")
    if not args.through_ros_tolerance >= 0:
        raise InputError(f"--through-ros-tolerance must be at least 0, got {args.through_ros_tolerance}")
    if args.ray is not None:
        from underground_ros.core.evaluation.runner import check_ray_address

        check_ray_address(args.ray)


def _probe_methods(specs: Sequence[EpisodeSpec]) -> dict[str, str]:
    """Why each method that cannot be built is unavailable (built once per world and model, here)."""
    from underground_ros.core.evaluation.runner import check_controller

    errors: dict[str, str] = {}
    cells = {(spec.method, spec.world): spec for spec in specs}
    for name in dict.fromkeys(spec.method for spec in specs):
        for (method, world), spec in cells.items():
            if method != name:
                continue
            reason = check_controller(spec.controller, world, spec.resolution, spec.model_dir)
            if reason is not None:
                errors[name] = f"{world}: {reason}"
                LOG.error("method %s is not available: %s", name, errors[name])
                break
    return errors


def _fly(specs: list[EpisodeSpec], store, total: int, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Fly ``specs``, storing each record as it arrives; the errors of episodes that could not fly."""
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    from underground_ros.core.evaluation.runner import is_error, iter_records

    use_ray = args.ray is not None
    address = args.ray  # Ray reads 'local' as a new private instance and 'auto' as the running cluster
    errors: list[dict[str, Any]] = []
    bar = tqdm(total=total, initial=total - len(specs), unit="episode", file=sys.stderr, dynamic_ncols=True,
               desc="benchmark", smoothing=0.1)
    try:
        with logging_redirect_tqdm():
            for record in iter_records(specs, workers=args.workers, ray_address=address, use_ray=use_ray):
                spec = EpisodeSpec.from_dict(record["spec"])
                if is_error(record):
                    errors.append({"episode": spec.describe(), "error": record["error"], "kind": record["error_kind"]})
                    LOG.error("%s could not be flown: %s", spec.describe(), record["error"])
                    if "traceback" in record:
                        LOG.debug("%s", record["traceback"])
                else:
                    store.append(record)
                    bar.set_postfix_str(f"{spec.describe()} {record['metrics']['outcome']}", refresh=False)
                bar.update(1)
    finally:
        bar.close()
    return errors


def _through_graph(spec: EpisodeSpec, args: argparse.Namespace) -> dict[str, Any]:
    """Fly ``spec`` through bringup in lock-step; its one JSON line, or ``{"error": ...}``."""
    command = [*bringup_command(), "--world", spec.world, "--controller", spec.controller,
               "--task", str(spec.task), "--seed", str(spec.seed), "--exit-on-done", "--json"]
    command += ["--time-limit", str(spec.time_limit_s)]
    if spec.model_dir is not None:
        command += ["--model", spec.model_dir]
    if spec.flow_precision is not None:
        command += ["-p", f"flow_mppi.sampling_dtype:={spec.flow_precision}"]
    if args.ros_domain_id is not None:
        command += ["--domain-id", str(args.ros_domain_id)]
    # The same torch thread count as in-process: the sampling controllers' sums depend on it.
    environment = {**os.environ, "OMP_NUM_THREADS": str(spec.threads)}
    try:
        finished = subprocess.run(command, capture_output=True, text=True, env=environment,
                                  timeout=300.0 + 20.0 * spec.time_limit_s)
    except subprocess.TimeoutExpired:
        return {"error": "bringup did not finish in time"}
    lines = [line for line in finished.stdout.splitlines() if line.strip()]
    if finished.returncode not in (0, 1) or not lines:
        last = (finished.stderr.strip().splitlines() or [f"exit code {finished.returncode}"])[-1]
        return {"error": f"bringup failed: {last}"}
    try:
        return json.loads(lines[-1])
    except ValueError:
        return {"error": "bringup printed no JSON object"}


def _step_s() -> float:
    """The simulator's step dt [s], from config/quadrotor.yaml (the episodes' step counts are in it)."""
    from underground_ros.core.params import QuadrotorParams, load_params

    return load_params(QuadrotorParams, "quadrotor").dt


def _check_through_ros(specs: list[EpisodeSpec], store, args: argparse.Namespace) -> dict[str, Any]:
    from underground_ros.core.evaluation.consistency import COMPARED_KEYS, compare_metrics, spread_selection

    flown = [spec for spec in specs if store.get(spec) is not None]
    checks = []
    for spec in spread_selection(flown, args.through_ros):
        LOG.info("flying %s through the graph", spec.describe())
        graph = _through_graph(spec, args)
        entry: dict[str, Any] = {"method": spec.method, "world": spec.world, "task": spec.task}
        if "error" in graph:
            entry.update(match=False, error=graph["error"])
        else:
            differences = compare_metrics(store.get(spec)["metrics"], graph, args.through_ros_tolerance)
            entry.update(match=not differences, differences={key: list(pair) for key, pair in differences.items()},
                         graph={key: graph.get(key) for key in (*COMPARED_KEYS, "steps")})
        checks.append(entry)
    return {"checked": len(checks), "matched": sum(entry["match"] for entry in checks), "episodes": checks}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; see the module docstring for the exit codes."""
    from underground_ros.core.evaluation.methods import get_method, get_suite
    from underground_ros.core.evaluation.runner import check_task_counts, model_identity
    from underground_ros.core.evaluation.spec import RunSettings, plan_episodes
    from underground_ros.core.evaluation.store import ResultStore
    from underground_ros.core.evaluation.tables import (
        build_cells,
        markdown_table,
        rows_json,
        wall_time_rows,
        write_tables,
    )

    started = time.perf_counter()
    args = _parser().parse_args(argv)
    args.methods = list(dict.fromkeys(args.methods))
    _check_arguments(args)
    suites = get_suite(args.suite)
    worlds = [world for suite in suites for world in suite.worlds]
    settings = RunSettings(time_limit_s=args.time_limit, resolution=args.resolution, threads=args.threads,
                           base_seed=args.seed, flow_precision=args.flow_precision)
    check_task_counts(worlds, args.episodes)
    if args.models is not None and not args.models.is_dir():
        raise InputError(f"--models {args.models} is not a directory")
    models = None
    if any(get_method(name).learned for name in args.methods):
        models = {world: model_identity(world, args.models, suite.trained_on) for suite in suites for world in suite.worlds}
    specs = planned = plan_episodes(suites, args.methods, args.episodes, settings, models)
    if args.worlds is not None:
        unknown = sorted(set(args.worlds) - set(worlds))
        if unknown:
            raise InputError(f"--worlds {' '.join(unknown)}: the suite's worlds are {', '.join(worlds)}")
        specs = [spec for spec in specs if spec.world in args.worlds]
    store = ResultStore(args.out)

    method_errors = {} if args.report_only else _probe_methods(specs)
    runnable = [spec for spec in specs if spec.method not in method_errors]
    missing = store.missing(runnable)
    LOG.info("%d episodes: %d stored in %s, %d %s", len(runnable), len(runnable) - len(missing), store.path,
             len(missing), "not flown (--report-only)" if args.report_only else "to fly")
    episode_errors = [] if args.report_only else _fly(missing, store, len(runnable), args)

    records_by_cell: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for spec in planned:  # the table has every world's cells: what --worlds left out, as stored
        if spec.method in method_errors:
            continue
        record = store.get(spec)
        if record is not None:
            records_by_cell.setdefault(spec.cell, []).append(record)
    metrics_by_cell = {cell: [record["metrics"] for record in records] for cell, records in records_by_cell.items()}
    wall_time = wall_time_rows(records_by_cell, _step_s())
    cells = build_cells(suites, args.methods, metrics_by_cell, method_errors, seed=args.seed)
    run_settings = {"suite": args.suite, "methods": args.methods, "episodes": args.episodes,
                    "time_limit_s": args.time_limit, "resolution_m": args.resolution, "threads": args.threads,
                    "seed": args.seed, "models": None if args.models is None else str(args.models),
                    "flow_precision": settings.resolved_flow_precision()}
    files = write_tables(cells, args.out, extra={"settings": run_settings, "errors": method_errors},
                         wall_time=wall_time)
    if not args.no_plots:
        from underground_ros.core.evaluation.plots import write_plots

        files += write_plots(cells, args.out)

    through_ros = _check_through_ros(runnable, store, args) if args.through_ros else None
    result: dict[str, Any] = {
        **run_settings,
        "out": str(args.out),
        "flown": 0 if args.report_only else len(missing) - len(episode_errors),
        "resumed": len(runnable) - len(missing),
        "rows": rows_json(cells),
        "wall_time": wall_time,
        "errors": method_errors,
        "episode_errors": episode_errors,
        "through_ros": through_ros,
        "files": [str(path) for path in files],
        "wall_s": round(time.perf_counter() - started, 2),
    }
    if args.json:
        emit(result, True)
    else:
        print(markdown_table(cells))
        emit({key: result[key] for key in ("out", "flown", "resumed", "errors", "episode_errors", "through_ros",
                                           "wall_s")}, False)
    failed = method_errors or episode_errors or (through_ros is not None and through_ros["matched"] < through_ros["checked"])
    return EXIT_FAILED if failed else EXIT_OK


def run() -> None:
    """``scripts/benchmark.py``, ``python -m underground_ros.cli.benchmark`` and the installed
    ``underground_ros_benchmark``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
