"""Variational autoencoder of the local signed distance field (paper III-B; Table II).

Encoder q(z | x) = N(mu(x), diag(exp(logvar(x)))) and decoder p(x | z) = N(x_hat(z), sigma_x^2 I)
are MLPs; x is the 864-feature patch of :mod:`underground_ros.core.learning.patches` and z the
128-d latent. Training minimises the negative evidence lower bound per patch,

    L(x) = |x - x_hat(z)|^2 / (2 sigma_x^2) + beta KL(q(z | x) || N(0, I)),   z ~ q(z | x),

with the reparameterisation z = mu + exp(logvar / 2) eps. FlowMPPI's context and the OOD prior
use the posterior mean mu(x) (deterministic, so a patch always has one encoding).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from underground_ros.core.learning.patches import PATCH_FEATURES

__all__ = ["VaeParams", "SdfVae", "mlp"]


@dataclasses.dataclass(frozen=True)
class VaeParams:
    """VAE architecture and loss weights."""

    input_size: int = PATCH_FEATURES
    """Patch features (Table II: 864)."""
    latent_size: int = 128
    """Latent dimensions (Table II: 128)."""
    hidden_sizes: tuple[int, ...] = (512, 256)
    """Encoder hidden layers (the decoder mirrors them); not in the paper."""
    reconstruction_std: float = 0.1
    """sigma_x of the Gaussian decoder [feature units]; not in the paper."""
    kl_weight: float = 1.0
    """beta of the KL term (1 is the plain ELBO)."""


def mlp(sizes: tuple[int, ...], activation: type[nn.Module] = nn.SiLU) -> nn.Sequential:
    """Linear layers of the given sizes with ``activation`` between them (none after the last)."""
    layers: list[nn.Module] = []
    for index, (inputs, outputs) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(inputs, outputs))
        if index < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class SdfVae(nn.Module):
    """The SDF patch VAE.

    Args:
        params: sizes and loss weights.
    """

    def __init__(self, params: VaeParams = VaeParams()):
        super().__init__()
        self.params = params
        hidden = tuple(params.hidden_sizes)
        self.encoder = mlp((params.input_size, *hidden, 2 * params.latent_size))
        self.decoder = mlp((params.latent_size, *reversed(hidden), params.input_size))

    def encode(self, patches: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean and log-variance, each (B, latent), of patches (B, 864)."""
        mean, log_variance = self.encoder(patches).chunk(2, dim=-1)
        return mean, log_variance.clamp(-12.0, 6.0)

    def embed(self, patches: torch.Tensor) -> torch.Tensor:
        """The deterministic encoding mu(x) (B, latent) used downstream."""
        return self.encode(patches)[0]

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Reconstructed patches (B, 864) of latents (B, latent)."""
        return self.decoder(latents)

    def loss(self, patches: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """Mean negative ELBO over the batch and its parts: ``loss``, ``reconstruction``, ``kl``."""
        mean, log_variance = self.encode(patches)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        latents = mean + torch.exp(0.5 * log_variance) * noise
        error = (self.decode(latents) - patches).square().sum(-1)
        reconstruction = error / (2.0 * self.params.reconstruction_std**2)
        kl = 0.5 * (mean.square() + log_variance.exp() - 1.0 - log_variance).sum(-1)
        loss = reconstruction + self.params.kl_weight * kl
        return {"loss": loss.mean(), "reconstruction": reconstruction.mean(), "kl": kl.mean(),
                "mse": error.mean() / self.params.input_size}
