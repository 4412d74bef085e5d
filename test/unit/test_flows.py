"""Coupling flows: exact inverses, log-determinants against autograd, normalised densities."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from underground_ros.core.learning.flows import (
    AffineCoupling,
    ContextPrior,
    ContextPriorParams,
    ControlFlow,
    ControlFlowParams,
    CouplingFlow,
    FlowSampler,
    canonical_angles,
    context_vector,
    control_masks,
)


def _randomise(module: torch.nn.Module, seed: int, scale: float = 0.3) -> None:
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in module.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=generator, dtype=parameter.dtype) * scale)


@pytest.fixture
def small_flow() -> CouplingFlow:
    masks = [np.array([True, False, True, False, False, True]), np.array([False, True, False, True, True, False])] * 2
    flow = CouplingFlow(masks, context_size=3, hidden_sizes=(16, 16)).double()
    _randomise(flow, 0)
    return flow


def test_layers_start_as_the_identity():
    layer = AffineCoupling(np.array([True, False, False, True]), context_size=2, hidden_sizes=(8,))
    x = torch.randn(5, 4)
    y, log_det = layer(x, layer.context_bias(torch.randn(2)))
    assert torch.equal(y, x) and torch.equal(log_det, torch.zeros(5))


def test_inverse_undoes_sampling(small_flow):
    z = torch.randn(50, 6, dtype=torch.float64)
    embedding = torch.randn(50, 3, dtype=torch.float64)
    y, _ = small_flow.sample_with_log_prob(z, embedding)
    back, _ = small_flow.inverse(y, embedding)
    assert torch.allclose(back, z, atol=1e-10)
    assert not torch.allclose(y, z)  # the randomised flow is not the identity


def test_log_density_matches_the_autograd_jacobian(small_flow):
    embedding = torch.randn(3, dtype=torch.float64)
    for seed in range(3):
        z = torch.randn(6, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
        jacobian = torch.autograd.functional.jacobian(lambda v: small_flow.sample(v, embedding), z)
        expected = torch.distributions.Normal(0.0, 1.0).log_prob(z).sum() - torch.linalg.slogdet(jacobian).logabsdet
        y, log_q = small_flow.sample_with_log_prob(z, embedding)
        assert float(log_q) == pytest.approx(float(expected), abs=1e-9)
        assert float(small_flow.log_prob(y, embedding)) == pytest.approx(float(expected), abs=1e-9)


def test_a_two_dimensional_flow_integrates_to_one():
    masks = [np.array([True, False]), np.array([False, True])] * 2
    flow = CouplingFlow(masks, context_size=0, hidden_sizes=(16,)).double()
    _randomise(flow, 1, scale=0.5)
    axis = torch.linspace(-12, 12, 601, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(axis, axis, indexing="ij"), dim=-1).reshape(-1, 2)
    with torch.no_grad():
        density = flow.log_prob(grid).exp()
    cell = float(axis[1] - axis[0]) ** 2
    assert float(density.sum()) * cell == pytest.approx(1.0, abs=2e-3)


def test_the_context_prior_is_the_latent_density_times_the_motion_given_the_latent():
    """log p(c) = log p(z) + log p(m | z), and the motion part really depends on z."""
    prior = ContextPrior(ContextPriorParams(features=16, transforms=3, hidden_sizes=(24,))).double()
    _randomise(prior, 5, scale=0.2)
    features = torch.randn(7, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        environment, motion = prior.log_probs(features)
        torch.testing.assert_close(environment, prior.environment.log_prob(features[:, :4]))
        torch.testing.assert_close(motion, prior.motion.log_prob(features[:, 4:], features[:, :4]))
        torch.testing.assert_close(prior.log_prob(features), environment + motion)
        moved = features.clone()
        moved[:, :4] += 1.0
        assert not torch.allclose(prior.log_probs(moved)[1], motion)
    with pytest.raises(ValueError):
        ContextPrior(ContextPriorParams(features=12))


def test_control_flow_samples_are_commands_within_bounds_and_zero_is_hover():
    flow = ControlFlow(ControlFlowParams(horizon=5, transforms=2, hidden_sizes=(16,)), 0.0, 4.0, 2.4525)
    zero = torch.zeros(1, flow.features)
    assert torch.allclose(flow.to_controls(zero), torch.full((1, 5, 4), 2.4525), atol=1e-6)
    extreme = torch.tensor([[-1e3, 1e3] * (flow.features // 2)])
    controls = flow.to_controls(extreme)
    assert float(controls.min()) >= 0.0 and float(controls.max()) <= 4.0
    inside = torch.rand(3, 5, 4) * 3.8 + 0.1
    assert torch.allclose(flow.to_controls(flow.from_controls(inside)), inside, atol=1e-5)


def test_control_flow_log_prob_agrees_with_sampling():
    flow = ControlFlow(ControlFlowParams(horizon=4, transforms=8, hidden_sizes=(32, 32)), 0.0, 4.0, 2.4525).double()
    _randomise(flow, 2, scale=0.2)
    context = torch.randn(152, dtype=torch.float64)
    noise = torch.randn(7, flow.features, dtype=torch.float64)
    y, log_q = flow.sample_with_log_prob(context, noise)
    assert torch.allclose(flow.log_prob(y, context), log_q, atol=1e-9)
    assert torch.allclose(flow.sample(context, noise), y)


def test_masks_split_every_layer_in_half_and_alternate():
    masks = control_masks(50, 8)
    assert len(masks) == 8
    for first, second in zip(masks[0::2], masks[1::2], strict=True):
        assert first.sum() == 100 and np.array_equal(first, ~second)


def test_context_is_vehicle_centred_and_clips_far_goals():
    latent = torch.randn(128)
    state = torch.zeros(12)
    state[0:3] = torch.tensor([1.0, 2.0, 3.0])
    state[6:9] = torch.tensor([3.0, 0.0, 0.0])
    goal = torch.tensor([1.0, 2.0, 33.0])
    context = context_vector(latent, state, goal)
    assert context.shape == (152,)
    shifted = state.clone()
    shifted[0:3] += torch.tensor([5.0, -7.0, 2.0])
    assert torch.allclose(context_vector(latent, shifted, goal + torch.tensor([5.0, -7.0, 2.0])), context)
    goal_slot = context[128 + 12: 128 + 15]
    assert torch.allclose(goal_slot, torch.tensor([0.0, 0.0, 1.0]))  # 30 m away: clipped to 6 m, over 6 m
    near = context_vector(latent, state, state[0:3] + torch.tensor([0.0, 3.0, 0.0]))
    assert torch.allclose(near[128 + 12: 128 + 15], torch.tensor([0.0, 0.5, 0.0]))
    assert float(context[128 + 6]) == pytest.approx(1.0)  # vx / 3 m/s
    batch = context_vector(latent, state.expand(4, 12), goal.expand(4, 3))
    assert batch.shape == (4, 152) and torch.allclose(batch[2], context)
    assert math.isfinite(float(context_vector(latent, state, state[0:3]).abs().sum()))


def test_context_angles_name_the_same_attitude_canonically():
    """Unwrapped angles (a heading that turned many times, a loop) give the context the canonical
    triple of the same rotation: the model's attitude, as scipy reads Z-Y-X angles, is unchanged."""
    from scipy.spatial.transform import Rotation

    from underground_ros.core.vehicle.dynamics import canonical_attitude

    angles = np.random.default_rng(3).uniform(-20.0, 20.0, (500, 3))
    canonical = canonical_angles(torch.as_tensor(angles)).numpy()
    assert np.all(np.abs(canonical[:, 1]) <= 0.5 * math.pi + 1e-12)
    assert np.all((canonical[:, [0, 2]] >= -math.pi) & (canonical[:, [0, 2]] < math.pi))
    np.testing.assert_allclose(Rotation.from_euler("ZYX", canonical).as_matrix(), Rotation.from_euler("ZYX", angles).as_matrix(),
                               atol=1e-9)
    states = np.zeros((500, 12))
    states[:, 3:6] = angles
    reference = canonical_attitude(states)[:, 3:6]
    np.testing.assert_allclose(canonical[:, 1:], reference[:, 1:], atol=1e-9)
    np.testing.assert_allclose(np.cos(canonical[:, 0] - reference[:, 0]), 1.0, atol=1e-9)
    state = torch.zeros(12)
    turned = state.clone()
    turned[3] = 4.0 * math.pi + 0.3
    state[3] = 0.3
    latent, goal = torch.randn(128), torch.tensor([1.0, 2.0, 0.0])
    assert torch.allclose(context_vector(latent, turned, goal), context_vector(latent, state, goal), atol=1e-5)


