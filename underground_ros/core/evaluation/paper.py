"""The paper's Table I: the figures our table shows beside its own.

Transcribed from the paper's LaTeX source (``tab:oodenvsresults``). Each method was trained and
tuned on the in-distribution world of its pair (Block for Block and Pillars, Tunnels for Tunnels
and Chamber) and tested on N = 100 stored tasks per world. The paper gives no intervals. Its
last column is the "average total control effort" in N; we report the mean rotor thrust ``k*u``
[N] per rotor. These are not the same quantity: a mean per-rotor thrust below hover, as some of
the paper's figures are, cannot hold the vehicle up for a flight, so the paper's figure must be
something else (docs/RESULTS.md discusses it); the two columns sit side by side, not as equals.
"""

from __future__ import annotations

import dataclasses

__all__ = ["PaperFigures", "TABLE_I", "paper_figures"]


@dataclasses.dataclass(frozen=True)
class PaperFigures:
    """One cell of Table I (one method on one world)."""

    sr: float
    """Success rate [%]."""
    t_done_s: float
    """Mean completion time of successful tasks [s]."""
    mean_speed: float
    """Mean speed [m/s]."""
    path_length_m: float
    """Mean path length [m]."""
    mean_thrust_n: float
    """Mean control effort [N]."""


def _row(*values: float) -> tuple[PaperFigures, PaperFigures]:
    return PaperFigures(*values[:5]), PaperFigures(*values[5:])


# Rows as in the paper: (in-distribution world, out-of-distribution world) per pair.
_SMALL = {
    "al-ilqr": _row(100, 40.32, 2.24, 43.22, 2.62, 94, 60.29, 2.85, 54.39, 3.27),
    "mppi": _row(98, 34.58, 5.03, 58.50, 4.19, 93, 37.10, 5.47, 42.99, 4.02),
    "flowmppi": _row(100, 36.15, 4.98, 54.57, 4.76, 71, 28.16, 4.70, 35.32, 4.96),
    "combined": _row(99, 39.33, 4.74, 51.22, 4.83, 92, 51.18, 3.01, 49.68, 3.99),
}
_LARGE = {
    "al-ilqr": _row(93, 144.81, 2.18, 64.12, 2.14, 86, 133.47, 2.06, 39.97, 2.63),
    "mppi": _row(90, 45.60, 3.54, 91.97, 5.62, 78, 40.54, 6.59, 53.96, 4.14),
    "flowmppi": _row(88, 43.11, 3.89, 78.38, 5.11, 76, 38.43, 6.04, 48.13, 4.91),
    "combined": _row(92, 46.44, 3.75, 80.20, 5.02, 84, 50.52, 5.11, 45.76, 4.22),
}

TABLE_I: dict[tuple[str, str], PaperFigures] = {
    **{(method, "block"): cells[0] for method, cells in _SMALL.items()},
    **{(method, "pillars"): cells[1] for method, cells in _SMALL.items()},
    **{(method, "tunnels"): cells[0] for method, cells in _LARGE.items()},
    **{(method, "chamber"): cells[1] for method, cells in _LARGE.items()},
}
"""Table I keyed by (benchmark method name, world)."""


def paper_figures(method: str, world: str) -> PaperFigures | None:
    """Table I's cell for ``method`` on ``world``; None where the paper has none (our variants)."""
    return TABLE_I.get((method, world))
