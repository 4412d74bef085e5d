"""FlowMPPI (paper III-B, Algorithm 1 with a learned proposal; Power and Berenson, RSS 2022).

Every control step, from the current state s_1 with goal g:

1. Context. C = [mu(x), start(s_1), goal(s_1, g)] (152,), where x is the 864-feature SDF patch
   around the vehicle and mu the VAE encoder (:func:`underground_ros.core.learning.flows.context_vector`).
2. Proposal, in two parts, in the flow's coordinates y (logits of the commands about hover):
   - ``proposal_fraction`` of the K samples come from the flow itself: y^k = f(z^k; C) with
     z^k ~ N(0, I), exactly samples of q(U | C), the distribution training taught;
   - the rest are drawn about the warm start Y_w, the last step's weighted sequence shifted one
     step (hover appended): y^k = Y_w + sigma_w eps^k, eps^k ~ N(0, I); sample 0 is Y_w itself,
     so the last plan is kept unless something beats it. This half is MPPI's proposal in the
     flow's coordinates: it gives the step the time consistency of a warm start, which flow
     samples alone (drawn afresh every step) lack, and it bounds the harm of a proposal that is
     wrong for a context, whose samples then simply weigh nothing. (Flow samples added to a
     warm-started Gaussian, as generative predictive control does, rather than the warm start
     taken through the flow: a trained coupling flow mixes time steps, so neither a shifted
     latent nor the latent of a shifted sequence stays where the flow was trained.)
   - within ``warm_only_radius`` of the goal every sample is drawn about the warm start (not in
     the paper). The weights are the costs' alone (Algorithm 1), so a proposal that leans one
     way pulls the weighted average that way: measured, the Tunnels model's flow samples held
     a vehicle hovering 0.2 m above a Chamber goal (task 4), outside the r/2 success radius,
     until the time limit; about the warm start alone it settled within 0.04 m.
   - within ``settle_radius`` of the goal the spread about the warm start is
     ``settle_warm_std`` (0.3, about 0.28 in commands, as MPPI's settling sigma; not in the
     paper): a vehicle held on Tunnels task 5's goal, 0.25 m of clearance beyond r, settled
     0.13 m off it with 0.5 and 0.08 m with 0.3 and the cost's goal-relative barrier.
   Every y^k is squashed to commands U^k = u_min + (u_max - u_min) sigmoid(y^k + y_hover) in
   R^{H x 4}; all noise is drawn with the controller's own generator.
3. Rollout with the true model and cost C^k = sum_h c(s_h, U^k_h) (the cost of
   :class:`TrajectoryCost`, the same as MPPI's and training's) in one fused pass
   (:class:`FusedRolloutCost`); weights w = softmax(-(C - min C) / lambda) (the temperature
   convention of :mod:`underground_ros.core.control.mppi`).
4. The weighted sequence is averaged in flow coordinates, Y* = sum_k w_k y^k, and
   U* = squash(Y*); apply U*_1. Averaging before the squash keeps the warm start unbiased: the
   mean of sigmoids about hover lies below hover, so an average of commands would sag a little
   every step. Update ("P* <- update" of Algorithm 1): Y_w becomes Y* shifted one step, zeros
   (hover) appended.

The flow's sampling pass (:class:`FlowSampler`) runs its matrix products in bfloat16 where the
CPU multiplies bfloat16 natively (AMX tiles or AVX512-BF16 instructions) and in float32
elsewhere (``sampling_dtype: auto``); the samples themselves, the rollouts, costs and weights
are float32/float64 and belong to the commands actually evaluated, so the precision of the
proposal never biases the weighting.

The flow was trained offline with the variational-inference MPC objective
(:mod:`underground_ros.core.learning.training`) to approximate the optimal control
distribution of each context; with an untrained flow (about the identity) its half of the
samples is hover-centred noise, and ``proposal_fraction: 0`` makes the step plain MPPI in the
flow's coordinates.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import torch
from numpy.typing import NDArray

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.mppi import SampledSequenceController, sample_weights, within_radius
from underground_ros.core.control.rollout_kernel import FusedRolloutCost
from underground_ros.core.errors import InputError
from underground_ros.core.learning.flows import ControlFlow, CouplingFlow, FlowSampler, context_vector
from underground_ros.core.learning.models import LearnedModels
from underground_ros.core.learning.patches import patch_features
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.sdf_torch import TorchSdf
from underground_ros.core.params import FLOW_PRECISIONS, QuadrotorParams, check_numbers

__all__ = ["FlowMppiParams", "FlowMppiController", "FlowMppiBatch", "has_native_bfloat16", "near_goal", "propose",
           "resolve_sampling_dtype", "resolved_sampling_dtype_name", "warm_sample_count"]

_SAMPLING_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


_NATIVE_BFLOAT16_EXTENSIONS = ("amx_bf16", "avx512_bf16")
"""CPU extensions that multiply bfloat16 natively (``torch.cpu.get_capabilities`` names)."""


@functools.cache
def has_native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 natively (AMX-BF16 tiles or AVX512-BF16 instructions).

    Measured, the flow's sampling pass in bfloat16 took 0.42-0.55x its float32 time on an AMD
    EPYC with AVX512-BF16 (``bench_speed.py --only controllers``, three runs); without either extension
    torch emulates bfloat16 products, about a hundred times slower than float32.
    """
    capabilities = torch.cpu.get_capabilities()
    return any(bool(capabilities.get(name, False)) for name in _NATIVE_BFLOAT16_EXTENSIONS)


