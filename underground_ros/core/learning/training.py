"""Training of the learned parts on one in-distribution world (``scripts/train.py``).

Three phases, each seeded from ``TrainingConfig.seed``:

1. **VAE** on SDF patches at positions drawn uniformly from the world's free space (clearance
   at least the vehicle radius r), by the negative ELBO of :class:`SdfVae`.
2. **Control flow** (below).
3. **OOD monitor**: the context prior (:class:`ContextPrior`) by maximum likelihood on the
   monitor features of the contexts the control flow was trained on (latent, state, goal: the
   synthetic contexts and the training episodes' states). A held-out share of them is split in
   two: the NLL of one half gives the score's quantile normalisation (:class:`OodNormalization`),
   the other half measures the false-alarm rate at the threshold (``monitor_holdout_false_alarm_rate``,
   to compare with 1 - Phi(threshold)). ``train.py --monitor-only`` retrains this phase alone for
   a trained model, on contexts drawn the same way (its own flow flies the episodes).

The control flow is trained in the variational-inference MPC setting (Okada and Taniguchi; the training
   of FlowMPPI in Power and Berenson). For a context C the optimal control distribution is
   q*(y | C) proportional to p(y) exp(-J(y; C) / lambda), with p = N(0, I) the prior over flow
   coordinates y (y = 0 is hover) and J the trajectory cost of :class:`TrajectoryCost` of the
   rollout of U(y) with the true model. Each training context carries its own target, a
   diagonal Gaussian T_C = N(m_C, diag s_C^2) in y, sharpened by **iterated reweighting**
   every time the context is drawn:

       samples: N_f from the current flow q_theta(. | C) and N_t from T_C (from p on the first visit);
       elites: the E with the lowest J;   m_C <- (1 - a) m_C + a mean(elites),   s_C <- s;
       repeated ``target_iterations`` times (later rounds from T_C only),

   (the cross-entropy method's mean update, the hard-threshold limit of the exponentiated-cost
   weighting that MPPI applies online). The spread s is fixed: the elites' own spread stays
   near the prior's in the many coordinates the cost hardly depends on, and a target that wide
   taught the flow nothing (measured: the loss stayed at 1.33 nats per coordinate, the prior's
   being 1.42). The flow is then fitted to the targets by **weighted maximum
   likelihood** (minimising KL(T_C || q_theta) by samples), with a share eta of its target the
   prior p so that FlowMPPI keeps exploring:

       L(theta) = -E_C [ (1 - eta) mean_j log q_theta(y_j | C) + eta mean_i log q_theta(y~_i | C) ],
       y_j ~ T_C,  y~_i ~ p.

   Because the targets persist, the sharpening is amortised over the whole run: a context seen
   ten times has had ten rounds of reweighting. Measured on the previous estimator (the flow's
   own samples reweighted once at a temperature widened to the costs' spread, eta = 0.3): its
   flow barely moved from the prior (entropy 283.8 -> 283.5 nats) and its samples cost 0.94x
   (Block) and 0.77x (Tunnels) the prior's; with lambda = 20 alone the weights sat on one
   sample; with the self-normalised importance ratio p / q_theta the ratio's noise in 200
   dimensions outweighed the cost; and differentiating the cost through the 50-step rollout
   learned little per step and diverged. The rollouts need no gradients, only the flow's
   density does.

   Contexts come from a replay pool seeded with states drawn over the free space (random
   speed, attitude and rates) paired with goals from a fixed pool of ``goal_pool`` free
   points (so the geodesic goal term needs one search per pool goal), then grown with the
   states of the training episodes. The episodes are a curriculum of short hops (a start
   ``hop_min_m`` to ``hop_max_m`` from a pool goal, reachable without a long detour), flown in
   rounds with the current flow (FlowMPPI with ``collection_samples`` samples and
   :class:`FlowMppiParams`' defaults: half of them from the flow, half about the warm start with
   spread ``warm_std``), so that they do reach their goals and their states are the ones the
   learned controller meets. A round's episodes fly together (:func:`fly_hops_together`), one
   flow and one rollout call per step for all of them. ``fly_hops.py`` flies the same hops with any controller setting:
   of the first 16 Block hops, 9 held their goal with ``warm_std`` 0.5 and 5 with 1.0
   (README, FlowMPPI). The
   dynamics are known, so the model-based RL loop needs no model fitting.

   Reported, on ``holdout_contexts`` contexts drawn with another seed: the mean J of K flow
   samples over that of K prior samples (``flow_over_prior_cost_ratio``) and the flow's
   entropy (mean -log q of its samples), before and after training; and the episodes' success
   rate per round.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from statistics import NormalDist
from typing import Any

import numpy as np
import torch

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.flow_mppi import FlowMppiBatch, FlowMppiParams
from underground_ros.core.control.rollout_kernel import FusedRolloutCost
from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.episode import EpisodeRules, Outcome, TaskJudge
from underground_ros.core.learning.flows import (
    STATE_GOAL_FEATURES,
    ContextPrior,
    ContextPriorParams,
    ControlFlow,
    ControlFlowParams,
    context_vector,
    monitor_features,
)
from underground_ros.core.learning.models import LearnedModels, OodNormalization, architecture_of
from underground_ros.core.learning.patches import patch_features, sample_free_positions
from underground_ros.core.learning.vae import SdfVae, VaeParams
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.sdf_torch import TorchSdf
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.planning.geodesic import GoalDetourCache
from underground_ros.core.vehicle import dynamics

__all__ = [
    "ContextTargets", "QUICK_OVERRIDES", "TrainingConfig", "TrainingDraws", "TrainingResult", "flow_evaluation",
    "fly_hop", "fly_hops_together", "hop_tasks", "training_draws", "encode_contexts", "monitor_contexts", "refine_targets", "synthetic_contexts", "target_likelihood_loss", "train_models", "train_monitor",
]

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
    """Share of patches (VAE validation) and of contexts (OOD normalisation and its check) held out."""
    vae_steps: int = 2500
    vae_batch: int = 256
    vae_learning_rate: float = 1e-3
    prior_steps: int = 500
    """Steps of the OOD monitor's context prior (measured on Block's 8090 training contexts: 2000
    steps overfitted them, train NLL -327 nats against held-out +204; 500 steps -190 against -175)."""
    prior_batch: int = 512
    prior_learning_rate: float = 1e-3
    episodes: int = 256
    """Training episodes (Table II: 256)."""
    episode_steps: int = 480
    """Control steps a training episode may fly (12 s); it ends early at success or collision."""
    hop_min_m: float = 4.0
    """Shortest start-goal distance of a training episode [m]."""
    hop_max_m: float = 12.0
    """Longest start-goal distance of a training episode [m]."""
    goal_pool: int = 64
    """Free points every training goal is drawn from."""
    context_stride: int = 4
    """Every n-th state of an episode joins the context pool."""
    rounds: int = 8
    """The episodes are flown in this many rounds, with flow training between them."""
    synthetic_contexts: int = 4000
    """Contexts drawn over free space before the first round."""
    holdout_contexts: int = 256
    """Contexts (another seed) for the reported cost ratio and entropy."""
    evaluation_samples: int = 256
    """K of the reported cost ratio: samples of the flow and of the prior per held-out context."""
    flow_pretrain_steps: int = 800
    flow_steps_per_round: int = 120
    flow_contexts_per_batch: int = 32
    flow_samples_per_context: int = 16
    """Samples of each context's target the likelihood is fitted on, per step."""
    flow_learning_rate: float = 1e-3
    target_flow_samples: int = 32
    """N_f: flow samples that may join a context's target, per visit."""
    target_samples: int = 96
    """N_t: samples of the target itself, per reweighting round."""
    target_elites: int = 16
    """E: the lowest-cost samples the target moves to."""
    target_iterations: int = 2
    """Reweighting rounds per visit."""
    target_step: float = 0.7
    """a: how far the target moves to its elites per round."""
    target_std: float = 0.4
    """s: the targets' spread per coordinate after the first visit (the elites' own spread stays
    near the prior's in the many coordinates the cost hardly depends on)."""
    prior_weight: float = 0.05
    """eta: share of the flow's target that is the prior N(0, I) (keeps FlowMPPI exploring)."""
    prior_samples_per_context: int = 4
    temperature: float = 20.0
    """lambda of the FlowMPPI that flies the training episodes (Table II's MPPI temperature)."""
    gradient_clip: float = 10.0
    collection_samples: int = 128
    """K of the FlowMPPI that flies the training episodes (smaller than 1024 for speed)."""
    threads: int = 0
    """torch threads (0: leave torch's default)."""

    def __post_init__(self) -> None:
        if not 0 < self.holdout_fraction < 1:
            raise InputError(f"TrainingConfig.holdout_fraction must be in (0, 1), got {self.holdout_fraction}")
        if self.rounds < 1 or self.episodes < 0:
            raise InputError("TrainingConfig.rounds must be at least 1 and episodes non-negative")
        if not 0 < self.hop_min_m < self.hop_max_m:
            raise InputError("TrainingConfig needs 0 < hop_min_m < hop_max_m")
        if not 0 < self.target_elites <= self.target_samples or not 0 < self.target_step <= 1:
            raise InputError("TrainingConfig needs 0 < target_elites <= target_samples and 0 < target_step <= 1")
        if not 0 < self.target_std <= 1:
            raise InputError(f"TrainingConfig.target_std must be in (0, 1], got {self.target_std}")


