"""The runtime OOD monitor: how far the local map is from what the learned controller saw.

Score (Table II: "normalized OOD threshold (log space) 3.12"). The prior p(z) is a flow over
the VAE encodings z = mu(x) of in-distribution patches. The negative log-likelihood
NLL(z) = -log p(z) is already a log-space quantity [nats]; we normalise it by the mean and
standard deviation of the NLL of *held-out* in-distribution encodings:

    score(x) = (NLL(mu(x)) - mean_InD NLL) / std_InD NLL.

So a score is "standard deviations of in-distribution surprise": 0 is a typical
in-distribution patch, and the paper's threshold 3.12 means 3.12 standard deviations more
surprising than typical (the 99.9th percentile were the in-distribution NLL Gaussian; the
measured false-alarm rate is reported by ``scripts/ood_report.py``). Scores are computed in
float32; a non-finite score is treated as out of distribution by the supervisor.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.learning.models import LearnedModels, OodNormalization
from underground_ros.core.learning.patches import patch_features
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.sdf_torch import TorchSdf

__all__ = ["OodMonitor", "normalized_scores", "auroc"]


def normalized_scores(nll: torch.Tensor, normalization: OodNormalization) -> torch.Tensor:
    """OOD scores (...) of negative log-likelihoods (...) [nats]."""
    return (nll - normalization.nll_mean) / normalization.nll_std


class OodMonitor:
    """Scores vehicle positions in one map with one trained model.

    Args:
        models: the loaded model directory.
        sdf: the map (numpy field or a float32 :class:`TorchSdf`).
        threshold: override of the manifest's threshold (default: the manifest's, 3.12).
    """

    def __init__(self, models: LearnedModels, sdf: SignedDistanceField | TorchSdf, threshold: float | None = None):
        self.models = models
        self.sdf = TorchSdf.of(sdf, torch.float32)
        self.threshold = float(models.normalization.threshold if threshold is None else threshold)

    def encode(self, positions: torch.Tensor) -> torch.Tensor:
        """VAE encodings (B, 128) of the patches at positions (B, 3) [m; core NED]."""
        return self.models.vae.embed(patch_features(self.sdf, positions))

    def scores_of_latents(self, latents: torch.Tensor) -> torch.Tensor:
        """OOD scores (B,) of encodings (B, 128)."""
        return normalized_scores(-self.models.ood_prior.log_prob(latents), self.models.normalization)

    def scores(self, positions: ArrayLike, batch_size: int = 4096) -> NDArray[np.float64]:
        """OOD scores (B,) of positions (B, 3) [m; core NED]."""
        points = torch.as_tensor(np.asarray(positions, dtype=np.float64).reshape(-1, 3), dtype=torch.float32)
        out = []
        with torch.inference_mode():
            for start in range(0, len(points), batch_size):
                out.append(self.scores_of_latents(self.encode(points[start:start + batch_size])))
        return torch.cat(out).double().numpy() if out else np.zeros(0)

    def score_of_latent(self, latent: torch.Tensor) -> float:
        """OOD score of one encoding (128,) (as :meth:`encode` gives it)."""
        with torch.inference_mode():
            return float(self.scores_of_latents(latent.reshape(1, -1))[0])

    def score(self, position: ArrayLike) -> float:
        """OOD score of one position (3,) [m; core NED]."""
        return float(self.scores(np.asarray(position, dtype=np.float64).reshape(1, 3))[0])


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
