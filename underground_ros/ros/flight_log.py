"""Flights read back from a bag: states, commands, modes, OOD scores, and their metrics.

A flight starts with a ``/task/goal`` message (stamped with its first step) and ends with the
simulator's terminal ``/task/status`` of the same flight number. Its states are the
``/quadrotor/odom`` messages stamped from the first step to the last (a step the simulator
re-sent counts once), its commands the ``/quadrotor/cmd`` messages of the steps in between
(clamped to the rotor bounds, as the simulator applies them), its modes and scores the
``/supervisor/mode`` and ``/ood/score`` messages the supervisor published for its steps (one
each per step, in order). Metrics come from ``core.evaluation.episode.flight_figures``, the function
``fly.py`` uses, so a lock-step graph run and ``fly.py`` report the same numbers.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from underground_ros.core.control.failsafe import FailsafeParams, HoverHold
from underground_ros.core.control.supervisor import learned_mode_name
from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.episode import Outcome, flight_figures, supervised_mode_figures
from underground_ros.core.params import QuadrotorParams, load_params
from underground_ros.core.paths import CONFIG_DIR
from underground_ros.ros import topics
from underground_ros.ros.bag import read_messages
from underground_ros.ros.conversions import flight_status_values, ns_to_seconds, seconds_to_ns, stamp_ns
from underground_ros.ros.settings import SimulatorSettings

__all__ = ["Flight", "BagFlights", "read_flights"]


def _stamp(header) -> int:
    return stamp_ns(header.stamp)


def _configured_command_timeout_s() -> float:
    """The simulator's realtime command timeout [s] in ``config/simulator.yaml`` (for bags whose status lacks it)."""
    return load_params(SimulatorSettings, "", CONFIG_DIR / "simulator.yaml").command_timeout_s


def _applied_commands(commands: dict[int, NDArray[np.float64]], step_stamps: list[int], states: NDArray[np.float64],
                      params: QuadrotorParams, timeout_ns: int) -> tuple[NDArray[np.float64], int]:
    """The commands (N, 4) the simulator applied at ``step_stamps`` [ns] from ``states`` (N+1, 12),
    and how many steps had none of their own.

    Lock-step: every step has the command stamped for it. Realtime: a step without one flew the
    latest earlier command if it is at most ``timeout_ns`` old, else the failsafe hold
    (:class:`HoverHold`, engaged where the commands stopped), as the simulator does (it flies the
    newest command stamped for that step or before it that has come; a bag cannot say whether a
    command stamped for a step came before the step was flown).
    """
    ordered = sorted(commands)
    applied = np.empty((len(step_stamps), 4))
    failsafe = HoverHold(params, load_params(FailsafeParams, "failsafe"))
    held, cursor, latest = 0, 0, None
    for index, stamp in enumerate(step_stamps):
        while cursor < len(ordered) and ordered[cursor] <= stamp:
            latest = ordered[cursor]
            cursor += 1
        held += latest != stamp
        if latest is not None and stamp - latest <= timeout_ns:
            applied[index] = commands[latest]
            failsafe.release()
        else:
            applied[index] = failsafe.command(states[index])
    return applied, held




@dataclasses.dataclass(eq=False)
class Flight:
    """One flight of a bag (arrays in the core frame, times from the flight's start).

    Attributes:
        index: the simulator's flight number (1, 2, ...).
        goal: (3,) [m; core NED].
        outcome: succeeded, collided, timed_out, preempted (a new goal came), or flying (the bag ends first).
        times: (N,) [s].
        states: (N, 12).
        controls: (N-1, 4), clamped.
        modes: the supervisor's mode per step (learned / safety / hover).
        scores: OOD score per step (empty when no monitor ran).
        plans: planned paths (M, 3) [m; map frame] published during the flight.
        status: the terminal status' values.
        steps_without_command: steps with no command stamped for them (realtime: the simulator
            flew the latest earlier command, or the failsafe hold; see :func:`_applied_commands`).
        missing_odometry: steps at the flight's end whose odometry the bag lacks (a node or the
            recorder stopped first); the flight is read up to the last recorded state.
    """

    index: int
    goal: NDArray[np.float64]
    outcome: str
    times: NDArray[np.float64]
    states: NDArray[np.float64]
    controls: NDArray[np.float64]
    modes: list[str]
    scores: NDArray[np.float64]
    plans: list[NDArray[np.float64]]
    status: dict[str, Any]
    steps_without_command: int = 0
    missing_odometry: int = 0

    def metrics(self, params: QuadrotorParams, policy: str = "") -> dict[str, Any]:
        """fly.py's fields (success, collision, outcome, t_done_s, mean_speed, path_length_m,
        mean_thrust_n, steps, mode_fractions) plus switches and OOD score statistics."""
        return {
            **flight_figures(self.outcome, self.times, self.states, self.controls, params),
            **supervised_mode_figures(self.modes, learned_mode_name(policy)),
            "ood_score": self.score_figures(),
            "steps_without_command": self.steps_without_command,
            "missing_odometry": self.missing_odometry,
        }

    def score_figures(self, threshold: float | None = None) -> dict[str, Any] | None:
        """Mean, min, max, 95th percentile of the OOD score and the fraction of steps above threshold."""
        scores = self.scores[np.isfinite(self.scores)]
        if not len(self.scores):
            return None
        from underground_ros.core.control.supervisor import SupervisorParams

        threshold = load_params(SupervisorParams, "supervisor").threshold if threshold is None else threshold
        return {
            "steps": int(len(self.scores)),
            "non_finite": int(len(self.scores) - len(scores)),
            "mean": round(float(scores.mean()), 4) if len(scores) else None,
            "min": round(float(scores.min()), 4) if len(scores) else None,
            "max": round(float(scores.max()), 4) if len(scores) else None,
            "p95": round(float(np.percentile(scores, 95)), 4) if len(scores) else None,
            "threshold": threshold,
            "fraction_above_threshold": round(float(np.mean(~(self.scores <= threshold))), 4),
        }


