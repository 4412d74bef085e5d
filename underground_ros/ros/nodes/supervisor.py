"""Supervisor: the OOD score, the switching decision, and the one command the vehicle gets.

Each step (``/quadrotor/odom``, stamp k) the supervisor

1. computes the OOD score of the vehicle's situation (the local map, its state and the flight's
   goal; ``core.learning.ood``), publishes it on ``/ood/score``;
2. decides who flies with :class:`~underground_ros.core.control.supervisor.Supervisor` (policy
   combined, flowmppi, mppi or safety; threshold, hysteresis and dwell from
   ``config/supervisor.yaml``);
3. asks that controller for step k's command by sending it the odometry
   (``/controller/<ns>/request``; on a handover to safety ``/controller/safety/replan``, so the
   safety controller re-plans from where the vehicle is);
4. forwards the answer to ``/quadrotor/cmd`` stamped k, after ``/supervisor/mode`` (published
   with every forwarded command, so a bag holds one mode per step).

In realtime the supervisor asks one step ahead (``ask_one_step_ahead``): step k's odometry
decides step k+1 and asks for it with the state the model predicts for it (``dynamics.step``
from step k's state and the command forwarded for step k), so a controller has two periods for
its answer; the odometry of a vehicle waiting for its flight's first step (the simulator's
``realtime_start_delay_s``) decides that first step. A realtime handover to the safety controller
waits for its plan (``handover_plan_wait_s``): the learned controller flies on while the
planner plans from the handover's state, and the safety controller flies from the first step
after its plan is in (the tracker joins it where the vehicle is by then).

Only the controller that flies computes, so the graph costs what the in-process combined
controller costs. To overlap its work with the score, the controller that flew step k-1 is asked
for step k before the score is computed (a wasted answer at a switch, never a different flight).

A controller whose answer is not finite, that does not answer (lock-step: within
``answer_timeout_s`` of wall time; realtime: within ``supervisor.stale_after_s`` of sim time),
whose node is gone, or whose node sent no ``/diagnostics`` heartbeat for ``heartbeat_timeout_s``
of wall time (killed, or hung: SIGSTOP, a blocked call) is dropped for ``retry_after_s`` of sim time: the other one flies, and
with neither the vehicle flies the failsafe hold (:class:`HoverHold`: attitude and position held
where the vehicle stops braking straight ahead from where the hover began).

In realtime a controller too slow for the period would otherwise take the vehicle back every
``retry_after_s``, go stale within ``stale_after_s`` and hand it over again, each handover a new
safety plan. So a controller dropped for stale commands is tried again on probation: it is asked
beside the controller that flies, and may fly only once it has answered ``probation_steps``
steps in a row, each before the next step came; each stale drop in a row doubles the wait before
the next try, up to ``retry_after_max_s``, and the wait falls back to ``retry_after_s`` once the
controller has flown as long as it last waited.
"""

from __future__ import annotations

import math

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from numpy.typing import NDArray
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, String
from trajectory_msgs.msg import MultiDOFJointTrajectory
from underground_ros_interfaces.msg import FlightStatus

from underground_ros.core.control.failsafe import FailsafeParams, HoverHold
from underground_ros.core.control.supervisor import Decision, Mode, Supervisor, SupervisorParams
from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.episode import Outcome, mode_fractions
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.vehicle import dynamics
from underground_ros.ros import topics
from underground_ros.ros.conversions import (
    controls_to_joint_state,
    joint_state_to_controls,
    ns_to_seconds,
    ns_to_stamp,
    odometry_to_state,
    pose_to_goal,
    seconds_to_ns,
    state_to_odometry,
)
from underground_ros.ros.nodes.base import OK, GraphNode, run_node, stamp_ns
from underground_ros.ros.params import declare_dataclass, watch_dataclass
from underground_ros.ros.plan_messages import serialized_stamp_ns
from underground_ros.ros.settings import SupervisorNodeSettings

__all__ = ["SupervisorNode", "ControllerLink", "main"]

CONTROLLER_NODES = {"safety": "tracker", "learned": "flow_mppi", "mppi": "mppi"}
"""Controller namespace -> the node that answers it (bringup's node names); any other namespace
is a plugin's, answered by the ``plugin_controller`` node."""
PLUGIN_NODE = "plugin_controller"
WRITABLE_SUPERVISOR = ("threshold", "hysteresis", "min_safety_s")
"""The switching rule's parameters that may change while flying (``ros2 param set /supervisor
supervisor.threshold 4.0``): they take effect from the next step."""


