"""Closed-loop flight of one task without ROS: the true model, a controller, the paper's rules.

Rules (docs/DESIGN.md, "Task and metrics"): the vehicle starts at rest and level at the start;
it collides when the signed distance at its position is at most its radius r; it succeeds when
it stays within r/2 of the goal position for 3 s in a row, before the time limit, without
colliding. The rules' values are ``config/simulator.yaml``'s section ``rules``
(:func:`configured_rules`), which every entry point flies: the simulator node, ``fly.py``, the
benchmark. Commands are clamped to [u_min, u_max] before they are applied.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams, check_numbers, load_params
from underground_ros.core.paths import CONFIG_DIR
from underground_ros.core.vehicle import dynamics

__all__ = ["Controller", "EpisodeRules", "configured_rules", "flight_figures", "mode_fractions", "supervised_mode_figures", "EpisodeResult", "Outcome", "fly_episode", "flight_metrics", "TaskJudge"]


class Controller(Protocol):
    """What the runner needs of a controller (safety, MPPI, FlowMPPI, combined)."""

    def reset(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> None:
        """Start a new flight from ``state`` (12,) to ``goal`` position (3,) [m; core NED]."""

    def command(self, time_s: float, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """Rotor commands (4,) for the step that starts at ``time_s`` [s] in ``state`` (12,)."""

    @property
    def mode(self) -> str:
        """Which controller produced the last command (for combined controllers)."""


@dataclasses.dataclass(frozen=True)
class EpisodeRules:
    """Success, collision and timeout rules of a task."""

    goal_tolerance_radii: float = 0.5
    """Success radius around the goal, in vehicle radii (r/2)."""
    hold_s: float = 3.0
    """Time to stay within the success radius [s]."""
    time_limit_s: float = 300.0
    """Sim-time limit [s] (our choice: the paper states none)."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("goal_tolerance_radii", "time_limit_s"), non_negative=("hold_s",))


def configured_rules(time_limit_s: float | None = None) -> EpisodeRules:
    """The task rules of ``config/simulator.yaml`` (section ``rules``), with ``time_limit_s`` [s] when given.

    Raises:
        InputError: the file or the time limit is bad.
    """
    rules = load_params(EpisodeRules, "rules", CONFIG_DIR / "simulator.yaml")
    return rules if time_limit_s is None else dataclasses.replace(rules, time_limit_s=float(time_limit_s))


class Outcome(enum.StrEnum):
    """A flight's status (the text of /task/status; equal to its string, as JSON writes it)."""

    FLYING = "flying"
    SUCCEEDED = "succeeded"
    COLLIDED = "collided"
    TIMED_OUT = "timed_out"
    PREEMPTED = "preempted"
    """The graph only: a new goal arrived during the flight, which ends there (the judge never says it)."""
    CANCELED = "canceled"
    """The graph only: the fly-to-goal action's goal was cancelled; the vehicle waits where it is."""

    @classmethod
    def ends_flight(cls, status: str) -> bool:
        """Whether ``status`` (an outcome or any /task/status text) is one that ends a flight."""
        return status in (cls.SUCCEEDED, cls.COLLIDED, cls.TIMED_OUT, cls.PREEMPTED, cls.CANCELED)


class TaskJudge:
    """Applies the rules step by step; the simulator node uses the same judge.

    Args:
        sdf: the world's distance field.
        goal: goal position (3,) [m; core NED].
        params: vehicle parameters (radius r, dt).
        rules: the task rules.
    """

    def __init__(self, sdf: SignedDistanceField, goal: NDArray[np.float64], params: QuadrotorParams, rules: EpisodeRules):
        self.sdf = sdf
        self.goal = np.asarray(goal, dtype=np.float64)
        self.params = params
        self.rules = rules
        self.hold_steps = int(round(rules.hold_s / params.dt))
        self.limit_steps = int(round(rules.time_limit_s / params.dt))
        self._inside_steps = 0

    def judge(self, step_index: int, state: NDArray[np.float64]) -> str:
        """Outcome after the state at ``step_index`` (0 = start) is reached."""
        position = state[:3]
        if not np.all(np.isfinite(state)) or float(self.sdf.query(position)) <= self.params.radius:
            return Outcome.COLLIDED
        if np.linalg.norm(position - self.goal) <= self.rules.goal_tolerance_radii * self.params.radius:
            self._inside_steps += 1
        else:
            self._inside_steps = 0
        # The hold counts whole steps spent inside: hold_steps + 1 consecutive states span hold_s.
        if self._inside_steps > self.hold_steps:
            return Outcome.SUCCEEDED
        if step_index >= self.limit_steps:
            return Outcome.TIMED_OUT
        return Outcome.FLYING


@dataclasses.dataclass(frozen=True, eq=False)
class EpisodeResult:
    """One flight: its trajectory (core frame) and metrics.

    Attributes:
        times: (N,) [s].
        states: (N, 12) states produced by the true model.
        controls: (N-1, 4) applied (clamped) commands; controls[i] acts from times[i] to times[i+1].
        modes: (N-1,) controller mode per step.
        outcome: one of :class:`Outcome`'s final values.
        goal: (3,) [m; core NED].
        wall_s: wall time of the flight [s].
    """

    times: NDArray[np.float64]
    states: NDArray[np.float64]
    controls: NDArray[np.float64]
    modes: tuple[str, ...]
    outcome: str
    goal: NDArray[np.float64]
    wall_s: float
    params: QuadrotorParams

    @property
    def success(self) -> bool:
        return self.outcome == Outcome.SUCCEEDED

    @property
    def collision(self) -> bool:
        return self.outcome == Outcome.COLLIDED

    def metrics(self) -> dict[str, object]:
        """The metrics of docs/DESIGN.md ("Task and metrics") plus steps, wall time and mode fractions."""
        figures = flight_figures(self.outcome, self.times, self.states, self.controls, self.params)
        return {**figures, "wall_s": round(self.wall_s, 3), "mode_fractions": mode_fractions(Counter(self.modes))}


