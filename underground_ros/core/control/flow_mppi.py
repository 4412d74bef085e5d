"""FlowMPPI (paper III-B, Algorithm 1 with a learned proposal; Power and Berenson, RSS 2022).

Every control step, from the current state s_1 with goal g:

1. Context. C = [mu(x), start(s_1), goal(s_1, g)] (152,), where x is the 864-feature SDF patch
   around the vehicle and mu the VAE encoder (:func:`underground_ros.core.learning.flows.context_vector`).
2. Proposal, in the flow's latent space (as Power and Berenson run MPPI through the flow):
   z^k = M + sigma_z eps^k, eps^k ~ N(0, I) drawn with the controller's own generator, where M
   (H*4,) is the latent mean kept from the previous step (warm start); each z^k is pushed
   through the conditional flow, y^k = f(z^k; C), and squashed to commands
   U^k = u_min + (u_max - u_min) sigmoid(y^k + y_hover) in R^{H x 4}. With M = 0 and
   sigma_z = 1 these are exactly samples of the flow's distribution q(U | C); M carries what
   the last steps learned about this flight. Sample 0 is z = M itself.
3. Rollout with the true model, cost C^k = sum_h c(s_h, U^k_h) (:class:`TrajectoryCost`, the
   same cost as MPPI and as training), weights w = softmax(-(C - min C) / lambda) (the
   temperature convention of :mod:`underground_ros.core.control.mppi`).
4. U* = sum_k w_k U^k; apply U*_1. Update ("P* <- update" of Algorithm 1): M <- sum_k w_k z^k,
   shifted one step (its first four entries dropped, zeros appended: the flow's mode).

The flow was trained offline with the variational-inference MPC objective
(:mod:`underground_ros.core.learning.training`) to approximate the optimal control
distribution of each context; an untrained flow (the identity) makes this plain MPPI with a
Gaussian proposal around the warm start.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from numpy.typing import NDArray

from underground_ros.core.control.costs import CostParams, TrajectoryCost
from underground_ros.core.control.mppi import SampledSequenceController
from underground_ros.core.dynamics import QuadrotorTorch
from underground_ros.core.learning.flows import context_vector
from underground_ros.core.learning.models import LearnedModels
from underground_ros.core.learning.patches import patch_features
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.sdf import SignedDistanceField, TorchSdf

__all__ = ["FlowMppiParams", "FlowMppiController"]

_SAMPLING_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


@dataclasses.dataclass(frozen=True)
class FlowMppiParams:
    """FlowMPPI's sampling hyperparameters (Table II; ``config/flow_mppi.yaml``, section ``flow_mppi``)."""

    samples: int = 1024
    """K: sequences per step."""
    temperature: float = 20.0
    """lambda: weights are softmax(-(C - min C) / lambda)."""
    latent_std: float = 1.0
    """sigma_z: spread of the latent samples about the warm-start mean (1 = the flow's own)."""
    sampling_dtype: str = "float32"
    """``float32`` or ``bfloat16``: precision of the flow's sampling pass only (rollouts, costs and
    weights stay float32, so the weights always belong to the commands actually evaluated).
    bfloat16 is several times faster on CPUs with AMX/AVX-512-BF16 matrix units."""
    seed: int = 0
    """Seed of the controller's own generator when none is given."""

    def __post_init__(self) -> None:
        if self.samples < 1 or self.temperature <= 0 or self.latent_std <= 0:
            raise ValueError("samples must be at least 1, temperature and latent_std positive")
        if self.sampling_dtype not in _SAMPLING_DTYPES:
            raise ValueError(f"sampling_dtype must be one of {', '.join(_SAMPLING_DTYPES)}")


