"""Gaussian MPPI (paper III-A, Algorithm 1): the baseline controller.

Every control step, from the current state s_1:

1. Proposal. Sample K control sequences U^k = clip(M + E^k, u_min, u_max), U^k in R^{H x 4},
   E^k_{h,i} ~ N(0, sigma^2) i.i.d. (diagonal covariance), where M is the previous step's
   optimal sequence shifted one step (warm start; its last row is the hover command; at reset
   M is all hover). The variance is a quarter of the command range (III-A and Table II text):
   sigma^2 = (u_max - u_min) / 4 = 1 for u in [0, 4], so sigma = 1.
   Sample 0 is M itself (no noise), so the previous plan always competes.
   Not in the paper: within ``settle_radius`` (0.5 m) of the goal the variance is
   ``settle_variance_fraction`` (0.02: sigma = 0.28). Stored goals lie as close as 2r to rock;
   at sigma = 1 the samples that reach the rock there weigh the average away from it, and a
   vehicle held on Tunnels task 5's goal settled 0.32 m off it (outside the r/2 success radius,
   never succeeding); at sigma = 0.28, with the goal-relative barrier of the cost, 0.05 m.
2. Rollout and 3. Cost, fused. s^k_{h+1} = F(s^k_h, U^k_h) with the true model and
   C^k = sum_h c(s^k_{h+1}, U^k_h) (the cost of :class:`TrajectoryCost`), all K sequences in one
   compiled pass (:class:`FusedRolloutCost`, float64 arithmetic).
4. Weights. w = softmax(-(C - min_k C^k) / lambda) (:func:`sample_weights`).
5. Update. U* = sum_k w_k U^k; apply U*_1; M <- [U*_2, ..., U*_H, u_hover].

Temperature convention. Algorithm 1 writes softmax(-lambda C) while Table II calls lambda = 20
a "temperature". We follow Williams et al. (the paper's reference for MPPI), whose weights are
exp(-C / lambda): lambda is a temperature, larger means a flatter average. With
softmax(-20 C) the average would collapse onto the single best sample for any cost whose
spread across samples is more than a fraction of a unit, i.e. MPPI would degrade to random
shooting. Subtracting min C (which softmax is invariant to) keeps exp() in range. With
lambda = 20 and the weights of ``config/mppi.yaml`` the effective sample size 1 / sum w^2 is
measured at about 1-5 in flight (it is reported in
:attr:`MppiController.last_effective_samples`): sharper than textbook MPPI, chosen because
flatter averages (goal weights of 1-3 per metre, effective size in the hundreds) were pulled
towards the centre 2.0 of [0, 4] by clamping, below hover (2.45), and the vehicle sagged about
2 m below the goal.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from numpy.typing import NDArray

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.rollout_kernel import FusedRolloutCost
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.sdf_torch import TorchSdf
from underground_ros.core.params import QuadrotorParams, check_numbers
from underground_ros.core.vehicle.dynamics import rollout

__all__ = ["MppiParams", "MppiController", "SampledSequenceController", "sample_weights", "warm_up_flight", "within_radius"]


def warm_up_flight(sdf: SignedDistanceField, clearance: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A start and a goal (3,) each [m; core NED] for :meth:`SampledSequenceController.warm_up`:
    the voxel centre farthest from rock, and of the voxel centres at least ``clearance`` [m] from
    rock (at least half the largest distance, where no voxel is that clear) the farthest from it,
    so the warm-up step samples the flow and weighs rollouts as a flight does."""
    values = sdf.values
    start_index = np.unravel_index(int(np.argmax(values)), values.shape)
    start = sdf.origin + np.asarray(start_index, dtype=np.float64) * sdf.resolution
    clear = np.argwhere(values >= min(clearance, 0.5 * float(values.max())))
    centres = sdf.origin + clear * sdf.resolution
    goal = centres[int(np.argmax(np.sum(np.square(centres - start), axis=1)))]
    return start, goal


def sample_weights(costs: NDArray[np.float64], temperature: float) -> NDArray[np.float64]:
    """MPPI's weights w = softmax(-(C - min C) / lambda) (N,) of sample costs C (N,).

    Non-finite costs get weight 0. When no cost is finite (every rollout diverged) all weight
    goes to sample 0, the controllers' un-noised warm start, so the previous plan is kept.
    """
    finite = np.isfinite(costs)
    weights = np.zeros(len(costs))
    if not finite.any():
        weights[0] = 1.0
        return weights
    shifted = costs[finite] - costs[finite].min()
    weights[finite] = np.exp(-shifted / temperature)
    return weights / weights.sum()