def resolve_sampling_dtype(name: str) -> torch.dtype:
    """The flow's matrix-product dtype for a ``sampling_dtype`` setting (``auto``: bfloat16 where
    :func:`has_native_bfloat16`, else float32). Decided by the CPU's extensions, never by a timing,
    so the same machine always flies the same flight."""
    if name == "auto":
        return torch.bfloat16 if has_native_bfloat16() else torch.float32
    return _SAMPLING_DTYPES[name]


def resolved_sampling_dtype_name(name: str) -> str:
    """``float32`` or ``bfloat16``: :func:`resolve_sampling_dtype`'s dtype for ``name``, by name."""
    return str(resolve_sampling_dtype(name)).removeprefix("torch.")


@dataclasses.dataclass(frozen=True)
class FlowMppiParams:
    """FlowMPPI's sampling hyperparameters (Table II; ``config/flow_mppi.yaml``, section ``flow_mppi``)."""

    samples: int = 1024
    """K: sequences per step."""
    temperature: float = 20.0
    """lambda: weights are softmax(-(C - min C) / lambda)."""
    warm_std: float = 0.5
    """sigma_w: spread of the samples about the warm start, in flow coordinates (logits)."""
    proposal_fraction: float = 0.5
    """Share of the K samples drawn from the flow's own distribution (z ~ N(0, I)); the rest
    are drawn about the warm start. 0 makes the step MPPI in the flow's coordinates."""
    warm_only_radius: float = 1.0
    """Within this distance of the goal [m] all K samples are drawn about the warm start (the flow
    is not sampled): the terminal hover is where a leaning proposal costs a task (module
    docstring, step 2). 0 samples the flow everywhere, as the paper does."""
    settle_radius: float = 0.5
    """Within this distance of the goal [m] the samples about the warm start spread
    ``settle_warm_std`` (not in the paper; 0: never), as MPPI's ``settle_radius``."""
    settle_warm_std: float = 0.3
    """sigma_w within ``settle_radius`` of the goal, in flow coordinates (logits)."""
    sampling_dtype: str = "auto"
    """``auto``, ``float32`` or ``bfloat16``: precision of the flow's matrix products only (the
    samples, rollouts, costs and weights stay float32/float64). ``auto`` picks bfloat16 on CPUs
    that multiply it natively (AMX-BF16 or AVX512-BF16), where it is about twice as fast, and
    float32 elsewhere (:func:`resolve_sampling_dtype`)."""
    def __post_init__(self) -> None:
        check_numbers(self, positive=("samples", "temperature", "warm_std", "settle_warm_std"),
                      non_negative=("warm_only_radius", "settle_radius"),
                      unit_interval=("proposal_fraction",))
        if self.sampling_dtype not in FLOW_PRECISIONS:
            raise InputError(f"FlowMppiParams.sampling_dtype must be one of {', '.join(FLOW_PRECISIONS)}, "
                             f"got {self.sampling_dtype!r}")


