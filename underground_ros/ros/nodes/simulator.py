"""Simulator: the core quadrotor model, the task judge, /clock and /quadrotor/odom.

Lock-step (default): the simulator publishes ``/clock`` and ``/quadrotor/odom`` for step k and
advances only when the ``/quadrotor/cmd`` stamped for step k arrives, so a run is the same
whatever the CPU speed. ``realtime: true`` steps on the wall clock with the latest command
(the failsafe hold, :class:`HoverHold`, when it is older than ``command_timeout_s``); a command
that comes before its step (the supervisor asks one step ahead) is kept and flown at that step.
A realtime step flown with anything but the command stamped for that very step (an older
command, or the failsafe) counts as *stale*; the counts per flight are in the final
``/task/status`` (``stale_steps``, ``failsafe_steps``; always 0 in lock-step). In realtime a
flight whose goal comes while the vehicle waits starts ``realtime_start_delay_s`` later (its
``/task/goal`` is stamped with that first step; the vehicle waits on, unmoved, as between
flights), so its first command can be ready for its first step; a goal that replaces a flight
in the air starts at the next step, as in lock-step.

Goals arrive on ``/goal_pose`` (``PoseStamped`` in ``map``; with ``ground_goals_keep_altitude``
one at z = 0, as RViz's goal tool sends, is flown at the vehicle's current altitude). A goal that is not finite, not in
``map``, without a unit quaternion, outside the map or within the vehicle radius of rock is rejected on ``/task/status``
with the reason, and the vehicle keeps doing what it did. An accepted goal starts a flight from
the current state (the start, or where the last flight ended; after a collision the vehicle is
put back at the start): the simulator latches it on ``/task/goal`` stamped with the flight's
first step, then publishes that step's odometry. Collisions and success follow the paper's
rules (``core.evaluation.episode.TaskJudge``); the final ``/task/status`` carries the flight's figures
(``core.evaluation.episode.flight_figures`` on the simulator's exact states). Between flights sim time
stands still in lock-step.

The fly-to-goal action (``/fly_to_goal``, ``underground_ros_interfaces/action/FlyToGoal``) is
a second way in: its goal is checked and flown exactly as a ``/goal_pose`` goal (a rejected one
is aborted with the reason in its result), its feedback (every ``feedback_period_s`` of sim time)
says the distance to go, the supervisor's mode and the OOD score, and its result is the flight's
terminal ``FlightStatus``. Cancelling ends the flight at once with the outcome ``canceled``; the
vehicle then waits where it is, as after any flight (sim time stands still in lock-step). A
flight ended by a newer goal aborts the action with ``preempted``.

tf (REP-105): ``/tf_static`` holds ``map -> odom`` (the identity: the simulator's odometry is
exact), ``/tf`` gets ``odom -> base_link`` with every odometry message, the same pose at the same
stamp.

Ordering: ``/task/goal`` and ``/task/status`` are acknowledged by every subscriber before the
step's odometry goes out, and the consumers create those subscriptions before the odometry's,
so a node always knows the flight an odometry message belongs to.
"""

from __future__ import annotations

import copy
import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from numpy.typing import NDArray
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.action.server import ServerGoalHandle
from rclpy.duration import Duration
from rclpy.task import Future
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from tf2_msgs.msg import TFMessage
from underground_ros_interfaces.action import FlyToGoal
from underground_ros_interfaces.msg import FlightStatus

from underground_ros.core.control.failsafe import FailsafeParams, HoverHold
from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.episode import EpisodeRules, Outcome, TaskJudge, flight_figures
from underground_ros.core.mapping.frames import core_to_map_points, map_to_core_points
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.vehicle import dynamics
from underground_ros.ros import topics
from underground_ros.ros.conversions import (
    flight_status_message,
    goal_to_pose,
    identity_transform,
    joint_state_to_controls,
    ns_to_seconds,
    ns_to_stamp,
    pose_to_goal,
    seconds_to_ns,
    state_to_odometry,
    state_to_transform,
)
from underground_ros.ros.nodes.base import OK, GraphNode, run_node, stamp_ns
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.settings import SimulatorSettings

