"""The benchmark's pictures: success rate against completion time, and completion-time spreads."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from underground_ros.core.evaluation.methods import all_methods, get_method
from underground_ros.core.evaluation.paper import paper_figures
from underground_ros.core.evaluation.tables import Cell

__all__ = ["plot_sr_vs_t_done", "plot_completion_times", "write_plots"]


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


def _label_lines(method: str, width: int = 14) -> str:
    """A method's label wrapped to lines of about ``width`` characters, for tick labels."""
    return "\n".join(textwrap.wrap(get_method(method).label, width))


def plot_sr_vs_t_done(cells: Sequence[Cell], path: Path) -> Path:
    """SR [%] against T_done [s]: one panel per world, one colour per method, 95% intervals as bars;
    Table I's cells as hollow markers of the same colour, joined to ours by a thin line."""
    plt = _pyplot()
    from matplotlib.ticker import ScalarFormatter

    colours = _colours()
    worlds = _worlds(cells)
    columns = min(len(worlds), 2) or 1
    rows = max(1, -(-len(worlds) // columns))
    figure, axes = plt.subplots(rows, columns, figsize=(5.2 * columns + 2.6, 4.0 * rows), squeeze=False)
    for panel, world in zip(axes.flat, worlds, strict=False):
        for cell in (cell for cell in cells if cell.world == world):
            if cell.stats is None or cell.stats.t_done_s is None:
                continue
            stats = cell.stats
            colour = colours[cell.method]
            low, high = stats.t_done_s_ci
            panel.errorbar(stats.t_done_s, stats.sr,
                           xerr=[[stats.t_done_s - low], [high - stats.t_done_s]],
                           yerr=[[stats.sr - stats.sr_ci[0]], [stats.sr_ci[1] - stats.sr]],
                           fmt="o", color=colour, capsize=3, markersize=6)
            paper = paper_figures(cell.method, cell.world)
            if paper is not None:
                panel.plot([stats.t_done_s, paper.t_done_s], [stats.sr, paper.sr], color=colour, linewidth=0.6, alpha=0.5)
                panel.plot(paper.t_done_s, paper.sr, "o", markerfacecolor="none", color=colour, markersize=8)
        panel.set_title(world.capitalize())
        # Log time: ours lie within 10-20 s, the paper's reach 145 s; a linear axis stacks ours.
        panel.set_xscale("log")
        panel.xaxis.set_major_formatter(ScalarFormatter())
        panel.set_xticks([5, 10, 20, 50, 100, 200])
        panel.set_xlim(left=min(5.0, panel.get_xlim()[0]))
        panel.set_xlabel("T_done, successful episodes [s] (log)")
        panel.set_ylabel("success rate [%]")
        panel.grid(alpha=0.3)
    for panel in list(axes.flat)[len(worlds):]:
        panel.set_visible(False)
    handles = [axes.flat[0].plot([], [], "o", color=colours[method], label=get_method(method).label)[0]
               for method in dict.fromkeys(cell.method for cell in cells if cell.stats is not None)]
    handles.append(axes.flat[0].plot([], [], "o", markerfacecolor="none", color="0.3", label="paper (Table I)")[0])
    figure.legend(handles=handles, loc="center right", fontsize=8, frameon=False)
    figure.suptitle("Success rate against completion time (filled: ours, 95% intervals; hollow: the paper's)", fontsize=10)
    figure.tight_layout(rect=(0.0, 0.0, 1.0 - 2.6 / (5.2 * columns + 2.6), 1.0))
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
    figure, axes = plt.subplots(1, max(len(worlds), 1), figsize=(4.4 * max(len(worlds), 1), 4.8), squeeze=False)
    jitter = np.random.default_rng(0)  # dot placement only
    for panel, world in zip(axes[0], worlds, strict=False):
        world_cells = [cell for cell in cells if cell.world == world]
        labels = []
        for position, cell in enumerate(world_cells, start=1):
            labels.append(_label_lines(cell.method) + ("" if get_method(cell.method).in_paper else " *"))
            times = np.asarray(cell.stats.completion_times_s if cell.stats is not None else (), dtype=float)
            colour = colours[cell.method]
            if times.size:
                panel.boxplot([times], positions=[position], widths=0.5, showfliers=False,
                              medianprops={"color": colour})
                panel.scatter(position + jitter.uniform(-0.15, 0.15, times.size), times, s=8, color=colour, alpha=0.6)
            paper = paper_figures(cell.method, world)
            if paper is not None:
                panel.plot(position, paper.t_done_s, "x", color="black", markersize=7)
        panel.set_xticks(range(1, len(labels) + 1), labels, rotation=90, fontsize=7)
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
