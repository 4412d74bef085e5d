"""train.py, ood_report.py and fly.py with the learned controllers, end to end on a quick model."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--set", "vae_patches=600", "vae_steps=20", "prior_steps=20", "episodes=2", "episode_steps=10",
        "synthetic_contexts=300", "flow_pretrain_steps=4", "flow_steps_per_round=2"]


def _run(script: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / script), *args], capture_output=True, text=True,
                          timeout=600, cwd=ROOT)


@pytest.fixture(scope="module")
def quick_model(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("models") / "block_quick"
    result = _run("train.py", "--world", "block", "--out", str(out), "--quick", "--json")
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert report["world"] == "block" and report["quick"] is True
    return out


def test_quick_training_writes_a_complete_verified_model(quick_model):
    manifest = json.loads((quick_model / "manifest.json").read_text())
    assert set(manifest["sha256"]) == {"vae.pt", "control_flow.pt", "ood_prior.pt"}
    assert manifest["architecture"]["control_flow"]["transforms"] == 8
    assert manifest["architecture"]["vae"]["latent_size"] == 128
    assert manifest["training_config"]["episodes"] == 4 and manifest["seed"] == 0
    metrics = manifest["metrics"]
    assert manifest["format_version"] == 3 and manifest["architecture"]["ood_prior"]["features"] == 140
    assert 0.0 <= metrics["monitor_holdout_false_alarm_rate"] <= 1.0
    assert metrics["monitor_stated_false_alarm_rate"] == pytest.approx(0.000904, abs=1e-5)
    assert sum(metrics["monitor_contexts"].values()) == metrics["contexts_synthetic"] + metrics["contexts_from_episodes"]
    for name in ("train.log", "history.json", "loss_curves.png"):
        assert (quick_model / name).stat().st_size > 0
    assert "control flow" in (quick_model / "train.log").read_text()


def test_training_is_repeatable_for_a_seed(tmp_path):
    hashes = []
    for name in ("a", "b"):
        result = _run("train.py", "--world", "block", "--out", str(tmp_path / name), "--quick", *TINY, "--json")
        assert result.returncode == 0, result.stderr[-2000:]
        hashes.append(json.loads((tmp_path / name / "manifest.json").read_text())["sha256"])
    assert hashes[0] == hashes[1]


def test_monitor_only_retrains_the_monitor_and_keeps_the_flow_and_an_older_model_is_refused(quick_model, tmp_path):
    """A format-2 model (raw Euler angles in its contexts) is refused with the way out; --monitor-only
    retrains a current model's monitor, from its stored contexts, and keeps its VAE and flow."""
    import shutil

    import torch

    from underground_ros.core.learning.models import ModelError, load_models

    old = tmp_path / "old"
    shutil.copytree(quick_model, old)
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["format_version"] = 2
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="retrain it with train.py"):
        load_models(old)
    refused = _run("train.py", "--world", "block", "--out", str(old), "--monitor-only", "--quick")
    assert refused.returncode == 2 and "retrain it with train.py" in refused.stderr
    again = tmp_path / "again"
    shutil.copytree(quick_model, again)
    result = _run("train.py", "--world", "block", "--out", str(again), "--monitor-only", "--quick", "--json")
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert report["monitor_only"] is True and 0.0 <= report["monitor_holdout_false_alarm_rate"] <= 1.0
    retrained, original = load_models(again), load_models(quick_model)
    assert retrained.manifest["format_version"] == 3 and "monitor_training" in retrained.manifest
    assert retrained.manifest["metrics"]["flow_over_prior_cost_ratio"] == original.manifest["metrics"]["flow_over_prior_cost_ratio"]
    patches = torch.randn(3, 864)
    assert torch.equal(retrained.vae.embed(patches), original.vae.embed(patches))
    for mine, theirs in zip(retrained.control_flow.parameters(), original.control_flow.parameters(), strict=True):
        assert torch.equal(mine, theirs)
    wrong_world = _run("train.py", "--world", "tunnels", "--out", str(again), "--monitor-only", "--quick")
    assert wrong_world.returncode == 2 and "trained on 'block'" in wrong_world.stderr


def test_ood_report_prints_the_separation_figures_and_draws_histograms(quick_model, tmp_path):
    result = _run("ood_report.py", "--train-world", "block", "--worlds", "block", "pillars", "--model", str(quick_model),
                  "--patches", "200", "--plots", str(tmp_path), "--json")
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert 0.0 <= report["auroc"] <= 1.0 and report["threshold"] == 3.12
    assert 0.0 <= report["false_alarm_rate"] <= 1.0 and 0.0 <= report["detection_rate"] <= 1.0
    assert report["per_world"]["pillars"]["auroc"] == report["auroc"]
    regions = report["per_region"]["block"]
    assert set(regions) >= {"all", "fast", "near_rock", "open"} and regions["all"]["count"] == 200
    assert (tmp_path / "ood_scores_block.png").stat().st_size > 0
    assert report["model"] == str(quick_model)  # outside the data root: as given


def test_ood_report_records_a_shipped_model_relative_to_the_data_root():
    from underground_ros.cli.ood_report import _shown
    from underground_ros.core.paths import MODELS_DIR

    assert _shown(MODELS_DIR / "tunnels") == "models/tunnels"


@pytest.mark.parametrize("controller", ["flowmppi", "combined"])
def test_fly_runs_the_learned_controllers_with_a_model(quick_model, tmp_path, controller):
    out = tmp_path / "run.npz"
    result = _run("fly.py", "--world", "block", "--task", "0", "--controller", controller, "--model", str(quick_model),
                  "--time-limit", "0.5", "--out", str(out), "--json")
    assert result.returncode == 1, result.stderr[-2000:]  # 0.5 s cannot reach the goal: a timed-out flight
    report = json.loads(result.stdout)
    assert report["outcome"] == "timed_out" and report["steps"] == 20
    assert sum(report["mode_fractions"].values()) == pytest.approx(1.0)
    import numpy as np

    run = np.load(out)
    assert run["states"].shape == (21, 12) and run["controls"].shape == (20, 4)


def test_bad_models_and_inputs_are_one_line_errors(tmp_path):
    result = _run("fly.py", "--world", "block", "--task", "0", "--controller", "flowmppi", "--model", str(tmp_path / "none"))
    assert result.returncode == 2 and result.stderr.strip().splitlines()[-1].startswith("error: model directory")
    result = _run("ood_report.py", "--train-world", "block", "--worlds", "pillars", "--json")
    assert result.returncode == 2 and "must include the --train-world" in result.stderr
    result = _run("train.py", "--world", "block", "--out", str(tmp_path / "x"), "--set", "nonsense=1")
    assert result.returncode == 2 and "expected KEY=VALUE" in result.stderr
