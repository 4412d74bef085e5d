"""A trained model directory: the VAE, the control flow, the OOD prior, and their manifest.

Layout of ``models/NAME/``::

    vae.pt           state dict of :class:`SdfVae`
    control_flow.pt  state dict of :class:`ControlFlow`
    ood_prior.pt     state dict of :class:`LatentPrior`
    manifest.json    format version, architecture, OOD normalisation constants, training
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
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from underground_ros.core.errors import InputError
from underground_ros.core.learning.flows import ControlFlow, ControlFlowParams, LatentPrior, LatentPriorParams
from underground_ros.core.learning.vae import SdfVae, VaeParams
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.paths import MODELS_DIR

__all__ = [
    "FORMAT_VERSION",
    "WEIGHT_FILES",
    "ModelError",
    "OodNormalization",
    "LearnedModels",
    "save_models",
    "load_models",
    "default_model_dir",
    "IN_DISTRIBUTION_PARTNER",
]

FORMAT_VERSION = 1
WEIGHT_FILES = {"vae": "vae.pt", "control_flow": "control_flow.pt", "ood_prior": "ood_prior.pt"}
MANIFEST = "manifest.json"
IN_DISTRIBUTION_PARTNER = {"block": "block", "pillars": "block", "tunnels": "tunnels", "chamber": "tunnels"}
"""The shipped model each named world uses by default (Table I's train/test pairs)."""


class ModelError(InputError):
    """A model directory that is missing, corrupt, mismatched or tampered with."""


@dataclasses.dataclass(frozen=True)
class OodNormalization:
    """Constants that turn the prior's negative log-likelihood into the OOD score.

    score = (NLL(z) - nll_mean) / nll_std, with NLL = -log p(z) [nats] and the mean and
    standard deviation measured on held-out in-distribution encodings
    (:mod:`underground_ros.core.learning.ood`).
    """

    nll_mean: float
    """Mean NLL of held-out in-distribution encodings [nats]."""
    nll_std: float
    """Their standard deviation [nats]."""
    threshold: float = 3.12
    """Scores above this are out of distribution (Table II)."""

    def __post_init__(self) -> None:
        if not (self.nll_std > 0 and all(map(_finite, (self.nll_mean, self.nll_std, self.threshold)))):
            raise ValueError("OOD normalisation needs a finite mean and a positive, finite standard deviation")


def _finite(value: float) -> bool:
    return value == value and abs(value) != float("inf")


@dataclasses.dataclass(eq=False)
class LearnedModels:
    """The three networks of one training run, in eval mode, float32, on the CPU."""

    vae: SdfVae
    control_flow: ControlFlow
    ood_prior: LatentPrior
    normalization: OodNormalization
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
    prior = LatentPrior(_dataclass_from(LatentPriorParams, architecture["ood_prior"]))
    return {"vae": vae, "control_flow": flow, "ood_prior": prior}


def architecture_of(vae: VaeParams, flow: ControlFlowParams, prior: LatentPriorParams) -> dict[str, Any]:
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


def load_models(directory: Path, quadrotor: QuadrotorParams | None = None) -> LearnedModels:
    """Load and verify a model directory (see the module docstring).

    Args:
        directory: the model directory.
        quadrotor: if given, must equal the vehicle the model was trained for.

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
        raise ModelError(f"{manifest_path}: unsupported format (expected format_version {FORMAT_VERSION})")
    try:
        hashes = manifest["sha256"]
        trained_for = QuadrotorParams(**manifest["quadrotor"])
        normalization = OodNormalization(**manifest["ood_normalization"])
        modules = build_modules(manifest["architecture"], trained_for)
    except (KeyError, TypeError, ValueError) as error:
        raise ModelError(f"{manifest_path}: incomplete or invalid manifest ({error})") from None
    if quadrotor is not None and quadrotor != trained_for:
        raise ModelError(f"{directory} was trained for different vehicle parameters than the ones in use")
    for name, filename in WEIGHT_FILES.items():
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