class ControllerLink:
    """The supervisor's side of one controller: requests out, answers in, dropped or not.

    Args:
        node: the supervisor node.
        namespace: ``safety``, ``learned`` or ``mppi``.
        on_answer: called with ``(link, stamp_ns)`` when an answer arrives.
    """

    def __init__(self, node: SupervisorNode, namespace: str, on_answer):
        self.node = node
        self.namespace = namespace
        self.node_name = CONTROLLER_NODES.get(namespace, PLUGIN_NODE)
        """The node that answers on this link: its /diagnostics are the heartbeat."""
        request_topic = topics.controller_request(namespace)
        self._request = node.create_publisher(Odometry, request_topic, topics.publisher_qos(request_topic))
        self.request_topic = self._request.topic_name
        """The request topic's fully qualified name (in the node's namespace)."""
        self._replan = (node.create_publisher(Odometry, topics.SAFETY_REPLAN, topics.publisher_qos(topics.SAFETY_REPLAN))
                        if namespace == "safety" else None)
        self._on_answer = on_answer
        node.create_subscription(JointState, topics.controller_cmd(namespace), self._received,
                                 topics.subscriber_qos(topics.controller_cmd(namespace)))
        self.answers: dict[int, NDArray[np.float64] | None] = {}
        self.requested: dict[int, tuple[Odometry, bool, int]] = {}  # stamp -> (msg, replan, first wall ns)
        self.drops = 0
        self.reset()

    def reset(self) -> None:
        """A new flight: forget answers, requests, drops and probation."""
        self.answers.clear()
        self.requested.clear()
        self.dropped_until_ns = -1
        self.run_start: int | None = None
        self.last_answer_stamp: int | None = None
        self.stale_drops = 0
        """Realtime: drops for stale commands in a row; each doubles the wait before the next try."""
        self.wait_ns = 0
        """The wait of the last drop [ns, sim]."""
        self.on_probation = False
        """Realtime, after a stale drop: asked beside the flying controller, not flown until it keeps up."""
        self.probe_answers: set[int] = set()
        """Stamps of the probed steps it answered (finitely) before the next step came."""
        self.probation_start: int | None = None
        """Stamp of the first probe since the last drop."""
        self.flown_since: int | None = None
        """Stamp of the first step of its present run of flown steps (None: the last step was not its)."""

    def alive(self) -> bool:
        """Its node is there (subscribed to its requests) and sends heartbeats."""
        return self.node.count_subscribers(self.request_topic) > 0 and self.node.heartbeat_ok(self.node_name)

    def ok(self, stamp: int) -> bool:
        """May this controller fly step ``stamp``? (not dropped nor on probation, its node alive)."""
        return stamp >= self.dropped_until_ns and not self.on_probation and self.alive()

    def probe_due(self, stamp: int) -> bool:
        """Realtime: is this controller on probation and to be asked for step ``stamp``?"""
        return self.on_probation and stamp >= self.dropped_until_ns and self.alive()

    def drop(self, stamp: int, why: str, stale: bool = False) -> None:
        """Do not use this controller for a while: ``retry_after_s``, or after a stale drop
        (``stale``) twice the last stale drop's wait, at most ``retry_after_max_s``, on probation."""
        settings = self.node.settings
        self.wait_ns = seconds_to_ns(settings.retry_after_s)
        if stale:
            longest = seconds_to_ns(max(settings.retry_after_max_s, settings.retry_after_s))
            self.wait_ns = min(self.wait_ns * 2 ** min(self.stale_drops, 30), longest)
            self.stale_drops += 1
        self.dropped_until_ns = stamp + self.wait_ns
        self.flown_since = None
        self.run_start = None  # not stale before it is asked again
        self.end_probation(keep=stale)
        self.drops += 1
        self.node.get_logger().warning(f"dropped the {self.namespace} controller at t = {ns_to_seconds(stamp):.3f} s: {why}"
                                       + (f"; next try in {ns_to_seconds(self.wait_ns):.1f} s" if stale else ""))

    def end_probation(self, keep: bool = False) -> None:
        """Forget the probes; ``keep``: a new probation begins with the next probe."""
        self.on_probation = keep
        self.probe_answers.clear()
        self.probation_start = None

    def flew(self, stamp: int, flown: bool) -> None:
        """Whether its command flew step ``stamp``: once it has flown as long as it last waited,
        without a step of another's between, stale drops count from 0."""
        if not flown:
            self.flown_since = None
        elif self.flown_since is None:
            self.flown_since = stamp
        elif self.stale_drops and stamp - self.flown_since >= self.wait_ns:
            self.stale_drops = 0

    def request(self, msg: Odometry, replan: bool = False) -> None:
        """Ask for the command of ``msg``'s step (``replan``: re-plan from it first)."""
        stamp = stamp_ns(msg.header.stamp)
        if stamp in self.requested and not (replan and not self.requested[stamp][1]):
            return
        previous = next(iter(self.requested), None)
        if previous is None or stamp - previous > self.node.dt_ns:
            self.run_start = stamp  # asked again after a pause
        self.requested = {stamp: (msg, replan, self.node.steady_clock.now().nanoseconds)}
        (self._replan if replan else self._request).publish(msg)

    def stale(self, stamp: int, stale_ns: int) -> bool:
        """Realtime: asked for at least ``stale_ns`` and no answer that recent."""
        if self.run_start is None or stamp - self.run_start < stale_ns:
            return False
        return self.last_answer_stamp is None or stamp - self.last_answer_stamp > stale_ns

    def resend(self, stamp: int) -> None:
        """Ask again (an answer may have been lost; the controller repeats it)."""
        if stamp in self.requested:
            msg, replan, _ = self.requested[stamp]
            (self._replan if replan else self._request).publish(msg)

    def waited_s(self, stamp: int) -> float:
        """Wall time since the request for ``stamp`` went out [s] (0 if none)."""
        if stamp not in self.requested:
            return 0.0
        return ns_to_seconds(self.node.steady_clock.now().nanoseconds - self.requested[stamp][2])

    def _received(self, msg: JointState) -> None:
        if not self.node.accepts_command(msg):
            return
        stamp = stamp_ns(msg.header.stamp)
        try:
            command: NDArray[np.float64] | None = joint_state_to_controls(msg)
        except ValueError:
            command = None  # not finite (or malformed): this controller is dropped when it is asked
        self.answers = {stamp: command}
        self.last_answer_stamp = stamp
        if self.on_probation and command is not None and self.node.in_time(stamp):
            self.probe_answers.add(stamp)
        self._on_answer(self, stamp)

    def kept_up(self, stamp: int, steps: int) -> bool:
        """On probation: did it answer in time each of the ``steps`` steps before ``stamp`` whose
        answers are due by now (asking one step ahead, the step before ``stamp`` is still due)?"""
        dt, last = self.node.dt_ns, stamp - self.node.lead_ns
        return all(last - k * dt in self.probe_answers for k in range(1, steps + 1))


