"""Intervals for the table: Wilson for success rates, percentile bootstrap for means.

Both are 95% by default. Wilson's interval is the set of success probabilities p that a score
test does not reject at level 1 - confidence given k successes in n trials; it stays inside
[0, 1] and is sensible at k = 0 and k = n, where the normal approximation collapses.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy import special

from underground_ros.core.evaluation.episode import Outcome

__all__ = ["wilson_interval", "bootstrap_mean_interval", "CellStats", "summarize_cell"]


def _z(confidence: float) -> float:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return float(special.ndtri(0.5 + confidence / 2.0))


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a success probability.

    Solves :math:`(\\hat p - p)^2 = z^2 p (1 - p) / n` for p, with :math:`\\hat p = k / n` and z
    the two-sided normal quantile:

    .. math:: p_\\pm = \\frac{k + z^2/2}{n + z^2} \\pm \\frac{z}{n + z^2}\\sqrt{\\frac{k (n - k)}{n} + \\frac{z^2}{4}}

    Args:
        successes: k, 0 <= k <= n.
        trials: n >= 1.
        confidence: coverage, e.g. 0.95.

    Returns:
        (lower, upper) as fractions in [0, 1].
    """
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes} of {trials}")
    z = _z(confidence)
    z2 = z * z
    centre = (successes + z2 / 2.0) / (trials + z2)
    half = z / (trials + z2) * math.sqrt(successes * (trials - successes) / trials + z2 / 4.0)
    # At k = 0 (k = n) the bound is exactly 0 (1); in floating point it can land a rounding off
    # it, on the wrong side of k / n (39 of 39 gave 0.9999999999999999).
    lower = 0.0 if successes == 0 else max(0.0, centre - half)
    upper = 1.0 if successes == trials else min(1.0, centre + half)
    return lower, upper


def bootstrap_mean_interval(
    values: ArrayLike, rng: np.random.Generator, confidence: float = 0.95, resamples: int = 10_000
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values``.

    Draws ``resamples`` samples of size n with replacement and returns the (1 - c)/2 and
    (1 + c)/2 quantiles of their means. With one value the interval is that value.

    Args:
        values: (n,) observations, n >= 1.
        rng: the generator that draws the resamples (same generator state, same interval).
        confidence: coverage, e.g. 0.95.
        resamples: number of bootstrap samples.

    Returns:
        (lower, upper) in the units of ``values``.
    """
    data = np.asarray(values, dtype=np.float64).ravel()
    if data.size == 0:
        raise ValueError("bootstrap of no values")
    _z(confidence)  # validates confidence
    if data.size == 1:
        return float(data[0]), float(data[0])
    means = np.empty(resamples)
    chunk = max(1, 2_000_000 // data.size)  # bounds the index array at about 16 MB
    for begin in range(0, resamples, chunk):
        end = min(resamples, begin + chunk)
        means[begin:end] = data[rng.integers(0, data.size, size=(end - begin, data.size))].mean(axis=1)
    tail = (1.0 - confidence) / 2.0
    lower, upper = np.quantile(means, [tail, 1.0 - tail])
    return float(lower), float(upper)


@dataclasses.dataclass(frozen=True)
class CellStats:
    """The table's figures for one method on one world.

    Means of T_done are over successful episodes; mean speed, path length and thrust are over
    all episodes (each flight as flown, up to its success, collision or time limit).
    Intervals are (lower, upper); None where there is nothing to average.
    """

    episodes: int
    successes: int
    collisions: int
    timeouts: int
    sr: float
    """Success rate [%]."""
    sr_ci: tuple[float, float]
    t_done_s: float | None
    t_done_s_ci: tuple[float, float] | None
    mean_speed: float
    mean_speed_ci: tuple[float, float]
    path_length_m: float
    path_length_m_ci: tuple[float, float]
    mean_thrust_n: float
    mean_thrust_n_ci: tuple[float, float]
    completion_times_s: tuple[float, ...]
    """Completion time of each successful episode [s] (for the distribution plot)."""
    mode_fractions: dict[str, float]
    """Mean over episodes of the fraction of steps each controller mode flew."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready values (intervals as two-element lists)."""
        values = dataclasses.asdict(self)
        for key, value in values.items():
            if isinstance(value, tuple):
                values[key] = list(value)
        return values


def _mean_and_interval(values: Sequence[float], rng: np.random.Generator, confidence: float, resamples: int):
    if not values:
        return None, None
    lower, upper = bootstrap_mean_interval(values, rng, confidence, resamples)
    return float(np.mean(values)), (lower, upper)


def summarize_cell(
    metrics: Sequence[dict[str, Any]], rng: np.random.Generator, confidence: float = 0.95, resamples: int = 10_000
) -> CellStats:
    """Figures and intervals of one cell from its episodes' metrics.

    Args:
        metrics: one dict per episode with success, outcome, t_done_s, mean_speed,
            path_length_m, mean_thrust_n and mode_fractions (as stored by the runner).
        rng: generator for the bootstrap resamples.
        confidence: interval coverage.
        resamples: bootstrap samples per interval.
    """
    if not metrics:
        raise ValueError("a cell needs at least one episode")
    count = len(metrics)
    successes = sum(bool(item["success"]) for item in metrics)
    times = [float(item["t_done_s"]) for item in metrics if item["success"]]
    sr_low, sr_high = wilson_interval(successes, count, confidence)
    t_done, t_done_ci = _mean_and_interval(times, rng, confidence, resamples)
    figures = {}
    for key in ("mean_speed", "path_length_m", "mean_thrust_n"):
        figures[key] = _mean_and_interval([float(item[key]) for item in metrics], rng, confidence, resamples)
    modes: dict[str, float] = {}
    for item in metrics:
        for mode, fraction in (item.get("mode_fractions") or {}).items():
            modes[mode] = modes.get(mode, 0.0) + float(fraction) / count
    return CellStats(
        episodes=count,
        successes=successes,
        collisions=sum(bool(item.get("collision")) for item in metrics),
        timeouts=sum(item.get("outcome") == Outcome.TIMED_OUT for item in metrics),
        sr=100.0 * successes / count,
        sr_ci=(100.0 * sr_low, 100.0 * sr_high),
        t_done_s=t_done,
        t_done_s_ci=t_done_ci,
        mean_speed=figures["mean_speed"][0],
        mean_speed_ci=figures["mean_speed"][1],
        path_length_m=figures["path_length_m"][0],
        path_length_m_ci=figures["path_length_m"][1],
        mean_thrust_n=figures["mean_thrust_n"][0],
        mean_thrust_n_ci=figures["mean_thrust_n"][1],
        completion_times_s=tuple(times),
        mode_fractions={mode: round(value, 4) for mode, value in sorted(modes.items())},
    )