@dataclasses.dataclass(eq=False)
class BagFlights:
    """A bag's flights and what the viewers need (map, cloud)."""

    path: Path
    flights: list[Flight]
    custom_data: dict[str, str]
    sdf: Any = None
    cloud: NDArray[np.float32] | None = None
    topic_counts: dict[str, int] = dataclasses.field(default_factory=dict)


def _custom_data(path: Path) -> dict[str, str]:

    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return dict(info.get("custom_data") or {})


def read_flights(path: Path, with_map: bool = False) -> BagFlights:
    """Every flight in the bag at ``path``.

    Args:
        path: the bag folder.
        with_map: also decode /map/sdf and /map/cloud (for pictures).

    Raises:
        InputError: not a bag folder, or it holds no flight.
    """
    from underground_ros.ros.conversions import (
        joint_state_to_controls,
        message_to_sdf,
        odometry_to_state,
        pose_to_goal,
    )
    from underground_ros.ros.map_messages import cloud_to_points

    path = Path(path)
    if not (path / "metadata.yaml").is_file():
        raise InputError(f"{path} is not a bag folder (no metadata.yaml)")
    wanted = [topics.TASK_GOAL, topics.TASK_STATUS, topics.ODOM, topics.CMD, topics.SUPERVISOR_MODE,
              topics.OOD_SCORE, topics.PLANNER_PATH]
    if with_map:
        wanted += [topics.MAP_SDF, topics.MAP_CLOUD]
    starts: list[tuple[int, Any]] = []  # (flight number, goal msg)
    odom: dict[int, NDArray[np.float64]] = {}
    commands: dict[int, NDArray[np.float64]] = {}
    per_flight: dict[int, dict[str, list]] = {}
    ends: dict[int, tuple[str, dict[str, Any]]] = {}
    counts: dict[str, int] = {}
    result = BagFlights(path, [], _custom_data(path))
    current = 0
    try:
        messages = list(read_messages(path, wanted))
    except Exception as error:  # noqa: BLE001 - any reader failure means a damaged bag
        raise InputError(f"cannot read bag {path}: {error}") from None
    for topic, _, msg, _ in messages:
        counts[topic] = counts.get(topic, 0) + 1
        if topic == topics.TASK_GOAL:
            current += 1
            starts.append((current, msg))
            per_flight[current] = {"modes": [], "scores": [], "plans": []}
        elif topic == topics.TASK_STATUS and Outcome.ends_flight(msg.state):
            values = flight_status_values(msg)
            ends.setdefault(int(msg.flight), (msg.state, values))
        elif topic == topics.ODOM:
            odom.setdefault(_stamp(msg.header), odometry_to_state(msg))
        elif topic == topics.CMD:
            commands.setdefault(_stamp(msg.header), joint_state_to_controls(msg))
        elif current and topic == topics.SUPERVISOR_MODE:
            per_flight[current]["modes"].append(str(msg.data))
        elif current and topic == topics.OOD_SCORE:
            per_flight[current]["scores"].append(float(msg.data))
        elif current and topic == topics.PLANNER_PATH:
            per_flight[current]["plans"].append(np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                                                          for p in msg.poses]).reshape(-1, 3))
        elif topic == topics.MAP_SDF:
            result.sdf = message_to_sdf(msg)
        elif topic == topics.MAP_CLOUD:
            result.cloud = cloud_to_points(msg)
    result.topic_counts = counts
    params = load_params(QuadrotorParams, "quadrotor")
    dt_ns = seconds_to_ns(params.dt)
    configured_timeout_s = _configured_command_timeout_s()
    for number, goal_msg in starts:
        start_ns = _stamp(goal_msg.header)
        outcome, values = ends.get(number, (Outcome.FLYING, {}))
        steps = values.get("steps")
        if steps is None:  # the bag ends mid-flight: take the odometry there is
            stamps = sorted(s for s in odom if s >= start_ns)
            steps = max(len(stamps) - 1, 0)
        state_stamps = [start_ns + i * dt_ns for i in range(int(steps) + 1)]
        recorded = next((i for i, stamp in enumerate(state_stamps) if stamp not in odom), len(state_stamps))
        if recorded < 2:
            raise InputError(f"bag {path}: flight {number} has no odometry for its first steps")
        missing_odometry = len(state_stamps) - recorded
        state_stamps = state_stamps[:recorded]
        timeout_s = float(values.get("command_timeout_s", configured_timeout_s))
        states = np.array([odom[s] for s in state_stamps])
        applied, held = _applied_commands(commands, state_stamps[:-1], states, params, seconds_to_ns(timeout_s))
        bounds = (params.u_min, params.u_max)
        info = per_flight[number]
        result.flights.append(Flight(
            index=number,
            goal=pose_to_goal(goal_msg),
            outcome=outcome,
            times=ns_to_seconds(np.array(state_stamps, dtype=np.int64) - start_ns),
            states=states,
            controls=np.clip(applied, *bounds),
            modes=info["modes"][: len(applied)],
            scores=np.array(info["scores"][: len(applied)], dtype=np.float64),
            plans=info["plans"],
            status=values,
            steps_without_command=held,
            missing_odometry=missing_odometry,
        ))
    if not result.flights:
        raise InputError(f"bag {path} holds no flight (no /task/goal)")
    return result