class SupervisorNode(GraphNode):
    """The switching node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("supervisor", **kwargs)
        self.settings = declare_dataclass(self, "", SupervisorNodeSettings)
        self.policy = self.settings.policy
        self.params = declare_dataclass(self, "supervisor", SupervisorParams, writable=WRITABLE_SUPERVISOR)
        watch_dataclass(self, "supervisor", lambda: self.params, self._set_rule)
        self.heartbeats: dict[str, int] = {}
        """Node name -> wall time [ns] of its last /diagnostics (controllers only)."""
        self.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diagnostics,
                                 topics.subscriber_qos(topics.DIAGNOSTICS))
        self.quadrotor = declare_dataclass(self, "quadrotor", QuadrotorParams)
        self.failsafe = HoverHold(self.quadrotor, declare_dataclass(self, "failsafe", FailsafeParams))
        """Hover mode's commands: attitude and position held about where it began (core/control/failsafe.py)."""
        self.dt_ns = seconds_to_ns(self.quadrotor.dt)
        self.lead_ns = self.dt_ns if self.settings.realtime and self.settings.ask_one_step_ahead else 0
        """How far the step asked for lies ahead of the latest odometry [ns, sim]: one step when
        asking one step ahead in realtime, else 0."""
        self.last_sent: tuple[int, NDArray[np.float64]] | None = None
        """This flight's newest forwarded command and its step's stamp [ns] (asking one step ahead,
        it predicts the state: when step k's odometry comes, no step after k has been asked for)."""
        self.supervisor = Supervisor(self.params, self.policy)
        self.monitor = None
        self.flying = False
        self.flight_start_ns = 0
        self.flight_number = 0
        """The simulator's number of the flight the last 'flying' or terminal status was about."""
        self.step_stamp: int | None = None
        self.odom: Odometry | None = None
        self.score: float | None = None
        self.goal: NDArray[np.float64] | None = None
        """The flight's goal [m; core NED] (the monitor scores it with the state)."""
        self.waiting: ControllerLink | None = None
        self.forwarded: JointState | None = None
        self.step_mode: str = self.supervisor.mode
        """Who flies the step decided last: the rule's mode, but the learned controller while a
        realtime handover waits for the safety plan."""
        self.handover_stamp: int | None = None
        """Realtime: the step of the handover whose safety plan is not in yet (None: none waits)."""
        self.plan_stamp = -1
        """Realtime: the stamp of the latest /planner/trajectory [ns, sim] (a plan's stamp is its request's)."""
        self.mode_counts: dict[str, int] = {}
        self.steps = 0

        self._mode = self.create_publisher(String, topics.SUPERVISOR_MODE, topics.publisher_qos(topics.SUPERVISOR_MODE))
        self._cmd = self.create_publisher(JointState, topics.CMD, topics.publisher_qos(topics.CMD))
        self._score = self.create_publisher(Float64, topics.OOD_SCORE, topics.publisher_qos(topics.OOD_SCORE))
        self.wait_for_map(self._on_map)

    # -- set-up -----------------------------------------------------------------------------------

    def _load_monitor(self, sdf: SignedDistanceField):
        import torch  # only with a monitor: a graph without one stays free of torch

        from underground_ros.core.learning.models import load_models
        from underground_ros.core.learning.ood import OodMonitor
        from underground_ros.ros.nodes.flow_mppi import model_directory

        try:
            models = load_models(model_directory(self.settings.model_dir, self.settings.world), self.quadrotor)
        except InputError as error:
            if self.policy == "combined":
                raise
            self.get_logger().info(f"no OOD score in this run: {error}")
            return None
        if self.settings.torch_threads > 0:
            torch.set_num_threads(self.settings.torch_threads)
        return OodMonitor(models, sdf, threshold=self.params.threshold)

    def _on_map(self, sdf: SignedDistanceField) -> None:
        # A policy that does not switch on the score scores only in lock-step: in realtime the score
        # (about 10 ms on a 2-core machine) would take from the period the flight needs.
        if self.policy == "combined" or (self.settings.score_all_modes and not self.settings.realtime):
            self.monitor = self._load_monitor(sdf)
        # Goal and status before odometry: a waiting goal or status is always taken first.
        self.create_subscription(PoseStamped, topics.TASK_GOAL, self._on_goal, topics.subscriber_qos(topics.TASK_GOAL))
        self.create_subscription(FlightStatus, topics.TASK_STATUS, self._on_status,
                                 topics.subscriber_qos(topics.TASK_STATUS))
        self.create_subscription(Odometry, topics.ODOM, self._on_odom, topics.subscriber_qos(topics.ODOM))
        self.learned = (None if self.policy == "safety"
                        else ControllerLink(self, topics.learned_namespace(self.policy), self._on_answer))
        self.safety = ControllerLink(self, "safety", self._on_answer)
        if self.settings.realtime and self.learned is not None and self.settings.handover_plan_wait_s > 0:
            # Raw: only the stamp is read (plan_messages.serialized_stamp_ns).
            self.create_subscription(MultiDOFJointTrajectory, topics.PLANNER_TRAJECTORY, self._on_plan,
                                     topics.subscriber_qos(topics.PLANNER_TRAJECTORY), raw=True)
        self.create_timer(0.1, self._watchdog, clock=self.steady_clock)
        self.set_status(OK, "ready")

    # -- flights ----------------------------------------------------------------------------------

    def _on_goal(self, msg: PoseStamped) -> None:
        try:
            self.goal = pose_to_goal(msg)
        except ValueError as error:  # the simulator checked it; a bad one scores as out of distribution
            self.get_logger().error(f"unreadable flight goal: {error}")
            self.goal = None
        self.flying = True
        self.flight_start_ns = stamp_ns(msg.header.stamp)
        self.supervisor.reset()
        self.step_stamp = None
        self.waiting = None
        self.forwarded = None
        self.step_mode = self.supervisor.mode
        self.handover_stamp = None
        self.last_sent = None
        self.mode_counts = {}
        for link in self._links():
            link.reset()

    def _on_status(self, msg: FlightStatus) -> None:
        # Statuses arrive in order on their one topic, but not in order with /task/goal: the
        # flight number says whether an end belongs to the flight now flying (a preempted
        # flight's end can be taken after the next flight's goal).
        flight = int(msg.flight)
        if msg.state == Outcome.FLYING:
            self.flight_number = flight
            self.flying = True
        elif Outcome.ends_flight(msg.state) and flight >= self.flight_number:
            self.flight_number = flight
            self.flying = False
            self.waiting = None

    def _links(self) -> list[ControllerLink]:
        return [link for link in (getattr(self, "learned", None), getattr(self, "safety", None)) if link is not None]

    def _link(self, mode: str) -> ControllerLink | None:
        return self.learned if mode == Mode.LEARNED else self.safety if mode == Mode.SAFETY else None

    # -- steps ------------------------------------------------------------------------------------

    def in_time(self, stamp: int) -> bool:
        """Realtime: does an answer for step ``stamp`` that comes now come before that step is flown?"""
        return self.step_stamp is not None and stamp >= self.step_stamp - self.lead_ns

    def _on_odom(self, msg: Odometry) -> None:
        stamp = stamp_ns(msg.header.stamp)
        if not self.flying:
            return
        if self.lead_ns:
            self._ask_one_step_ahead(msg, stamp)
            return
        if stamp < self.flight_start_ns:
            return
        if stamp == self.step_stamp:  # the simulator re-sent the step: our command may be lost
            if self.forwarded is not None:
                self._cmd.publish(self.forwarded)
            return
        self._step(stamp, msg)

    def _ask_one_step_ahead(self, msg: Odometry, stamp: int) -> None:
        """Realtime, one step ahead: step k's odometry decides step k+1, from the state predicted
        with the simulator's model (``core.vehicle.dynamics.step``) from step k's state and the
        command flown at k. Before the flight's first step (the vehicle waits for it, its state
        unchanged) the first odometry decides that first step, and asks the learned controller for it
        too when the safety controller flies it."""
        if stamp < self.flight_start_ns:
            if self.step_stamp is None:
                first = state_to_odometry(odometry_to_state(msg), ns_to_stamp(self.flight_start_ns))
                self._step(self.flight_start_ns, first)
                if self.learned is not None and self.waiting is not self.learned and self.learned.ok(self.flight_start_ns):
                    # Asked too while the vehicle waits, so that its flight's first answer (its
                    # reset, the goal's detour field: 200 ms in Chamber) is not paid mid-flight.
                    self.learned.request(first)
            return
        ahead = stamp + self.lead_ns
        if self.step_stamp is not None and ahead <= self.step_stamp:
            return  # decided already
        state = odometry_to_state(msg)
        predicted = dynamics.step(state, self._flown_command(stamp), self.quadrotor)
        self._step(ahead, state_to_odometry(predicted, ns_to_stamp(ahead)))

    def _flown_command(self, stamp: int) -> NDArray[np.float64]:
        """The command the simulator flies at step ``stamp`` as far as this node knows (clipped to
        the rotor limits, as the simulator clips it): the one forwarded for that step, else the
        latest forwarded before it, else the hover command."""
        known = self.last_sent is not None and self.last_sent[0] <= stamp
        command = self.last_sent[1] if known else dynamics.hover_control(self.quadrotor)
        return np.clip(command, self.quadrotor.u_min, self.quadrotor.u_max)

    def _step(self, stamp: int, msg: Odometry) -> None:
        """Decide who flies step ``stamp`` from ``msg`` (its odometry, or the state predicted for it) and ask."""
        self.step_stamp, self.odom, self.forwarded, self.waiting = stamp, msg, None, None
        early = self._link(self.step_mode)
        if early is not None and early.ok(stamp):
            early.request(msg)  # overlap the controller's work with the score
        if self.settings.realtime:
            self._probe(stamp, msg)
        self.score = None
        if self.monitor is not None:
            state = odometry_to_state(msg)
            self.score = math.nan if self.goal is None else self.monitor.score(state, self.goal)
            self._score.publish(Float64(data=float(self.score)))
        self._decide()

    def _decide(self) -> None:
        stamp, msg = self.step_stamp, self.odom
        learned_ok = self.learned is not None and self.learned.ok(stamp)
        decision = self.supervisor.update(ns_to_seconds(stamp), self.score, learned_ok, self.safety.ok(stamp))
        self.step_mode = decision.mode
        if self._awaits_safety_plan(stamp, decision, learned_ok):
            self.safety.request(msg, replan=decision.handover)  # it plans meanwhile; its answers wait
            self.step_mode = Mode.LEARNED
        link = self._link(self.step_mode)
        if link is None:
            self.waiting = None  # a dropped controller's late answer must not fly as the hover's
            self._forward(self.step_mode, self.failsafe.command(odometry_to_state(msg)))
            return
        self.failsafe.release()
        link.request(msg, replan=decision.handover and link is self.safety)
        self.waiting = link
        if self.settings.realtime:
            if link.stale(stamp - self.lead_ns, seconds_to_ns(self.params.stale_after_s)):
                link.drop(stamp, f"no fresh command for {self.params.stale_after_s} s", stale=True)
                self._decide()
            return
        if stamp in link.answers:
            self._on_answer(link, stamp)

    def _awaits_safety_plan(self, stamp: int, decision: Decision, learned_ok: bool) -> bool:
        """Realtime: does the rule's safety mode wait for the plan of its handover (asked at
        ``handover_stamp``), the learned controller (``learned_ok``) flying on meanwhile, at most
        ``handover_plan_wait_s``? A safety controller taken over at speed flies a braking hover
        until its plan is in, and at 7 m/s that hover flipped the vehicle (Tunnels task 0)."""
        if (not self.settings.realtime or self.settings.handover_plan_wait_s <= 0 or decision.mode != Mode.SAFETY
                or not learned_ok):
            self.handover_stamp = None
            return False
        if decision.handover:
            self.handover_stamp = stamp
            self.get_logger().info(f"handover at t = {ns_to_seconds(stamp):.3f} s: the learned controller flies on "
                                   "until the safety plan is in")
        if self.handover_stamp is None:
            return False
        if self.plan_stamp >= self.handover_stamp:
            self.get_logger().info(f"safety plan in {ns_to_seconds(stamp - self.handover_stamp):.3f} s after the "
                                   "handover: the safety controller flies")
            self.handover_stamp = None
            return False
        if stamp - self.handover_stamp >= seconds_to_ns(self.settings.handover_plan_wait_s):
            self.get_logger().warning(f"no safety plan {self.settings.handover_plan_wait_s} s after the handover "
                                      f"at t = {ns_to_seconds(self.handover_stamp):.3f} s: the safety controller flies")
            self.handover_stamp = None
            return False
        return True

    def _on_plan(self, data: bytes) -> None:
        try:
            self.plan_stamp = max(self.plan_stamp, serialized_stamp_ns(data))
        except ValueError:
            return

    def _probe(self, stamp: int, msg: Odometry) -> None:
        """Realtime: ask a controller on probation for this step beside the one that flies. It may fly
        again once it has answered ``probation_steps`` steps in a row, each before the next step
        came; it is dropped again (a longer wait) when its command goes stale or it has not kept up
        within four times that many steps."""
        steps = self.settings.probation_steps
        for link in self._links():
            if not link.probe_due(stamp):
                continue
            if link.probation_start is None:
                link.probation_start = stamp
            probed = (stamp - link.probation_start) // self.dt_ns
            previous = next(iter(link.requested), None)
            if previous is None or stamp - previous > self.dt_ns:
                link.request(msg)  # the first probe, or the first after missed steps: not judged on the gap
            elif probed >= steps and link.kept_up(stamp, steps):
                link.end_probation()  # flies from this step on, if the rule picks it
            elif link.stale(stamp - self.lead_ns, seconds_to_ns(self.params.stale_after_s)):
                link.drop(stamp, f"on probation, no fresh command for {self.params.stale_after_s} s", stale=True)
            elif probed >= 4 * steps:
                link.drop(stamp, f"on probation, it did not answer {steps} steps in a row in time", stale=True)
            else:
                link.request(msg)

    def _on_answer(self, link: ControllerLink, stamp: int) -> None:
        if self.settings.realtime:
            self._on_answer_realtime(link, stamp)
            return
        if link is not self.waiting or stamp != self.step_stamp or self.forwarded is not None:
            return
        command = link.answers.get(stamp)
        if command is None:
            link.drop(stamp, "its command is not finite")
            self._decide()
            return
        self._forward(self.step_mode, command)

    def _on_answer_realtime(self, link: ControllerLink, stamp: int) -> None:
        if link is not self.waiting or self.step_stamp is None:
            return
        command = link.answers.get(stamp)
        if command is None:
            link.drop(self.step_stamp, "its command is not finite")
            self._decide()
        elif self.step_stamp - stamp <= seconds_to_ns(self.params.stale_after_s):
            self._forward(self.step_mode, command, stamp)

    def _forward(self, mode: str, command: NDArray[np.float64], stamp: int | None = None) -> None:
        stamp = self.step_stamp if stamp is None else stamp
        self.waiting = None if not self.settings.realtime else self.waiting
        flying = self._link(mode)
        for link in self._links():
            link.flew(self.step_stamp, link is flying)
        self.mode_counts[mode] = self.mode_counts.get(mode, 0) + 1
        self.steps += 1
        self.forwarded = controls_to_joint_state(command, self.odom.header.stamp if stamp == self.step_stamp
                                                 else ns_to_stamp(stamp))
        self.forwarded.header.frame_id = self.run_id  # the simulator takes only this graph's commands
        if self.lead_ns and (self.last_sent is None or stamp >= self.last_sent[0]):
            self.last_sent = (stamp, command)
        self._cmd.publish(self.forwarded)  # first: the simulator's next step waits for it
        self._mode.publish(String(data=mode))

    def _set_rule(self, params: SupervisorParams) -> None:
        """A changed switching rule, in effect from the next step (the monitor's threshold too)."""
        self.params = params
        self.supervisor.params = params
        if self.monitor is not None:
            self.monitor.threshold = params.threshold
        self.get_logger().info(f"switching rule now: threshold {params.threshold}, hysteresis {params.hysteresis}, "
                               f"min_safety_s {params.min_safety_s}")

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        now = self.steady_clock.now().nanoseconds
        for status in msg.status:
            if status.name in CONTROLLER_NODES.values() or status.name == PLUGIN_NODE:
                self.heartbeats[status.name] = now

    def heartbeat_ok(self, name: str) -> bool:
        """Whether the node ``name`` is alive: no heartbeat seen yet (it may not report), or one recent enough."""
        last = self.heartbeats.get(name)
        return last is None or self.steady_clock.now().nanoseconds - last <= seconds_to_ns(self.settings.heartbeat_timeout_s)

    def _watchdog(self) -> None:
        link, stamp = self.waiting, self.step_stamp
        if link is None or stamp is None or not self.flying:
            return
        if self.settings.realtime:
            return  # staleness is judged on the next odometry (sim time)
        if link.node.count_subscribers(link.request_topic) == 0:
            link.drop(stamp, "its node is gone")
            self._decide()
            return
        if not self.heartbeat_ok(link.node_name):
            link.drop(stamp, f"no heartbeat from {link.node_name} in {self.settings.heartbeat_timeout_s} s")
            self._decide()
            return
        waited = link.waited_s(stamp)
        if waited >= self.settings.answer_timeout_s:
            link.drop(stamp, f"no answer in {waited:.0f} s")
            self._decide()
        elif waited >= self.settings.resend_after_s and int(waited / self.settings.resend_after_s) > int((waited - 0.1) / self.settings.resend_after_s):
            link.resend(stamp)

    def diagnostic_values(self) -> dict[str, str]:
        values = {"policy": self.policy, "mode": self.supervisor.mode, "switches": str(self.supervisor.switches),
                  "monitor": "on" if self.monitor is not None else "off"}
        values.update({f"fraction_{mode}": f"{share:.3f}" for mode, share in mode_fractions(self.mode_counts).items()})
        if self.score is not None and math.isfinite(self.score):
            values["ood_score"] = f"{self.score:.3f}"
        return values




def main(args=None) -> None:
    """Run the supervisor (``--ros-args --params-file config/supervisor.yaml``)."""
    run_node(SupervisorNode, args)


if __name__ == "__main__":
    main()
