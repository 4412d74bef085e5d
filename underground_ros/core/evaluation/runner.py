"""Flying benchmark episodes: one at a time in-process, in local worker processes, or on Ray.

Every backend calls :func:`run_episode` on an :class:`EpisodeSpec` and gets back a plain
record (JSON-ready dict), so what is stored does not depend on where an episode ran. Each
worker process builds a world once and keeps it for the episodes that follow.
"""

from __future__ import annotations

import functools
import hashlib
import multiprocessing
import os
import socket
import traceback
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.spec import EpisodeSpec
from underground_ros.core.processes import die_with_parent

__all__ = ["run_episode", "check_controller", "check_task_counts", "check_ray_address", "model_identity", "iter_records", "is_error", "METRIC_KEYS"]

METRIC_KEYS = ("success", "collision", "outcome", "t_done_s", "mean_speed", "path_length_m", "mean_thrust_n",
               "steps", "mode_fractions")
"""The metrics of a record that depend on the spec alone (wall time is stored beside them)."""


@functools.lru_cache(maxsize=4)
def _world(name: str, resolution: float):
    """The world, built (or read from the disk cache) once per process."""
    from underground_ros.core.mapping.world import load_world

    return load_world(name, resolution=resolution)


@functools.lru_cache(maxsize=1)
def _quadrotor():
    from underground_ros.core.params import QuadrotorParams, load_params

    return load_params(QuadrotorParams, "quadrotor")


@functools.lru_cache(maxsize=8)
def _tasks(world: str):
    from underground_ros.core.evaluation.tasks import load_tasks

    return tuple(load_tasks(world))


def _set_threads(threads: int) -> None:
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def _method_settings(method: str) -> tuple[int | None, float | None]:
    """The K and FlowMPPI flow share a benchmark method sets (None: the configured one, or not a
    built-in method)."""
    from underground_ros.core.evaluation.methods import METHODS

    chosen = METHODS.get(method)
    return (None, None) if chosen is None else (chosen.samples, chosen.proposal_fraction)


def _build(controller: str, world, seed: int, model_dir: str | None = None):
    from underground_ros.core.control.factory import build_controller

    return build_controller(controller, world.sdf, _quadrotor(), world_name=world.name,
                            model_dir=None if model_dir is None else Path(model_dir), seed=seed)


def model_identity(world: str, models_root: Path | None, trained_on: str) -> tuple[str | None, str | None]:
    """Which model a learned controller loads on ``world``, and a digest of it.

    Args:
        world: the test world.
        models_root: a directory holding one trained model per training world
            (``<root>/<trained_on>``); None for the factory's shipped default.
        trained_on: the suite's training world.

    Returns:
        (model directory as given, or None for the default; first 16 hex digits of the SHA-256
        of its manifest, or None when there is no manifest: the build check then says why).
    """
    from underground_ros.core.learning.models import MANIFEST, default_model_dir

    directory = None if models_root is None else Path(models_root) / trained_on
    try:
        manifest = (directory if directory is not None else default_model_dir(world)) / MANIFEST
        digest = hashlib.sha256(manifest.read_bytes()).hexdigest()[:16]
    except (OSError, InputError):
        digest = None
    return (None if directory is None else str(directory)), digest


def run_episode(spec: EpisodeSpec) -> dict[str, Any]:
    """Fly one episode and return its record.

    Returns:
        ``{"spec": ..., "metrics": ..., "wall_s": ...}``, or ``{"spec": ..., "error": ...,
        "error_kind": "input" | "crash"}`` when the controller cannot be built (input) or the
        episode raised (crash). Errors are returned, not raised, so every backend handles them
        the same way.
    """
    from underground_ros.core.control.factory import set_proposal_fraction, set_samples, set_sampling_dtype
    from underground_ros.core.evaluation.episode import configured_rules, fly_episode

    record: dict[str, Any] = {"spec": spec.as_dict()}
    try:
        _set_threads(spec.threads)
        world = _world(spec.world, spec.resolution)
        tasks = _tasks(spec.world)
        if not 0 <= spec.task < len(tasks):
            raise InputError(f"task {spec.task} does not exist: {spec.world} has tasks 0..{len(tasks) - 1}")
        task = tasks[spec.task]
        controller = _build(spec.controller, world, spec.seed, spec.model_dir)
        samples, proposal_fraction = _method_settings(spec.method)
        if samples is not None:
            set_samples(controller, samples)
        if proposal_fraction is not None:
            set_proposal_fraction(controller, proposal_fraction)
        if spec.flow_precision is not None:
            set_sampling_dtype(controller, spec.flow_precision)
        result = fly_episode(controller, task.start, task.goal, world.sdf, _quadrotor(),
                             configured_rules(spec.time_limit_s))
    except InputError as error:
        return {**record, "error": str(error), "error_kind": "input"}
    except ImportError as error:  # a controller whose module has not landed yet
        return {**record, "error": f"not available: {error}", "error_kind": "input"}
    except Exception as error:  # a crashing controller must not take the other episodes with it
        return {**record, "error": f"{type(error).__name__}: {error}", "error_kind": "crash",
                "traceback": traceback.format_exc(limit=8)}
    metrics = result.metrics()
    return {**record, "metrics": {key: metrics[key] for key in METRIC_KEYS}, "wall_s": metrics["wall_s"]}