@dataclasses.dataclass(frozen=True)
class MppiParams:
    """MPPI hyperparameters (Table II, "MPPI hyperparameters"; ``config/mppi.yaml``, section ``mppi``)."""

    samples: int = 1024
    """K: sampled control sequences per step."""
    horizon: int = 50
    """H: steps per sequence (50 x 0.025 s = 1.25 s)."""
    temperature: float = 20.0
    """lambda: weights are softmax(-(C - min C) / lambda) [same units as the cost]."""
    variance_fraction: float = 0.25
    """Per-command proposal variance as a fraction of (u_max - u_min) (the paper's one quarter)."""
    settle_radius: float = 0.5
    """Within this distance of the goal [m] the proposal variance is ``settle_variance_fraction``
    (not in the paper; 0: never). See the module docstring, step 1."""
    settle_variance_fraction: float = 0.02
    """The proposal variance fraction within ``settle_radius`` of the goal."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("samples", "horizon", "temperature", "variance_fraction", "settle_variance_fraction"),
                      non_negative=("settle_radius",))


def within_radius(radius: float, position: NDArray[np.float64], goal: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Whether positions (..., 3) are closer than ``radius`` [m] to their goals (..., 3) [m; core NED]: (...)."""
    return np.linalg.norm(np.asarray(position) - np.asarray(goal), axis=-1) < radius