def warm_sample_count(params: FlowMppiParams) -> int:
    """How many of the K samples are drawn about the warm start: K - round(K * proposal_fraction)."""
    return params.samples - int(round(params.samples * params.proposal_fraction))


def propose(
    sampler: FlowSampler | CouplingFlow, params: FlowMppiParams, warm_y: torch.Tensor,
    embedding: torch.Tensor | None, noise: torch.Tensor, warm_only: torch.Tensor | None = None,
    settling: torch.Tensor | None = None,
) -> torch.Tensor:
    """Step 2 of the module docstring: the K proposals y (K, ..., D) in flow coordinates.

    Args:
        sampler: the flow's sampling pass (``sample(noise, embedding)``).
        params: the share of flow samples and the warm start's spread.
        warm_y: warm start (..., D), one per flight.
        embedding: the flights' context embeddings (..., E); None: no sample comes from the flow.
        noise: base noise (K, ..., D): its first :func:`warm_sample_count` rows are spread about
            the warm start (row 0 is the warm start itself), the rest go through the flow.
        warm_only: (...,) bool, the flights near their goal (``warm_only_radius``): all their
            rows are spread about the warm start; None: none is.
        settling: (...,) bool, the flights within ``settle_radius`` of their goal: their spread
            about the warm start is ``settle_warm_std``; None: none is.
    """
    warm_count = warm_sample_count(params)
    spread = torch.tensor(params.warm_std, dtype=noise.dtype)
    if settling is not None:
        spread = torch.where(settling[..., None], torch.tensor(params.settle_warm_std, dtype=noise.dtype), spread)
    y = torch.addcmul(warm_y, noise, spread)  # every row about the warm start
    y[0] = warm_y
    if embedding is not None and warm_count < len(noise):
        flow_y = sampler.sample(noise[warm_count:], embedding)
        if warm_only is not None:  # those flights keep their rows about the warm start
            flow_y = torch.where(warm_only[..., None], y[warm_count:], flow_y)
        y[warm_count:] = flow_y
    return y


