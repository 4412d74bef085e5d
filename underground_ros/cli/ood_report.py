"""``ood_report.py --train-world IND --worlds IND OOD [--model DIR] [--plots DIR] --json``.

Scores SDF patches of each world with the OOD monitor of the model trained on IND and reports
how well the score separates IND from the other worlds: ``auroc`` (IND patches against all the
other worlds' patches pooled; ``per_world`` breaks it down), ``threshold``,
``false_alarm_rate`` (IND patches scored above the threshold) and ``detection_rate`` (other
worlds' patches above it). Patches are taken at positions drawn uniformly over each world's
free space (clearance at least the vehicle radius) with a seed different from training's.
``--plots DIR`` draws the score histograms with the threshold.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from underground_ros.cli.common import EXIT_OK, emit
from underground_ros.core.errors import InputError

__all__ = ["main", "plot_histograms"]


def plot_histograms(scores: dict[str, np.ndarray], threshold: float, train_world: str, path: Path) -> None:
    """Histograms of each world's scores (clipped for display) with the threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    finite = np.concatenate([values[np.isfinite(values)] for values in scores.values()])
    high = float(np.percentile(finite, 99.5)) if finite.size else threshold + 1
    low = float(min(np.percentile(finite, 0.5), -3.0)) if finite.size else -3.0
    high = max(high, threshold + 1.0)
    # Linear up to 10, logarithmic beyond: in-distribution scores sit near 0, OOD ones reach thousands.
    linear_top = min(10.0, high)
    bins = np.linspace(low, linear_top, 40)
    if high > linear_top:
        bins = np.concatenate((bins, np.geomspace(linear_top, high, 41)[1:]))
    figure, axis = plt.subplots(figsize=(8, 4.5))
    for world, values in scores.items():
        label = f"{world} ({'in' if world == train_world else 'out of'} distribution)"
        axis.hist(np.clip(values, low, high), bins=bins, alpha=0.55, label=label, density=True)
    axis.axvline(threshold, color="k", ls="--", lw=1.2, label=f"threshold {threshold:g}")
    axis.set_xscale("symlog", linthresh=10.0)
    axis.set_xlabel("OOD score (normalised NLL; linear to 10, then logarithmic; extremes clipped)")
    axis.set_ylabel("density")
    axis.set_yscale("log")
    axis.set_title(f"OOD scores, model trained on {train_world}")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv: Sequence[str] | None = None) -> int:
    """Score every world's patches and print the separation figures."""
    from underground_ros.core.learning.models import default_model_dir, load_models
    from underground_ros.core.learning.ood import OodMonitor, auroc
    from underground_ros.core.learning.patches import sample_free_positions
    from underground_ros.core.mapping.world import load_world
    from underground_ros.core.params import QuadrotorParams, load_params

    parser = argparse.ArgumentParser(prog="ood_report.py", description=__doc__)
    parser.add_argument("--train-world", required=True, help="the in-distribution world the model was trained on")
    parser.add_argument("--worlds", nargs="+", required=True, help="worlds to score (include the training world)")
    parser.add_argument("--model", type=Path, help="model directory (default: the shipped model of --train-world)")
    parser.add_argument("--patches", type=int, default=2000, help="patches per world (default 2000)")
    parser.add_argument("--threshold", type=float, help="override the model's threshold (default: its manifest's, 3.12)")
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--plots", type=Path, help="directory for ood_scores_<train-world>.png")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.train_world not in args.worlds:
        raise InputError("--worlds must include the --train-world (its patches are the in-distribution class)")
    if len(set(args.worlds)) < 2:
        raise InputError("--worlds needs at least one world besides the training world")
    if args.patches < 10:
        raise InputError("--patches must be at least 10")
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    model_dir = args.model if args.model is not None else default_model_dir(args.train_world)
    models = load_models(model_dir, quadrotor)
    scores: dict[str, np.ndarray] = {}
    threshold = None
    for index, name in enumerate(dict.fromkeys(args.worlds)):
        world = load_world(name)
        monitor = OodMonitor(models, world.sdf, threshold=args.threshold)
        threshold = monitor.threshold
        rng = np.random.default_rng([args.seed, index])
        scores[world.name] = monitor.scores(sample_free_positions(world.sdf, args.patches, rng, quadrotor.radius))
    assert threshold is not None
    ind = scores[args.train_world]
    others = {name: values for name, values in scores.items() if name != args.train_world}
    pooled = np.concatenate(list(others.values()))
    result = {
        "train_world": args.train_world,
        "model": str(model_dir),
        "patches_per_world": args.patches,
        "threshold": threshold,
        "auroc": round(auroc(ind, pooled), 4),
        "false_alarm_rate": round(float(np.mean(ind > threshold)), 4),
        "detection_rate": round(float(np.mean(pooled > threshold)), 4),
        "per_world": {
            name: {
                "auroc": round(auroc(ind, values), 4) if name != args.train_world else None,
                "above_threshold": round(float(np.mean(values > threshold)), 4),
                "score_median": round(float(np.median(values)), 3),
                "score_p90": round(float(np.percentile(values, 90)), 3),
            }
            for name, values in scores.items()
        },
    }
    if args.plots is not None:
        args.plots.mkdir(parents=True, exist_ok=True)
        path = args.plots / f"ood_scores_{args.train_world}.png"
        plot_histograms(scores, threshold, args.train_world, path)
        result["plot"] = str(path)
    emit(result, args.json)
    return EXIT_OK


def run() -> None:
    """``scripts/ood_report.py``, ``python -m underground_ros.cli.ood_report`` and the installed
    ``underground_ros_ood_report``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
