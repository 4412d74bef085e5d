"""A trained model directory: the VAE, the control flow, the OOD prior, and their manifest.

Layout of ``models/NAME/``::

    vae.pt           state dict of :class:`SdfVae`
    control_flow.pt  state dict of :class:`ControlFlow`
    ood_prior.pt     state dict of :class:`ContextPrior` (the OOD monitor)
    manifest.json    format version, architecture, OOD normalisation quantiles, training
                     config, data, seed, metrics, and the SHA-256 of each weights file

Loading checks everything before anything is used: the manifest parses and has the expected
format, every file exists and matches its hash (so a corrupt or tampered file is refused),
weights are read with ``torch.load(..., weights_only=True)`` (no pickled code runs), and each
state dict must match its architecture exactly (``strict=True``). Any failure raises
:class:`ModelError` with one line that says which file and why; nothing is half-loaded.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from statistics import NormalDist
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn

from underground_ros.core.errors import InputError
from underground_ros.core.learning.flows import (
    STATE_GOAL_FEATURES,
    ContextPrior,
    ContextPriorParams,
    ControlFlow,
    ControlFlowParams,
)
from underground_ros.core.learning.vae import SdfVae, VaeParams
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.paths import MODELS_DIR

__all__ = [
    "FORMAT_VERSION",
    "WEIGHT_FILES",
    "ModelError",
    "OodNormalization",
    "QuantileScale",
    "LearnedModels",
    "save_models",
    "load_models",
    "default_model_dir",
    "IN_DISTRIBUTION_PARTNER",
]

FORMAT_VERSION = 3
"""3: the contexts' attitude is canonical, yaw wrapped (2: raw Euler angles; 2 and 1: the monitor
a prior over latent, state and goal with quantile normalisation; 1: latent only, z-score)."""
WEIGHT_FILES = {"vae": "vae.pt", "control_flow": "control_flow.pt", "ood_prior": "ood_prior.pt"}
MANIFEST = "manifest.json"
IN_DISTRIBUTION_PARTNER = {"block": "block", "pillars": "block", "tunnels": "tunnels", "chamber": "tunnels"}
"""The shipped model each named world uses by default (Table I's train/test pairs)."""


class ModelError(InputError):
    """A model directory that is missing, corrupt, mismatched or tampered with."""


@dataclasses.dataclass(frozen=True)
class QuantileScale:
    """A monotone map from a surprise value to a standard-normal score, fitted on held-out values.

    score = Phi^-1(F(value)), F the values' distribution on held-out in-distribution contexts
    (piecewise linear between the stored quantiles), Phi^-1 the standard normal quantile
    function. A share 1 - Phi(s) of in-distribution contexts scores above s. Beyond the last
    stored quantile q_M (level p_M) the upper tail is exponential,
    P(value > v) = (1 - p_M) exp(-(v - q_M) / beta), with beta the held-out values' mean excess
    over their 0.9 quantile (a peaks-over-threshold fit), so the score keeps its meaning past
    the table, where a few held-out values decide, and keeps growing with the value. The
    exponential tail is heavier than a Gaussian's: for light-tailed values it errs towards fewer
    false alarms than stated, for heavy-tailed NLLs (an overfitted prior's) it holds the rate
    where a linear extrapolation of the score gave ten times too many. Below the
    first stored quantile the score continues linearly (unusually low surprise is no alarm).
    """

    levels: tuple[float, ...]
    """Probabilities (M,) of the stored quantiles, increasing in (0, 1)."""
    quantiles: tuple[float, ...]
    """The held-out values at ``levels`` (M,), increasing."""
    upper_tail_scale: float
    """beta: the exponential upper tail's scale, in the values' unit (> 0)."""

    def __post_init__(self) -> None:
        levels = np.asarray(self.levels, dtype=np.float64)
        quantiles = np.asarray(self.quantiles, dtype=np.float64)
        if (levels.ndim != 1 or len(levels) < 3 or levels.shape != quantiles.shape or not np.all(np.isfinite(quantiles))
                or np.any(np.diff(levels) <= 0) or np.any(np.diff(quantiles) <= 0) or levels[0] <= 0.0 or levels[-1] >= 1.0
                or not (_finite(self.upper_tail_scale) and self.upper_tail_scale > 0)):
            raise ValueError("an OOD quantile scale needs at least 3 increasing levels in (0, 1) with increasing, finite "
                             "quantiles and a positive tail scale")
        object.__setattr__(self, "levels", tuple(float(v) for v in levels))
        object.__setattr__(self, "quantiles", tuple(float(v) for v in quantiles))
        object.__setattr__(self, "upper_tail_scale", float(self.upper_tail_scale))
        # Derived once (not fields): scores run every control step.
        z = np.array([_NORMAL.inv_cdf(level) for level in self.levels])
        tail = min(4, len(z) - 1)
        object.__setattr__(self, "_z", z)
        object.__setattr__(self, "_lower_slope", (z[tail] - z[0]) / (quantiles[tail] - quantiles[0]))
        object.__setattr__(self, "_log_top_exceedance", math.log(1.0 - self.levels[-1]))

    @classmethod
    def fit(cls, values: ArrayLike, tail_count: int = 5) -> QuantileScale:
        """The scale of held-out in-distribution values (N,).

        Quantiles are stored every 0.25 in score out to the level that leaves ``tail_count``
        samples beyond it on each side (|score| <= 4).
        """
        values = np.sort(np.asarray(values, dtype=np.float64).ravel())
        values = values[np.isfinite(values)]
        if len(values) < 4 * tail_count:
            raise ValueError(f"an OOD quantile scale needs at least {4 * tail_count} finite held-out values, got {len(values)}")
        outer = min(4.0, _NORMAL.inv_cdf(1.0 - tail_count / len(values)))
        scores = np.unique(np.concatenate((np.arange(-outer, outer, 0.25), [outer])))
        levels = np.array([_NORMAL.cdf(float(z)) for z in scores])
        quantiles = np.quantile(values, levels)
        # Ties would make F a step; keep the quantiles strictly increasing.
        spacing = 1e-9 * (1.0 + np.abs(quantiles))
        for index in range(1, len(quantiles)):
            quantiles[index] = max(quantiles[index], quantiles[index - 1] + spacing[index])
        top = np.quantile(values, 0.9)
        excess = values[values > top] - top
        tail_scale = float(excess.mean()) if excess.size and excess.mean() > 0 else float(spacing[-1])
        return cls(tuple(levels), tuple(quantiles), tail_scale)

    def scores(self, values: ArrayLike) -> NDArray[np.float64]:
        """Scores (...) of values (...); NaN stays NaN."""
        from scipy.special import ndtri_exp

        values = np.asarray(values, dtype=np.float64)
        quantiles, z = np.asarray(self.quantiles), self._z
        inside = np.interp(values, quantiles, z)
        # log P(value > v) in the exponential tail, then Phi^-1(1 - P) = -Phi^-1(P), accurate for tiny P.
        log_exceedance = self._log_top_exceedance - np.maximum(values - quantiles[-1], 0.0) / self.upper_tail_scale
        above = -ndtri_exp(log_exceedance)
        below = z[0] + (values - quantiles[0]) * self._lower_slope
        return np.where(values > quantiles[-1], above, np.where(values < quantiles[0], below, inside))


@dataclasses.dataclass(frozen=True)
class OodNormalization:
    """Turns the prior's two negative log-likelihoods into the OOD score, with one meaning for every model.

    The environment's NLL -log p(z) and the motion's -log p(m | z) [nats] are each mapped to a
    standard-normal score by their :class:`QuantileScale`; the larger of the two is mapped once
    more by ``combined``, fitted on the same held-out contexts. So a share 1 - Phi(s) of
    in-distribution contexts scores above s whatever the model (Table II's 3.12: a false-alarm
    rate of 0.09%, 2.33: 1%), and a context is flagged when its place or its state and goal is
    unusual, whichever it is.
    """

    environment: QuantileScale
    """The scale of -log p(z)."""
    motion: QuantileScale
    """The scale of -log p(m | z)."""
    combined: QuantileScale
    """The scale of max(environment score, motion score)."""
    threshold: float = 3.12
    """Scores above this are out of distribution (Table II)."""

    def __post_init__(self) -> None:
        for name in ("environment", "motion", "combined"):
            value = getattr(self, name)
            if isinstance(value, dict):  # as a manifest stores it
                object.__setattr__(self, name, QuantileScale(**value))
        if not _finite(self.threshold):
            raise ValueError("the OOD threshold must be finite")

    @classmethod
    def fit(cls, environment_nll: ArrayLike, motion_nll: ArrayLike, threshold: float = 3.12) -> OodNormalization:
        """The normalisation of held-out in-distribution NLLs (N,) and (N,) [nats]."""
        environment = QuantileScale.fit(environment_nll)
        motion = QuantileScale.fit(motion_nll)
        combined = QuantileScale.fit(np.maximum(environment.scores(environment_nll), motion.scores(motion_nll)))
        return cls(environment, motion, combined, threshold)

    def part_scores(self, environment_nll: ArrayLike, motion_nll: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The environment's and the motion's own scores (...) of their NLLs (...)."""
        return self.environment.scores(environment_nll), self.motion.scores(motion_nll)

    def scores(self, environment_nll: ArrayLike, motion_nll: ArrayLike) -> NDArray[np.float64]:
        """OOD scores (...) of the two NLLs (...) [nats]; NaN stays NaN."""
        return self.combined.scores(np.maximum(*self.part_scores(environment_nll, motion_nll)))

    @staticmethod
    def threshold_for(false_alarm_rate: float) -> float:
        """The score exceeded by ``false_alarm_rate`` of in-distribution contexts (0 < rate < 1)."""
        if not 0.0 < false_alarm_rate < 1.0:
            raise ValueError(f"a false-alarm rate lies in (0, 1), got {false_alarm_rate}")
        return _NORMAL.inv_cdf(1.0 - false_alarm_rate)


_NORMAL = NormalDist()


def _finite(value: float) -> bool:
    return value == value and abs(value) != float("inf")


@dataclasses.dataclass(eq=False)
class LearnedModels:
    """The three networks of one training run, in eval mode, float32, on the CPU."""

    vae: SdfVae
    control_flow: ControlFlow
    ood_prior: ContextPrior
    normalization: OodNormalization | None
    """The monitor's score normalisation (None only while training, before the monitor is fitted)."""
    manifest: dict[str, Any]
    directory: Path | None = None

    def modules(self) -> dict[str, nn.Module]:
        return {"vae": self.vae, "control_flow": self.control_flow, "ood_prior": self.ood_prior}


def build_modules(architecture: dict[str, Any], quadrotor: QuadrotorParams) -> dict[str, nn.Module]:
    """Fresh (untrained) networks of the manifest's ``architecture`` section."""
    vae = SdfVae(_dataclass_from(VaeParams, architecture["vae"]))
    flow = ControlFlow(
        _dataclass_from(ControlFlowParams, architecture["control_flow"]),
        u_min=quadrotor.u_min, u_max=quadrotor.u_max, u_hover=quadrotor.hover_command,
    )
    prior_params = _dataclass_from(ContextPriorParams, architecture["ood_prior"])
    if prior_params.features != vae.params.latent_size + STATE_GOAL_FEATURES:
        raise ValueError(f"the OOD prior's {prior_params.features} features are not the latent's "
                         f"{vae.params.latent_size} + {STATE_GOAL_FEATURES}")
    prior = ContextPrior(prior_params)
    return {"vae": vae, "control_flow": flow, "ood_prior": prior}


def architecture_of(vae: VaeParams, flow: ControlFlowParams, prior: ContextPriorParams) -> dict[str, Any]:
    """The manifest's ``architecture`` section."""
    return {"vae": dataclasses.asdict(vae), "control_flow": dataclasses.asdict(flow), "ood_prior": dataclasses.asdict(prior)}


def _dataclass_from(cls: type, values: dict[str, Any]):
    fields = {field.name: field for field in dataclasses.fields(cls)}
    unknown = set(values) - set(fields)
    if unknown:
        raise KeyError(f"unknown {cls.__name__} fields {sorted(unknown)}")
    converted = {key: tuple(value) if isinstance(value, list) else value for key, value in values.items()}
    return cls(**converted)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _atomic_write_bytes(path: Path, write) -> None:
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def save_models(
    directory: Path,
    modules: dict[str, nn.Module],
    architecture: dict[str, Any],
    normalization: OodNormalization,
    quadrotor: QuadrotorParams,
    extra: dict[str, Any],
) -> dict[str, Any]:
    """Write the weights and the manifest (weights first, manifest last, each atomically).

    Args:
        directory: created if needed.
        modules: ``vae``, ``control_flow``, ``ood_prior``.
        architecture: from :func:`architecture_of`.
        normalization: the OOD score's constants.
        quadrotor: the vehicle the flow was trained for (its bounds and hover command).
        extra: training config, data, seed, metrics (JSON-serialisable).

    Returns:
        The manifest written.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    hashes = {}
    for name, filename in WEIGHT_FILES.items():
        state = {key: value.detach().cpu().contiguous() for key, value in modules[name].state_dict().items()}
        _atomic_write_bytes(directory / filename, lambda stream, state=state: torch.save(state, stream))
        hashes[filename] = _sha256(directory / filename)
    manifest = {
        "format_version": FORMAT_VERSION,
        "architecture": architecture,
        "quadrotor": dataclasses.asdict(quadrotor),
        "ood_normalization": dataclasses.asdict(normalization),
        **extra,
        "sha256": hashes,
    }
    text = json.dumps(manifest, indent=2, sort_keys=False) + "\n"
    _atomic_write_bytes(directory / MANIFEST, lambda stream: stream.write(text.encode()))
    return manifest


def load_models(directory: Path, quadrotor: QuadrotorParams | None = None, without_monitor: bool = False) -> LearnedModels:
    """Load and verify a model directory (see the module docstring).

    Args:
        directory: the model directory.
        quadrotor: if given, must equal the vehicle the model was trained for.
        without_monitor: load only the VAE and the control flow, for retraining the monitor
            (``train.py --monitor-only``), with an untrained :class:`ContextPrior` and no
            normalisation.

    Raises:
        ModelError: one line naming the file and the problem.
    """
    directory = Path(directory)
    manifest_path = directory / MANIFEST
    if not directory.is_dir():
        raise ModelError(f"model directory {directory} does not exist")
    if not manifest_path.is_file():
        raise ModelError(f"{manifest_path} is missing: not a trained model directory")
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ModelError(f"{manifest_path} is not valid JSON ({error.__class__.__name__})") from None
    if not isinstance(manifest, dict) or manifest.get("format_version") != FORMAT_VERSION:
        found = manifest.get("format_version") if isinstance(manifest, dict) else None
        hint = " (its networks saw raw Euler angles in their contexts: retrain it with train.py)" if found in (1, 2) else ""
        raise ModelError(f"{manifest_path}: unsupported format {found} (expected format_version {FORMAT_VERSION}){hint}")
    try:
        hashes = manifest["sha256"]
        trained_for = QuadrotorParams(**manifest["quadrotor"])
        architecture = dict(manifest["architecture"])
        normalization = None if without_monitor else OodNormalization(**manifest["ood_normalization"])
        modules = build_modules(architecture, trained_for)
    except (KeyError, TypeError, ValueError) as error:
        raise ModelError(f"{manifest_path}: incomplete or invalid manifest ({error})") from None
    if quadrotor is not None and quadrotor != trained_for:
        raise ModelError(f"{directory} was trained for different vehicle parameters than the ones in use")
    for name, filename in WEIGHT_FILES.items():
        if without_monitor and name == "ood_prior":
            continue
        path = directory / filename
        if not path.is_file():
            raise ModelError(f"{path} is missing")
        if hashes.get(filename) != _sha256(path):
            raise ModelError(f"{path} does not match the SHA-256 in its manifest (corrupt or modified)")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            modules[name].load_state_dict(state, strict=True)
        except Exception as error:  # noqa: BLE001 - any failure to read weights is a bad file
            first_line = str(error).strip().splitlines()[0] if str(error).strip() else error.__class__.__name__
            raise ModelError(f"{path} cannot be loaded: {first_line}") from None
    for module in modules.values():
        module.eval()
        module.requires_grad_(False)
    return LearnedModels(
        vae=modules["vae"], control_flow=modules["control_flow"], ood_prior=modules["ood_prior"],
        normalization=normalization, manifest=manifest, directory=directory,
    )


def default_model_dir(world_name: str) -> Path:
    """The shipped model for a named world (its in-distribution partner's).

    Raises:
        ModelError: the world has no default (a scan): pass a model directory explicitly.
    """
    partner = IN_DISTRIBUTION_PARTNER.get(world_name)
    if partner is None:
        raise ModelError(f"no shipped model for world '{world_name}': pass a model directory (--model DIR)")
    return MODELS_DIR / partner
