"""The benchmark's pictures: success rate against completion time, and completion-time spreads."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from underground_ros.core.evaluation.methods import all_methods, get_method
from underground_ros.core.evaluation.paper import paper_figures
from underground_ros.core.evaluation.tables import Cell

__all__ = ["plot_sr_vs_t_done", "plot_completion_times", "write_plots"]

_MARKERS = ("o", "s", "^", "D")


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    return plt


def _colours() -> dict[str, str]:
    palette = [f"C{index}" for index in range(10)]
    return {name: palette[index % len(palette)] for index, name in enumerate(all_methods())}


def _worlds(cells: Sequence[Cell]) -> list[str]:
    return list(dict.fromkeys(cell.world for cell in cells))


def plot_sr_vs_t_done(cells: Sequence[Cell], path: Path) -> Path:
    """SR [%] against T_done [s] per method (colour) and world (marker), 95% intervals as bars;
    Table I's cells as hollow markers joined to ours by a thin line."""
    plt = _pyplot()
    colours = _colours()
    worlds = _worlds(cells)
    figure, axes = plt.subplots(figsize=(7.5, 5.0))
    for cell in cells:
        if cell.stats is None or cell.stats.t_done_s is None:
            continue
        stats = cell.stats
        colour = colours[cell.method]
        marker = _MARKERS[worlds.index(cell.world) % len(_MARKERS)]
        low, high = stats.t_done_s_ci
        axes.errorbar(stats.t_done_s, stats.sr,
                      xerr=[[stats.t_done_s - low], [high - stats.t_done_s]],
                      yerr=[[stats.sr - stats.sr_ci[0]], [stats.sr_ci[1] - stats.sr]],
                      fmt=marker, color=colour, capsize=3, markersize=7)
        paper = paper_figures(cell.method, cell.world)
        if paper is not None:
            axes.plot([stats.t_done_s, paper.t_done_s], [stats.sr, paper.sr], color=colour, linewidth=0.6, alpha=0.5)
            axes.plot(paper.t_done_s, paper.sr, marker, markerfacecolor="none", color=colour, markersize=7)
    for method in dict.fromkeys(cell.method for cell in cells if cell.stats is not None):
        axes.plot([], [], "s", color=colours[method], label=get_method(method).label)
    for index, world in enumerate(worlds):
        axes.plot([], [], _MARKERS[index % len(_MARKERS)], color="0.3", label=world.capitalize())
    axes.plot([], [], "o", markerfacecolor="none", color="0.3", label="paper (Table I)")
    axes.set_xlabel("T_done, successful episodes [s]")
    axes.set_ylabel("success rate [%]")
    axes.set_title("Success rate against completion time (95% intervals)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8, loc="best")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def plot_completion_times(cells: Sequence[Cell], path: Path) -> Path:
    """Completion times [s] of the successful episodes: one panel per world, one box per method,
    each episode a dot; Table I's mean T_done as a cross."""
    plt = _pyplot()
    colours = _colours()
    worlds = _worlds(cells)
    figure, axes = plt.subplots(1, max(len(worlds), 1), figsize=(3.6 * max(len(worlds), 1), 4.2), squeeze=False)
    jitter = np.random.default_rng(0)  # dot placement only
    for panel, world in zip(axes[0], worlds, strict=False):
        world_cells = [cell for cell in cells if cell.world == world]
        labels = []
        for position, cell in enumerate(world_cells, start=1):
            labels.append(get_method(cell.method).label.split(",")[0] + ("*" if "-" in cell.method else ""))
            times = np.asarray(cell.stats.completion_times_s if cell.stats is not None else (), dtype=float)
            colour = colours[cell.method]
            if times.size:
                panel.boxplot([times], positions=[position], widths=0.5, showfliers=False,
                              medianprops={"color": colour})
                panel.scatter(position + jitter.uniform(-0.15, 0.15, times.size), times, s=8, color=colour, alpha=0.6)
            paper = paper_figures(cell.method, world)
            if paper is not None:
                panel.plot(position, paper.t_done_s, "x", color="black", markersize=7)
        panel.set_xticks(range(1, len(labels) + 1), labels, rotation=30, fontsize=8)
        panel.set_title(world.capitalize())
        panel.set_ylabel("T_done [s]")
        panel.grid(alpha=0.3, axis="y")
    figure.suptitle("Completion times of successful episodes (x: paper's mean; *: beyond the paper)", fontsize=9)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def write_plots(cells: Sequence[Cell], directory: Path) -> list[Path]:
    """Both pictures into ``directory``: ``sr_vs_t_done.png`` and ``completion_times.png``."""
    directory = Path(directory)
    return [plot_sr_vs_t_done(cells, directory / "sr_vs_t_done.png"),
            plot_completion_times(cells, directory / "completion_times.png")]