class SampledSequenceController:
    """What MPPI and FlowMPPI share: one :meth:`optimize` per control step, then apply its first command.

    Subclasses set ``dtype``, ``quadrotor``, ``rollout_cost``, ``temperature`` and implement
    ``optimize(state) -> (H, 4)``.
    """

    dtype: torch.dtype
    generator: torch.Generator
    quadrotor: QuadrotorParams
    rollout_cost: FusedRolloutCost
    temperature: float
    last_sequence: NDArray[np.float64]
    last_min_cost: float
    last_effective_samples: float
    _goal_numpy: NDArray[np.float64]
    _last_weighed: tuple[NDArray[np.float64], torch.Tensor, NDArray[np.float64]] | None = None
    """The last step's start state (12,), sampled sequences (K, H, 4) and weights (K,) for
    :meth:`sampled_rollouts`: the arrays the step made anyway, kept by reference (only the
    state's 12 numbers are copied), so the step does no extra work."""

    def warm_up(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> None:
        """Fly one step from ``state`` (12,) towards ``goal`` (3,) [m; core NED], then put the
        controller back as it was: its attributes (tensors and arrays copied) and its generator's
        state. So a flight after it flies as one without it, and its first step no longer pays
        the first calls' costs (the rollout kernel's compilation, the first flow and VAE passes,
        oneDNN's choice of kernels); a node does it before it reports ready. The goal's detour
        field stays cached (``goal_term: geodesic``), which changes no cost."""
        saved = {name: value.clone() if isinstance(value, torch.Tensor) else
                 value.copy() if isinstance(value, np.ndarray) else value
                 for name, value in vars(self).items()}
        generator_state = self.generator.get_state()
        try:
            self.reset(state, goal)
            self.command(0.0, state)
        finally:
            vars(self).clear()
            vars(self).update(saved)
            self.generator.set_state(generator_state)

    def set_goal(self, goal: NDArray[np.float64]) -> None:
        """Change the goal (3,) [m; core NED], keeping the warm start."""
        self._goal_numpy = np.asarray(goal, dtype=np.float64).reshape(3).copy()

    def weigh(self, state: NDArray[np.float64], samples: torch.Tensor) -> NDArray[np.float32]:
        """MPPI's weights (K,) float32 of the sequences ``samples`` (K, H, 4) from ``state`` (12,).

        One fused rollout-and-cost pass, then :func:`sample_weights`; records the diagnostics.
        """
        costs = self.rollout_cost(state, samples.numpy(), self._goal_numpy)
        weights = sample_weights(costs, self.temperature)
        self.last_min_cost = float(costs.min())
        self.last_effective_samples = float(1.0 / np.square(weights).sum())
        self._last_weighed = (np.array(state, dtype=np.float64), samples, weights)
        return weights.astype(np.float32)

    def sampled_rollouts(self, count: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Positions along ``count`` of the last step's K sampled sequences, and their weights.

        The sequences are evenly spaced over the K samples (sample 0, the warm start, first; for
        FlowMPPI both the warm-start and the flow's share), rolled out again from the step's start
        state with the true model, as the fused kernel did (it keeps no states). Called after a
        step, for viewers: it reads what the step left and touches neither the warm start nor the
        generator, so a flight is the same with or without it.

        Args:
            count: how many sequences (at most K).

        Returns:
            positions (n, H + 1, 3) [m; core NED] (``[:, 0]`` is the start) and their weights
            (n,) in MPPI's softmax; n = min(count, K), and 0 before the first step.
        """
        if self._last_weighed is None or count <= 0:
            return np.zeros((0, 0, 3)), np.zeros(0)
        state, samples, weights = self._last_weighed
        rows = np.unique(np.linspace(0, len(weights) - 1, min(count, len(weights))).round().astype(np.int64))
        states = rollout(state, samples.numpy()[rows], self.quadrotor)
        return states[..., 0:3], weights[rows]

    def optimize(self, state: NDArray[np.float64]) -> torch.Tensor:
        raise NotImplementedError

    def command(self, time_s: float, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """Rotor commands (4,) in [u_min, u_max] for the step starting at ``time_s`` in ``state`` (12,)."""
        del time_s
        return self.apply(state)

    def apply(self, state: NDArray[np.float64], **inputs) -> NDArray[np.float64]:
        """Run :meth:`optimize` from ``state`` (with a subclass's extra ``inputs``) and return its first command, clamped."""
        with torch.inference_mode():
            sequence = self.optimize(np.asarray(state, dtype=np.float64), **inputs)
        self.last_sequence = sequence.numpy().astype(np.float64)
        return np.clip(self.last_sequence[0], self.quadrotor.u_min, self.quadrotor.u_max)


class MppiController(SampledSequenceController):
    """Gaussian MPPI; implements the episode runner's controller interface (mode ``"mppi"``).

    Args:
        sdf: the map (numpy field or its :class:`TorchSdf`; float32 is used).
        quadrotor: the true model's parameters (rollouts use the same model).
        mppi_params: K, H, lambda and the proposal variance.
        cost_params: weights of :class:`TrajectoryCost`.
        generator: source of the proposal noise (the run's seed: ``fly.py --seed``, the node's
            ``seed`` parameter). Same generator state and inputs give the same commands.
    """

    mode = "mppi"

    def __init__(
        self,
        sdf: SignedDistanceField | TorchSdf,
        quadrotor: QuadrotorParams,
        mppi_params: MppiParams,
        cost_params: CostParams,
        generator: torch.Generator,
    ) -> None:
        self.dtype = torch.float32
        self.field = sdf.field if isinstance(sdf, TorchSdf) else sdf
        self.quadrotor = quadrotor
        self.params = mppi_params
        self.temperature = mppi_params.temperature
        self.rollout_cost = FusedRolloutCost(self.field, quadrotor, cost_params)
        self.generator = generator
        command_range = quadrotor.u_max - quadrotor.u_min
        self.sigma = float(np.sqrt(mppi_params.variance_fraction * command_range))
        """Proposal standard deviation per command [-]."""
        self.settle_sigma = float(np.sqrt(mppi_params.settle_variance_fraction * command_range))
        """Proposal standard deviation within ``settle_radius`` of the goal [-]."""
        self._hover = torch.full((4,), quadrotor.hover_command, dtype=self.dtype)
        self._mean = self._hover.expand(mppi_params.horizon, 4).clone()
        self._goal_numpy = np.zeros(3)
        self.last_min_cost = float("nan")
        """Lowest sample cost of the last step [-]."""
        self.last_effective_samples = float("nan")
        """Effective sample size 1 / sum w_k^2 of the last step."""
        self.last_sequence: NDArray[np.float64] = self._mean.numpy().astype(np.float64)
        """(H, 4) weighted control sequence of the last step."""

    def reset(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> None:
        """New flight to ``goal`` (3,) [m; core NED]; the warm start returns to hover."""
        del state
        self.set_goal(goal)
        self._mean = self._hover.expand(self.params.horizon, 4).clone()

    def optimize(self, state: NDArray[np.float64]) -> torch.Tensor:
        """One MPPI iteration from ``state`` (12,) [core NED]; returns the weighted sequence (H, 4) float32.

        Updates the warm start (shifted result) and the diagnostics.
        """
        samples_count, horizon = self.params.samples, self.params.horizon
        u_min, u_max = self.quadrotor.u_min, self.quadrotor.u_max
        noise = torch.randn((samples_count, horizon, 4), generator=self.generator, dtype=self.dtype)
        # The element-wise work runs in numpy on the noise's own memory: torch's thread pool
        # would wake for each of these small operations and compete with the kernel's threads.
        samples = noise.numpy()
        mean = self._mean.numpy()
        settling = within_radius(self.params.settle_radius, state[0:3], self._goal_numpy)
        np.multiply(samples, np.float32(self.settle_sigma if settling else self.sigma), out=samples)
        np.add(samples, mean, out=samples)
        np.clip(samples, u_min, u_max, out=samples)
        samples[0] = mean
        weights = self.weigh(state, noise)
        sequence = torch.from_numpy((weights @ samples.reshape(samples_count, horizon * 4)).reshape(horizon, 4))
        self._mean = torch.cat((sequence[1:], self._hover[None]), dim=0)
        return sequence

