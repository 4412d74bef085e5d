"""Training of the learned parts on one in-distribution world (``scripts/train.py``).

Three phases, each seeded from ``TrainingConfig.seed``:

1. **VAE** on SDF patches at positions drawn uniformly from the world's free space (clearance
   at least the vehicle radius r), by the negative ELBO of :class:`SdfVae`.
2. **OOD prior** by maximum likelihood on the VAE encodings mu(x) of those patches; the NLL of
   a held-out in-distribution split gives the score's normalisation constants
   (:class:`OodNormalization`).
3. **Control flow**, the variational-inference MPC objective (Okada and Taniguchi; the training
   of FlowMPPI in Power and Berenson). For a context C the optimal control distribution is
   q*(y | C) proportional to p(y) exp(-J(y; C) / lambda), with p = N(0, I) the prior over flow
   coordinates y (y = 0 is hover) and J the trajectory cost of :class:`TrajectoryCost` of the
   rollout of U(y) with the true model. The flow q_theta is fitted by weighted maximum
   likelihood (minimising KL(target || q_theta)) to a target that mixes the cost-weighted
   samples of the current flow with the prior:

       L(theta) = -E_C [ (1 - eta) sum_k w_k log q_theta(y_k | C) + eta mean_j log q_theta(y~_j | C) ],
       y_k ~ q_theta(. | C),  y~_j ~ p = N(0, I),
       w = softmax_k(-(J(y_k; C) - min_j J(y_j; C)) / lambda_C),  lambda_C = max(lambda, std_k J(y_k; C)),

   with the weights held constant. The first term is the exponentiated-cost weighting MPPI
   applies online (VI-MPC's update), so the flow learns to propose what MPPI's weighted average
   would choose; the prior term keeps a share eta of its mass spread as widely as p, so
   FlowMPPI always explores. Measured departures from the plain estimator, each of which failed:
   with lambda = 20 alone the weights sit on one sample (effective sample size 1.0-1.5 of 32);
   with the self-normalised importance ratio p / q_theta (which would make the fixed point
   exactly p exp(-J / lambda)) the ratio's noise in 200 dimensions outweighed the cost and the
   flow fell out of the sky; without the prior term the flow collapsed onto its elite samples
   (entropy from 283 to below 0 nats in 700 steps) until its density overflowed; and
   differentiating the cost through the 50-step rollout (the reverse KL) learned little per step
   and diverged on contexts from the flown episodes. The rollouts need no gradients (only the
   flow's density does), which keeps a training step to about a tenth of a second on two cores.
   Contexts come from a replay pool seeded with states drawn over the free space (random
   speed, attitude and rates, goals far and near), then grown with the states of the training
   episodes, flown in rounds with the current flow (FlowMPPI with ``collection_samples``
   samples) between random start/goal pairs that are not the evaluation tasks (a different
   task seed). The dynamics are known, so the model-based RL loop needs no model fitting:
   each round widens the contexts to where the learned controller actually flies.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from underground_ros.core import dynamics
from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.flow_mppi import FlowMppiController, FlowMppiParams
from underground_ros.core.control.rollout_kernel import FusedRolloutCost
from underground_ros.core.episode import EpisodeRules, TaskJudge
from underground_ros.core.learning.flows import (
    ControlFlow,
    ControlFlowParams,
    LatentPrior,
    LatentPriorParams,
    context_vector,
)
from underground_ros.core.learning.models import LearnedModels, OodNormalization, architecture_of
from underground_ros.core.learning.patches import patch_features, sample_free_positions
from underground_ros.core.learning.vae import SdfVae, VaeParams
from underground_ros.core.params import QuadrotorParams, TaskSetParams
from underground_ros.core.sdf import SignedDistanceField
from underground_ros.core.sdf_torch import TorchSdf
from underground_ros.core.tasks import generate_tasks

__all__ = ["TrainingConfig", "TrainingResult", "train_models", "vi_mpc_loss", "synthetic_contexts", "QUICK_OVERRIDES"]

LOG = logging.getLogger(__name__)

ProgressFactory = Callable[[int, str], Any]
"""``progress(total, description)`` returns an object with ``update(n)``, ``set_postfix(**kw)`` and ``close()`` (tqdm's)."""


@dataclasses.dataclass(frozen=True)
class TrainingConfig:
    """Everything that decides a training run (stored in the manifest)."""

    seed: int = 0
    """Seed of every generator of the run."""
    vae_patches: int = 20000
    """Patches drawn for the VAE and the prior."""
    holdout_fraction: float = 0.2
    """Share of patches held out (VAE validation, OOD normalisation)."""
    vae_steps: int = 2500
    vae_batch: int = 256
    vae_learning_rate: float = 1e-3
    prior_steps: int = 2000
    prior_batch: int = 512
    prior_learning_rate: float = 1e-3
    episodes: int = 256
    """Training episodes (Table II: 256)."""
    episode_steps: int = 160
    """Control steps flown per training episode (4 s)."""
    context_stride: int = 4
    """Every n-th state of an episode joins the context pool."""
    rounds: int = 8
    """The episodes are flown in this many rounds, with flow training between them."""
    synthetic_contexts: int = 10000
    """Contexts drawn over free space before the first round."""
    flow_pretrain_steps: int = 800
    """Flow steps on the synthetic contexts before the first round."""
    flow_steps_per_round: int = 120
    flow_contexts_per_batch: int = 32
    flow_samples_per_context: int = 32
    flow_learning_rate: float = 5e-4
    prior_weight: float = 0.3
    """eta: share of the flow's target that is the prior N(0, I) (keeps FlowMPPI exploring)."""
    prior_samples_per_context: int = 8
    temperature: float = 20.0
    """lambda of the objective (Table II's MPPI temperature)."""
    gradient_clip: float = 10.0
    collection_samples: int = 128
    """K of the FlowMPPI that flies the training episodes (smaller than 1024 for speed)."""
    threads: int = 0
    """torch threads (0: leave torch's default)."""

    def __post_init__(self) -> None:
        if not 0 < self.holdout_fraction < 1:
            raise ValueError("holdout_fraction must be in (0, 1)")
        if self.rounds < 1 or self.episodes < 0:
            raise ValueError("rounds must be at least 1 and episodes non-negative")


QUICK_OVERRIDES: dict[str, Any] = {
    "vae_patches": 2000, "vae_steps": 150, "prior_steps": 150, "episodes": 4, "episode_steps": 40,
    "rounds": 2, "synthetic_contexts": 500, "flow_pretrain_steps": 30, "flow_steps_per_round": 10,
    "flow_contexts_per_batch": 8, "flow_samples_per_context": 8, "collection_samples": 64,
}
"""``--quick``: the same pipeline in about a minute (tests and smoke runs)."""


@dataclasses.dataclass(eq=False)
class TrainingResult:
    """Trained networks, their normalisation, the loss history and the run's metrics."""

    models: LearnedModels
    architecture: dict[str, Any]
    history: dict[str, list[float]]
    metrics: dict[str, Any]


def _torch_generator(seed: int, stream: int) -> torch.Generator:
    return torch.Generator().manual_seed(int(np.random.SeedSequence([seed, stream]).generate_state(1)[0]))


def _batches(count: int, batch: int, generator: torch.Generator) -> torch.Tensor:
    return torch.randint(count, (batch,), generator=generator)


def train_vae(
    train: torch.Tensor, holdout: torch.Tensor, params: VaeParams, config: TrainingConfig, progress: ProgressFactory
) -> tuple[SdfVae, list[float], dict[str, float]]:
    """Fit the VAE on patch features (N, 864); returns it, the loss curve and held-out figures."""
    generator = _torch_generator(config.seed, 1)
    torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=generator)))  # weight init only
    vae = SdfVae(params)
    optimizer = torch.optim.Adam(vae.parameters(), lr=config.vae_learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(config.vae_steps, 1))
    curve = []
    bar = progress(config.vae_steps, "vae")
    for _ in range(config.vae_steps):
        batch = train[_batches(len(train), config.vae_batch, generator)]
        parts = vae.loss(batch, generator)
        optimizer.zero_grad(set_to_none=True)
        parts["loss"].backward()
        optimizer.step()
        schedule.step()
        curve.append(float(parts["loss"]))
        bar.update(1)
        bar.set_postfix(loss=f"{curve[-1]:.1f}", mse=f"{float(parts['mse']):.4f}")
    bar.close()
    vae.eval()
    with torch.no_grad():
        parts = vae.loss(holdout, _torch_generator(config.seed, 2))
    return vae, curve, {"vae_holdout_loss": float(parts["loss"]), "vae_holdout_mse": float(parts["mse"]),
                        "vae_holdout_kl": float(parts["kl"])}


