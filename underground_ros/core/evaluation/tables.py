"""The benchmark table: per method and world, our figures with intervals and Table I's beside them.

:func:`build_cells` turns stored episode records into :class:`Cell` s; the writers lay them out
as the paper does (one block per suite, methods as rows, the in-distribution world's five
columns then the out-of-distribution world's), in markdown and CSV, and as JSON rows.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from underground_ros.core.evaluation.methods import Suite, get_method
from underground_ros.core.evaluation.paper import paper_figures
from underground_ros.core.evaluation.stats import CellStats, summarize_cell

__all__ = ["Cell", "COLUMNS", "build_cells", "rows_json", "markdown_table", "csv_table", "write_tables",
           "wall_time_rows", "wall_time_markdown"]


@dataclasses.dataclass(frozen=True)
class Column:
    """One figure of the table."""

    key: str
    header: str
    decimals: int


COLUMNS = (
    Column("sr", "SR (%)", 0),
    Column("t_done_s", "T_done (s)", 2),
    Column("mean_speed", "v (m/s)", 2),
    Column("path_length_m", "d (m)", 2),
    Column("mean_thrust_n", "u (N)", 2),
)
"""Table I's five figures, in its order."""


@dataclasses.dataclass(frozen=True)
class Cell:
    """One method on one world: where it sits in the table and its figures.

    Attributes:
        method: benchmark method name.
        world: test world.
        suite: the suite the world belongs to.
        stats: our figures, or None when the method was not run (see ``error``).
        error: why the method has no figures.
    """

    method: str
    world: str
    suite: Suite
    stats: CellStats | None
    error: str | None = None


def _cell_rng(method: str, world: str, seed: int) -> np.random.Generator:
    # One generator per cell, from its names: a cell's intervals do not depend on which other
    # cells are in the table.
    return np.random.default_rng([seed, zlib.crc32(method.encode()), zlib.crc32(world.encode())])


def build_cells(
    suites: Sequence[Suite],
    methods: Sequence[str],
    metrics_by_cell: Mapping[tuple[str, str], Sequence[dict[str, Any]]],
    errors: Mapping[str, str],
    seed: int = 0,
    resamples: int = 10_000,
) -> list[Cell]:
    """Every (method, world) cell of the table, in table order.

    Args:
        suites: the suites run.
        methods: method names, in row order.
        metrics_by_cell: stored episode metrics keyed by (method, world).
        errors: why a method was not run, by method name.
        seed: seed of the bootstrap generators.
        resamples: bootstrap samples per interval.
    """
    cells = []
    for suite in suites:
        for method in methods:
            for world in suite.worlds:
                metrics = metrics_by_cell.get((method, world), ())
                if metrics:
                    stats = summarize_cell(metrics, _cell_rng(method, world, seed), resamples=resamples)
                    cells.append(Cell(method, world, suite, stats))
                else:
                    cells.append(Cell(method, world, suite, None, errors.get(method, "no episodes flown")))
    return cells


def _rounded(value: Any, decimals: int = 4) -> Any:
    if isinstance(value, float):
        return round(value, decimals)
    if isinstance(value, list | tuple):
        return [_rounded(item, decimals) for item in value]
    return value


def rows_json(cells: Sequence[Cell]) -> list[dict[str, Any]]:
    """The cells that were run, as JSON-ready rows with Table I's figures under ``paper``."""
    rows = []
    for cell in cells:
        if cell.stats is None:
            continue
        method = get_method(cell.method)
        figures = cell.stats.as_dict()
        figures.pop("completion_times_s")
        paper = paper_figures(cell.method, cell.world)
        rows.append({
            "method": cell.method,
            "label": method.label,
            "controller": method.controller,
            "world": cell.world,
            "suite": cell.suite.name,
            "trained_on": cell.suite.trained_on,
            "in_distribution": cell.suite.in_distribution(cell.world),
            **{key: _rounded(value) for key, value in figures.items()},
            "paper": dataclasses.asdict(paper) if paper is not None else None,
        })
    return rows


def _format(value: float | None, decimals: int) -> str:
    return "—" if value is None else f"{value:.{decimals}f}"


def _format_ci(value: float | None, interval: Sequence[float] | None, decimals: int) -> str:
    if value is None:
        return "—"
    if interval is None:
        return _format(value, decimals)
    return f"{value:.{decimals}f} [{interval[0]:.{decimals}f}, {interval[1]:.{decimals}f}]"


