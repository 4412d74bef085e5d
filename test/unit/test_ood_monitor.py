"""The OOD monitor: a score with one meaning for every model, over map, state and goal."""

from __future__ import annotations

import dataclasses
from statistics import NormalDist

import numpy as np
import pytest
import torch

from underground_ros.core.learning.flows import ContextPriorParams, context_vector, monitor_features
from underground_ros.core.learning.models import OodNormalization, QuantileScale
from underground_ros.core.learning.training import TrainingConfig, train_monitor

NORMAL = NormalDist()


class _NoBar:
    def update(self, n):
        pass

    def set_postfix(self, **kwargs):
        pass

    def close(self):
        pass


def _draws(kind: str, count: int, rng: np.random.Generator) -> np.ndarray:
    """NLL-like samples [nats] of three shapes and spreads (the z-score's meaning differed with each)."""
    if kind == "narrow":
        return rng.normal(-206.0, 30.0, count)
    if kind == "wide-skewed":
        return -250.0 + 261.0 * rng.lognormal(0.0, 0.8, count)
    return np.where(rng.uniform(size=count) < 0.7, rng.normal(-100.0, 5.0, count), rng.normal(-40.0, 20.0, count))


@pytest.mark.parametrize("kind", ["narrow", "wide-skewed", "bimodal"])
def test_the_held_out_false_alarm_rate_at_a_score_is_the_stated_one(kind):
    """Fitted on one sample, the share of a fresh sample above score s is 1 - Phi(s), whatever the NLL's shape."""
    rng = np.random.default_rng(1)
    scale = QuantileScale.fit(_draws(kind, 20000, rng))
    fresh = scale.scores(_draws(kind, 400000, rng))
    for threshold in (0.0, 1.0, 2.0, 2.33, 3.12):
        stated = 1.0 - NORMAL.cdf(threshold)
        measured = float(np.mean(fresh > threshold))
        # The quantiles' own sampling error (20000 draws) dominates the 400000-draw check's.
        tolerance = 4.0 * np.sqrt(stated * (1.0 - stated) / 20000) + 0.05 * stated
        assert measured == pytest.approx(stated, abs=tolerance), (threshold, measured, stated)


@pytest.mark.parametrize("kind", ["narrow", "wide-skewed", "bimodal"])
def test_past_the_table_the_exponential_tail_keeps_the_rate_near_the_stated_one(kind):
    """1000 held-out values store quantiles only to score 2.58; at 3.12 the tail fit decides.

    The exponential tail is heavier than a Gaussian's, so for light-tailed NLLs it errs towards
    fewer false alarms than stated (measured: 0.02% for the Gaussian); never towards many more."""
    rng = np.random.default_rng(8)
    scale = QuantileScale.fit(_draws(kind, 1000, rng))
    assert _NORMAL_TOP(scale) < 3.12
    fresh = scale.scores(_draws(kind, 400000, rng))
    measured, stated = float(np.mean(fresh > 3.12)), 1.0 - NORMAL.cdf(3.12)
    assert measured < 2.0 * stated, measured


def _NORMAL_TOP(scale: QuantileScale) -> float:
    return NORMAL.inv_cdf(scale.levels[-1])


def test_a_z_score_would_give_different_false_alarm_rates_where_the_quantiles_give_one():
    """The reason for the normalisation: the old (NLL - mean) / std at 3.12 differs per model's NLL shape."""
    rng = np.random.default_rng(2)
    z_rates, quantile_rates = [], []
    for kind in ("narrow", "wide-skewed"):
        calibration, fresh = _draws(kind, 20000, rng), _draws(kind, 200000, rng)
        z_rates.append(float(np.mean((fresh - calibration.mean()) / calibration.std() > 3.12)))
        quantile_rates.append(float(np.mean(QuantileScale.fit(calibration).scores(fresh) > 3.12)))
    assert max(z_rates) > 5 * min(z_rates)
    assert max(quantile_rates) < 2 * min(quantile_rates)


def test_scores_grow_with_the_nll_past_the_table_and_keep_nan():
    normalization = QuantileScale.fit(np.random.default_rng(3).normal(0.0, 1.0, 5000))
    quantiles = np.asarray(normalization.quantiles)
    nll = np.linspace(quantiles[0] - 50.0, quantiles[-1] + 50.0, 20001)
    scores = normalization.scores(nll)
    assert np.all(np.diff(scores) > 0)
    for end in (quantiles[0], quantiles[-1]):  # continuous: no jump where the table ends
        assert abs(float(normalization.scores(end + 1e-9) - normalization.scores(end - 1e-9))) < 1e-6
    assert normalization.scores(quantiles[-1] + 1000.0) > 20.0
    assert np.isnan(normalization.scores(np.nan))


def test_the_combined_score_is_calibrated_and_flags_either_part():
    """Two NLLs, each scaled, their max scaled again: the stated rate holds, and one part alone can flag."""
    rng = np.random.default_rng(7)
    environment, motion = rng.normal(-200.0, 30.0, 20000), -20.0 + 4.0 * rng.lognormal(0.0, 0.5, 20000)
    normalization = OodNormalization.fit(environment, motion)
    fresh = normalization.scores(rng.normal(-200.0, 30.0, 400000), -20.0 + 4.0 * rng.lognormal(0.0, 0.5, 400000))
    for threshold in (1.0, 2.33, 3.12):
        stated = 1.0 - NORMAL.cdf(threshold)
        assert np.mean(fresh > threshold) == pytest.approx(stated, abs=4.0 * np.sqrt(stated / 20000) + 0.05 * stated)
    usual_place, odd_motion = np.median(environment), np.max(motion) + 20.0
    assert normalization.scores(usual_place, odd_motion) > 3.12
    assert normalization.scores(np.max(environment) + 60.0, np.median(motion)) > 3.12
    assert normalization.scores(usual_place, np.median(motion)) < 1.0
    assert np.isnan(normalization.scores(np.nan, np.median(motion)))