def is_error(record: dict[str, Any]) -> bool:
    """Whether ``record`` reports an episode that could not be flown."""
    return "error" in record


def check_controller(controller: str, world: str, resolution: float, model_dir: str | None = None) -> str | None:
    """Build ``controller`` for ``world`` once; the reason it cannot be built, or None.

    Lets the benchmark report a method that is not available (a learned model missing, a
    factory name not there yet) as one clean error instead of a hundred failed episodes.
    """
    loaded = _world(world, resolution)  # a world that cannot be built is bad input, not the method's fault
    try:
        _build(controller, loaded, seed=0, model_dir=model_dir)
    except InputError as error:
        return str(error)
    except ImportError as error:  # the controller's module is not in this checkout (yet)
        return f"not available: {error}"
    return None


def check_task_counts(worlds: Sequence[str], episodes: int) -> None:
    """Make sure every world has at least ``episodes`` stored tasks.

    Raises:
        InputError: a world has fewer, or no task set.
    """
    for world in worlds:
        count = len(_tasks(world))
        if episodes > count:
            raise InputError(f"{world} has {count} stored tasks, fewer than the {episodes} episodes asked for")


def _pool_records(specs: Sequence[EpisodeSpec], workers: int) -> Iterator[dict[str, Any]]:
    # spawn, not fork: torch and its thread pools must not be copied mid-flight into a child.
    # The workers die with this process (PR_SET_PDEATHSIG), and leaving the loop early (an
    # interrupt, SIGTERM, an error) terminates them: no episode keeps flying for nobody.
    context = multiprocessing.get_context("spawn")
    pool = context.Pool(workers, initializer=die_with_parent, initargs=(os.getpid(),))
    try:
        yield from pool.imap_unordered(run_episode, specs, chunksize=1)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def check_ray_address(address: str | None, timeout_s: float = 5.0) -> None:
    """Fail fast on a ``host:port`` nobody answers at: ``ray.init`` would retry it forever."""
    if address is None or address in ("auto", "local"):
        return
    target = address.removeprefix("ray://")
    host, _, port = target.rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout_s):
            pass
    except ValueError:
        raise InputError(f"Ray address must be 'auto', 'local', host:port or ray://host:port, got '{address}'") from None
    except OSError as error:
        raise InputError(f"cannot reach the Ray cluster at '{address}': {error.strerror or error}") from None


def _ray_records(specs: Sequence[EpisodeSpec], address: str | None) -> Iterator[dict[str, Any]]:
    import ray

    connected_here = False
    if not ray.is_initialized():
        check_ray_address(address)
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        except ConnectionError as error:
            raise InputError(f"cannot reach the Ray cluster at '{address}': {error}") from None
        connected_here = True
    remote = ray.remote(run_episode)
    pending = [remote.options(num_cpus=spec.threads).remote(spec) for spec in specs]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for reference in done:
                yield ray.get(reference)
    finally:
        for reference in pending:
            ray.cancel(reference, force=True)
        if connected_here:
            ray.shutdown()


def iter_records(
    specs: Sequence[EpisodeSpec], *, workers: int = 1, ray_address: str | None = None, use_ray: bool = False
) -> Iterator[dict[str, Any]]:
    """Fly ``specs`` and yield each record as soon as its episode finishes (in finishing order).

    Args:
        specs: the episodes.
        workers: local processes; 1 flies in this process.
        ray_address: Ray cluster address (``auto``, ``host:port``, ``ray://host:port``); used when
            ``use_ray``. With Ray already initialised in this process, that instance is used.
        use_ray: run the episodes as Ray tasks.

    Raises:
        InputError: fewer than one worker, or the Ray cluster cannot be reached.
    """
    if workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}")
    if not specs:
        return
    if use_ray:
        yield from _ray_records(specs, ray_address)
    elif workers == 1:
        for spec in specs:
            yield run_episode(spec)
    else:
        yield from _pool_records(specs, min(workers, len(specs)))