def _blocks(cells: Sequence[Cell]) -> list[tuple[Suite, list[str], dict[tuple[str, str], Cell]]]:
    """Cells grouped by suite: (suite, method order, cells by (method, world))."""
    blocks: dict[str, tuple[Suite, list[str], dict[tuple[str, str], Cell]]] = {}
    for cell in cells:
        suite, methods, by_key = blocks.setdefault(cell.suite.name, (cell.suite, [], {}))
        if cell.method not in methods:
            methods.append(cell.method)
        by_key[(cell.method, cell.world)] = cell
    return list(blocks.values())


def _modes(method: str, fractions: Mapping[str, float]) -> str:
    """A combined controller's share of steps per mode (``learned 94, safety 6``); "" for a method of one mode."""
    if not get_method(method).controller.startswith("combined"):
        return ""
    return ", ".join(f"{mode} {100.0 * share:.0f}" for mode, share in sorted(fractions.items(), key=lambda item: -item[1]))


def _failures_markdown(worlds: Sequence[str], methods: Sequence[str], by_key: Mapping[tuple[str, str], Cell]) -> str:
    """Our failures split into collisions and time-outs per cell, and the combined controllers'
    modes (the paper gives neither)."""
    header = ["Method"]
    for world in worlds:
        header += [f"{world.capitalize()} collisions", "time-outs", "steps per mode (%)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for method_name in methods:
        row = [get_method(method_name).label]
        for world in worlds:
            cell = by_key.get((method_name, world))
            stats = cell.stats if cell is not None else None
            row += ["—", "—", ""] if stats is None else \
                [str(stats.collisions), str(stats.timeouts), _modes(method_name, stats.mode_fractions)]
        lines.append("| " + " | ".join(row) + " |")
    return "Failures:\n\n" + "\n".join(lines) + "\n\n"


def markdown_table(cells: Sequence[Cell]) -> str:
    """The table in markdown: one block per suite; under each of our rows, the paper's.

    Our figures read ``mean [lower, upper]`` (95% intervals: Wilson for SR, bootstrap for the
    rest); ``n`` is the number of episodes in the cell.
    """
    out = io.StringIO()
    for suite, methods, by_key in _blocks(cells):
        worlds = suite.worlds
        titles = [f"{world.capitalize()} ({'in' if suite.in_distribution(world) else 'out-of'}-distribution)"
                  for world in worlds]
        out.write(f"### {suite.name.capitalize()} suite: trained on {suite.trained_on.capitalize()}; "
                  f"{', '.join(titles)}\n\n")
        header = ["Method"]
        for world in worlds:
            header += [f"{world.capitalize()} n"] + [column.header for column in COLUMNS]
        out.write("| " + " | ".join(header) + " |\n")
        out.write("|" + "---|" * len(header) + "\n")
        notes = []
        for method_name in methods:
            method = get_method(method_name)
            ours = [f"{method.label} (ours)"]
            paper_row = [f"*{method.label} (paper)*"]
            for world in worlds:
                cell = by_key.get((method_name, world))
                stats = cell.stats if cell is not None else None
                if stats is None:
                    ours += ["0"] + ["—"] * len(COLUMNS)
                    if cell is not None and cell.error and (method_name, cell.error) not in notes:
                        notes.append((method_name, cell.error))
                else:
                    ours.append(str(stats.episodes))
                    for column in COLUMNS:
                        ours.append(_format_ci(getattr(stats, column.key), getattr(stats, f"{column.key}_ci"),
                                               column.decimals))
                figures = paper_figures(method_name, world)
                paper_row.append("*100*" if figures is not None else "")
                for column in COLUMNS:
                    paper_row.append(f"*{_format(getattr(figures, column.key), column.decimals)}*"
                                     if figures is not None else "")
            out.write("| " + " | ".join(ours) + " |\n")
            if method.in_paper:
                out.write("| " + " | ".join(paper_row) + " |\n")
        out.write("\n")
        out.write(_failures_markdown(worlds, methods, by_key))
        for method_name, error in notes:
            out.write(f"- {method_name}: not run ({error})\n")
        if notes:
            out.write("\n")
    out.write("Ours: mean [95% interval]; Wilson interval for SR, percentile bootstrap (10,000 resamples) for "
              "the rest. T_done averages successful episodes; v, d and u average all episodes. "
              "The paper's figures (italic) have no intervals; it flew n = 100 tasks per world.\n")
    return out.getvalue()


def csv_table(cells: Sequence[Cell], suite: Suite) -> str:
    """One suite's block as CSV in the paper's layout: a row per method and source (ours, paper),
    the in-distribution world's columns then the out-of-distribution world's, each figure with
    ``_lo`` and ``_hi`` interval columns (empty for the paper)."""
    blocks = [block for block in _blocks(cells) if block[0].name == suite.name]
    header = ["method", "source"]
    for world in suite.worlds:
        header.append(f"{world}_n")
        for column in COLUMNS:
            header += [f"{world}_{column.key}", f"{world}_{column.key}_lo", f"{world}_{column.key}_hi"]
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    for _, methods, by_key in blocks:
        for method_name in methods:
            ours: list[Any] = [method_name, "ours"]
            paper_row: list[Any] = [method_name, "paper"]
            for world in suite.worlds:
                cell = by_key.get((method_name, world))
                stats = cell.stats if cell is not None else None
                ours.append(stats.episodes if stats is not None else 0)
                figures = paper_figures(method_name, world)
                paper_row.append(100 if figures is not None else "")
                for column in COLUMNS:
                    value = getattr(stats, column.key) if stats is not None else None
                    interval = getattr(stats, f"{column.key}_ci") if stats is not None else None
                    ours += ["" if value is None else round(value, 4)]
                    ours += ["", ""] if interval is None else [round(interval[0], 4), round(interval[1], 4)]
                    paper_row += [getattr(figures, column.key) if figures is not None else "", "", ""]
            writer.writerow(ours)
            if get_method(method_name).in_paper:
                writer.writerow(paper_row)
    return out.getvalue()


def wall_time_rows(records_by_cell: Mapping[tuple[str, str], Sequence[dict[str, Any]]],
                   step_s: float) -> list[dict[str, Any]]:
    """What each cell cost to fly here: one row per (method, world), then one per method (world "all").

    Unlike the table's figures these depend on the machine, its load and the worker count.

    Args:
        records_by_cell: stored records (with ``wall_s`` and ``metrics.steps``) keyed by (method, world).
        step_s: the simulator's step [s] (dt), to turn step counts into sim time.

    Returns:
        Rows with method, world, episodes, wall_s (sum over episodes), wall_s_per_episode,
        sim_s (sim time flown, summed) and real_time_factor (sim_s / wall_s).
    """
    def row(method: str, world: str, records: Sequence[dict[str, Any]]) -> dict[str, Any]:
        wall = sum(float(record["wall_s"]) for record in records)
        sim = step_s * sum(int(record["metrics"]["steps"]) for record in records)
        return {"method": method, "world": world, "episodes": len(records), "wall_s": round(wall, 3),
                "wall_s_per_episode": round(wall / len(records), 3), "sim_s": round(sim, 1),
                "real_time_factor": round(sim / wall, 3) if wall > 0 else None}

    rows, by_method = [], {}
    for (method, world), records in records_by_cell.items():
        if records:
            rows.append(row(method, world, records))
            by_method.setdefault(method, []).extend(records)
    rows += [row(method, "all", records) for method, records in by_method.items()]
    return rows


def wall_time_markdown(rows: Sequence[dict[str, Any]]) -> str:
    """:func:`wall_time_rows` as a markdown table, the per-method totals in bold."""
    out = io.StringIO()
    out.write("| Method | World | n | wall (s) | wall per episode (s) | sim flown (s) | real-time factor |\n")
    out.write("|---|---|---|---|---|---|---|\n")
    for item in rows:
        bold = "**" if item["world"] == "all" else ""
        factor = "—" if item["real_time_factor"] is None else f"{item['real_time_factor']:.2f}"
        out.write(f"| {bold}{get_method(item['method']).label}{bold} | {bold}{item['world']}{bold} | {item['episodes']} "
                  f"| {bold}{item['wall_s']:.0f}{bold} | {item['wall_s_per_episode']:.1f} | {item['sim_s']:.0f} "
                  f"| {factor} |\n")
    return out.getvalue()


def write_tables(cells: Sequence[Cell], directory: Path, extra: Mapping[str, Any] | None = None,
                 wall_time: Sequence[dict[str, Any]] | None = None) -> list[Path]:
    """Write ``table.md``, ``table_<suite>.csv`` per suite and ``table.json`` into ``directory``.

    Args:
        cells: from :func:`build_cells`.
        directory: output directory.
        extra: more top-level entries for ``table.json`` (settings, errors).
        wall_time: rows of :func:`wall_time_rows`, appended to ``table.md`` and stored in
            ``table.json`` under ``wall_time``.

    Returns:
        The files written.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = [directory / "table.md"]
    text = markdown_table(cells)
    if wall_time:
        text += "\n### Wall time on this machine\n\n" + wall_time_markdown(wall_time)
    written[0].write_text(text)
    for suite, _, _ in _blocks(cells):
        path = directory / f"table_{suite.name}.csv"
        path.write_text(csv_table(cells, suite))
        written.append(path)
    path = directory / "table.json"
    contents = {"rows": rows_json(cells), **(extra or {})}
    if wall_time is not None:
        contents["wall_time"] = list(wall_time)
    path.write_text(json.dumps(contents, indent=1) + "\n")
    written.append(path)
    return written