__all__ = ["SimulatorNode", "check_goal", "main", "IDLE", "REJECTED"]

IDLE = "idle"
REJECTED = "rejected"
_ACK_TIMEOUT = Duration(seconds=2.0)
_MAX_COMMANDS_AHEAD = 64
"""Realtime: at most this many commands kept for steps still to come (a runaway sender cannot grow it)."""


def check_goal(msg: PoseStamped, sdf: SignedDistanceField, radius: float) -> NDArray[np.float64]:
    """The goal (3,) [m; core NED] of a ``/goal_pose`` message, or why it cannot be flown.

    Raises:
        InputError: not in frame ``map``, not finite, outside the map, or within ``radius`` of rock.
    """
    try:
        goal = pose_to_goal(msg)
    except ValueError as error:
        raise InputError(str(error)) from None
    shown = ", ".join(f"{v:.3f}" for v in core_to_map_points(goal))
    if np.any(goal < sdf.lower) or np.any(goal > sdf.upper):
        raise InputError(f"goal ({shown}) is outside the map")
    clearance = float(sdf.query(goal))
    if clearance <= radius:
        where = "inside an obstacle" if clearance <= 0.0 else f"{clearance:.2f} m from rock, within the vehicle radius"
        raise InputError(f"goal ({shown}) is {where}")
    return goal


