"""``ood_report.py --train-world IND --worlds IND OOD [--model DIR] [--plots DIR] --json``.

Scores contexts (the map patch, the vehicle's state and its goal) of each world with the OOD
monitor of the model trained on IND and reports how well the score separates IND from the other
worlds: ``auroc`` (IND contexts against all the other worlds' pooled; ``per_world`` breaks it
down), ``threshold``, ``false_alarm_rate`` (IND contexts scored above the threshold) and
``detection_rate`` (other worlds' above it). Contexts are drawn as training draws its synthetic
ones (positions uniform over the free space with clearance 1.5 r, speeds up to 2.5 m/s, small
attitudes and rates, goals from a pool of free points), with a seed different from training's.
``per_region`` gives each world's share above the threshold and median score near rock
(clearance below 1 m), in the open (clearance above 3 m), for fast states (the same contexts at
4-6 m/s) and, on Chamber, in its mineshafts (:func:`region_masks`). ``--plots DIR`` draws the
score histograms with the threshold.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from underground_ros.cli.common import EXIT_OK, emit
from underground_ros.core.errors import InputError

__all__ = ["main", "plot_histograms", "region_masks"]

FAST_SPEEDS_M_S = (4.0, 6.0)
"""The 'fast' region: the same contexts with speeds drawn uniformly from this range [m/s]."""


def region_masks(world_name: str, sdf, states: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean masks (N,) of the report's position regions for states (N, 12) [core NED] in a world."""
    clearance = sdf.query(states[:, 0:3])
    masks = {"near_rock": clearance < 1.0, "open": clearance > 3.0}
    if world_name == "chamber":
        from underground_ros.core.worlds import world_recipe
        from underground_ros.core.worlds.chamber import in_shafts

        masks["shafts"] = in_shafts(world_recipe("chamber"), states[:, 0:3])
    return masks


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
    axis.set_xlabel("OOD score (quantile-normalised NLL; linear to 10, then logarithmic; extremes clipped)")
    axis.set_ylabel("density")
    axis.set_yscale("log")
    axis.set_title(f"OOD scores, model trained on {train_world}")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _shown(path: Path) -> str:
    """``path`` as a record shows it: relative to the data root (``models/tunnels``) when it lies
    under it, so a committed record names no directory of the machine that wrote it."""
    from underground_ros.core.paths import REPO_ROOT

    resolved = Path(path).resolve()
    return str(resolved.relative_to(REPO_ROOT)) if resolved.is_relative_to(REPO_ROOT) else str(path)


def main(argv: Sequence[str] | None = None) -> int:
    """Score every world's patches and print the separation figures."""
    from underground_ros.core.learning.models import default_model_dir, load_models
    from underground_ros.core.learning.ood import OodMonitor, auroc
    from underground_ros.core.learning.patches import sample_free_positions
    from underground_ros.core.learning.training import synthetic_contexts
    from underground_ros.core.mapping.world import load_world
    from underground_ros.core.params import QuadrotorParams, load_params

    parser = argparse.ArgumentParser(prog="ood_report.py", description=__doc__)
    parser.add_argument("--train-world", required=True, help="the in-distribution world the model was trained on")
    parser.add_argument("--worlds", nargs="+", required=True, help="worlds to score (include the training world)")
    parser.add_argument("--model", type=Path, help="model directory (default: the shipped model of --train-world)")
    parser.add_argument("--patches", type=int, default=2000, help="contexts per world (default 2000)")
    parser.add_argument("--threshold", type=float, help="override the model's threshold (default: its manifest's, 3.12)")
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--plots", type=Path, help="directory for ood_scores_<train-world>.png")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.train_world not in args.worlds:
        raise InputError("--worlds must include the --train-world (its contexts are the in-distribution class)")
    if len(set(args.worlds)) < 2:
        raise InputError("--worlds needs at least one world besides the training world")
    if args.patches < 10:
        raise InputError("--patches must be at least 10")
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    model_dir = args.model if args.model is not None else default_model_dir(args.train_world)
    models = load_models(model_dir, quadrotor)
    scores: dict[str, np.ndarray] = {}
    regions: dict[str, dict[str, dict[str, float]]] = {}
    threshold = None

    def figures(values: np.ndarray) -> dict[str, float]:
        return {"count": int(values.size), "above_threshold": round(float(np.mean(values > threshold)), 4) if values.size else None,
                "score_median": round(float(np.median(values)), 3) if values.size else None}

    for index, name in enumerate(dict.fromkeys(args.worlds)):
        world = load_world(name)
        monitor = OodMonitor(models, world.sdf, threshold=args.threshold)
        threshold = monitor.threshold
        rng = np.random.default_rng([args.seed, index])
        goal_pool = sample_free_positions(world.sdf, 64, rng, 2.0 * quadrotor.radius)
        states, goals = synthetic_contexts(world.sdf, args.patches, rng, quadrotor.radius, goal_pool)
        scores[world.name] = monitor.scores(states, goals)
        fast = states.copy()
        speed = np.linalg.norm(fast[:, 6:9], axis=1, keepdims=True)
        direction = np.where(speed > 1e-9, fast[:, 6:9] / np.maximum(speed, 1e-9), np.array([1.0, 0.0, 0.0]))
        fast[:, 6:9] = direction * rng.uniform(*FAST_SPEEDS_M_S, (len(fast), 1))
        regions[world.name] = {"all": figures(scores[world.name]), "fast": figures(monitor.scores(fast, goals))}
        for region, mask in region_masks(world.name, world.sdf, states).items():
            regions[world.name][region] = figures(scores[world.name][mask])
    assert threshold is not None
    ind = scores[args.train_world]
    others = {name: values for name, values in scores.items() if name != args.train_world}
    pooled = np.concatenate(list(others.values()))
    result = {
        "train_world": args.train_world,
        "model": _shown(model_dir),
        "contexts_per_world": args.patches,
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
        "per_region": regions,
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