class FlowMppiController(SampledSequenceController):
    """MPPI with the conditional flow as proposal; implements the runner's controller interface.

    Args:
        sdf: the map (numpy field or float32 :class:`TorchSdf`).
        quad_params: the true model's parameters.
        params: K, lambda, warm start.
        cost_params: weights of :class:`TrajectoryCost` (the ones the flow was trained with).
        models: the trained VAE and control flow.
        generator: source of the base noise; ``None`` makes one seeded with ``params.seed``.
    """

    mode = "flowmppi"

    def __init__(
        self,
        sdf: SignedDistanceField | TorchSdf,
        quad_params: QuadrotorParams,
        params: FlowMppiParams,
        cost_params: CostParams,
        models: LearnedModels,
        generator: torch.Generator | None = None,
    ) -> None:
        self.dtype = torch.float32
        self.sdf = TorchSdf.of(sdf, self.dtype)
        self.quad_params = quad_params
        self.params = params
        self.models = models
        self.flow = models.control_flow
        self._sampling_dtype = _SAMPLING_DTYPES[params.sampling_dtype]
        self._sampling_flow = self.flow if self._sampling_dtype == torch.float32 else \
            copy.deepcopy(self.flow).to(self._sampling_dtype)
        self.horizon = self.flow.params.horizon
        self.model = QuadrotorTorch(quad_params, self.dtype)
        self.cost = TrajectoryCost(self.sdf, quad_params, cost_params)
        self.generator = generator if generator is not None else torch.Generator().manual_seed(params.seed)
        self._hover = torch.full((4,), quad_params.hover_command, dtype=self.dtype)
        self._latent_mean = torch.zeros(self.flow.features, dtype=self.dtype)
        self._goal = torch.zeros(3, dtype=self.dtype)
        self.last_latent = torch.zeros(models.vae.params.latent_size)
        """VAE encoding (128,) of the last step's patch (the OOD monitor can reuse it)."""
        self.last_min_cost = float("nan")
        self.last_effective_samples = float("nan")
        self.last_sequence: NDArray[np.float64] = self._hover.expand(self.horizon, 4).numpy().astype(np.float64)
        """(H, 4) weighted sequence of the last step."""

    def reset(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> None:
        """New flight to ``goal`` (3,) [m; core NED]; the warm start returns to hover."""
        del state
        self.set_goal(goal)
        self._latent_mean = torch.zeros(self.flow.features, dtype=self.dtype)

    def set_goal(self, goal: NDArray[np.float64]) -> None:
        """Change the goal (3,) [m; core NED], keeping the warm start."""
        self._goal = torch.as_tensor(np.asarray(goal, dtype=np.float64).reshape(3), dtype=self.dtype)

    def context(self, state: torch.Tensor) -> torch.Tensor:
        """The context vector (152,) at ``state`` (12,); also stores :attr:`last_latent`."""
        latent = self.models.vae.embed(patch_features(self.sdf, state[None, 0:3]))[0]
        self.last_latent = latent
        return context_vector(latent, state, self._goal)

    def optimize(self, state: torch.Tensor) -> torch.Tensor:
        """One FlowMPPI iteration from ``state`` (12,) float32; returns the weighted sequence (H, 4)."""
        count = self.params.samples
        context = self.context(state)
        noise = torch.randn((count, self.flow.features), generator=self.generator, dtype=self.dtype)
        noise[0] = 0.0
        latents = torch.addcmul(self._latent_mean, noise, torch.tensor(self.params.latent_std, dtype=self.dtype))
        dtype = self._sampling_dtype
        flow_samples = self._sampling_flow.sample(context.to(dtype), latents.to(dtype)).to(self.dtype)
        samples = self.flow.to_controls(flow_samples)
        trajectories = self.model.rollout(state, samples)
        costs = torch.nan_to_num(self.cost(trajectories[:, 1:], samples, self._goal), nan=float("inf"))
        minimum = costs.min()
        weights = torch.softmax(-(costs - minimum) / self.params.temperature, dim=0)
        sequence = (weights @ samples.reshape(count, -1)).reshape(self.horizon, 4)
        mean = weights @ latents
        self._latent_mean = torch.cat((mean[4:], torch.zeros(4, dtype=self.dtype)))
        self.last_min_cost = float(minimum)
        self.last_effective_samples = float(1.0 / weights.square().sum())
        return sequence
