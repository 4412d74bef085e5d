"""What one benchmark episode is, and how its seed is derived.

An episode is fully described by its :class:`EpisodeSpec`: the method, the world, the index of
the stored task, the controller's seed and the settings every episode of a run shares (time
limit, map resolution, torch threads). The runner flies exactly that, so the result depends on
the spec alone, never on the process or machine that flew it.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Mapping, Sequence
from typing import Any

from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.episode import EpisodeRules
from underground_ros.core.evaluation.methods import Suite, get_method
from underground_ros.core.params import DEFAULT_RESOLUTION_M, FLOW_PRECISIONS

__all__ = ["EpisodeSpec", "RunSettings", "episode_seed", "plan_episodes"]

_SEED_BITS = 31


def episode_seed(world: str, task: int, method: str, base_seed: int) -> int:
    """The controller seed of one episode, in [0, 2^31).

    A hash (SHA-256, not Python's salted ``hash``) of the world, task index, method and base
    seed, so it is the same in every process, on every machine and in every rerun.
    """
    text = f"{int(base_seed)}/{world}/{int(task)}/{method}".encode()
    return int.from_bytes(hashlib.sha256(text).digest()[:8], "big") >> (64 - _SEED_BITS)


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """Settings shared by every episode of a run.

    Attributes:
        time_limit_s: sim-time limit of an episode [s]; a timed-out episode is a failure.
        resolution: map voxel edge [m] (the stored tasks were drawn at ``DEFAULT_RESOLUTION_M``).
        threads: torch intra-op threads while flying. Fixed because the sampling controllers'
            reductions, and so their commands, change in the last bits with the thread count.
        base_seed: the run's seed, from which every episode's seed is derived.
        flow_precision: the dtype of the flow's matrix products in the learned methods
            (FlowMPPI's ``sampling_dtype``): ``auto`` (bfloat16 where this CPU multiplies it
            natively, else float32), ``float32`` or ``bfloat16``. Part of each learned episode's
            spec, resolved, because it changes the flight.
    """

    time_limit_s: float = EpisodeRules.time_limit_s
    resolution: float = DEFAULT_RESOLUTION_M
    threads: int = 1
    base_seed: int = 0
    flow_precision: str = "auto"

    def __post_init__(self) -> None:
        if not self.time_limit_s > 0:
            raise InputError(f"time limit must be a positive number of seconds, got {self.time_limit_s}")
        if not self.resolution > 0:
            raise InputError(f"resolution must be a positive number of metres, got {self.resolution}")
        if self.threads < 1:
            raise InputError(f"threads must be at least 1, got {self.threads}")
        if self.flow_precision not in FLOW_PRECISIONS:
            raise InputError(f"flow precision must be one of {', '.join(FLOW_PRECISIONS)}, got {self.flow_precision!r}")

    def resolved_flow_precision(self) -> str:
        """``flow_precision`` with ``auto`` resolved on this CPU: ``float32`` or ``bfloat16``."""
        from underground_ros.core.control.flow_mppi import resolved_sampling_dtype_name

        return resolved_sampling_dtype_name(self.flow_precision)


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """One episode: task ``task`` of ``world`` flown by ``method`` with ``seed``.

    Attributes:
        method: benchmark method name.
        controller: the factory name of the method's controller.
        world: world name.
        task: index into ``maps/tasks/<world>.json``.
        seed: the controller's seed (:func:`episode_seed`).
        time_limit_s, resolution, threads: see :class:`RunSettings`.
        model_dir: the trained model a learned controller loads; None for the factory's default
            (the shipped model of the world's training partner) and for unlearned methods.
        model: SHA-256 prefix of that model's manifest (which hashes every weights file), so a
            retrained model never resumes from the old one's records; None when not learned.
        flow_precision: ``float32`` or ``bfloat16``, the flow's matrix products in a learned
            method (:attr:`RunSettings.flow_precision`, resolved), so records flown in one are never
            pooled with, or resumed from, the other's; None when not learned.
    """

    method: str
    controller: str
    world: str
    task: int
    seed: int
    time_limit_s: float
    resolution: float
    threads: int
    model_dir: str | None = None
    model: str | None = None
    flow_precision: str | None = None

    def as_dict(self) -> dict[str, Any]:
        """The spec as JSON-ready values (the key a stored record is matched by); ``flow_precision``
        only where it is set, so the specs of unlearned methods are those they always were."""
        values = dataclasses.asdict(self)
        if values["flow_precision"] is None:
            del values["flow_precision"]
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> EpisodeSpec:
        """Inverse of :meth:`as_dict`."""
        return cls(
            method=str(values["method"]),
            controller=str(values["controller"]),
            world=str(values["world"]),
            task=int(values["task"]),
            seed=int(values["seed"]),
            time_limit_s=float(values["time_limit_s"]),
            resolution=float(values["resolution"]),
            threads=int(values["threads"]),
            model_dir=values.get("model_dir"),
            model=values.get("model"),
            flow_precision=values.get("flow_precision"),
        )

    @property
    def cell(self) -> tuple[str, str]:
        """(method, world): the table cell it counts towards."""
        return self.method, self.world

    def describe(self) -> str:
        """Short name for logs: ``mppi/block/3``."""
        return f"{self.method}/{self.world}/{self.task}"


def _learned_fields(learned: bool, world: str, models, flow_precision: str | None) -> dict[str, str | None]:
    if not learned:
        return {}
    if models is None or world not in models:
        return {"flow_precision": flow_precision}
    model_dir, digest = models[world]
    return {"model_dir": model_dir, "model": digest, "flow_precision": flow_precision}


def plan_episodes(
    suites: Sequence[Suite],
    methods: Sequence[str],
    episodes: int,
    settings: RunSettings,
    models: Mapping[str, tuple[str | None, str | None]] | None = None,
) -> list[EpisodeSpec]:
    """Every episode of a run: tasks 0..episodes-1 of each suite world for each method.

    Ordered task by task across all cells, so a partial run fills every cell evenly.

    Args:
        suites: the suites to run.
        methods: method names (duplicates ignored).
        episodes: tasks per world.
        settings: what every episode shares.
        models: per world, (model directory, manifest digest) for the learned methods
            (:func:`underground_ros.core.evaluation.runner.model_identity`); None: no model fields.

    Raises:
        InputError: unknown method, or fewer than one episode.
    """
    if episodes < 1:
        raise InputError(f"episodes must be at least 1, got {episodes}")
    resolved = [get_method(name) for name in dict.fromkeys(methods)]
    worlds = [world for suite in suites for world in suite.worlds]
    flow_precision = settings.resolved_flow_precision() if any(method.learned for method in resolved) else None
    return [
        EpisodeSpec(
            method=method.name,
            controller=method.controller,
            world=world,
            task=task,
            seed=episode_seed(world, task, method.name, settings.base_seed),
            time_limit_s=float(settings.time_limit_s),
            resolution=float(settings.resolution),
            threads=int(settings.threads),
            **_learned_fields(method.learned, world, models, flow_precision),
        )
        for task in range(episodes)
        for world in worlds
        for method in resolved
    ]