QUICK_OVERRIDES: dict[str, Any] = {
    "vae_patches": 2000, "vae_steps": 150, "prior_steps": 150, "episodes": 4, "episode_steps": 40,
    "rounds": 2, "synthetic_contexts": 500, "flow_pretrain_steps": 30, "flow_steps_per_round": 10,
    "flow_contexts_per_batch": 8, "flow_samples_per_context": 8, "collection_samples": 64, "goal_pool": 8,
    "holdout_contexts": 32, "evaluation_samples": 64,
}
"""``--quick``: the same pipeline in about a minute (tests and smoke runs)."""


@dataclasses.dataclass(eq=False)
class TrainingResult:
    """Trained networks, their normalisation, the loss history and the run's metrics."""

    models: LearnedModels
    architecture: dict[str, Any]
    history: dict[str, list[float]]
    metrics: dict[str, Any]
    context_states: torch.Tensor
    """The states (N, 12) [core NED] of the contexts the flow and the monitor were trained on."""
    context_goals: torch.Tensor
    """Their goals (N, 3) [m; core NED]."""


def encode_contexts(models: LearnedModels, sdf: SignedDistanceField, states: torch.Tensor) -> torch.Tensor:
    """VAE encodings (N, L) of the patches at the states' positions (states (N, 12) [core NED])."""
    return _encode(models.vae, TorchSdf(sdf, torch.float32), states[:, 0:3].float())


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


