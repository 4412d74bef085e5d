"""SDF patches (the VAE input), the VAE loss, the OOD score's AUROC."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from underground_ros.core.learning.ood import auroc
from underground_ros.core.learning.patches import PATCH_FEATURES, patch_features, sample_free_positions
from underground_ros.core.learning.vae import SdfVae, VaeParams
from underground_ros.core.mapping.sdf import SignedDistanceField, patch_offsets
from underground_ros.core.mapping.sdf_torch import TorchSdf
from underground_ros.core.mapping.voxels import VoxelGrid


@pytest.fixture(scope="module")
def room() -> SignedDistanceField:
    """A 10 m cube of free space with a 2 m block in one corner, 0.2 m voxels."""
    occupied = np.ones((60, 60, 60), dtype=bool)
    occupied[5:55, 5:55, 5:55] = False
    occupied[10:20, 10:20, 10:20] = True
    return SignedDistanceField.from_grid(VoxelGrid(occupied, np.full(3, -5.9), 0.2))


def test_patch_features_are_clipped_distances_and_gradients_on_a_1m_lattice(room):
    positions = np.array([[0.0, 0.0, 0.0], [-2.0, -2.0, -2.5]])
    features = patch_features(TorchSdf(room, torch.float64), torch.as_tensor(positions)).numpy()
    assert features.shape == (2, PATCH_FEATURES) == (2, 864)
    channels = features.reshape(2, 4, 6, 6, 6)
    points = positions[:, None, None, None, :] + patch_offsets(6.0, 6)
    distance, gradient = room.query_with_gradient(points.reshape(-1, 3))
    distance = distance.reshape(2, 6, 6, 6)
    gradient = gradient.reshape(2, 6, 6, 6, 3)
    assert np.allclose(channels[:, 0], np.clip(distance, -0.5, 3.0) / 3.0, atol=1e-6)
    near = distance < 3.0
    assert np.allclose(np.moveaxis(channels[:, 1:], 1, -1)[near], gradient[near], atol=1e-6)
    assert np.all(channels[:, 1:][np.broadcast_to(~near[:, None], channels[:, 1:].shape)] == 0.0)


def test_free_positions_keep_their_clearance(room):
    points = sample_free_positions(room, 500, np.random.default_rng(0), 0.5)
    assert points.shape == (500, 3) and np.all(room.query(points) >= 0.5)
    again = sample_free_positions(room, 500, np.random.default_rng(0), 0.5)
    assert np.array_equal(points, again)
    with pytest.raises(ValueError, match="no free space"):
        sample_free_positions(room, 5, np.random.default_rng(0), 50.0)


def test_vae_kl_term_matches_torch_distributions_and_training_lowers_the_loss():
    torch.manual_seed(0)
    vae = SdfVae(VaeParams(hidden_sizes=(64,), latent_size=8))
    data = torch.randn(64, 864) * 0.3
    mean, log_variance = vae.encode(data)
    posterior = torch.distributions.Normal(mean, torch.exp(0.5 * log_variance))
    reference = torch.distributions.kl_divergence(posterior, torch.distributions.Normal(0.0, 1.0)).sum(-1).mean()
    assert float(vae.loss(data)["kl"]) == pytest.approx(float(reference), rel=1e-5)
    generator = torch.Generator().manual_seed(0)
    optimizer = torch.optim.Adam(vae.parameters(), lr=1e-3)
    first = float(vae.loss(data, generator)["loss"])
    for _ in range(60):
        loss = vae.loss(data, generator)["loss"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert float(vae.loss(data, generator)["loss"]) < 0.7 * first


def test_auroc_matches_the_pairwise_definition():
    rng = np.random.default_rng(3)
    negatives = np.round(rng.normal(0.0, 1.0, 40), 1)
    positives = np.round(rng.normal(1.0, 1.0, 30), 1)  # rounded: ties occur
    pairs = (positives[:, None] > negatives[None, :]) + 0.5 * (positives[:, None] == negatives[None, :])
    assert auroc(negatives, positives) == pytest.approx(pairs.mean())
    assert auroc([0.0, 1.0], [2.0, 3.0]) == 1.0 and auroc([2.0, 3.0], [0.0, 1.0]) == 0.0
    assert auroc([0.0], [np.nan]) == 1.0  # a non-finite score is the most out of distribution
