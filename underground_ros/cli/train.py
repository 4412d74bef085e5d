"""``train.py --world block|tunnels --out models/NAME [--episodes 256] [--quick] [--seed S] [--monitor-only] --json``.

Trains the VAE, FlowMPPI's control flow and the OOD monitor on one in-distribution world
(:mod:`underground_ros.core.learning.training`), then writes the model directory with its
manifest, ``train.log``, ``history.json`` and loss curves (``loss_curves.png``). Seeded and
repeatable: the same arguments on the same machine give the same weights.

``--monitor-only`` retrains only the OOD monitor of the trained model in ``--out``, on the
contexts its training stored (``contexts.npz``; without them, drawn as training draws them,
with the model's own flow flying the episodes); the VAE and the flow are kept, and the
manifest records both runs (``monitor_training``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from underground_ros.cli.common import (
    EXIT_OK,
    add_world_arguments,
    emit,
    field_overrides,
    load_world_from_args,
)
from underground_ros.core.errors import InputError

__all__ = ["main", "plot_history"]

LOG = logging.getLogger("train")


def plot_history(history: dict[str, list[float]], path: Path) -> None:
    """Loss curves of the three phases, one panel each (the flow's cost on a second axis)."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(15, 4))
    panels = [("vae_loss", "VAE: negative ELBO per patch"), ("monitor_nll_per_dim", "OOD monitor: NLL per dimension [nats]"),
              ("flow_loss", "control flow: target NLL per dimension")]
    for axis, (key, title) in zip(axes, panels, strict=True):
        values = history.get(key, [])
        axis.plot(values, lw=0.8)
        axis.set_title(title)
        axis.set_xlabel("step")
        if key == "vae_loss" and values and min(values) > 0:
            axis.set_yscale("log")
        finite = [value for value in values if math.isfinite(value)]
        if key == "flow_loss" and len(finite) > 10:  # one bad batch must not flatten the curve
            low, high = np.percentile(finite, [0.5, 99.5])
            axis.set_ylim(low - 0.05 * (high - low), high + 0.05 * (high - low))
    if history.get("flow_target_cost"):
        twin = axes[2].twinx()
        twin.plot(history["flow_target_cost"], lw=0.6, color="tab:orange", alpha=0.6)
        twin.set_ylabel("targets' elite cost J", color="tab:orange")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv: Sequence[str] | None = None) -> int:
    """Train and write the model directory; exit 2 on bad input."""
    import torch
    from tqdm import tqdm

    from underground_ros.core.control.costs import CostParams
    from underground_ros.core.learning.models import load_models, save_models
    from underground_ros.core.learning.training import QUICK_OVERRIDES, TrainingConfig, train_models
    from underground_ros.core.params import QuadrotorParams, load_params
    from underground_ros.core.paths import CONFIG_DIR

    parser = argparse.ArgumentParser(prog="train.py", description=__doc__)
    add_world_arguments(parser)
    parser.add_argument("--out", type=Path, required=True, help="model directory to write (e.g. models/block)")
    parser.add_argument("--episodes", type=int, help="training episodes (default 256, Table II)")
    parser.add_argument("--quick", action="store_true", help="a tiny run of the whole pipeline (about a minute)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    parser.add_argument("--monitor-only", action="store_true",
                        help="retrain only the OOD monitor of the trained model in --out")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override TrainingConfig fields")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)

    overrides: dict[str, object] = dict(QUICK_OVERRIDES) if args.quick else {}
    overrides.update(field_overrides(TrainingConfig, args.set))
    if args.episodes is not None:
        if args.episodes < 0:
            raise InputError("--episodes must be non-negative")
        overrides["episodes"] = args.episodes
    config = TrainingConfig(seed=args.seed, threads=args.threads, **overrides)

    world = load_world_from_args(args)
    quadrotor = load_params(QuadrotorParams, "quadrotor")
    cost = load_params(CostParams, "cost", CONFIG_DIR / "mppi.yaml")
    if args.monitor_only and not (args.out / "manifest.json").is_file():
        raise InputError(f"--monitor-only: {args.out} holds no trained model")
    args.out.mkdir(parents=True, exist_ok=True)
    # --monitor-only adds to the training run's log: it keeps the record of how the flow was trained.
    log_handler = logging.FileHandler(args.out / "train.log", mode="a" if args.monitor_only else "w")
    log_handler.setFormatter(logging.Formatter("%(asctime)s %(name)s: %(message)s"))
    logging.getLogger().addHandler(log_handler)
    LOG.info("training on %s with %s", world.name, json.dumps(dataclasses.asdict(config)))

    def progress(total: int, description: str):
        bar = tqdm(total=total, desc=description, file=sys.stderr, dynamic_ncols=True, mininterval=1.0)
        original_close = bar.close
        logged = []

        def close() -> None:  # tqdm closes again when the bar is collected: log once
            if not logged:
                LOG.info("%s: %s", description, bar.postfix or "done")
                logged.append(True)
            original_close()

        bar.close = close
        return bar

    torch.use_deterministic_algorithms(True, warn_only=True)
    started = time.perf_counter()
    if args.monitor_only:
        metrics = _retrain_monitor(args.out, world, quadrotor, cost, config, progress)
        LOG.info("wrote %s in %.1f s", args.out, time.perf_counter() - started)
        logging.getLogger().removeHandler(log_handler)
        log_handler.close()
        emit({"world": world.name, "out": str(args.out), "seed": config.seed, "quick": args.quick, "monitor_only": True,
              **metrics}, args.json)
        return EXIT_OK
    result = train_models(world.name, world.sdf, quadrotor, cost, config, progress)
    extra = {
        "world": world.name,
        "world_key": world.key,
        "training_config": dataclasses.asdict(config),
        "cost": dataclasses.asdict(cost),
        "data": {
            "patches": f"{config.vae_patches} positions uniform over {world.name}'s free space (clearance >= r), "
                       f"{config.holdout_fraction:.0%} held out",
            "contexts": f"{config.synthetic_contexts} drawn over free space + every {config.context_stride}th state of "
                        f"{config.episodes} training episodes (task seed {1000 + config.seed}, not the evaluation tasks)",
        },
        "seed": config.seed,
        "metrics": result.metrics,
        "torch_version": torch.__version__,
    }
    save_models(args.out, result.models.modules(), result.architecture, result.models.normalization, quadrotor, extra)
    save_contexts(args.out, result.context_states, result.context_goals, extra["data"]["contexts"],
                  {key: result.metrics[key] for key in ("contexts_synthetic", "contexts_from_episodes", "episode_outcomes")})
    (args.out / "history.json").write_text(json.dumps(result.history) + "\n")
    plot_history(result.history, args.out / "loss_curves.png")
    load_models(args.out, quadrotor)  # what was written loads and verifies
    LOG.info("wrote %s in %.1f s", args.out, time.perf_counter() - started)
    logging.getLogger().removeHandler(log_handler)
    log_handler.close()
    emit({"world": world.name, "out": str(args.out), "seed": config.seed, "quick": args.quick, **result.metrics}, args.json)
    return EXIT_OK