def train_monitor(
    latents: torch.Tensor, states: torch.Tensor, goals: torch.Tensor, params: ContextPriorParams, config: TrainingConfig,
    progress: ProgressFactory,
) -> tuple[ContextPrior, OodNormalization, list[float], dict[str, Any]]:
    """Fit the OOD monitor's context prior on in-distribution contexts; normalise and check it on held-out ones.

    Args:
        latents: VAE encodings (N, L) of the contexts' patches.
        states: vehicle states (N, 12) [core NED].
        goals: goals (N, 3) [m; core NED].

    A random ``holdout_fraction`` of the contexts is held out and split in two halves: the
    calibration half gives :class:`OodNormalization`'s three quantile scales, the check half the reported
    false-alarm rates (the share scored above a threshold, against 1 - Phi(threshold)).
    """
    generator = _torch_generator(config.seed, 3)
    torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=generator)))
    features = monitor_features(latents.float(), states.float(), goals.float())
    order = torch.randperm(len(features), generator=generator)
    held = int(round(len(features) * config.holdout_fraction))
    calibration, check, train = order[: held // 2], order[held // 2: held], order[held:]
    prior = ContextPrior(params)
    optimizer = torch.optim.Adam(prior.parameters(), lr=config.prior_learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(config.prior_steps, 1))
    curve = []
    bar = progress(config.prior_steps, "ood monitor")
    for _ in range(config.prior_steps):
        batch = features[train[_batches(len(train), config.prior_batch, generator)]]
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
        nll = {name: tuple((-part).double().numpy() for part in prior.log_probs(features[rows]))
               for name, rows in (("calibration", calibration), ("check", check), ("train", train[: len(check)]))}
    normalization = OodNormalization.fit(*nll["calibration"])
    check_scores = normalization.scores(*nll["check"])
    environment_scores, motion_scores = normalization.part_scores(*nll["check"])
    return prior, normalization, curve, {
        "monitor_contexts": {"train": len(train), "calibration": len(calibration), "check": len(check)},
        "monitor_train_nll_mean": float(np.mean(sum(nll["train"]))),
        "monitor_holdout_nll_mean": float(np.mean(sum(nll["check"]))),
        # Which part flags the held-out contexts above the threshold (both may).
        "monitor_holdout_flagged_by": {"environment": float(np.mean(environment_scores > normalization.threshold)),
                                       "motion": float(np.mean(motion_scores > normalization.threshold))},
        "monitor_threshold": normalization.threshold,
        "monitor_stated_false_alarm_rate": 1.0 - NormalDist().cdf(normalization.threshold),
        "monitor_holdout_false_alarm_rate": float(np.mean(check_scores > normalization.threshold)),
        # The check half's share above each score, beside the share the normalisation states.
        "monitor_holdout_exceedance": {f"{threshold:.2f}": [round(float(np.mean(check_scores > threshold)), 5),
                                                            round(1.0 - NormalDist().cdf(threshold), 5)]
                                       for threshold in (1.0, 2.0, 2.33, 3.12)},
    }


def synthetic_contexts(sdf: SignedDistanceField, count: int, rng: np.random.Generator, radius: float,
                       goal_pool: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States (count, 12) and goals (count, 3) [core NED] spread over the free space.

    Positions with at least 1.5 r clearance; speed uniform in [0, 2.5] m/s in a random
    direction; yaw uniform in [-pi, pi), pitch and roll ~ N(0, 0.15) rad (within 0.5); body
    rates ~ N(0, 0.3) rad/s. Goals from
    ``goal_pool`` (G, 3): with probability 0.5 the one nearest the state (stopping and holding
    and short hops), else any.
    """
    positions = sample_free_positions(sdf, count, rng, 1.5 * radius)
    states = np.zeros((count, 12))
    states[:, 0:3] = positions
    states[:, 3:6] = np.clip(rng.normal(0.0, 0.15, (count, 3)), -0.5, 0.5)
    states[:, 3] = rng.uniform(-math.pi, math.pi, count)  # any heading: the episodes' yaw turns freely
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    states[:, 6:9] = direction * rng.uniform(0.0, 2.5, (count, 1))
    states[:, 9:12] = rng.normal(0.0, 0.3, (count, 3))
    nearest = np.argmin(np.linalg.norm(positions[:, None, :] - goal_pool[None, :, :], axis=-1), axis=1)
    chosen = np.where(rng.uniform(size=count) < 0.5, nearest, rng.integers(len(goal_pool), size=count))
    return states, goal_pool[chosen].copy()


def hop_tasks(sdf: SignedDistanceField, goal_pool: np.ndarray, detours: GoalDetourCache, count: int,
              rng: np.random.Generator, radius: float, hop_min_m: float, hop_max_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` (start, goal) pairs [m; core NED]: goal i from the pool in turn, a start with 2 r clearance
    ``hop_min_m`` to ``hop_max_m`` from it and less than 2 m of detour through free space (so the
    hop is flyable in an episode).

    Raises:
        ValueError: when a pool goal has no such start.
    """
    candidates = sample_free_positions(sdf, 20000, rng, 2.0 * radius)
    tasks = []
    for index in range(count):
        goal = goal_pool[index % len(goal_pool)]
        distance = np.linalg.norm(candidates - goal, axis=1)
        usable = np.flatnonzero((distance >= hop_min_m) & (distance <= hop_max_m))
        usable = usable[detours.detour_field(goal).query(candidates[usable]) < 2.0]
        if not len(usable):
            raise ValueError(f"no start {hop_min_m}-{hop_max_m} m from training goal {goal.round(2).tolist()}")
        tasks.append((candidates[rng.choice(usable)].copy(), goal.copy()))
    return tasks


class ContextTargets:
    """The training contexts and each one's target T_C = N(mean, s^2 I) over flow coordinates y.

    Latents (N, L), states (N, 12) and goals (N, 3) float32; targets (N, D); ``visits`` (N,)
    counts the reweighting visits (0: the target is still the prior).
    """

    def __init__(self, features: int, latent_size: int = 128) -> None:
        self.features = features
        self.latents = torch.zeros((0, latent_size))
        self.states = torch.zeros((0, 12))
        self.goals = torch.zeros((0, 3))
        self.mean = torch.zeros((0, features))
        self.visits = torch.zeros(0, dtype=torch.int64)

    def __len__(self) -> int:
        return len(self.states)

    def add(self, latents: torch.Tensor, states: torch.Tensor, goals: torch.Tensor) -> None:
        count = len(states)
        self.latents = torch.cat((self.latents, latents.float()))
        self.states = torch.cat((self.states, states.float()))
        self.goals = torch.cat((self.goals, goals.float()))
        self.mean = torch.cat((self.mean, torch.zeros((count, self.features))))
        self.visits = torch.cat((self.visits, torch.zeros(count, dtype=torch.int64)))

    def spread(self, rows: torch.Tensor, target_std: float) -> torch.Tensor:
        """The targets' spread s (B, 1) of ``rows``: the prior's 1 before the first visit, ``target_std`` after."""
        return torch.where(self.visits[rows] > 0, target_std, 1.0)[:, None]

    def contexts(self, rows: torch.Tensor) -> torch.Tensor:
        """Context vectors (B, 152) of ``rows``."""
        return context_vector(self.latents[rows], self.states[rows], self.goals[rows])


def _sequence_costs(flow: ControlFlow, y: torch.Tensor, states: torch.Tensor, goals: torch.Tensor,
                    rollout_cost: FusedRolloutCost) -> torch.Tensor:
    """Costs J (M, B) float64 of flow coordinates y (M, B, D) from states (B, 12) to goals (B, 3) (+inf: diverged)."""
    controls = flow.to_controls(y)
    samples, contexts = controls.shape[0], controls.shape[1]
    # Flattened sample-major: sequence m B + b starts from context b (the kernel's pairing).
    flat = controls.reshape(samples * contexts, *controls.shape[2:]).numpy()
    return torch.from_numpy(rollout_cost(states.double().numpy(), flat, goals.double().numpy())).reshape(samples, contexts)


def refine_targets(flow: ControlFlow, targets: ContextTargets, rows: torch.Tensor, rollout_cost: FusedRolloutCost,
                   config: TrainingConfig, generator: torch.Generator) -> dict[str, float]:
    """Sharpen the targets of ``rows`` (B,) by iterated reweighting (the module docstring); returns diagnostics.

    ``target_cost`` is the mean J of the elites in the last round, ``flow_share`` the share of the
    first round's elites that came from the flow.
    """
    states, goals = targets.states[rows], targets.goals[rows]
    mean = targets.mean[rows].clone()
    std = targets.spread(rows, config.target_std)
    step = torch.where(targets.visits[rows] > 0, config.target_step, 1.0)[:, None]
    with torch.no_grad():
        from_flow = flow.sample(targets.contexts(rows), torch.randn((config.target_flow_samples, len(rows), flow.features),
                                                                    generator=generator))
    flow_share = 0.0
    elite_cost = torch.zeros(len(rows), dtype=torch.float64)
    for iteration in range(config.target_iterations):
        noise = torch.randn((config.target_samples, len(rows), flow.features), generator=generator)
        samples = mean + std * noise
        if iteration == 0:
            samples = torch.cat((from_flow, samples))
        costs = _sequence_costs(flow, samples, states, goals, rollout_cost)
        costs = torch.nan_to_num(costs, nan=float("inf"))
        elite = torch.topk(costs, config.target_elites, dim=0, largest=False).indices  # (E, B)
        chosen = torch.gather(samples, 0, elite[..., None].expand(-1, -1, flow.features))
        if iteration == 0:
            flow_share = float((elite < config.target_flow_samples).double().mean())
        mean = (1.0 - step) * mean + step * chosen.mean(0)
        std = torch.full_like(std, config.target_std)  # the spread of every later round and visit
        step = torch.full_like(step, config.target_step)
        elite_cost = torch.gather(costs, 0, elite).mean(0)
    targets.mean[rows] = mean
    targets.visits[rows] += 1
    finite = torch.isfinite(elite_cost)
    return {"target_cost": float(elite_cost[finite].mean()) if finite.any() else float("nan"), "flow_share": flow_share}


def target_likelihood_loss(flow: ControlFlow, targets: ContextTargets, rows: torch.Tensor, config: TrainingConfig,
                           generator: torch.Generator) -> torch.Tensor:
    """L(theta) of the module docstring for the contexts ``rows`` (scalar, differentiable in theta)."""
    contexts = targets.contexts(rows)
    embedding = flow.embedding(contexts)
    fitted_y = targets.mean[rows] + targets.spread(rows, config.target_std) * torch.randn(
        (config.flow_samples_per_context, len(rows), flow.features), generator=generator)
    prior_y = torch.randn((config.prior_samples_per_context, len(rows), flow.features), generator=generator)
    fitted = flow.flow.log_prob(fitted_y, embedding).mean()
    spread = flow.flow.log_prob(prior_y, embedding).mean() if config.prior_samples_per_context else torch.zeros(())
    return -((1.0 - config.prior_weight) * fitted + config.prior_weight * spread) / flow.features


def flow_evaluation(flow: ControlFlow, contexts: torch.Tensor, states: torch.Tensor, goals: torch.Tensor,
                    rollout_cost: FusedRolloutCost, samples: int, generator: torch.Generator) -> dict[str, float]:
    """The reported figures on held-out contexts (B, 152) with their states (B, 12) and goals (B, 3).

    ``flow_over_prior_cost_ratio``: mean J of ``samples`` flow samples over the mean J of as many
    samples of the prior N(0, I) in the same coordinates (only sequences finite under both
    count); ``entropy``: mean -log q of the flow's samples [nats]; ``flow_cost``, ``prior_cost``.
    """
    with torch.no_grad():
        noise = torch.randn((samples, len(contexts), flow.features), generator=generator)
        y, log_q = flow.sample_with_log_prob(contexts, noise)
        flow_costs = _sequence_costs(flow, y, states, goals, rollout_cost)
        prior_costs = _sequence_costs(flow, torch.randn(noise.shape, generator=generator), states, goals, rollout_cost)
    flow_mean = float(flow_costs[torch.isfinite(flow_costs)].mean())
    prior_mean = float(prior_costs[torch.isfinite(prior_costs)].mean())
    return {"flow_over_prior_cost_ratio": flow_mean / prior_mean, "entropy": float(-log_q.mean()),
            "flow_cost": flow_mean, "prior_cost": prior_mean}


def _encode(vae: SdfVae, sdf: TorchSdf, positions: torch.Tensor, batch: int = 4096) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([vae.embed(patch_features(sdf, positions[i:i + batch])) for i in range(0, len(positions), batch)])


def _flow_steps(
    flow: ControlFlow, optimizer: torch.optim.Optimizer, targets: ContextTargets, steps: int, config: TrainingConfig,
    rollout_cost: FusedRolloutCost, generator: torch.Generator, bar: Any, curve: dict[str, list[float]],
) -> None:
    for _ in range(steps):
        rows = torch.unique(_batches(len(targets), config.flow_contexts_per_batch, generator))
        diagnostics = refine_targets(flow, targets, rows, rollout_cost, config, generator)
        loss = target_likelihood_loss(flow, targets, rows, config, generator)
        optimizer.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
            torch.nn.utils.clip_grad_norm_(flow.parameters(), config.gradient_clip)
            optimizer.step()
        curve.setdefault("flow_loss", []).append(float(loss.detach()))
        curve.setdefault("flow_target_cost", []).append(diagnostics["target_cost"])
        curve.setdefault("flow_target_share_from_flow", []).append(diagnostics["flow_share"])
        bar.update(1)
        bar.set_postfix(loss=f"{float(loss):.3f}", target=f"{diagnostics['target_cost']:.0f}",
                        from_flow=f"{diagnostics['flow_share']:.2f}")


def _trainable_states(states: torch.Tensor, sdf: SignedDistanceField, radius: float) -> torch.Tensor:
    """Mask (N,) of flown states worth learning from: clear of rock, tilt below 0.8 rad, speed below 6 m/s."""
    clear = torch.as_tensor(sdf.query(states[:, 0:3].double().numpy()) > radius)
    level = states[:, 4:6].abs().max(dim=1).values < 0.8
    slow = torch.linalg.vector_norm(states[:, 6:9], dim=1) < 6.0
    return clear & level & slow


def fly_hop(
    controller: Any, start: np.ndarray, goal: np.ndarray, sdf: SignedDistanceField, quadrotor: QuadrotorParams,
    steps: int,
) -> tuple[np.ndarray, str, float]:
    """Fly one training episode from hover at ``start`` to ``goal`` [m; core NED] with ``controller``
    (the runner's interface) for up to ``steps`` control steps.

    Returns:
        The states (n, 12), the outcome (a flight ends at success or collision) and the mean share
        of each step's weight on the flow's own samples (NaN for a controller without a flow).
    """
    state = dynamics.hover_state(start)
    judge = TaskJudge(sdf, goal, quadrotor, EpisodeRules(time_limit_s=steps * quadrotor.dt))
    controller.reset(state, goal)
    visited = [state]
    outcome = Outcome.FLYING
    flow_weight = 0.0
    for index in range(steps):
        command = controller.command(index * quadrotor.dt, state)
        flow_weight += getattr(controller, "last_flow_weight", math.nan)
        state = dynamics.step(state, np.clip(command, quadrotor.u_min, quadrotor.u_max), quadrotor)
        visited.append(state)
        outcome = judge.judge(index + 1, state)
        if outcome != Outcome.FLYING:
            break
    return np.array(visited), outcome, flow_weight / (len(visited) - 1)


@dataclasses.dataclass
class _FlownRound:
    """What one round of training episodes gave: the trainable states and their goals, and figures."""

    states: list[torch.Tensor] = dataclasses.field(default_factory=list)
    goals: list[torch.Tensor] = dataclasses.field(default_factory=list)
    outcomes: dict[str, int] = dataclasses.field(default_factory=dict)
    succeeded: int = 0
    flow_weight: float = 0.0


def fly_hops_together(
    models: LearnedModels, torch_sdf: TorchSdf, quadrotor: QuadrotorParams, rollout_cost: FusedRolloutCost,
    params: FlowMppiParams, tasks: list[tuple[np.ndarray, np.ndarray]], steps: int, generator: torch.Generator,
    on_done: Callable[[], None] = lambda: None,
) -> list[tuple[np.ndarray, str, float]]:
    """Fly ``tasks`` (start, goal) [m; core NED] together with FlowMPPI on the models' flow, each by
    the rules of :func:`fly_hop` (from hover, until success, collision or ``steps``).

    :class:`FlowMppiBatch` steps every flight still flying in one encoding, flow and rollout call:
    at training's K = 128 a single flight's step is mostly per-call overhead. ``on_done()`` is
    called as each flight ends (a progress bar's update).

    Returns:
        Per task, as :func:`fly_hop`: the states (n, 12), the outcome and the mean share of each
        step's weight on the flow's own samples.
    """
    if not tasks:
        return []
    sdf = torch_sdf.field
    goals = np.array([goal for _, goal in tasks], dtype=np.float64)
    batch = FlowMppiBatch(models.control_flow, params, rollout_cost, goals, generator)
    rules = EpisodeRules(time_limit_s=steps * quadrotor.dt)
    judges = [TaskJudge(sdf, goal, quadrotor, rules) for goal in goals]
    states = np.array([dynamics.hover_state(start) for start, _ in tasks])
    visited = [[state.copy()] for state in states]
    outcomes = [Outcome.FLYING] * len(tasks)
    flow_weight = np.zeros(len(tasks))
    flying = np.arange(len(tasks))
    for index in range(steps):
        latents = _encode(models.vae, torch_sdf, torch.as_tensor(states[flying, 0:3], dtype=torch.float32))
        commands = batch.commands(flying, states[flying], latents)
        flow_weight[flying] += batch.last_flow_weights[flying]
        states[flying] = dynamics.step(states[flying], np.clip(commands, quadrotor.u_min, quadrotor.u_max), quadrotor)
        for row in flying:
            visited[row].append(states[row].copy())
            outcomes[row] = judges[row].judge(index + 1, states[row])
            if outcomes[row] != Outcome.FLYING:
                on_done()
        flying = np.array([row for row in flying if outcomes[row] == Outcome.FLYING], dtype=np.int64)
        if not len(flying):
            break
    return [(np.array(path), outcome, float(flow_weight[row] / (len(path) - 1)))
            for row, (path, outcome) in enumerate(zip(visited, outcomes, strict=True))]


def _fly_round(
    models: LearnedModels, torch_sdf: TorchSdf, sdf: SignedDistanceField, quadrotor: QuadrotorParams,
    rollout_cost: FusedRolloutCost, config: TrainingConfig, tasks: list[tuple[np.ndarray, np.ndarray]],
    generator: torch.Generator, bar: Any,
) -> _FlownRound:
    """Fly ``tasks`` (start, goal) together (:func:`fly_hops_together`) with FlowMPPI at
    ``collection_samples`` on the models' current flow; keep every ``context_stride``-th trainable
    state (:func:`_trainable_states`) with its goal."""
    params = FlowMppiParams(samples=config.collection_samples, temperature=config.temperature)
    flights = fly_hops_together(models, torch_sdf, quadrotor, rollout_cost, params, tasks, config.episode_steps,
                                generator, lambda: bar.update(1))
    flown = _FlownRound()
    for (_, goal), (path, outcome, flow_weight) in zip(tasks, flights, strict=True):
        flown.flow_weight += flow_weight
        flown.outcomes[outcome] = flown.outcomes.get(outcome, 0) + 1
        flown.succeeded += outcome == Outcome.SUCCEEDED
        kept = torch.as_tensor(path[:: config.context_stride], dtype=torch.float32)
        kept = kept[_trainable_states(kept, sdf, quadrotor.radius)]
        if len(kept):
            flown.states.append(kept)
            flown.goals.append(torch.as_tensor(goal, dtype=torch.float32).expand(len(kept), 3))
    bar.set_postfix(**flown.outcomes)
    return flown


@dataclasses.dataclass(frozen=True, eq=False)
class TrainingDraws:
    """What a training run draws from its numpy stream, in order: one stream, so a monitor-only run
    and ``fly_hops.py`` draw what training drew."""

    patch_positions: np.ndarray
    """The VAE's patch positions (N, 3) [m; core NED]."""
    goal_pool: np.ndarray
    """Every training goal (G, 3) [m; core NED]."""
    synthetic_states: np.ndarray
    """States (S, 12) of the synthetic contexts [core NED]."""
    synthetic_goals: np.ndarray
    """Their goals (S, 3) [m; core NED]."""
    hops: list[tuple[np.ndarray, np.ndarray]]
    """The training episodes' (start, goal) pairs [m; core NED], flown in rounds in this order."""
    rollout_cost: FusedRolloutCost
    """The trajectory cost, with the goal pool's detour fields."""


def training_draws(sdf: SignedDistanceField, quadrotor: QuadrotorParams, cost_params: CostParams,
                   config: TrainingConfig) -> TrainingDraws:
    """The draws of a training run with ``config`` on ``sdf`` (see :class:`TrainingDraws`)."""
    rng = np.random.default_rng([config.seed, 17])
    positions = sample_free_positions(sdf, config.vae_patches, rng, quadrotor.radius)
    goal_pool = sample_free_positions(sdf, config.goal_pool, rng, 2.0 * quadrotor.radius)
    rollout_cost = FusedRolloutCost(sdf, quadrotor, cost_params, detour_capacity=config.goal_pool)
    states, goals = synthetic_contexts(sdf, config.synthetic_contexts, rng, quadrotor.radius, goal_pool)
    detours = rollout_cost.detours or GoalDetourCache(sdf, quadrotor.radius, cost_params.geodesic_stride, config.goal_pool)
    hops = hop_tasks(sdf, goal_pool, detours, config.episodes, rng, quadrotor.radius, config.hop_min_m, config.hop_max_m)
    return TrainingDraws(positions, goal_pool, states, goals, hops, rollout_cost)


def monitor_contexts(
    models: LearnedModels, sdf: SignedDistanceField, quadrotor: QuadrotorParams, cost_params: CostParams,
    config: TrainingConfig, progress: ProgressFactory,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
    """In-distribution contexts for retraining a trained model's monitor alone: latents (N, L), states
    (N, 12), goals (N, 3) and the episodes' outcomes.

    Drawn as :func:`train_models` draws the control flow's: ``synthetic_contexts`` over the free
    space, then the trainable states of ``episodes`` hop episodes, flown in one round with the
    model's own flow (training flies them in rounds while the flow learns).
    """
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    torch_sdf = TorchSdf(sdf, torch.float32)
    draws = training_draws(sdf, quadrotor, cost_params, config)
    all_states = [torch.as_tensor(draws.synthetic_states, dtype=torch.float32)]
    all_goals = [torch.as_tensor(draws.synthetic_goals, dtype=torch.float32)]
    bar = progress(len(draws.hops), "episodes")
    flown = _fly_round(models, torch_sdf, sdf, quadrotor, draws.rollout_cost, config, draws.hops,
                       _torch_generator(config.seed, 100), bar)
    bar.close()
    states_t = torch.cat(all_states + flown.states)
    goals_t = torch.cat(all_goals + flown.goals)
    figures = {"episode_outcomes": flown.outcomes, "contexts_synthetic": int(config.synthetic_contexts),
               "contexts_from_episodes": int(sum(len(part) for part in flown.states))}
    return _encode(models.vae, torch_sdf, states_t[:, 0:3]), states_t, goals_t, figures


def train_models(
    world_name: str,
    sdf: SignedDistanceField,
    quadrotor: QuadrotorParams,
    cost_params: CostParams,
    config: TrainingConfig,
    progress: ProgressFactory,
    vae_params: VaeParams | None = None,
    flow_params: ControlFlowParams | None = None,
    prior_params: ContextPriorParams | None = None,
) -> TrainingResult:
    """Run the three phases on one world (see the module docstring); architectures default to Table II's."""
    vae_params = vae_params or VaeParams()
    flow_params = flow_params or ControlFlowParams()
    prior_params = prior_params or ContextPriorParams(features=vae_params.latent_size + STATE_GOAL_FEATURES)
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    started = time.perf_counter()
    torch_sdf = TorchSdf(sdf, torch.float32)
    timings: dict[str, float] = {}

    draws = training_draws(sdf, quadrotor, cost_params, config)
    rollout_cost = draws.rollout_cost
    positions = torch.as_tensor(draws.patch_positions, dtype=torch.float32)
    features = patch_features(torch_sdf, positions)
    split = int(round(len(features) * (1.0 - config.holdout_fraction)))
    vae, vae_curve, vae_metrics = train_vae(features[:split], features[split:], vae_params, config, progress)
    timings["vae_s"] = time.perf_counter() - started

    generator = _torch_generator(config.seed, 4)
    torch.manual_seed(int(torch.randint(2**31 - 1, (1,), generator=generator)))
    flow = ControlFlow(flow_params, quadrotor.u_min, quadrotor.u_max, quadrotor.hover_command)
    optimizer = torch.optim.Adam(flow.parameters(), lr=config.flow_learning_rate)
    targets = ContextTargets(flow.features, vae_params.latent_size)
    states_t = torch.as_tensor(draws.synthetic_states, dtype=torch.float32)
    targets.add(_encode(vae, torch_sdf, states_t[:, 0:3]), states_t, torch.as_tensor(draws.synthetic_goals, dtype=torch.float32))
    holdout_rng = np.random.default_rng([config.seed, 29])
    holdout_states, holdout_goals = synthetic_contexts(sdf, config.holdout_contexts, holdout_rng, quadrotor.radius,
                                                      draws.goal_pool)
    holdout_states_t = torch.as_tensor(holdout_states, dtype=torch.float32)
    holdout_goals_t = torch.as_tensor(holdout_goals, dtype=torch.float32)
    holdout_contexts = context_vector(_encode(vae, torch_sdf, holdout_states_t[:, 0:3]), holdout_states_t, holdout_goals_t)

    def evaluate() -> dict[str, float]:
        flow.eval()
        figures = flow_evaluation(flow, holdout_contexts, holdout_states_t, holdout_goals_t, rollout_cost,
                                  config.evaluation_samples, _torch_generator(config.seed, 30))
        flow.train()
        return figures

    before = evaluate()
    LOG.info("control flow before training: %s", before)
    # The monitor is trained last, on the contexts the flow was trained on; FlowMPPI needs only the VAE and flow.
    models = LearnedModels(vae=vae, control_flow=flow, ood_prior=ContextPrior(prior_params), normalization=None, manifest={})
    flow_curve: dict[str, list[float]] = {}
    total_flow_steps = config.flow_pretrain_steps + config.rounds * config.flow_steps_per_round
    flow_bar = progress(total_flow_steps, "control flow")
    _flow_steps(flow, optimizer, targets, config.flow_pretrain_steps, config, rollout_cost, generator, flow_bar, flow_curve)

    tasks = draws.hops
    episode_bar = progress(config.episodes, "episodes")
    outcomes: dict[str, int] = {}
    round_success: list[float] = []
    round_flow_weight: list[float] = []
    flown_contexts = 0
    per_round = math.ceil(config.episodes / config.rounds) if config.episodes else 0
    for round_index in range(config.rounds):
        chosen = tasks[round_index * per_round:(round_index + 1) * per_round]
        flow.eval()
        flown = _fly_round(models, torch_sdf, sdf, quadrotor, rollout_cost, config, chosen,
                           _torch_generator(config.seed, 100 + round_index), episode_bar)
        for states_kept, goals_kept in zip(flown.states, flown.goals, strict=True):
            targets.add(_encode(vae, torch_sdf, states_kept[:, 0:3]), states_kept, goals_kept)
            flown_contexts += len(states_kept)
        for outcome, count in flown.outcomes.items():
            outcomes[outcome] = outcomes.get(outcome, 0) + count
        if chosen:
            round_success.append(round(flown.succeeded / len(chosen), 4))
            round_flow_weight.append(round(flown.flow_weight / len(chosen), 4))
            LOG.info("round %d: success %.2f, flow weight %.2f", round_index, round_success[-1], round_flow_weight[-1])
        flow.train()
        _flow_steps(flow, optimizer, targets, config.flow_steps_per_round, config, rollout_cost, generator, flow_bar, flow_curve)
    episode_bar.close()
    flow_bar.close()
    after = evaluate()
    LOG.info("control flow after training: %s", after)
    flow.eval()
    timings["flow_s"] = time.perf_counter() - started - timings["vae_s"]

    prior, normalization, prior_curve, prior_metrics = train_monitor(targets.latents, targets.states, targets.goals,
                                                                     prior_params, config, progress)
    models.ood_prior, models.normalization = prior, normalization
    timings["monitor_s"] = time.perf_counter() - started - timings["vae_s"] - timings["flow_s"]
    for module in (vae, flow, prior):
        module.requires_grad_(False)

    metrics = {
        **vae_metrics,
        **prior_metrics,
        "flow_over_prior_cost_ratio": round(after["flow_over_prior_cost_ratio"], 4),
        "flow_over_prior_cost_ratio_before": round(before["flow_over_prior_cost_ratio"], 4),
        "flow_entropy_before": round(before["entropy"], 2),
        "flow_entropy_after": round(after["entropy"], 2),
        "flow_holdout_cost": round(after["flow_cost"], 1),
        "prior_holdout_cost": round(after["prior_cost"], 1),
        "flow_final_loss": float(np.nanmean(flow_curve["flow_loss"][-50:])),
        "flow_final_target_cost": float(np.nanmean(flow_curve["flow_target_cost"][-50:])),
        "episode_outcomes": outcomes,
        "episode_success_rate_per_round": round_success,
        "episode_flow_weight_per_round": round_flow_weight,
        "contexts_synthetic": int(config.synthetic_contexts),
        "contexts_from_episodes": int(flown_contexts),
        "timings_s": {key: round(value, 1) for key, value in timings.items()},
        "training_s": round(time.perf_counter() - started, 1),
    }
    history = {"vae_loss": vae_curve, "monitor_nll_per_dim": prior_curve, **flow_curve}
    return TrainingResult(models=models, architecture=architecture_of(vae_params, flow_params, prior_params),
                          history=history, metrics=metrics, context_states=targets.states, context_goals=targets.goals)