def train_prior(
    train: torch.Tensor, holdout: torch.Tensor, params: LatentPriorParams, config: TrainingConfig, progress: ProgressFactory
) -> tuple[LatentPrior, OodNormalization, list[float], dict[str, float]]:
    """Fit the latent prior on encodings (N, 128); normalise the score on the held-out split."""
    generator = _torch_generator(config.seed, 3)
    torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=generator)))
    prior = LatentPrior(params)
    optimizer = torch.optim.Adam(prior.parameters(), lr=config.prior_learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(config.prior_steps, 1))
    curve = []
    bar = progress(config.prior_steps, "ood prior")
    for _ in range(config.prior_steps):
        batch = train[_batches(len(train), config.prior_batch, generator)]
        loss = -prior.log_prob(batch).mean() / params.features
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(prior.parameters(), config.gradient_clip)
        optimizer.step()
        schedule.step()
        curve.append(float(loss))
        bar.update(1)
        bar.set_postfix(nll_per_dim=f"{curve[-1]:.3f}")
    bar.close()
    prior.eval()
    with torch.no_grad():
        nll = -prior.log_prob(holdout).double()
        train_nll = -prior.log_prob(train[: len(holdout)]).double()
    normalization = OodNormalization(nll_mean=float(nll.mean()), nll_std=float(nll.std()))
    scores = (nll - normalization.nll_mean) / normalization.nll_std
    return prior, normalization, curve, {
        "prior_holdout_nll_mean": normalization.nll_mean,
        "prior_holdout_nll_std": normalization.nll_std,
        "prior_train_nll_mean": float(train_nll.mean()),
        "holdout_false_alarm_rate": float((scores > normalization.threshold).double().mean()),
        # For thresholds calibrated to a false-alarm rate (the benchmark's calibrated variant).
        "holdout_score_quantiles": {f"{q:.4f}": float(torch.quantile(scores, q)) for q in (0.95, 0.99, 0.995, 0.999)},
    }