CONTEXTS_FILE = "contexts.npz"
"""The states and goals of the contexts a model's flow and monitor were trained on (float32)."""


def save_contexts(directory: Path, states, goals, description: str, figures: dict) -> None:
    """Write the training contexts' states (N, 12) and goals (N, 3) [core NED] to the model
    directory, with how they were drawn (a sentence and figures, so a later run can say)."""
    import numpy as np

    np.savez_compressed(directory / CONTEXTS_FILE, states=np.asarray(states, dtype=np.float32),
                        goals=np.asarray(goals, dtype=np.float32), description=np.str_(description),
                        figures=np.str_(json.dumps(figures)))


def load_contexts(directory: Path):
    """The stored training contexts: float32 tensors (states, goals), how they were drawn (a
    sentence) and their figures; or None when the directory has none.

    Raises:
        InputError: the file is unreadable or its arrays have the wrong shapes.
    """
    import numpy as np
    import torch

    path = directory / CONTEXTS_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path) as stored:
            states, goals = stored["states"], stored["goals"]
            description, figures = str(stored["description"]), json.loads(str(stored["figures"]))
    except (OSError, ValueError, KeyError) as error:
        raise InputError(f"{path} cannot be read ({error.__class__.__name__})") from None
    if states.ndim != 2 or states.shape[1] != 12 or goals.shape != (len(states), 3) or not len(states):
        raise InputError(f"{path}: expected states (N, 12) and goals (N, 3), got {states.shape} and {goals.shape}")
    return torch.as_tensor(states, dtype=torch.float32), torch.as_tensor(goals, dtype=torch.float32), description, figures


