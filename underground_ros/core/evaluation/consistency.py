"""Checks that an episode flown through the node graph matches the same episode flown in-process.

In lock-step mode the graph advances the model one step per command stamped for that step, so
its flight should repeat the in-process one. The map reaches the nodes as float32 (origin and
resolution included), so figures are compared with a small tolerance, not bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from underground_ros.core.evaluation.spec import EpisodeSpec

__all__ = ["COMPARED_KEYS", "compare_metrics", "spread_selection"]

COMPARED_KEYS = ("success", "collision", "t_done_s", "mean_speed", "path_length_m", "mean_thrust_n")
"""The figures that must agree."""


def compare_metrics(
    in_process: Mapping[str, Any], through_graph: Mapping[str, Any], tolerance: float = 1e-3
) -> dict[str, tuple[Any, Any]]:
    """The figures that differ: ``{key: (in-process, graph)}``; empty when the flights match.

    Booleans and missing values must be equal; numbers may differ by ``tolerance`` relative to
    the in-process value (absolute below 1).
    """
    differences: dict[str, tuple[Any, Any]] = {}
    for key in COMPARED_KEYS:
        ours, theirs = in_process.get(key), through_graph.get(key)
        if isinstance(ours, bool) or isinstance(theirs, bool) or ours is None or theirs is None:
            same = ours == theirs
        else:
            try:
                same = abs(float(ours) - float(theirs)) <= tolerance * max(1.0, abs(float(ours)))
            except (TypeError, ValueError):
                same = False
        if not same:
            differences[key] = (ours, theirs)
    return differences


def spread_selection(specs: Sequence[EpisodeSpec], count: int) -> list[EpisodeSpec]:
    """``count`` specs taken in turn from each (method, world) cell, lowest task index first."""
    by_cell: dict[tuple[str, str], list[EpisodeSpec]] = {}
    for spec in sorted(specs, key=lambda item: item.task):
        by_cell.setdefault(spec.cell, []).append(spec)
    chosen: list[EpisodeSpec] = []
    queues = list(by_cell.values())
    depth = 0
    while len(chosen) < count and any(depth < len(queue) for queue in queues):
        for queue in queues:
            if depth < len(queue) and len(chosen) < count:
                chosen.append(queue[depth])
        depth += 1
    return chosen