def flight_figures(outcome: str, times: NDArray[np.float64], states: NDArray[np.float64],
                   controls: NDArray[np.float64], params: QuadrotorParams) -> dict[str, object]:
    """What every flight reports, in-process, from the simulator node and from a bag.

    Returns:
        success, collision, outcome, t_done_s (the duration of a successful flight, else None),
        mean_speed, path_length_m, mean_thrust_n (:func:`flight_metrics`) and steps (commands applied).
    """
    figures = flight_metrics(times, states, controls, params)
    success = outcome == Outcome.SUCCEEDED
    return {
        "success": success,
        "collision": outcome == Outcome.COLLIDED,
        "outcome": str(outcome),
        "t_done_s": figures["duration_s"] if success else None,
        **{key: value for key, value in figures.items() if key != "duration_s"},
        "steps": len(controls),
    }


def supervised_mode_figures(modes: Sequence[str], learned_name: str) -> dict[str, object]:
    """Mode fractions and switches of a flight the supervisor flew (its modes per step: learned,
    safety, hover), with ``learned`` called ``learned_name`` (the controller's own name, as
    :func:`~underground_ros.core.control.supervisor.learned_mode_name` gives it)."""
    named = [learned_name if mode == "learned" else mode for mode in modes]
    return {"mode_fractions": mode_fractions(Counter(named)),
            "switches": sum(1 for a, b in zip(modes, modes[1:], strict=False) if a != b)}


def mode_fractions(counts: Mapping[str, int]) -> dict[str, float]:
    """Share of the steps each mode flew, from steps per mode (names sorted, 4 decimals)."""
    total = max(sum(counts.values()), 1)
    return {mode: round(count / total, 4) for mode, count in sorted(counts.items())}


def flight_metrics(
    times: NDArray[np.float64], states: NDArray[np.float64], controls: NDArray[np.float64], params: QuadrotorParams
) -> dict[str, float]:
    """Duration [s], mean speed [m/s], path length [m] and mean rotor thrust k*u [N] of a flight.

    Mean speed is the time average of |v| over the flight; mean thrust averages k*u over steps
    and the four rotors. The same function serves flights flown in-process and read from bags.
    """
    duration = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    steps = np.linalg.norm(np.diff(states[:, :3], axis=0), axis=1)
    speeds = np.linalg.norm(states[:, 6:9], axis=1)
    return {
        "duration_s": round(duration, 4),
        "mean_speed": round(float(speeds.mean()), 4) if len(speeds) else 0.0,
        "path_length_m": round(float(steps.sum()), 4),
        "mean_thrust_n": round(float(params.thrust_coefficient * controls.mean()), 4) if len(controls) else 0.0,
    }


def fly_episode(
    controller: Controller,
    start: NDArray[np.float64],
    goal: NDArray[np.float64],
    sdf: SignedDistanceField,
    params: QuadrotorParams,
    rules: EpisodeRules = EpisodeRules(),
    progress: Callable[[int, NDArray[np.float64]], None] | None = None,
) -> EpisodeResult:
    """Fly from rest at ``start`` to ``goal`` (positions (3,) [m; core NED]) until an outcome.

    Args:
        controller: anything with ``reset``, ``command`` and ``mode``.
        start, goal: positions [m; core NED].
        sdf: the world's distance field (collision judge).
        params: the model's parameters (the same "true model" for every controller).
        rules: success/collision/timeout rules.
        progress: optional callback ``(step_index, state)`` after each step.
    """
    started = time.perf_counter()
    state = dynamics.hover_state(start)
    goal = np.asarray(goal, dtype=np.float64)
    judge = TaskJudge(sdf, goal, params, rules)
    controller.reset(state.copy(), goal.copy())
    states = [state]
    controls: list[NDArray[np.float64]] = []
    modes: list[str] = []
    outcome = judge.judge(0, state)
    step_index = 0
    while outcome == Outcome.FLYING:
        command = np.asarray(controller.command(step_index * params.dt, state.copy()), dtype=np.float64)
        if command.shape != (4,) or not np.all(np.isfinite(command)):
            command = dynamics.hover_control(params)  # a broken command never reaches the model
        command = np.clip(command, params.u_min, params.u_max)
        state = dynamics.step(state, command, params)
        step_index += 1
        states.append(state)
        controls.append(command)
        modes.append(controller.mode)
        if progress is not None:
            progress(step_index, state)
        outcome = judge.judge(step_index, state)
    times = np.arange(len(states)) * params.dt
    return EpisodeResult(
        times=times,
        states=np.array(states),
        controls=np.array(controls).reshape(-1, 4),
        modes=tuple(modes),
        outcome=outcome,
        goal=goal,
        wall_s=time.perf_counter() - started,
        params=params,
    )