@pytest.mark.parametrize(("conditional", "weight_scale", "transforms"), [(True, 0.2, 4), (True, 0.6, 1), (False, 0.2, 3)])
def test_flow_sampler_is_the_flow_sampling_pass(conditional, weight_scale, transforms):
    """The control step's sampler equals the coupling layers to float32 rounding; bfloat16 stays close.

    At weight scale 0.6 three quarters of the log-scales sit near their bound S (|tanh| > 0.9),
    where the sampler's sigmoid form of S tanh(s / S) would show a wrong factor most; one layer
    only, since stacked layers that saturated amplify float32 rounding to the per-mille."""
    if conditional:
        flow = ControlFlow(ControlFlowParams(horizon=6, transforms=transforms, hidden_sizes=(32, 32), context_size=10,
                                             embedding_hidden=16, embedding_size=5))
        _randomise(flow, 3, scale=weight_scale)
        coupling, embedding = flow.flow, flow.embedding(torch.randn(10, generator=torch.Generator().manual_seed(1)))
    else:
        prior = ContextPrior(ContextPriorParams(features=24, transforms=transforms, hidden_sizes=(24,)))
        _randomise(prior, 4, scale=0.2)
        coupling, embedding = prior.environment, None
    noise = torch.randn(64, coupling.features, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        expected = coupling.sample(noise, embedding)
        full = FlowSampler(coupling, torch.float32).sample(noise, embedding)
        reduced = FlowSampler(coupling, torch.bfloat16).sample(noise, embedding)
    assert full.dtype == torch.float32 and reduced.dtype == torch.float32
    torch.testing.assert_close(full, expected, rtol=1e-5, atol=1e-5)
    assert (reduced - expected).abs().max() < 0.05 * expected.std()
    assert not torch.equal(expected, noise)  # the layers are not the identity, so the check has teeth