class SimulatorNode(GraphNode):
    """The true model in the loop; see the module docstring for the protocol."""

    def __init__(self, **kwargs):
        super().__init__("simulator", **kwargs)
        self.quadrotor = declare_dataclass(self, "quadrotor", QuadrotorParams)
        self.rules = declare_dataclass(self, "rules", EpisodeRules)
        self.settings = declare_dataclass(self, "", SimulatorSettings)
        failsafe = declare_dataclass(self, "failsafe", FailsafeParams)
        self.start = self._start_position(self.settings.start)
        self.dt_ns = seconds_to_ns(self.quadrotor.dt)
        self.failsafe = HoverHold(self.quadrotor, failsafe)
        """Realtime: what flies when no command came for ``command_timeout_s`` (core/control/failsafe.py)."""

        self.sdf: SignedDistanceField | None = None
        self.step_index = 0
        self.state = dynamics.hover_state(self.start)
        self.status = IDLE
        self.collided = False
        self.judge: TaskJudge | None = None
        self.flight_start = 0
        self.flight_states: list[NDArray[np.float64]] = []
        self.flight_controls: list[NDArray[np.float64]] = []
        self.goal: NDArray[np.float64] | None = None
        self.goal_stamp_ns = 0
        self.pending_goal: tuple[NDArray[np.float64], int] | None = None
        self.latest_command: tuple[NDArray[np.float64], int] | None = None
        """Realtime: the latest command stamped for a step already begun, and its stamp [ns]."""
        self.commands_ahead: dict[int, NDArray[np.float64]] = {}
        """Realtime: commands that came before their step (stamp [ns] -> command)."""
        self.last_publish_ns = 0
        self.flights = 0
        self.stale_steps = 0
        self.failsafe_steps = 0
        """Realtime steps of the current flight flown without the command stamped for them."""
        self._last_goal: tuple | None = None
        self.action_goal: tuple[ServerGoalHandle, Future] | None = None
        """The fly-to-goal action goal of the current flight, and the future its result goes into."""
        self.pending_action: tuple[ServerGoalHandle, Future] | None = None
        self.mode = ""
        self.ood_score = math.nan
        self.last_feedback_step = 0

        self._clock_pub = self.create_publisher(Clock, topics.CLOCK, topics.publisher_qos(topics.CLOCK))
        self._odom = self.create_publisher(Odometry, topics.ODOM, topics.publisher_qos(topics.ODOM))
        self._status = self.create_publisher(FlightStatus, topics.TASK_STATUS, topics.publisher_qos(topics.TASK_STATUS))
        self._task_goal = self.create_publisher(PoseStamped, topics.TASK_GOAL, topics.publisher_qos(topics.TASK_GOAL))
        self._tf = self.create_publisher(TFMessage, topics.TF, topics.publisher_qos(topics.TF))
        self._tf_static = self.create_publisher(TFMessage, topics.TF_STATIC, topics.publisher_qos(topics.TF_STATIC))
        self.wait_for_map(self._on_map)

    def on_run_started(self) -> None:
        self._tf_static.publish(TFMessage(transforms=[identity_transform(self.stamp())]))

    def _start_position(self, start: list[float]) -> NDArray[np.float64]:
        if len(start) == 3 and all(math.isfinite(v) for v in start):
            return map_to_core_points(start)
        if not self.settings.world:
            raise InputError("simulator needs a start position (parameter start) or a world with stored tasks")
        from underground_ros.core.evaluation.tasks import load_tasks

        return load_tasks(self.settings.world)[0].start.copy()

    # -- time and publishing --------------------------------------------------------------------

    def stamp(self) -> Time:
        """Stamp of the current step."""
        return ns_to_stamp(self.step_index * self.dt_ns)

    @property
    def time_s(self) -> float:
        """Sim time of the current step [s]."""
        return ns_to_seconds(self.step_index * self.dt_ns)

    def _publish_state(self) -> None:
        stamp = self.stamp()
        # The odometry first: it is what the next step waits for (the supervisor asks a controller
        # from it); /clock goes to every node and would delay it.
        self._odom.publish(state_to_odometry(self.state, stamp))
        self._clock_pub.publish(Clock(clock=stamp))
        self._tf.publish(TFMessage(transforms=[state_to_transform(self.state, stamp)]))
        self.last_publish_ns = self.steady_clock.now().nanoseconds

    def _publish_status(self, outcome: str, wait: bool = True, **values: object) -> None:
        """Publish ``outcome`` on /task/status; ``wait``: until every reader has it (at most 2 s)."""
        goal = None if self.goal is None else core_to_map_points(self.goal).tolist()
        status = flight_status_message(outcome, {"goal": goal, "goal_stamp_ns": self.goal_stamp_ns,
                                                 "flight": self.flights, **values}, self.stamp())
        self._status.publish(status)
        if Outcome.ends_flight(outcome) and self.action_goal is not None:
            _, result = self.action_goal
            self.action_goal = None
            result.set_result(status)
        if outcome != REJECTED:
            self.status = outcome
        if wait:
            self._status.wait_for_all_acked(_ACK_TIMEOUT)

    # -- callbacks ------------------------------------------------------------------------------

    def _on_map(self, sdf: SignedDistanceField) -> None:
        self.sdf = sdf
        self.create_subscription(PoseStamped, topics.GOAL_POSE, self._on_goal, topics.subscriber_qos(topics.GOAL_POSE))
        self.create_subscription(JointState, topics.CMD, self._on_command, topics.subscriber_qos(topics.CMD))
        self.create_subscription(String, topics.SUPERVISOR_MODE, self._on_mode, topics.subscriber_qos(topics.SUPERVISOR_MODE))
        self.create_subscription(Float64, topics.OOD_SCORE, self._on_score, topics.subscriber_qos(topics.OOD_SCORE))
        self._action = ActionServer(self, FlyToGoal, topics.relative(topics.FLY_TO_GOAL), self._execute_action,
                                    goal_callback=self._on_action_goal, cancel_callback=self._on_action_cancel)
        if self.settings.realtime:
            self.create_timer(self.quadrotor.dt, self._realtime_tick, clock=self.steady_clock)
        else:
            self.create_timer(0.25, self._watchdog, clock=self.steady_clock)
        self._publish_status(IDLE)
        self._publish_state()
        self.set_status(OK, "ready")

    def _on_goal(self, msg: PoseStamped) -> None:
        goal_stamp = stamp_ns(msg.header.stamp)
        position = msg.pose.position
        key = (goal_stamp, msg.header.frame_id, repr((position.x, position.y, position.z)))
        if key == self._last_goal:
            return  # the same goal again (a sender re-sends until it is acknowledged)
        self._last_goal = key
        if self.settings.ground_goals_keep_altitude and position.z == 0.0:
            msg = copy.deepcopy(msg)
            msg.pose.position.z = float(core_to_map_points(self.state[0:3])[2])  # RViz's goal tool sends z = 0
        self._accept_goal(msg)

    def _accept_goal(self, msg: PoseStamped, action: tuple[ServerGoalHandle, Future] | None = None) -> str | None:
        """Fly ``msg``'s goal (now, or at the next step boundary during a flight); the reason it
        was rejected, or None. ``action``: the action goal whose result the flight will give."""
        goal_stamp = stamp_ns(msg.header.stamp)
        try:
            goal = check_goal(msg, self.sdf, self.quadrotor.radius)
        except InputError as error:
            self.get_logger().warning(f"goal rejected: {error}")
            self._publish_status(REJECTED, reason=str(error), goal=None, goal_stamp_ns=goal_stamp)
            return str(error)
        if self.status == Outcome.FLYING and self.step_index < self.flight_start:
            self._end_flight(Outcome.PREEMPTED, publish_final_state=False)  # replaced before its first step
        if self.status == Outcome.FLYING:
            if self.pending_action is not None:  # a goal that never flew: the newer one replaces it
                self.pending_action[1].set_result(None)
            self.pending_goal = (goal, goal_stamp)  # takes effect at the next step boundary
            self.pending_action = action
        else:
            self.action_goal = action
            self._start_flight(goal, goal_stamp, self.start_delay_steps())
            self._publish_state()
        return None

    # -- the fly-to-goal action -----------------------------------------------------------------

    def _on_mode(self, msg: String) -> None:
        self.mode = msg.data

    def _on_score(self, msg: Float64) -> None:
        self.ood_score = msg.data

    def _on_action_goal(self, request: FlyToGoal.Goal) -> GoalResponse:
        return GoalResponse.ACCEPT  # checked in _execute_action, which can say why in the result

    def _on_action_cancel(self, handle: ServerGoalHandle) -> CancelResponse:
        """Cancel: the goal's flight ends now (``canceled``); a goal still waiting for the step
        boundary is dropped."""
        if self.action_goal is not None and self.action_goal[0] is handle and self.status == Outcome.FLYING:
            self.get_logger().info(f"flight {self.flights}: cancelled by its action client")
            self._end_flight(Outcome.CANCELED, publish_final_state=False)
        elif self.pending_action is not None and self.pending_action[0] is handle:
            self.pending_action[1].set_result(None)
            self.pending_action = None
            self.pending_goal = None
        return CancelResponse.ACCEPT

    async def _execute_action(self, handle: ServerGoalHandle) -> FlyToGoal.Result:
        """Fly the action's goal; the result is the flight's terminal status."""
        result = Future()
        reason = self._accept_goal(handle.request.goal, (handle, result))
        if reason is not None:
            handle.abort()
            return FlyToGoal.Result(status=flight_status_message(
                REJECTED, {"reason": reason, "flight": self.flights,
                           "goal_stamp_ns": stamp_ns(handle.request.goal.header.stamp)}, self.stamp()))
        status: FlightStatus | None = await result
        if status is None:  # dropped before it flew (cancelled, or replaced by a newer goal)
            status = flight_status_message(Outcome.CANCELED if handle.is_cancel_requested else Outcome.PREEMPTED,
                                           {"reason": "the goal was dropped before it flew", "flight": self.flights},
                                           self.stamp())
        if status.state == Outcome.SUCCEEDED:
            handle.succeed()
        elif handle.is_cancel_requested:
            handle.canceled()
        else:
            handle.abort()
        return FlyToGoal.Result(status=status)

    def _send_feedback(self) -> None:
        """Feedback to the action client of the flight, every ``feedback_period_s`` of sim time."""
        if self.action_goal is None or self.goal is None:
            return
        if (self.step_index - self.last_feedback_step) * self.quadrotor.dt < self.settings.feedback_period_s - 1e-9:
            return
        self.last_feedback_step = self.step_index
        feedback = FlyToGoal.Feedback(
            distance_to_goal_m=float(np.linalg.norm(self.state[0:3] - self.goal)), active_controller=self.mode,
            ood_score=float(self.ood_score), elapsed_s=(self.step_index - self.flight_start) * self.quadrotor.dt)
        self.action_goal[0].publish_feedback(feedback)

    def start_delay_steps(self) -> int:
        """Steps a flight begun while the vehicle waits waits on (realtime: ``realtime_start_delay_s``)."""
        return round(self.settings.realtime_start_delay_s / self.quadrotor.dt) if self.settings.realtime else 0

    def _start_flight(self, goal: NDArray[np.float64], goal_stamp: int, delay_steps: int = 0) -> None:
        """Start the flight to ``goal``, its first step ``delay_steps`` from now (the vehicle waits till then)."""
        if self.collided:
            self.state = dynamics.hover_state(self.start)  # a crashed vehicle is put back at the start
            self.collided = False
        self.goal, self.goal_stamp_ns = goal, goal_stamp
        self.flights += 1
        self.judge = TaskJudge(self.sdf, goal, self.quadrotor, self.rules)
        self.flight_start = self.last_feedback_step = self.step_index + delay_steps
        self.flight_states = [self.state.copy()]
        self.flight_controls = []
        self.latest_command = None
        self.commands_ahead.clear()
        self.stale_steps = 0
        self.failsafe_steps = 0
        self.failsafe.release()
        self._task_goal.publish(goal_to_pose(goal, ns_to_stamp(self.flight_start * self.dt_ns)))
        self._task_goal.wait_for_all_acked(_ACK_TIMEOUT)
        self.get_logger().info(f"flight {self.flights} to {core_to_map_points(goal).round(3).tolist()} (map) "
                               f"at t = {ns_to_seconds(self.flight_start * self.dt_ns):.3f} s")
        outcome = self.judge.judge(0, self.state)
        if outcome == Outcome.FLYING:
            self._publish_status(Outcome.FLYING)
        else:
            self._end_flight(outcome)

    def _on_command(self, msg: JointState) -> None:
        if not self.accepts_command(msg):
            return
        try:
            command = joint_state_to_controls(msg)
        except ValueError as error:
            self.get_logger().warning(f"ignored rotor command: {error}")
            return
        if self.settings.realtime:
            stamp = stamp_ns(msg.header.stamp)
            if stamp > self.step_index * self.dt_ns:  # early: kept for its step
                if len(self.commands_ahead) < _MAX_COMMANDS_AHEAD:
                    self.commands_ahead[stamp] = command
            elif self.latest_command is None or stamp >= self.latest_command[1]:
                self.latest_command = (command, stamp)
            return
        if self.status != Outcome.FLYING or stamp_ns(msg.header.stamp) != self.step_index * self.dt_ns:
            return  # not the command of the step we wait for (a duplicate, or from before a pause)
        self._advance(command)
        if self.status == Outcome.FLYING:
            self._publish_state()

    def _advance(self, command: NDArray[np.float64]) -> None:
        """Apply ``command`` for one step, judge, and start a pending goal's flight."""
        command = np.clip(command, self.quadrotor.u_min, self.quadrotor.u_max)
        self.state = dynamics.step(self.state, command, self.quadrotor)
        self.step_index += 1
        self.flight_states.append(self.state.copy())
        self.flight_controls.append(command)
        outcome = self.judge.judge(self.step_index - self.flight_start, self.state)
        if outcome != Outcome.FLYING:
            self._end_flight(outcome)
        elif self.pending_goal is not None:
            # The next flight starts from this very state at this step: its odometry opens it.
            self._end_flight(Outcome.PREEMPTED, publish_final_state=False)
        if self.pending_goal is not None:
            goal, goal_stamp = self.pending_goal
            self.pending_goal = None
            self.action_goal, self.pending_action = self.pending_action, None
            self._start_flight(goal, goal_stamp)
            if self.status != Outcome.FLYING:
                self._publish_state()
        if self.status == Outcome.FLYING:
            self._send_feedback()

    def _end_flight(self, outcome: str, publish_final_state: bool = True) -> None:
        self.collided = outcome == Outcome.COLLIDED
        states = np.array(self.flight_states)
        controls = np.array(self.flight_controls).reshape(-1, 4)
        times = np.arange(len(states)) * self.quadrotor.dt
        figures = flight_figures(outcome, times, states, controls, self.quadrotor)
        del figures["outcome"]  # the status's message
        duration_s = round(float(times[-1]), 4) if len(times) else 0.0
        # The status first (readers take it before the state: nothing asks a command for a step
        # that will not be flown), then the final state that closes the flight's odometry, and
        # only then the wait for the readers: a graph stopped on the status still gets the state.
        self._publish_status(outcome, wait=False, **figures, duration_s=duration_s,
                             stale_steps=self.stale_steps, failsafe_steps=self.failsafe_steps,
                             foreign_commands=self.foreign_commands,
                             command_timeout_s=self.settings.command_timeout_s)
        if publish_final_state:
            self._publish_state()
        self._status.wait_for_all_acked(_ACK_TIMEOUT)
        self.get_logger().info(f"flight {self.flights}: {outcome} after {duration_s:.2f} s")

    def _watchdog(self) -> None:
        if self.status != Outcome.FLYING:
            return
        waited = ns_to_seconds(self.steady_clock.now().nanoseconds - self.last_publish_ns)
        if waited >= self.settings.resend_after_s:
            self.get_logger().warning(f"no command for step {self.step_index} after {waited:.1f} s: re-publishing it")
            self._publish_state()

    def _realtime_tick(self) -> None:
        if self.status == Outcome.FLYING and self.step_index < self.flight_start:
            self.step_index += 1  # the vehicle waits for the flight's first step
            self._publish_state()
        elif self.status == Outcome.FLYING:
            command = None
            step_stamp = self.step_index * self.dt_ns
            due = [stamp for stamp in self.commands_ahead if stamp <= step_stamp]
            if due:
                latest = max(due)
                if self.latest_command is None or latest >= self.latest_command[1]:
                    self.latest_command = (self.commands_ahead[latest], latest)
                for stamp in due:
                    del self.commands_ahead[stamp]
            fresh = False
            if self.latest_command is not None:
                latest, stamp = self.latest_command
                fresh = stamp == step_stamp
                if step_stamp - stamp <= seconds_to_ns(self.settings.command_timeout_s):
                    command = latest
            if not fresh:
                self.stale_steps += 1
            if command is None:  # no controller for command_timeout_s: hold attitude and position
                command = self.failsafe.command(self.state)
                self.failsafe_steps += 1
            else:
                self.failsafe.release()
            self._advance(command)
            if self.status == Outcome.FLYING:
                self._publish_state()
        else:
            self.step_index += 1  # sim time runs with the wall clock; the vehicle waits
            self._publish_state()

    def diagnostic_values(self) -> dict[str, str]:
        return {"status": self.status, "t_s": f"{self.time_s:.3f}", "step": str(self.step_index),
                "flights": str(self.flights), "mode": "realtime" if self.settings.realtime else "lock-step",
                "stale_steps": str(self.stale_steps)}


def main(args=None) -> None:
    """Run the simulator (``--ros-args --params-file config/simulator.yaml``)."""
    run_node(SimulatorNode, args)


if __name__ == "__main__":
    main()
