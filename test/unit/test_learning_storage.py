"""Model directories: round trip, and refusal of missing, corrupt, mismatched or tampered files."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest
import torch

from underground_ros.core.learning.flows import ContextPriorParams, ControlFlowParams
from underground_ros.core.learning.models import (
    ModelError,
    OodNormalization,
    architecture_of,
    build_modules,
    default_model_dir,
    load_models,
    save_models,
)
from underground_ros.core.learning.vae import VaeParams
from underground_ros.core.params import QuadrotorParams

QUAD = QuadrotorParams()
NORMALIZATION = OodNormalization.fit(*np.random.default_rng(0).normal(size=(2, 500)))
ARCHITECTURE = architecture_of(VaeParams(hidden_sizes=(32,), latent_size=8), ControlFlowParams(horizon=3, transforms=2, hidden_sizes=(16,),
                               embedding_hidden=16, embedding_size=8), ContextPriorParams(features=20, transforms=2, hidden_sizes=(16,)))


@pytest.fixture
def model_dir(tmp_path):
    torch.manual_seed(0)
    modules = build_modules(ARCHITECTURE, QUAD)
    with torch.no_grad():
        for module in modules.values():
            for parameter in module.parameters():
                parameter.add_(torch.randn_like(parameter) * 0.1)
    save_models(tmp_path / "m", modules, ARCHITECTURE, NORMALIZATION, QUAD, {"metrics": {"x": 1}})
    return tmp_path / "m", modules


def _rehash(directory, filename):
    manifest = json.loads((directory / "manifest.json").read_text())
    manifest["sha256"][filename] = hashlib.sha256((directory / filename).read_bytes()).hexdigest()
    (directory / "manifest.json").write_text(json.dumps(manifest))


def test_round_trip_gives_the_same_networks(model_dir):
    directory, modules = model_dir
    models = load_models(directory, QUAD)
    patches = torch.randn(4, 864)
    assert torch.equal(models.vae.embed(patches), modules["vae"].embed(patches))
    features = torch.randn(4, 20)
    assert torch.equal(models.ood_prior.log_prob(features), modules["ood_prior"].log_prob(features))
    assert models.normalization == NORMALIZATION
    assert not any(parameter.requires_grad for parameter in models.control_flow.parameters())


def test_missing_directory_manifest_or_weights_are_refused(model_dir, tmp_path):
    directory, _ = model_dir
    with pytest.raises(ModelError, match="does not exist"):
        load_models(tmp_path / "nowhere")
    (directory / "vae.pt").unlink()
    with pytest.raises(ModelError, match="vae.pt is missing"):
        load_models(directory)
    (directory / "manifest.json").unlink()
    with pytest.raises(ModelError, match="manifest.json is missing"):
        load_models(directory)


def test_a_modified_weights_file_is_refused(model_dir):
    directory, _ = model_dir
    data = bytearray((directory / "control_flow.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (directory / "control_flow.pt").write_bytes(bytes(data))
    with pytest.raises(ModelError, match="control_flow.pt does not match the SHA-256"):
        load_models(directory)


def test_a_corrupt_manifest_is_refused(model_dir):
    directory, _ = model_dir
    (directory / "manifest.json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        load_models(directory)


def test_mismatched_architecture_is_refused(model_dir):
    directory, _ = model_dir
    manifest = json.loads((directory / "manifest.json").read_text())
    manifest["architecture"]["vae"]["hidden_sizes"] = [64]
    (directory / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="vae.pt cannot be loaded"):
        load_models(directory)


def test_pickled_code_is_never_run_even_with_a_matching_hash(model_dir, tmp_path):
    directory, _ = model_dir
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    (directory / "ood_prior.pt").write_bytes(pickle.dumps({"weight": Payload()}))
    _rehash(directory, "ood_prior.pt")
    with pytest.raises(ModelError, match="ood_prior.pt cannot be loaded"):
        load_models(directory)
    assert not marker.exists()


def test_other_vehicle_parameters_are_refused(model_dir):
    directory, _ = model_dir
    with pytest.raises(ModelError, match="different vehicle"):
        load_models(directory, QuadrotorParams(mass=1.2))


def test_default_models_follow_the_papers_pairs():
    assert default_model_dir("pillars").name == "block" and default_model_dir("chamber").name == "tunnels"
    with pytest.raises(ModelError, match="no shipped model"):
        default_model_dir("maps/scan.ply")