def near_goal(params: FlowMppiParams, positions: NDArray[np.float64], goals: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Which flights (...,) are within ``params.warm_only_radius`` of their goal (positions, goals (..., 3) [m])."""
    return within_radius(params.warm_only_radius, positions, goals)


class FlowMppiController(SampledSequenceController):
    """MPPI with the conditional flow as proposal; implements the runner's controller interface.

    Args:
        sdf: the map (numpy field or float32 :class:`TorchSdf`).
        quadrotor: the true model's parameters.
        params: K, lambda, warm start.
        cost_params: weights of :class:`TrajectoryCost` (the ones the flow was trained with).
        models: the trained VAE and control flow.
        generator: source of the base noise (the run's seed, as for MPPI).
    """

    mode = "flowmppi"

    def __init__(
        self,
        sdf: SignedDistanceField | TorchSdf,
        quadrotor: QuadrotorParams,
        params: FlowMppiParams,
        cost_params: CostParams,
        models: LearnedModels,
        generator: torch.Generator,
    ) -> None:
        self.dtype = torch.float32
        self.sdf = TorchSdf.of(sdf, self.dtype)
        self.quadrotor = quadrotor
        self.params = params
        self.temperature = params.temperature
        self.models = models
        self.flow = models.control_flow
        self.sampling_dtype = resolve_sampling_dtype(params.sampling_dtype)
        """The dtype the flow's matrix products run in (``params.sampling_dtype`` resolved)."""
        self.sampler = FlowSampler(self.flow.flow, self.sampling_dtype)
        """The flow's sampling pass in that precision: ``sample(noise (N, D), embedding (E,)) -> (N, D)``."""
        self.horizon = self.flow.params.horizon
        self.rollout_cost = FusedRolloutCost(self.sdf.field, quadrotor, cost_params)
        self.generator = generator
        self._hover = torch.full((4,), quadrotor.hover_command, dtype=self.dtype)
        self._warm_y = torch.zeros(self.flow.features, dtype=self.dtype)
        """Warm start (H*4,) in flow coordinates: the last weighted sequence shifted (0 = hover)."""
        self._goal_numpy = np.zeros(3)
        self.last_min_cost = float("nan")
        self.last_effective_samples = float("nan")
        self.last_flow_weight = float("nan")
        """Share of the last step's weight on the flow's own samples [0, 1]: what the learned proposal contributed."""
        self.last_sequence: NDArray[np.float64] = self._hover.expand(self.horizon, 4).numpy().astype(np.float64)
        """(H, 4) weighted sequence of the last step."""

    def use_sampling_dtype(self, name: str) -> None:
        """Sample the flow in ``name`` (``auto``, ``float32`` or ``bfloat16``) from the next step on.

        Raises:
            InputError: an unknown name.
        """
        self.params = dataclasses.replace(self.params, sampling_dtype=name)
        self.sampling_dtype = resolve_sampling_dtype(name)
        self.sampler = FlowSampler(self.flow.flow, self.sampling_dtype)

    def reset(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> None:
        """New flight to ``goal`` (3,) [m; core NED]; the warm start returns to hover."""
        del state
        self.set_goal(goal)
        self._warm_y = torch.zeros(self.flow.features, dtype=self.dtype)

    def encode(self, position: NDArray[np.float64]) -> torch.Tensor:
        """The VAE encoding (128,) of the map patch around ``position`` (3,) [m; core NED]."""
        with torch.inference_mode():
            point = torch.as_tensor(np.asarray(position, dtype=np.float64).reshape(1, 3), dtype=self.dtype)
            return self.models.vae.embed(patch_features(self.sdf, point))[0]

    def command(self, time_s: float, state: NDArray[np.float64], latent: torch.Tensor | None = None) -> NDArray[np.float64]:
        """Rotor commands (4,) for the step at ``time_s`` [s] in ``state`` (12,).

        ``latent`` is this state's :meth:`encode` when the caller already has it (the combined
        controller's OOD monitor encodes the same patch), so the step does not encode twice.
        """
        del time_s
        return self.apply(state, latent=latent)

    def optimize(self, state: NDArray[np.float64], latent: torch.Tensor | None = None) -> torch.Tensor:
        """One FlowMPPI iteration from ``state`` (12,) [core NED]; returns the weighted sequence (H, 4) float32.

        ``latent``: this state's :meth:`encode`, when the caller has it.
        """
        count = self.params.samples
        warm_count = warm_sample_count(self.params)
        noise = torch.randn((count, self.flow.features), generator=self.generator, dtype=self.dtype)
        embedding = None
        warm_only = bool(near_goal(self.params, state[0:3], self._goal_numpy))
        settling = torch.tensor(bool(within_radius(self.params.settle_radius, state[0:3], self._goal_numpy)))
        if warm_count < count and not warm_only:  # only the flow's samples need the map patch and the context
            if latent is None:
                latent = self.encode(state[0:3])
            context = context_vector(latent, torch.as_tensor(state, dtype=self.dtype),
                                     torch.as_tensor(self._goal_numpy, dtype=self.dtype))
            embedding = self.flow.embedding(context)
        y = propose(self.sampler, self.params, self._warm_y, embedding, noise, settling=settling)
        weights = torch.from_numpy(self.weigh(state, self.flow.to_controls(y)))
        self.last_flow_weight = 0.0 if embedding is None else float(weights[warm_count:].sum())
        weighted_y = weights @ y
        self._warm_y = torch.cat((weighted_y[4:], torch.zeros(4, dtype=self.dtype)))
        return self.flow.to_controls(weighted_y)


class FlowMppiBatch:
    """B FlowMPPI flights stepped together: training's episodes (:mod:`underground_ros.core.learning.training`).

    Each flight takes the step of :meth:`FlowMppiController.optimize` (its own proposal, weights
    and warm start), but the flow's sampling pass, the rollouts and the contexts of all the
    flights still flying run as one call each: at training's K = 128 a single flight's step is
    mostly per-call overhead. The flow samples in float32 through its own coupling layers, the
    precision it is trained in.

    Args:
        flow: the control flow.
        params: K, lambda and the warm start (``sampling_dtype`` is not used).
        rollout_cost: the trajectory cost (with the goals' detour fields for ``goal_term: geodesic``).
        goals: the flights' goals (B, 3) [m; core NED].
        generator: source of all the noise.
    """

    def __init__(self, flow: ControlFlow, params: FlowMppiParams, rollout_cost: FusedRolloutCost,
                 goals: NDArray[np.float64], generator: torch.Generator) -> None:
        self.flow = flow
        self.params = params
        self.rollout_cost = rollout_cost
        self.goals = np.asarray(goals, dtype=np.float64).reshape(-1, 3)
        self.generator = generator
        self._warm_y = torch.zeros((len(self.goals), flow.features))
        """Warm starts (B, H*4) in flow coordinates (0 = hover)."""
        self.last_flow_weights = np.full(len(self.goals), np.nan)
        """Share of each flight's last weight on the flow's own samples (B,) [0, 1]."""

    def commands(self, rows: NDArray[np.int64], states: NDArray[np.float64], latents: torch.Tensor) -> NDArray[np.float64]:
        """Rotor commands (n, 4) for flights ``rows`` (n,) in ``states`` (n, 12) [core NED], whose map
        patches encode to ``latents`` (n, L); updates those flights' warm starts."""
        count, flights, horizon = self.params.samples, len(rows), self.flow.params.horizon
        warm_count = warm_sample_count(self.params)
        goals = self.goals[rows]
        with torch.no_grad():
            noise = torch.randn((count, flights, self.flow.features), generator=self.generator)
            contexts = context_vector(latents, torch.as_tensor(states, dtype=torch.float32),
                                      torch.as_tensor(goals, dtype=torch.float32))
            warm_only = near_goal(self.params, states[:, 0:3], goals)
            settling = within_radius(self.params.settle_radius, states[:, 0:3], goals)
            y = propose(self.flow.flow, self.params, self._warm_y[rows], self.flow.embedding(contexts), noise,
                        torch.from_numpy(warm_only), torch.from_numpy(settling))
            # Sample-major, as the kernel pairs them: sequence k n + j starts from flight j.
            controls = self.flow.to_controls(y).reshape(count * flights, horizon, 4).numpy()
            costs = self.rollout_cost(states, controls, goals).reshape(count, flights)
            weights = np.stack([sample_weights(costs[:, j], self.params.temperature) for j in range(flights)], axis=1)
            weighted_y = torch.einsum("kn,knd->nd", torch.from_numpy(weights.astype(np.float32)), y)
            self.last_flow_weights[rows] = np.where(warm_only, 0.0, weights[warm_count:].sum(axis=0))
            self._warm_y[rows] = torch.cat((weighted_y[:, 4:], torch.zeros((flights, 4))), dim=1)
            first = self.flow.to_controls(weighted_y)[:, 0].double().numpy()
        return first