def synthetic_contexts(sdf: SignedDistanceField, count: int, rng: np.random.Generator, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """States (count, 12) and goals (count, 3) [core NED] spread over the free space.

    Positions with at least 1.5 r clearance; speed uniform in [0, 2.5] m/s in a random
    direction; yaw, pitch, roll ~ N(0, 0.15) rad; body rates ~ N(0, 0.3) rad/s. Goals: with
    probability 0.3 within 4 m of the state (stopping and holding), else anywhere in free space.
    """
    positions = sample_free_positions(sdf, count, rng, 1.5 * radius)
    states = np.zeros((count, 12))
    states[:, 0:3] = positions
    states[:, 3:6] = np.clip(rng.normal(0.0, 0.15, (count, 3)), -0.5, 0.5)
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    states[:, 6:9] = direction * rng.uniform(0.0, 2.5, (count, 1))
    states[:, 9:12] = rng.normal(0.0, 0.3, (count, 3))
    goals = sample_free_positions(sdf, count, rng, 2.0 * radius)
    near = rng.uniform(size=count) < 0.3
    offsets = rng.normal(size=(count, 3))
    offsets *= rng.uniform(0.0, 4.0, (count, 1)) / np.linalg.norm(offsets, axis=1, keepdims=True)
    candidate = positions + offsets
    usable = near & (sdf.query(candidate) >= 2.0 * radius)
    goals[usable] = candidate[usable]
    return states, goals


def vi_mpc_loss(
    flow: ControlFlow,
    contexts: torch.Tensor,
    states: torch.Tensor,
    goals: torch.Tensor,
    rollout_cost: FusedRolloutCost,
    noise: torch.Tensor,
    temperature: float,
    prior_noise: torch.Tensor | None = None,
    prior_weight: float = 0.0,
) -> dict[str, torch.Tensor]:
    """The objective L(theta) of the module docstring for a batch of contexts.

    Args:
        contexts: (B, 152); states: (B, 12) [core NED]; goals: (B, 3) [m; core NED].
        rollout_cost: the true model and trajectory cost, fused (no gradient is needed through them).
        noise: base noise (M, B, H*4), M samples per context.
        temperature: lambda, the lower bound of each context's temperature.
        prior_noise: samples (J, B, H*4) of the prior p = N(0, I) for the spread term.
        prior_weight: eta.

    Returns:
        ``loss`` (scalar, differentiable in the flow's parameters), ``cost`` (mean J of the
        samples), ``best_cost`` (mean over contexts of the lowest J), ``entropy`` (mean -log q),
        ``effective_samples`` (mean 1 / sum w^2 per context).
    """
    with torch.no_grad():
        y, log_q = flow.sample_with_log_prob(contexts, noise)  # (M, B, D), (M, B)
        controls = flow.to_controls(y)  # (M, B, H, 4)
        samples, contexts_count = controls.shape[0], controls.shape[1]
        # Flattened sample-major, sequence m B + b starts from context b (the kernel's pairing).
        flat = controls.reshape(samples * contexts_count, *controls.shape[2:]).numpy()
        total = torch.from_numpy(rollout_cost(states.double().numpy(), flat, goals.double().numpy()))
        total = total.reshape(samples, contexts_count).to(controls.dtype)  # +inf where a rollout diverged
        finite_costs = torch.where(torch.isfinite(total), total, torch.full_like(total, float("nan")))
        spread = torch.from_numpy(np.nanstd(finite_costs.numpy(), axis=0)).to(total.dtype)
        widened = torch.clamp(torch.nan_to_num(spread, nan=temperature), min=temperature)
        weights = torch.softmax(-(total - total.min(dim=0).values) / widened, dim=0)
        usable = torch.isfinite(weights).all(dim=0)  # a context whose every rollout diverged teaches nothing
        weights = torch.where(usable[None, :], weights, torch.zeros_like(weights))
    log_density = flow.log_prob(y, contexts)
    fitted = (weights * log_density).sum(0).sum() / usable.sum().clamp(min=1)
    prior_samples = prior_noise if prior_noise is not None else torch.zeros((0, *noise.shape[1:]))
    spread = flow.log_prob(prior_samples, contexts).mean() if len(prior_samples) else torch.zeros(())
    loss = -((1.0 - prior_weight) * fitted + prior_weight * spread)
    finite = torch.isfinite(total)
    return {
        "loss": loss,
        "cost": total[finite].mean() if finite.any() else torch.tensor(float("nan")),
        "best_cost": total.min(dim=0).values[usable].mean() if usable.any() else torch.tensor(float("nan")),
        "entropy": -log_q.mean(),
        "effective_samples": (1.0 / weights[:, usable].square().sum(0)).mean() if usable.any() else torch.tensor(0.0),
    }


class _ContextPool:
    """Training contexts: latent (N, 128), state (N, 12), goal (N, 3), float32."""

    def __init__(self) -> None:
        self.latents: list[torch.Tensor] = []
        self.states: list[torch.Tensor] = []
        self.goals: list[torch.Tensor] = []

    def add(self, latents: torch.Tensor, states: torch.Tensor, goals: torch.Tensor) -> None:
        self.latents.append(latents.float())
        self.states.append(states.float())
        self.goals.append(goals.float())

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return torch.cat(self.latents), torch.cat(self.states), torch.cat(self.goals)


def _encode(vae: SdfVae, sdf: TorchSdf, positions: torch.Tensor, batch: int = 4096) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([vae.embed(patch_features(sdf, positions[i:i + batch])) for i in range(0, len(positions), batch)])


def _flow_steps(
    flow: ControlFlow, optimizer: torch.optim.Optimizer, pool: _ContextPool, steps: int, config: TrainingConfig,
    rollout_cost: FusedRolloutCost, generator: torch.Generator, bar: Any, curve: dict[str, list[float]],
) -> None:
    latents, states, goals = pool.tensors()
    for _ in range(steps):
        pick = _batches(len(states), config.flow_contexts_per_batch, generator)
        contexts = context_vector(latents[pick], states[pick], goals[pick])
        noise = torch.randn((config.flow_samples_per_context, len(pick), flow.features), generator=generator)
        prior_noise = torch.randn((config.prior_samples_per_context, len(pick), flow.features), generator=generator)
        parts = vi_mpc_loss(flow, contexts, states[pick], goals[pick], rollout_cost, noise, config.temperature,
                            prior_noise, config.prior_weight)
        optimizer.zero_grad(set_to_none=True)
        if torch.isfinite(parts["loss"]):
            parts["loss"].backward()
            torch.nn.utils.clip_grad_norm_(flow.parameters(), config.gradient_clip)
            optimizer.step()
        for key in ("loss", "cost", "best_cost", "entropy", "effective_samples"):
            curve.setdefault(f"flow_{key}", []).append(float(parts[key]))
        bar.update(1)
        bar.set_postfix(loss=f"{float(parts['loss']):.1f}", best=f"{float(parts['best_cost']):.0f}",
                        ess=f"{float(parts['effective_samples']):.1f}", entropy=f"{float(parts['entropy']):.0f}")


def _trainable_states(states: torch.Tensor, sdf: SignedDistanceField, radius: float) -> torch.Tensor:
    """Mask (N,) of flown states worth learning from: clear of rock, tilt below 0.8 rad, speed below 6 m/s."""
    clear = torch.as_tensor(sdf.query(states[:, 0:3].double().numpy()) > radius)
    level = states[:, 4:6].abs().max(dim=1).values < 0.8
    slow = torch.linalg.vector_norm(states[:, 6:9], dim=1) < 6.0
    return clear & level & slow


def _fly_training_episode(
    controller: FlowMppiController, start: np.ndarray, goal: np.ndarray, sdf: SignedDistanceField,
    quadrotor: QuadrotorParams, steps: int,
) -> tuple[np.ndarray, str]:
    """States (n, 12) of up to ``steps`` control steps and the outcome (collided flights end early)."""
    state = dynamics.hover_state(start)
    judge = TaskJudge(sdf, goal, quadrotor, EpisodeRules(time_limit_s=steps * quadrotor.dt))
    controller.reset(state, goal)
    visited = [state]
    outcome = "flying"
    for index in range(steps):
        command = controller.command(index * quadrotor.dt, state)
        state = dynamics.step(state, np.clip(command, quadrotor.u_min, quadrotor.u_max), quadrotor)
        visited.append(state)
        outcome = judge.judge(index + 1, state)
        if outcome != "flying":
            break
    return np.array(visited), outcome


def train_models(
    world_name: str,
    sdf: SignedDistanceField,
    quadrotor: QuadrotorParams,
    cost_params: CostParams,
    config: TrainingConfig,
    progress: ProgressFactory,
    vae_params: VaeParams | None = None,
    flow_params: ControlFlowParams | None = None,
    prior_params: LatentPriorParams | None = None,
) -> TrainingResult:
    """Run the three phases on one world (see the module docstring); architectures default to Table II's."""
    vae_params = vae_params or VaeParams()
    flow_params = flow_params or ControlFlowParams()
    prior_params = prior_params or LatentPriorParams()
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    started = time.perf_counter()
    rng = np.random.default_rng([config.seed, 17])
    torch_sdf = TorchSdf(sdf, torch.float32)
    timings: dict[str, float] = {}

    positions = torch.as_tensor(sample_free_positions(sdf, config.vae_patches, rng, quadrotor.radius), dtype=torch.float32)
    features = patch_features(torch_sdf, positions)
    split = int(round(len(features) * (1.0 - config.holdout_fraction)))
    vae, vae_curve, vae_metrics = train_vae(features[:split], features[split:], vae_params, config, progress)
    timings["vae_s"] = time.perf_counter() - started

    latents = _encode(vae, torch_sdf, positions)
    prior, normalization, prior_curve, prior_metrics = train_prior(latents[:split], latents[split:], prior_params, config, progress)
    timings["prior_s"] = time.perf_counter() - started - timings["vae_s"]

    generator = _torch_generator(config.seed, 4)
    torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=generator)))
    flow = ControlFlow(flow_params, quadrotor.u_min, quadrotor.u_max, quadrotor.hover_command)
    rollout_cost = FusedRolloutCost(sdf, quadrotor, cost_params)
    optimizer = torch.optim.Adam(flow.parameters(), lr=config.flow_learning_rate)
    pool = _ContextPool()
    states, goals = synthetic_contexts(sdf, config.synthetic_contexts, rng, quadrotor.radius)
    states_t = torch.as_tensor(states, dtype=torch.float32)
    pool.add(_encode(vae, torch_sdf, states_t[:, 0:3]), states_t, torch.as_tensor(goals, dtype=torch.float32))
    models = LearnedModels(vae=vae, control_flow=flow, ood_prior=prior, normalization=normalization, manifest={})
    flow_curve: dict[str, list[float]] = {}
    total_flow_steps = config.flow_pretrain_steps + config.rounds * config.flow_steps_per_round
    flow_bar = progress(total_flow_steps, "control flow")
    _flow_steps(flow, optimizer, pool, config.flow_pretrain_steps, config, rollout_cost, generator, flow_bar, flow_curve)

    tasks = generate_tasks(world_name, sdf, TaskSetParams(count=max(config.episodes, 1), seed=1000 + config.seed), quadrotor) \
        if config.episodes > 0 else []
    episode_bar = progress(config.episodes, "episodes")
    outcomes: dict[str, int] = {}
    flown_contexts = 0
    per_round = math.ceil(config.episodes / config.rounds) if config.episodes else 0
    for round_index in range(config.rounds):
        chosen = tasks[round_index * per_round:(round_index + 1) * per_round]
        flow.eval()
        controller = FlowMppiController(
            torch_sdf, quadrotor, FlowMppiParams(samples=config.collection_samples, temperature=config.temperature),
            cost_params, models, _torch_generator(config.seed, 100 + round_index),
        )
        for task in chosen:
            visited, outcome = _fly_training_episode(controller, task.start, task.goal, sdf, quadrotor, config.episode_steps)
            outcomes[outcome] = outcomes.get(outcome, 0) + 1
            kept = torch.as_tensor(visited[:: config.context_stride], dtype=torch.float32)
            kept = kept[_trainable_states(kept, sdf, quadrotor.radius)]
            if len(kept):
                goal = torch.as_tensor(task.goal, dtype=torch.float32).expand(len(kept), 3)
                pool.add(_encode(vae, torch_sdf, kept[:, 0:3]), kept, goal)
                flown_contexts += len(kept)
            episode_bar.update(1)
            episode_bar.set_postfix(**outcomes)
        flow.train()
        _flow_steps(flow, optimizer, pool, config.flow_steps_per_round, config, rollout_cost, generator, flow_bar, flow_curve)
    episode_bar.close()
    flow_bar.close()
    flow.eval()
    timings["flow_s"] = time.perf_counter() - started - timings["vae_s"] - timings["prior_s"]
    for module in (vae, flow, prior):
        module.requires_grad_(False)

    metrics = {
        **vae_metrics,
        **prior_metrics,
        "flow_final_loss": float(np.nanmean(flow_curve["flow_loss"][-50:])),
        "flow_final_best_cost": float(np.nanmean(flow_curve["flow_best_cost"][-50:])),
        "flow_final_effective_samples": float(np.nanmean(flow_curve["flow_effective_samples"][-50:])),
        "flow_final_entropy": float(np.nanmean(flow_curve["flow_entropy"][-50:])),
        "episode_outcomes": outcomes,
        "contexts_synthetic": int(config.synthetic_contexts),
        "contexts_from_episodes": int(flown_contexts),
        "timings_s": {key: round(value, 1) for key, value in timings.items()},
        "training_s": round(time.perf_counter() - started, 1),
    }
    history = {"vae_loss": vae_curve, "prior_nll_per_dim": prior_curve, **flow_curve}
    return TrainingResult(models=models, architecture=architecture_of(vae_params, flow_params, prior_params),
                          history=history, metrics=metrics)
