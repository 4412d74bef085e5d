"""The runtime OOD monitor: how far the vehicle's situation is from what the learned controller saw.

The paper's monitor "considers the environment, current state, and goal state". Ours scores the
monitor features c of :func:`~underground_ros.core.learning.flows.monitor_features`: the VAE
encoding mu(x) of the local SDF patch, the vehicle's attitude, velocity and body rates, and the
goal's offset from it, each scaled as in FlowMPPI's context. The prior p(c) = p(z) p(m | z) (z
the encoding, m the rest) is a pair of flows trained on the contexts the control flow was
trained on. Each NLL [nats] becomes a score by a quantile normalisation,

    s_env = Phi^-1(F_env(-log p(z))),   s_motion = Phi^-1(F_motion(-log p(m | z))),
    score = Phi^-1(F_max(max(s_env, s_motion))),

each F the distribution on held-out in-distribution contexts
(:class:`~underground_ros.core.learning.models.OodNormalization`). The parts are kept apart
because in the joint NLL the 128 latent dimensions' spread drowns the state's few: a vehicle at
twice its trained speed in a familiar place would go unflagged. The score has one meaning for
every model (Table II's "normalized OOD threshold (log space) 3.12" is a held-out
false-alarm rate of 1 - Phi(3.12) = 0.09%), where a z-score would mean something else for each
model's NLL spread. The held-out false-alarm rate at the threshold is measured on a split not
used for the quantiles and stored in the manifest. A non-finite score is treated as out of
distribution by the supervisor.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.learning.flows import monitor_features
from underground_ros.core.learning.models import LearnedModels
from underground_ros.core.learning.patches import patch_features
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.sdf_torch import TorchSdf

__all__ = ["OodMonitor", "auroc"]


class OodMonitor:
    """Scores the vehicle's situation (map patch, state, goal) in one map with one trained model.

    Args:
        models: the loaded model directory.
        sdf: the map (numpy field or a float32 :class:`TorchSdf`).
        threshold: override of the manifest's threshold (default: the manifest's, 3.12).
    """

    def __init__(self, models: LearnedModels, sdf: SignedDistanceField | TorchSdf, threshold: float | None = None):
        if models.normalization is None:
            raise ValueError("these models have no trained OOD monitor")
        self.models = models
        self.normalization = models.normalization
        self.sdf = TorchSdf.of(sdf, torch.float32)
        self.threshold = float(self.normalization.threshold if threshold is None else threshold)

    def encode(self, positions: torch.Tensor) -> torch.Tensor:
        """VAE encodings (B, L) of the patches at positions (B, 3) [m; core NED]."""
        return self.models.vae.embed(patch_features(self.sdf, positions))

    def nll_of_latents(self, latents: torch.Tensor, states: ArrayLike, goals: ArrayLike
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """-log p(z) and -log p(m | z) (B,) [nats] of encodings (B, L) with states (B, 12) and goals (B, 3) [core NED]."""
        states_t = torch.as_tensor(np.asarray(states, dtype=np.float64).reshape(-1, 12), dtype=torch.float32)
        goals_t = torch.as_tensor(np.asarray(goals, dtype=np.float64).reshape(-1, 3), dtype=torch.float32)
        with torch.inference_mode():
            features = monitor_features(latents.reshape(len(states_t), -1), states_t, goals_t)
            environment, motion = self.models.ood_prior.log_probs(features)
            return (-environment).double().numpy(), (-motion).double().numpy()

    def scores_of_latents(self, latents: torch.Tensor, states: ArrayLike, goals: ArrayLike) -> NDArray[np.float64]:
        """OOD scores (B,) of encodings (B, L) with states (B, 12) and goals (B, 3) [core NED]."""
        return self.normalization.scores(*self.nll_of_latents(latents, states, goals))

    def scores(self, states: ArrayLike, goals: ArrayLike, batch_size: int = 4096) -> NDArray[np.float64]:
        """OOD scores (B,) of vehicle states (B, 12) flying to goals (B, 3) [core NED]."""
        states = np.asarray(states, dtype=np.float64).reshape(-1, 12)
        goals = np.broadcast_to(np.asarray(goals, dtype=np.float64).reshape(-1, 3), (len(states), 3)).copy()
        out = []
        for start in range(0, len(states), batch_size):
            chunk = slice(start, start + batch_size)
            with torch.inference_mode():
                latents = self.encode(torch.as_tensor(states[chunk, 0:3], dtype=torch.float32))
            out.append(self.scores_of_latents(latents, states[chunk], goals[chunk]))
        return np.concatenate(out) if out else np.zeros(0)

    def score_of_latent(self, latent: torch.Tensor, state: ArrayLike, goal: ArrayLike) -> float:
        """OOD score of one encoding (L,) (as :meth:`encode` gives it) with a state (12,) and goal (3,)."""
        return float(self.scores_of_latents(latent.reshape(1, -1), state, goal)[0])

    def score(self, state: ArrayLike, goal: ArrayLike) -> float:
        """OOD score of one vehicle state (12,) flying to a goal (3,) [core NED]."""
        return float(self.scores(state, goal)[0])


def auroc(negatives: ArrayLike, positives: ArrayLike) -> float:
    """Area under the ROC curve of scores: P(positive > negative) + P(tie) / 2 (Mann-Whitney U).

    Args:
        negatives: scores (N,) of in-distribution samples.
        positives: scores (M,) of out-of-distribution samples.

    Non-finite scores rank as +inf (most out of distribution).
    """
    from scipy.stats import rankdata

    negatives = np.nan_to_num(np.asarray(negatives, dtype=np.float64).ravel(), nan=np.inf)
    positives = np.nan_to_num(np.asarray(positives, dtype=np.float64).ravel(), nan=np.inf)
    if negatives.size == 0 or positives.size == 0:
        raise ValueError("AUROC needs at least one score of each class")
    ranks = rankdata(np.concatenate((negatives, positives)))
    positive_rank_sum = ranks[negatives.size:].sum()
    u = positive_rank_sum - positives.size * (positives.size + 1) / 2.0
    return float(u / (negatives.size * positives.size))
