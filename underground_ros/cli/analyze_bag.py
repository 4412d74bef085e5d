"""``analyze_bag.py BAG [--flight N] [--plots DIR] --json``: a recorded flight's metrics and pictures.

Metrics: fly.py's fields (success, collision, outcome, t_done_s, mean_speed, path_length_m,
mean_thrust_n, steps, mode_fractions) from ``core.evaluation.episode.flight_figures``, plus the mode
switches, OOD score statistics, the bag's topics with message counts and the messages its
recorder counted as never received (``lost_messages``: topic -> count, None for a bag recorded
without the count). Pictures (``--plots``):
``trajectory.png`` (top and side views over the map slice at the flight's median height and
width, with the planned paths), ``ood.png`` (the score against the threshold over time, the
active mode shaded) and ``rotors.png`` (the four rotor commands). Exit 0 when the flight
succeeded, 1 when it did not, 2 when the bag cannot be read.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from underground_ros.cli.common import EXIT_FAILED, EXIT_OK, emit
from underground_ros.core.errors import InputError

__all__ = ["main", "analyze", "plot_flight"]

_MODE_COLOURS = {"learned": "tab:green", "safety": "tab:orange", "hover": "tab:red"}


def analyze(path: Path, flight: int | None = None, with_map: bool = False):
    """Metrics (a dict) and the chosen flight of the bag at ``path`` (default: the last flight)."""
    from underground_ros.core.control.supervisor import SupervisorParams
    from underground_ros.core.params import QuadrotorParams, load_params
    from underground_ros.ros.bag import bag_lost_messages, bag_topics
    from underground_ros.ros.flight_log import read_flights

    bag = read_flights(path, with_map=with_map)
    numbers = [f.index for f in bag.flights]
    if flight is None:
        chosen = bag.flights[-1]
    elif flight in numbers:
        chosen = bag.flights[numbers.index(flight)]
    else:
        raise InputError(f"bag {path} has flights {numbers}, not {flight}")
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    policy = bag.custom_data.get("controller", "")
    metrics: dict[str, Any] = {
        "bag": str(path),
        "world": bag.custom_data.get("world"),
        "controller": policy or None,
        "task": int(bag.custom_data["task"]) if bag.custom_data.get("task", "").isdigit() else None,
        "flight": chosen.index,
        "flights": len(bag.flights),
        **chosen.metrics(quadrotor, policy),
        "wall_s": None,  # a bag holds sim time only
    }
    threshold = load_params(SupervisorParams, "supervisor").threshold
    metrics["ood_score"] = chosen.score_figures(threshold)
    metrics["topics"] = {name: info["count"] for name, info in sorted(bag_topics(path).items())}
    metrics["lost_messages"] = bag_lost_messages(path)  # what the recorder never received (None: not counted)
    metrics["bag_bytes"] = sum(f.stat().st_size for f in Path(path).iterdir() if f.is_file())
    return metrics, chosen, bag


def _segments(modes: list[str], dt: float):
    """(mode, start_s, end_s) runs of equal modes."""
    runs, start = [], 0
    for index in range(1, len(modes) + 1):
        if index == len(modes) or modes[index] != modes[start]:
            runs.append((modes[start], start * dt, index * dt))
            start = index
    return runs


def _map_slices(sdf, positions_map: np.ndarray):
    """Rock masks of the top (x-y at the median height) and side (x-z at the median y) slices, in map."""
    median = np.median(positions_map, axis=0)
    origin, res = np.asarray(sdf.origin), float(sdf.resolution)
    values = np.asarray(sdf.values)
    k = int(np.clip(round((-median[2] - origin[2]) / res), 0, values.shape[2] - 1))  # core z = -map z
    j = int(np.clip(round((-median[1] - origin[1]) / res), 0, values.shape[1] - 1))  # core y = -map y
    xs = origin[0] + np.arange(values.shape[0]) * res
    ys_map = -(origin[1] + np.arange(values.shape[1]) * res)
    zs_map = -(origin[2] + np.arange(values.shape[2]) * res)
    top = (values[:, :, k] <= 0.0, xs, ys_map)
    side = (values[:, j, :] <= 0.0, xs, zs_map)
    return top, side, median


def plot_flight(flight, bag, directory: Path, threshold: float, dt: float) -> list[str]:
    """Draw trajectory.png, ood.png and rotors.png into ``directory``; returns the file paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from underground_ros.core.mapping.frames import core_to_map_points

    directory.mkdir(parents=True, exist_ok=True)
    files = []
    positions = core_to_map_points(flight.states[:, :3])
    goal = core_to_map_points(flight.goal)
    figure, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    views = (("top view (z up)", 0, 1, "x [m]", "y [m]"), ("side view", 0, 2, "x [m]", "z [m]"))
    slices = _map_slices(bag.sdf, positions) if bag.sdf is not None else None
    for axis, (title, a, b, xlabel, ylabel), index in zip(axes, views, (0, 1), strict=True):
        if slices is not None:
            rock, first, second = slices[index]
            axis.pcolormesh(first, second, rock.T.astype(float), cmap="Greys", vmin=0, vmax=1.6, shading="nearest",
                            rasterized=True)
        for number, plan in enumerate(flight.plans):
            if len(plan):
                axis.plot(plan[:, a], plan[:, b], "--", color="tab:blue", lw=1.0, label="planned path" if number == 0 else None)
        axis.plot(positions[:, a], positions[:, b], color="black", lw=1.6, label="flown")
        for mode, colour in _MODE_COLOURS.items():
            mask = np.array([m == mode for m in flight.modes] + [False])
            if mask.any():
                axis.scatter(positions[mask, a], positions[mask, b], s=3, color=colour, label=f"{mode} steps")
        axis.plot(*positions[0, [a, b]], "o", color="tab:green", ms=8, label="start")
        axis.plot(goal[a], goal[b], "*", color="tab:red", ms=13, label="goal")
        axis.set_title(title + ("" if slices is None else f", map slice at {'z' if index == 0 else 'y'} = "
                                f"{slices[2][2 if index == 0 else 1]:.1f} m"))
        axis.set_xlabel(xlabel)
        axis.set_ylabel(ylabel)
        axis.set_aspect("equal", adjustable="box")
        span = np.ptp(positions[:, [a, b]], axis=0).max() + 6.0
        centre = (positions[:, [a, b]].min(axis=0) + positions[:, [a, b]].max(axis=0)) / 2
        axis.set_xlim(centre[0] - span / 2, centre[0] + span / 2)
        axis.set_ylim(centre[1] - span / 2, centre[1] + span / 2)
    axes[0].legend(loc="best", fontsize=8)
    figure.suptitle(f"flight {flight.index}: {flight.outcome}")
    figure.tight_layout()
    files.append(str(directory / "trajectory.png"))
    figure.savefig(files[-1], dpi=110)
    plt.close(figure)

    figure, axis = plt.subplots(figsize=(11, 4))
    for mode, start, end in _segments(flight.modes, dt):
        axis.axvspan(start, end, color=_MODE_COLOURS.get(mode, "grey"), alpha=0.15, lw=0)
    if len(flight.scores):
        axis.plot(np.arange(len(flight.scores)) * dt, flight.scores, color="black", lw=1.0, label="OOD score")
    else:
        axis.text(0.5, 0.5, "no OOD score in this run (no model)", transform=axis.transAxes, ha="center")
    axis.axhline(threshold, color="tab:red", ls="--", label=f"threshold {threshold}")
    for mode, colour in _MODE_COLOURS.items():
        if mode in flight.modes:
            axis.plot([], [], color=colour, alpha=0.4, lw=8, label=f"{mode} mode")
    axis.set_xlabel("time since flight start [s]")
    axis.set_ylabel("normalised OOD score")
    axis.legend(loc="upper right", fontsize=8)
    figure.tight_layout()
    files.append(str(directory / "ood.png"))
    figure.savefig(files[-1], dpi=110)
    plt.close(figure)

    figure, axis = plt.subplots(figsize=(11, 4))
    times = flight.times[:-1]
    for rotor in range(4):
        axis.plot(times, flight.controls[:, rotor], lw=0.8, label=f"rotor_{rotor + 1}")
    axis.set_xlabel("time since flight start [s]")
    axis.set_ylabel("rotor command u [-]")
    axis.legend(loc="upper right", fontsize=8, ncols=4)
    figure.tight_layout()
    files.append(str(directory / "rotors.png"))
    figure.savefig(files[-1], dpi=110)
    plt.close(figure)
    return files


def main(argv: Sequence[str] | None = None) -> int:
    """Print the flight's metrics; draw its pictures with --plots."""
    from underground_ros.core.control.supervisor import SupervisorParams
    from underground_ros.core.params import QuadrotorParams, load_params

    parser = argparse.ArgumentParser(prog="analyze_bag.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=Path, help="the bag folder (metadata.yaml + .mcap)")
    parser.add_argument("--flight", type=int, help="which flight (1, 2, ...; default: the last)")
    parser.add_argument("--plots", type=Path, metavar="DIR", help="write trajectory.png, ood.png, rotors.png here")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    metrics, flight, bag = analyze(args.bag, args.flight, with_map=args.plots is not None)
    if args.plots is not None:
        dt = load_params(QuadrotorParams, "quadrotor").dt
        metrics["plots"] = plot_flight(flight, bag, args.plots, load_params(SupervisorParams, "supervisor").threshold, dt)
    emit(metrics, args.json)
    return EXIT_OK if metrics["success"] else EXIT_FAILED


def run() -> None:
    """``scripts/analyze_bag.py``, ``python -m underground_ros.cli.analyze_bag`` and the installed
    ``underground_ros_analyze_bag``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