def test_the_threshold_for_a_rate_inverts_the_stated_rate():
    assert OodNormalization.threshold_for(0.01) == pytest.approx(2.3263, abs=1e-4)
    assert 1.0 - NORMAL.cdf(OodNormalization.threshold_for(0.0009)) == pytest.approx(0.0009)
    with pytest.raises(ValueError):
        OodNormalization.threshold_for(0.0)


def test_bad_normalisations_are_refused():
    with pytest.raises(ValueError, match="at least 20"):
        QuantileScale.fit(np.arange(10.0))
    with pytest.raises(ValueError, match="increasing"):
        QuantileScale((0.1, 0.5, 0.9), (1.0, 0.5, 2.0), 1.0)
    with pytest.raises(ValueError, match="increasing"):
        QuantileScale((0.1, 0.5, 1.0), (1.0, 1.5, 2.0), 1.0)
    with pytest.raises(ValueError, match="increasing"):
        QuantileScale((0.1, 0.5, 0.9), (1.0, float("nan"), 2.0), 1.0)
    with pytest.raises(ValueError, match="tail"):
        QuantileScale((0.1, 0.5, 0.9), (1.0, 1.5, 2.0), 0.0)
    scale = QuantileScale.fit(np.arange(100.0))
    with pytest.raises(ValueError, match="finite"):
        OodNormalization(scale, scale, scale, threshold=float("inf"))
    stored = dataclasses.asdict(OodNormalization(scale, scale, scale))
    assert OodNormalization(**stored) == OodNormalization(scale, scale, scale)  # as a manifest holds it


def test_monitor_features_are_the_varying_entries_of_the_context():
    generator = torch.Generator().manual_seed(4)
    latent = torch.randn(5, 8, generator=generator)
    state = torch.randn(5, 12, generator=generator)
    goal = torch.randn(5, 3, generator=generator) * 10.0
    context = context_vector(latent, state, goal)
    features = monitor_features(latent, state, goal)
    assert features.shape == (5, 20)
    torch.testing.assert_close(features, torch.cat((context[:, :8], context[:, 11:23]), dim=1))
    assert torch.all(context[:, 8:11] == 0) and torch.all(context[:, 23:] == 0)  # what is left out is constant


def _contexts(count: int, rng: np.random.Generator, speed_range=(0.0, 1.5)):
    latents = torch.as_tensor(rng.normal(size=(count, 8)), dtype=torch.float32)
    states = np.zeros((count, 12))
    states[:, 0:3] = rng.uniform(-5.0, 5.0, (count, 3))
    states[:, 3:6] = rng.normal(0.0, 0.1, (count, 3))
    direction = rng.normal(size=(count, 3))
    states[:, 6:9] = direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(*speed_range, (count, 1))
    states[:, 9:12] = rng.normal(0.0, 0.2, (count, 3))
    goals = states[:, 0:3] + rng.normal(0.0, 3.0, (count, 3))
    return latents, torch.as_tensor(states, dtype=torch.float32), torch.as_tensor(goals, dtype=torch.float32)


@pytest.fixture(scope="module")
def small_monitor():
    config = dataclasses.replace(TrainingConfig(), prior_steps=400, prior_batch=256, holdout_fraction=0.3)
    latents, states, goals = _contexts(6000, np.random.default_rng(5))
    return train_monitor(latents, states, goals, ContextPriorParams(features=20, transforms=4, hidden_sizes=(64,)), config,
                         lambda total, description: _NoBar())


def test_a_trained_monitor_reports_its_held_out_false_alarm_rates(small_monitor):
    _, _, curve, metrics = small_monitor
    assert curve[-1] < curve[0]
    assert metrics["monitor_contexts"] == {"train": 4200, "calibration": 900, "check": 900}
    for threshold, (measured, stated) in metrics["monitor_holdout_exceedance"].items():
        assert measured == pytest.approx(stated, abs=4.0 * np.sqrt(stated / 900) + 0.01), threshold


def test_the_monitor_sees_the_state_and_the_goal_not_only_the_map(small_monitor):
    """Same patches (latents): contexts at speeds or goal offsets never trained on score out of distribution."""
    prior, normalization, _, _ = small_monitor
    rng = np.random.default_rng(6)

    def scores(latents, states, goals):
        with torch.no_grad():
            parts = prior.log_probs(monitor_features(latents, states, goals))
        return normalization.scores(*((-part).double().numpy() for part in parts))

    latents, states, goals = _contexts(500, rng)
    usual = scores(latents, states, goals)
    fast = states.clone()
    fast[:, 6:9] *= 6.0 / torch.linalg.vector_norm(fast[:, 6:9], dim=1, keepdim=True).clamp(min=1e-6)
    tilted = states.clone()
    tilted[:, 4] = 1.0  # pitch [rad], ten of training's sigmas
    assert np.mean(usual > normalization.threshold) < 0.02
    assert np.mean(scores(latents, fast, goals) > normalization.threshold) > 0.9
    assert np.mean(scores(latents, tilted, goals) > normalization.threshold) > 0.67
