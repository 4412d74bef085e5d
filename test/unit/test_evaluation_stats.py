"""Wilson and bootstrap intervals against references, and the per-cell figures."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize

from underground_ros.core.evaluation.stats import bootstrap_mean_interval, summarize_cell, wilson_interval

Z95 = 1.959963984540054


def _score_test_bounds(successes: int, trials: int) -> tuple[float, float]:
    """Reference: the p where the score statistic |p_hat - p| / sqrt(p (1-p) / n) equals z, by root finding."""
    p_hat = successes / trials

    def excess(p: float) -> float:
        return (p_hat - p) ** 2 - Z95**2 * p * (1 - p) / trials

    # p_hat itself is a root of the squared form only when it sits at 0 or 1: bracket beside it.
    lower = 0.0 if successes == 0 else optimize.brentq(excess, 1e-12, p_hat - 1e-12, xtol=1e-14)
    upper = 1.0 if successes == trials else optimize.brentq(excess, p_hat + 1e-12, 1 - 1e-12, xtol=1e-14)
    return lower, upper


@pytest.mark.parametrize("successes, trials", [(0, 1), (1, 1), (0, 10), (3, 10), (5, 10), (10, 10), (71, 100),
                                               (98, 100), (100, 100), (1, 1600), (1500, 1600)])
def test_wilson_solves_the_score_test(successes, trials):
    np.testing.assert_allclose(wilson_interval(successes, trials), _score_test_bounds(successes, trials), atol=1e-9)


def test_wilson_published_values_and_closed_form_edges():
    # 98/100 and 5/10 as tabulated for the Wilson score interval at 95%.
    assert wilson_interval(98, 100) == pytest.approx((0.9300, 0.9945), abs=5e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=5e-5)
    # k = 0: the upper bound is z^2 / (n + z^2).
    assert wilson_interval(0, 10) == pytest.approx((0.0, Z95**2 / (10 + Z95**2)))
    # Every success (none): the interval holds k / n itself, not a rounding below (above) it.
    for trials in range(1, 201):
        assert wilson_interval(trials, trials)[1] == 1.0 and wilson_interval(0, trials)[0] == 0.0


def test_wilson_is_symmetric_narrows_with_n_and_rejects_bad_counts():
    low, high = wilson_interval(30, 100)
    mirrored = wilson_interval(70, 100)
    assert mirrored == pytest.approx((1 - high, 1 - low))
    assert low < 0.3 < high
    assert np.diff(wilson_interval(300, 1000)) < np.diff(wilson_interval(30, 100))
    assert np.diff(wilson_interval(30, 100, confidence=0.99)) > np.diff(wilson_interval(30, 100))
    for bad in ((11, 10), (-1, 10), (0, 0)):
        with pytest.raises(ValueError):
            wilson_interval(*bad)


def test_bootstrap_is_determined_by_the_generator():
    values = np.random.default_rng(1).exponential(30.0, size=40)
    first = bootstrap_mean_interval(values, np.random.default_rng(5))
    assert first == bootstrap_mean_interval(values, np.random.default_rng(5))
    assert first != bootstrap_mean_interval(values, np.random.default_rng(6))
    assert first[0] < values.mean() < first[1]
    assert bootstrap_mean_interval([4.2], np.random.default_rng(0)) == (4.2, 4.2)
    with pytest.raises(ValueError):
        bootstrap_mean_interval([], np.random.default_rng(0))


def test_bootstrap_matches_the_normal_interval_for_a_large_sample():
    values = np.random.default_rng(2).normal(10.0, 3.0, size=400)
    low, high = bootstrap_mean_interval(values, np.random.default_rng(0), resamples=20_000)
    half = Z95 * values.std(ddof=1) / math.sqrt(values.size)
    assert low == pytest.approx(values.mean() - half, abs=0.1 * half)
    assert high == pytest.approx(values.mean() + half, abs=0.1 * half)


def test_bootstrap_covers_the_true_mean_about_95_percent_of_the_time():
    rng = np.random.default_rng(3)
    trials, covered = 400, 0
    for _ in range(trials):
        sample = rng.normal(5.0, 2.0, size=40)
        low, high = bootstrap_mean_interval(sample, rng, resamples=1_000)
        covered += low <= 5.0 <= high
    # Percentile bootstrap slightly under-covers at n = 40; a wrong spread would be far off.
    assert 0.90 <= covered / trials <= 0.98


def _episode(success, t, speed, length, thrust, outcome=None, modes=None):
    return {"success": success, "collision": outcome == "collided", "outcome": outcome or ("succeeded" if success else "timed_out"),
            "t_done_s": t if success else None, "mean_speed": speed, "path_length_m": length, "mean_thrust_n": thrust,
            "mode_fractions": modes or {"learned": 1.0}}


def test_cell_figures_average_t_done_over_successes_and_the_rest_over_all():
    episodes = [_episode(True, 30.0, 2.0, 40.0, 2.5), _episode(True, 50.0, 1.0, 60.0, 2.7),
                _episode(False, None, 3.0, 5.0, 3.0, "collided", {"learned": 0.5, "safety": 0.5})]
    stats = summarize_cell(episodes, np.random.default_rng(0), resamples=500)
    assert (stats.episodes, stats.successes, stats.collisions, stats.timeouts) == (3, 2, 1, 0)
    assert stats.sr == pytest.approx(200 / 3)
    assert stats.sr_ci == pytest.approx(tuple(100 * v for v in wilson_interval(2, 3)))
    assert stats.t_done_s == pytest.approx(40.0) and 30.0 <= stats.t_done_s_ci[0] <= stats.t_done_s_ci[1] <= 50.0
    assert stats.mean_speed == pytest.approx(2.0) and stats.path_length_m == pytest.approx(35.0)
    assert stats.completion_times_s == (30.0, 50.0)
    assert stats.mode_fractions == pytest.approx({"learned": 2.5 / 3, "safety": 0.5 / 3}, abs=1e-4)


def test_cell_without_successes_has_no_completion_time():
    stats = summarize_cell([_episode(False, None, 1.0, 2.0, 2.4)], np.random.default_rng(0))
    assert stats.t_done_s is None and stats.t_done_s_ci is None and stats.sr == 0.0
    assert stats.as_dict()["sr_ci"] == [0.0, pytest.approx(100 * Z95**2 / (1 + Z95**2))]
