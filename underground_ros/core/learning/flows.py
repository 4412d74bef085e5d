"""Normalizing flows: FlowMPPI's conditional control flow and the OOD monitor's context prior.

Both are stacks of affine coupling layers (Table II: "AffineCouplingTransform", Dinh et al.'s
RealNVP). Layer l splits its input x by a fixed mask into a conditioning half x_a and a
transformed half x_b and maps

    x_b' = x_b * exp(s(x_a, e)) + t(x_a, e),     x_a' = x_a,     log|det J| = sum(s),

where (s, t) is an MLP of x_a and the context embedding e, and s is softly bounded to
(-S, S) with S = 3 (s = S tanh(s_raw / S)) so no layer can blow up. Sampling pushes base noise
z ~ N(0, I) through the layers in order; the density log q(y) = log N(z) - sum_l sum(s_l) is
evaluated by running the exact inverse x_b = (x_b' - t) exp(-s) in reverse order.

The layers are our own rather than zuko's general coupling transform because this is the
control step's hot path: the context's share of the first layer is computed once per step
(e is the same for all K samples), and the step samples through :class:`FlowSampler`, the same
layers with their weights laid out for the products and those products in float32 or bfloat16.
``scripts/bench_speed.py --only controllers`` times it against the layers themselves and zuko's
RealNVP of the same size.

Control flow (FlowMPPI, III-B). A flow over the whole control sequence y in R^{H x 4}
(flattened, index 4 h + i for step h and rotor i), 8 coupling layers with hidden layers of 256
(Table II), conditioned on the context vector C (VAE latent 128 + start state 12 + goal state
12 = 152, :func:`context_vector`) embedded to 64 by an MLP. Rotor commands are
u = u_min + (u_max - u_min) sigmoid(y + y_hover), with y_hover chosen so that y = 0 is the
hover command: every sample is inside the command bounds, and the training loss stays
differentiable where a clamp would not be. Masks alternate between even and odd steps, rotor
pairs, the two halves of the horizon and a checkerboard.

Context prior (OOD monitor). Coupling flows over the monitor's features: the parts of
FlowMPPI's context that vary (:func:`monitor_features`: the VAE's 128-d encoding, the attitude,
scaled velocity and body rates, and the scaled goal offset, 140 in all), as p(z) p(m | z),
trained by maximum likelihood on the contexts the control flow was trained on. So the monitor "considers
the environment, current state, and goal state" as the paper's does; its negative
log-likelihood drives the OOD score (:mod:`underground_ros.core.learning.ood`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from underground_ros.core.learning.vae import mlp

__all__ = [
    "AffineCoupling",
    "CouplingFlow",
    "FlowSampler",
    "ControlFlowParams",
    "ControlFlow",
    "ContextPriorParams",
    "ContextPrior",
    "CONTEXT_SIZE",
    "STATE_GOAL_FEATURES",
    "canonical_angles",
    "context_vector",
    "monitor_features",
    "control_masks",
    "standard_normal_log_prob",
]

CONTEXT_SIZE = 152
"""VAE latent 128 + start state 12 + goal state 12 (Table II)."""
STATE_GOAL_FEATURES = 12
"""The monitor's features beside the latent: attitude 3, velocity 3, body rates 3, goal offset 3."""
SCALE_LIMIT = 3.0
"""S: bound of each coupling's log-scale."""
_GOAL_CLIP_M = 6.0
"""The goal enters the context at most this far away [m] (beyond the 1.25 s horizon only its direction matters)."""
_SPEED_SCALE = 3.0
_RATE_SCALE = 3.0


def standard_normal_log_prob(z: torch.Tensor) -> torch.Tensor:
    """log N(z; 0, I), summed over the last dimension."""
    return -0.5 * z.square().sum(-1) - 0.5 * z.shape[-1] * math.log(2.0 * math.pi)