def _retrain_monitor(directory: Path, world, quadrotor, cost, config, progress) -> dict:
    """``--monitor-only``: the monitor of the model in ``directory`` trained again; returns its metrics."""
    import torch

    from underground_ros.core.learning.flows import ContextPriorParams
    from underground_ros.core.learning.models import load_models, save_models
    from underground_ros.core.learning.training import encode_contexts, monitor_contexts, train_monitor

    models = load_models(directory, quadrotor, without_monitor=True)
    if models.manifest.get("world") != world.name:
        raise InputError(f"{directory} was trained on {models.manifest.get('world')!r}, not {world.name!r}")
    old_architecture = models.manifest["architecture"]
    prior_params = ContextPriorParams(
        features=models.ood_prior.params.features, transforms=int(old_architecture["ood_prior"]["transforms"]),
        hidden_sizes=tuple(old_architecture["ood_prior"]["hidden_sizes"]),
    )  # the motion flow's architecture: this code's default
    started = time.perf_counter()
    stored = load_contexts(directory)
    if stored is None:  # contexts.npz removed: draw them as training does, and keep them
        latents, states, goals, drawn = monitor_contexts(models, world.sdf, quadrotor, cost, config, progress)
        source = (f"{config.synthetic_contexts} drawn over free space + every {config.context_stride}th state of "
                  f"{config.episodes} hop episodes flown with this model's flow (seed {config.seed})")
        save_contexts(directory, states, goals, source, drawn)
    else:
        states, goals, source, drawn = stored
        latents = encode_contexts(models, world.sdf, states)
    prior, normalization, curve, metrics = train_monitor(latents, states, goals, prior_params, config, progress)
    metrics = {**metrics, **{f"monitor_{key}": value for key, value in drawn.items()},
               "monitor_training_s": round(time.perf_counter() - started, 1)}
    manifest = models.manifest
    kept = {key: value for key, value in manifest.items()
            if key not in ("format_version", "architecture", "quadrotor", "ood_normalization", "sha256", "metrics")}
    old_metrics = {key: value for key, value in manifest.get("metrics", {}).items()
                   if not key.startswith("monitor_")}
    kept["monitor_training"] = {
        "training_config": dataclasses.asdict(config), "torch_version": torch.__version__,
        "contexts": f"{source} ({CONTEXTS_FILE})",
    }
    architecture = {**old_architecture, "ood_prior": dataclasses.asdict(prior_params)}
    models.ood_prior = prior
    save_models(directory, models.modules(), architecture, normalization, quadrotor, {**kept, "metrics": {**old_metrics, **metrics}})
    history_path = directory / "history.json"
    history = json.loads(history_path.read_text()) if history_path.is_file() else {}
    history.pop("prior_nll_per_dim", None)
    history["monitor_nll_per_dim"] = curve
    history_path.write_text(json.dumps(history) + "\n")
    plot_history(history, directory / "loss_curves.png")
    load_models(directory, quadrotor)  # what was written loads and verifies
    return metrics


def run() -> None:
    """``scripts/train.py``, ``python -m underground_ros.cli.train`` and the installed
    ``underground_ros_train``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