class AffineCoupling(nn.Module):
    """One affine coupling layer (see the module docstring).

    Args:
        mask: (D,) bool, True for the conditioning half x_a (at least one of each).
        context_size: size of the context embedding e (0: unconditional).
        hidden_sizes: hidden layers of the (s, t) network.
    """

    def __init__(self, mask: NDArray[np.bool_], context_size: int, hidden_sizes: tuple[int, ...]):
        super().__init__()
        mask = np.asarray(mask, dtype=bool)
        if mask.ndim != 1 or mask.all() or not mask.any():
            raise ValueError("a coupling mask must be 1-D with both halves non-empty")
        self.register_buffer("index_a", torch.as_tensor(np.flatnonzero(mask)))
        self.register_buffer("index_b", torch.as_tensor(np.flatnonzero(~mask)))
        features_a, features_b = int(mask.sum()), int((~mask).sum())
        self.first = nn.Linear(features_a, hidden_sizes[0])
        self.context = nn.Linear(context_size, hidden_sizes[0], bias=False) if context_size else None
        self.rest = mlp((*hidden_sizes, 2 * features_b))
        nn.init.zeros_(self.rest[-1].weight)  # every layer starts as the identity
        nn.init.zeros_(self.rest[-1].bias)

    def context_bias(self, embedding: torch.Tensor | None) -> torch.Tensor | None:
        """The context's share W_e e of the first layer (..., hidden), computed once per context."""
        if self.context is None or embedding is None:
            return None
        return self.context(embedding)

    def _scale_shift(self, x_a: torch.Tensor, bias: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        hidden = self.first(x_a)
        if bias is not None:
            hidden = hidden + bias
        raw_scale, shift = self.rest(nn.functional.silu(hidden)).chunk(2, dim=-1)
        return SCALE_LIMIT * torch.tanh(raw_scale / SCALE_LIMIT), shift

    def forward(self, x: torch.Tensor, bias: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampling direction: (y, log|det dy/dx|) for x (..., D)."""
        scale, shift = self._scale_shift(x.index_select(-1, self.index_a), bias)
        x_b = x.index_select(-1, self.index_b) * torch.exp(scale) + shift
        return x.index_copy(-1, self.index_b, x_b), scale.sum(-1)

    def inverse(self, y: torch.Tensor, bias: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Density direction: (x, log|det dx/dy|) for y (..., D)."""
        scale, shift = self._scale_shift(y.index_select(-1, self.index_a), bias)
        x_b = (y.index_select(-1, self.index_b) - shift) * torch.exp(-scale)
        return y.index_copy(-1, self.index_b, x_b), -scale.sum(-1)


class CouplingFlow(nn.Module):
    """A stack of :class:`AffineCoupling` layers on a standard normal base.

    Args:
        masks: one conditioning mask (D,) per layer.
        context_size: size of the context embedding fed to every layer (0: unconditional).
        hidden_sizes: hidden layers of each coupling network.
    """

    def __init__(self, masks: list[NDArray[np.bool_]], context_size: int, hidden_sizes: tuple[int, ...]):
        super().__init__()
        self.features = len(masks[0])
        self.layers = nn.ModuleList(AffineCoupling(mask, context_size, hidden_sizes) for mask in masks)

    def _biases(self, embedding: torch.Tensor | None) -> list[torch.Tensor | None]:
        return [layer.context_bias(embedding) for layer in self.layers]

    def sample_with_log_prob(self, noise: torch.Tensor, embedding: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples y = f(z) (..., D) of base noise z (..., D) and log q(y) (...); differentiable.

        ``embedding`` (..., E) broadcasts against the noise's leading dimensions.
        """
        log_prob = standard_normal_log_prob(noise)
        x = noise
        for layer, bias in zip(self.layers, self._biases(embedding), strict=True):
            x, log_det = layer(x, bias)
            log_prob = log_prob - log_det
        return x, log_prob

    def sample(self, noise: torch.Tensor, embedding: torch.Tensor | None = None) -> torch.Tensor:
        """y = f(z) (..., D) of base noise z (..., D)."""
        x = noise
        for layer, bias in zip(self.layers, self._biases(embedding), strict=True):
            x, _ = layer(x, bias)
        return x

    def inverse(self, y: torch.Tensor, embedding: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """z = f^{-1}(y) (..., D) and log|det dz/dy| (...)."""
        x = y
        total = torch.zeros(y.shape[:-1], dtype=y.dtype, device=y.device)
        for layer, bias in zip(reversed(self.layers), reversed(self._biases(embedding)), strict=True):
            x, log_det = layer.inverse(x, bias)
            total = total + log_det
        return x, total

    def log_prob(self, y: torch.Tensor, embedding: torch.Tensor | None = None) -> torch.Tensor:
        """log q(y) (...) [nats] of points y (..., D)."""
        z, log_det = self.inverse(y, embedding)
        return standard_normal_log_prob(z) + log_det


class FlowSampler:
    """The sampling direction of a trained :class:`CouplingFlow`, with its matrix products in one dtype (the control step's path).

    The same layers as :meth:`CouplingFlow.sample`, rearranged for speed with no autograd:
    weights transposed once, each layer's context share W_e e added to the first bias once per
    call, the bounded scale S tanh(s / S) taken as 2 S sigmoid(2 s / S) - S with the 2 / S folded
    into the scale rows of the last weight, and the update ``x_b' = x_b * exp(scale) + t`` written
    in place. The matrix products run in ``matmul_dtype``; everything else (the samples x, the
    gathers of x_a and x_b, the scales, the shifts) stays float32, so rounding does not
    accumulate over the layers, and the gathers never run in bfloat16, where they are slow.

    bfloat16 products are fast on CPUs with AMX tiles or AVX512-BF16 instructions (the whole
    sampling pass about twice as fast as in float32, measured on both) and emulated, about a
    hundred times slower, elsewhere
    (:func:`underground_ros.core.control.flow_mppi.resolve_sampling_dtype`).

    Args:
        flow: the trained flow (read once; later changes to its weights are not seen).
        matmul_dtype: float32 or bfloat16.

    Example:
        >>> sampler = FlowSampler(control_flow.flow, torch.bfloat16)
        >>> y = sampler.sample(noise, control_flow.embedding(context))   # (K, D), (E,) -> (K, D)
    """

    def __init__(self, flow: CouplingFlow, matmul_dtype: torch.dtype = torch.float32):
        self.features = flow.features
        self.matmul_dtype = matmul_dtype
        self._layers = []
        with torch.no_grad():
            for layer in flow.layers:
                linears = [module for module in layer.rest if isinstance(module, nn.Linear)]
                last = linears[-1]
                half = len(layer.index_b)
                last_weight, last_bias = last.weight.detach().clone(), last.bias.detach().clone()
                # The scale rows carry 2 / S, so that S tanh(s_raw / S) = 2 S sigmoid(row . h) - S:
                # torch's sigmoid is several times faster than its tanh (88 us against 12 us on
                # 512 x 100 float32, measured), and the identity is exact up to float32 rounding.
                last_weight[:half] *= 2.0 / SCALE_LIMIT
                last_bias[:half] *= 2.0 / SCALE_LIMIT
                self._layers.append((
                    layer.index_a, layer.index_b,
                    layer.first.bias.detach().clone(),
                    None if layer.context is None else layer.context.weight.detach().clone(),
                    layer.first.weight.detach().t().contiguous().to(matmul_dtype),
                    [(module.weight.detach().t().contiguous().to(matmul_dtype), module.bias.detach().to(matmul_dtype))
                     for module in linears[:-1]],
                    last_weight.t().contiguous().to(matmul_dtype),
                    last_bias.to(matmul_dtype),
                ))

    def sample(self, noise: torch.Tensor, embedding: torch.Tensor | None) -> torch.Tensor:
        """y = f(z) (N, D) float32 of base noise z (N, D), for one context embedding (E,) (or None)."""
        dtype = self.matmul_dtype
        x = noise.to(torch.float32, copy=True)
        for index_a, index_b, first_bias, context_weight, first, hidden_layers, last, last_bias in self._layers:
            bias = first_bias if context_weight is None or embedding is None else \
                torch.addmv(first_bias, context_weight, embedding.to(torch.float32))
            hidden = nn.functional.silu(torch.addmm(bias.to(dtype), x.index_select(1, index_a).to(dtype), first),
                                        inplace=True)
            for weight, hidden_bias in hidden_layers:
                hidden = nn.functional.silu(torch.addmm(hidden_bias, hidden, weight), inplace=True)
            out = torch.addmm(last_bias, hidden, last).to(torch.float32)
            half = len(index_b)
            scale = torch.sigmoid(out[:, :half]).mul_(2.0 * SCALE_LIMIT).sub_(SCALE_LIMIT).exp_()
            x.index_copy_(1, index_b, torch.addcmul(out[:, half:], x.index_select(1, index_b), scale))
        return x


def _wrapped(angle: torch.Tensor) -> torch.Tensor:
    """``angle`` [rad] wrapped to [-pi, pi)."""
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def canonical_angles(angles: torch.Tensor) -> torch.Tensor:
    """Z-Y-X Euler angles (..., 3) (yaw, pitch, roll) [rad] of the same attitude, canonically:
    pitch in [-pi/2, pi/2], roll and yaw in [-pi, pi).

    The model integrates the angles without wrapping them, and with the yaw rate free in the
    cost a flight's heading turns many times (training episodes' yaw reached 33 rad): the same
    attitude must give the same context. As ``dynamics.canonical_attitude``, with yaw wrapped too.
    """
    yaw, pitch, roll = angles[..., 0], _wrapped(angles[..., 1]), _wrapped(angles[..., 2])
    flipped = pitch.abs() > 0.5 * math.pi
    yaw = _wrapped(torch.where(flipped, yaw + math.pi, yaw))
    pitch = torch.where(flipped, torch.copysign(torch.full_like(pitch, math.pi), pitch) - pitch, pitch)
    roll = torch.where(flipped, _wrapped(roll + math.pi), roll)
    return torch.stack((yaw, pitch, roll), dim=-1)


def _vehicle_frame(state: torch.Tensor, goal: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """The state's varying entries (..., 9) (yaw, pitch, roll [rad] as :func:`canonical_angles`,
    velocity / 3 m/s, body rates / 3 rad/s) and the goal offset (..., 3) from the vehicle,
    shortened to at most 6 m, / 6 m."""
    state = state.to(dtype)
    offset = goal.to(dtype) - state[..., 0:3]
    distance = torch.linalg.vector_norm(offset, dim=-1, keepdim=True)
    offset = offset * torch.clamp(_GOAL_CLIP_M / torch.clamp(distance, min=1e-9), max=1.0) / _GOAL_CLIP_M
    motion = torch.cat((canonical_angles(state[..., 3:6]), state[..., 6:9] / _SPEED_SCALE,
                        state[..., 9:12] / _RATE_SCALE), dim=-1)
    return motion, offset


def context_vector(latent: torch.Tensor, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """The context C (..., 152) of FlowMPPI, in a frame centred on the vehicle.

    Args:
        latent: VAE encoding (..., 128) of the patch around the vehicle.
        state: vehicle state (..., 12) [core NED].
        goal: goal position (..., 3) [m; core NED].

    The start state is the vehicle's state with its position at the origin of the
    vehicle-centred frame (so its position entries are 0): yaw, pitch, roll [rad] (canonical,
    :func:`canonical_angles`), velocity / 3 m/s, body rates / 3 rad/s. The goal state is the goal at rest and level: its position
    relative to the vehicle, shortened to at most 6 m and divided by 6 m, then nine zeros.
    Centring on the vehicle, like the patch, makes the context independent of where the
    world's origin is.
    """
    motion, offset = _vehicle_frame(state, goal, latent.dtype)
    start = torch.cat((torch.zeros_like(offset), motion), dim=-1)
    rest = torch.zeros((*offset.shape[:-1], 9), dtype=offset.dtype, device=offset.device)
    latent = latent.expand(*motion.shape[:-1], latent.shape[-1])
    return torch.cat((latent, start, offset, rest), dim=-1)


def monitor_features(latent: torch.Tensor, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """The OOD monitor's features (..., L + 12): the entries of :func:`context_vector` that vary.

    The latent (..., L), then the start state's attitude, velocity and rates and the goal offset,
    scaled as in the context. The context's constant entries (the start position, always 0, and
    the goal's rest state) are left out: a density over a constant is unbounded.
    """
    motion, offset = _vehicle_frame(state, goal, latent.dtype)
    latent = latent.expand(*motion.shape[:-1], latent.shape[-1])
    return torch.cat((latent, motion, offset), dim=-1)


def control_masks(horizon: int, count: int) -> list[NDArray[np.bool_]]:
    """``count`` masks over H x 4 features (True = conditioning half), cycling through 8 patterns."""
    steps, rotors = np.meshgrid(np.arange(horizon), np.arange(4), indexing="ij")
    patterns = [
        steps % 2 == 0,
        rotors < 2,
        steps < horizon // 2,
        (steps + rotors) % 2 == 0,
    ]
    patterns = [mask for pattern in patterns for mask in (pattern, ~pattern)]
    return [patterns[index % len(patterns)].reshape(-1) for index in range(count)]


@dataclasses.dataclass(frozen=True)
class ControlFlowParams:
    """Control-flow architecture (Table II, "FlowMPPI hyperparameters")."""

    horizon: int = 50
    """H: steps per sequence."""
    transforms: int = 8
    """Coupling layers (Table II: 8)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layers of each coupling network (Table II: 256)."""
    context_size: int = CONTEXT_SIZE
    """Context vector input size (Table II: 152)."""
    embedding_size: int = 64
    """Context embedding size (Table II: 64)."""
    embedding_hidden: int = 256
    """Hidden layer of the context embedding MLP (not in the paper)."""


class ControlFlow(nn.Module):
    """q(y | C): the conditional flow over control sequences, and the squashing to commands.

    Args:
        params: architecture.
        u_min, u_max: command bounds [-].
        u_hover: the command that y = 0 maps to [-].
    """

    def __init__(
        self, params: ControlFlowParams = ControlFlowParams(), u_min: float = 0.0, u_max: float = 4.0, u_hover: float = 2.4525
    ):
        super().__init__()
        if not u_min < u_hover < u_max:
            raise ValueError("the hover command must lie inside the command bounds")
        self.params = params
        self.features = 4 * params.horizon
        self.u_min = float(u_min)
        self.u_range = float(u_max - u_min)
        fraction = (u_hover - u_min) / self.u_range
        self.y_hover = math.log(fraction / (1.0 - fraction))
        self.embedding = mlp((params.context_size, params.embedding_hidden, params.embedding_size))
        self.flow = CouplingFlow(control_masks(params.horizon, params.transforms), params.embedding_size, tuple(params.hidden_sizes))

    def sample(self, context: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Flow samples y (N, ..., H*4) of base noise (N, ..., H*4) for contexts (..., 152).

        Taking the noise as an argument keeps sampling reproducible with an explicit generator.
        """
        return self.flow.sample(noise, self.embedding(context))

    def sample_with_log_prob(self, context: torch.Tensor, noise: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """y (N, ..., H*4) and log q(y | C) (N, ...), both differentiable (reparameterised)."""
        return self.flow.sample_with_log_prob(noise, self.embedding(context))

    def log_prob(self, y: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """log q(y | C) (...) for y (..., H*4) and contexts (..., 152)."""
        return self.flow.log_prob(y, self.embedding(context))

    def to_controls(self, y: torch.Tensor) -> torch.Tensor:
        """Rotor commands (..., H, 4) in (u_min, u_max) of flow samples y (..., H*4)."""
        controls = self.u_min + self.u_range * torch.sigmoid(y + self.y_hover)
        return controls.reshape(*y.shape[:-1], self.params.horizon, 4)

    def from_controls(self, controls: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`to_controls`: y (..., H*4) of commands (..., H, 4) (clipped just inside the bounds)."""
        fraction = ((controls - self.u_min) / self.u_range).clamp(1e-4, 1.0 - 1e-4)
        return (torch.logit(fraction) - self.y_hover).reshape(*controls.shape[:-2], self.features)


@dataclasses.dataclass(frozen=True)
class ContextPriorParams:
    """OOD prior architecture (the paper says only "a normalizing flow-based prior")."""

    features: int = 128 + STATE_GOAL_FEATURES
    """Monitor features: the VAE latent size plus 12 (:func:`monitor_features`)."""
    transforms: int = 6
    """Coupling layers of the latent's flow."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layers of each of its coupling networks."""
    motion_transforms: int = 4
    """Coupling layers of the state and goal's flow (12 features need less than the latent's 128;
    the score runs every control step)."""
    motion_hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden layers of each of its coupling networks."""


def _prior_masks(features: int, transforms: int, block: int) -> list[NDArray[np.bool_]]:
    index = np.arange(features)
    patterns = [index % 2 == 0, index < features // 2, (index // block) % 2 == 0]
    masks = [mask for pattern in patterns for mask in (pattern, ~pattern)]
    return [masks[layer % len(masks)] for layer in range(transforms)]


class ContextPrior(nn.Module):
    """p(c) = p(z) p(m | z) over the monitor's features c = (z, m) (:func:`monitor_features`).

    Two affine-coupling flows: ``environment``, unconditional over the latent z (L), and
    ``motion``, over the 12 state and goal features m conditioned on z (the state that is usual
    here). Keeping the two densities apart lets the monitor flag an unusual state in a usual
    place: in the joint density the 128 latent dimensions' spread drowns the state's few.

    Args:
        params: architecture.
    """

    def __init__(self, params: ContextPriorParams = ContextPriorParams()):
        super().__init__()
        self.params = params
        latent_size = params.features - STATE_GOAL_FEATURES
        if latent_size < 1:
            raise ValueError(f"the context prior needs more than {STATE_GOAL_FEATURES} features, got {params.features}")
        self.environment = CouplingFlow(_prior_masks(latent_size, params.transforms, 4), 0, tuple(params.hidden_sizes))
        self.motion = CouplingFlow(_prior_masks(STATE_GOAL_FEATURES, params.motion_transforms, 3), latent_size,
                                   tuple(params.motion_hidden_sizes))
        self.latent_size = latent_size

    def log_probs(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """log p(z) (B,) and log p(m | z) (B,) of monitor features (B, F) [nats]."""
        latent, motion = features[..., : self.latent_size], features[..., self.latent_size:]
        return self.environment.log_prob(latent), self.motion.log_prob(motion, latent)

    def log_prob(self, features: torch.Tensor) -> torch.Tensor:
        """log p(c) = log p(z) + log p(m | z) (B,) of monitor features (B, F) [nats]."""
        environment, motion = self.log_probs(features)
        return environment + motion
