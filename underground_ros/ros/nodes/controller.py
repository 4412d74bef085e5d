"""What the three controller nodes share: answer the supervisor's requests, one step each.

The supervisor asks a controller for the command of step k by sending it that step's odometry
on ``/controller/<ns>/request``; the controller answers on ``/controller/<ns>/cmd`` with a
``JointState`` stamped like the request. A request for a step already answered gets the same
answer again (the supervisor re-asks when an answer seems lost), so a controller's internal
state (warm start, random generator) advances exactly once per answered step, which is what
makes lock-step runs repeatable. A command that is not finite is sent as it is (NaN), so the
supervisor drops this controller at once instead of waiting for it.

Goals come from ``/task/goal`` (the simulator's accepted goal, stamped with the flight's first
step): the first request of a flight resets the core controller with that step's state and the
goal, as the in-process episode runner does.

A controller that samples rollouts (``sampled_rollouts``: MPPI, FlowMPPI) also shows a few of
them on ``/controller/<ns>/rollouts`` (``visualization_msgs/MarkerArray``, map frame): every
``ROLLOUT_EVERY``-th answer, after the answer is out, and only while a subscriber other than the
recorder listens (a viewer, RViz), so a flight nobody watches, recorded or not, does no extra
work and its bag is as before. The rollouts are computed from what the step left; the commands
are the same with or without them.
"""

from __future__ import annotations

import math
import time

import numpy as np
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from numpy.typing import NDArray
from sensor_msgs.msg import JointState
from visualization_msgs.msg import MarkerArray

from underground_ros.core.mapping.frames import core_to_map_points
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams
from underground_ros.ros import topics
from underground_ros.ros.conversions import (
    ROTOR_NAMES,
    controls_to_joint_state,
    ns_to_seconds,
    odometry_to_state,
    pose_to_goal,
)
from underground_ros.ros.nodes.base import OK, GraphNode, stamp_ns
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.rollout_markers import RolloutMarkers

__all__ = ["ControllerNode", "StepTimes", "command_message", "ROLLOUT_COUNT", "ROLLOUT_EVERY"]

ROLLOUT_COUNT = 16
"""Sampled rollouts shown per publication (evenly spaced over the K samples)."""
ROLLOUT_EVERY = 4
"""Rollouts go out with every this many answers (10 Hz of sim time at 25 ms steps)."""


def command_message(command: NDArray[np.float64], stamp) -> JointState:
    """A rotor command as ``JointState``; a non-finite one goes out as it is, for the supervisor to see."""
    command = np.asarray(command, dtype=np.float64).reshape(-1)
    if command.shape == (4,) and np.all(np.isfinite(command)):
        return controls_to_joint_state(command, stamp)
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(ROTOR_NAMES)
    msg.velocity = [float(v) for v in command[:4]] + [math.nan] * max(0, 4 - command.size)
    return msg


class StepTimes:
    """Wall time of a node's computed answers [s]: the last, the mean and the largest since start."""

    def __init__(self) -> None:
        self.count = 0
        self.total_s = 0.0
        self.last_s = math.nan
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        """Count one answer that took ``seconds`` of wall time."""
        self.count += 1
        self.total_s += seconds
        self.last_s = seconds
        self.max_s = max(self.max_s, seconds)

    def diagnostic_values(self) -> dict[str, str]:
        """``step_ms_last``, ``step_ms_mean``, ``step_ms_max`` [ms], once an answer was computed."""
        if self.count == 0:
            return {}
        return {"step_ms_last": f"{1e3 * self.last_s:.2f}", "step_ms_mean": f"{1e3 * self.total_s / self.count:.2f}",
                "step_ms_max": f"{1e3 * self.max_s:.2f}"}


class ControllerNode(GraphNode):
    """Base of the tracker, MPPI and FlowMPPI nodes.

    Subclasses implement :meth:`build` (the core controller, once the map is in) and may
    override :meth:`reset_controller` and :meth:`answer`.

    Args:
        name: node name.
        namespace: ``safety``, ``learned`` or ``mppi`` (the topics ``/controller/<ns>/...``);
            ``None``: :meth:`topic_namespace` says, once the node's parameters can be read.
    """

    def __init__(self, name: str, namespace: str | None, **kwargs):
        super().__init__(name, **kwargs)
        self.namespace = namespace if namespace is not None else self.topic_namespace()
        self.quadrotor = declare_dataclass(self, "quadrotor", QuadrotorParams)
        self.controller = None
        self.goal: NDArray[np.float64] | None = None
        self.flight_start_ns = 0
        self.needs_reset = False
        self.last_answer: tuple[int, JointState] | None = None
        self.answers = 0
        self.step_times = StepTimes()
        """Wall time of each computed answer (not of a repeated one)."""
        self._cmd = self.create_publisher(JointState, topics.controller_cmd(self.namespace),
                                          topics.publisher_qos(topics.controller_cmd(self.namespace)))
        self._rollouts = None
        """The rollouts' publisher, once the controller is built and samples rollouts."""
        self._rollout_markers: RolloutMarkers | None = None
        self.rollouts_published = 0
        self.wait_for_map(self._on_map)

    def build(self, sdf: SignedDistanceField):
        """The core controller for ``sdf`` (override)."""
        raise NotImplementedError

    def topic_namespace(self) -> str:
        """The topic namespace, from the node's parameters (override when ``namespace`` is ``None``)."""
        raise NotImplementedError

    def subscribe_requests(self) -> None:
        """Subscribe to the request topics (the tracker adds its re-plan topic)."""
        self.create_subscription(Odometry, topics.controller_request(self.namespace), self.on_request,
                                 topics.subscriber_qos(topics.controller_request(self.namespace)))

    def _on_map(self, sdf: SignedDistanceField) -> None:
        self.sdf = sdf
        self.controller = self.build(sdf)
        self.prepare()
        if callable(getattr(self.controller, "sampled_rollouts", None)):
            topic = topics.controller_rollouts(self.namespace)
            self._rollouts = self.create_publisher(MarkerArray, topic, topics.publisher_qos(topic))
        # The goal subscription comes first: a goal waiting with a request is taken before it.
        self.create_subscription(PoseStamped, topics.TASK_GOAL, self.on_goal, topics.subscriber_qos(topics.TASK_GOAL))
        self.subscribe_requests()
        self.set_status(OK, "ready")

    def prepare(self) -> None:
        """Work to do once the controller is built, before the node reports ready (none here)."""

    def on_goal(self, msg: PoseStamped) -> None:
        """A new flight: remember the goal; the next request resets the controller."""
        try:
            self.goal = pose_to_goal(msg)
        except ValueError as error:
            self.get_logger().warning(f"ignored goal: {error}")
            return
        self.flight_start_ns = stamp_ns(msg.header.stamp)
        self.needs_reset = True
        self.last_answer = None

    def reset_controller(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> None:
        """Start a flight (override when the reset needs more than ``controller.reset``)."""
        self.controller.reset(state, goal)

    def on_request(self, msg: Odometry) -> None:
        """Answer the request for one step (or repeat the answer already given)."""
        stamp = stamp_ns(msg.header.stamp)
        if self.goal is None or stamp < self.flight_start_ns:
            return  # a request from before this flight
        if self.last_answer is not None and self.last_answer[0] == stamp:
            self._cmd.publish(self.last_answer[1])
            return
        try:
            state = odometry_to_state(msg)
        except ValueError as error:
            self.get_logger().warning(f"ignored request: {error}")
            return
        start = time.perf_counter()
        self.answer(msg, state)
        self.step_times.add(time.perf_counter() - start)

    def time_in_flight(self, msg: Odometry) -> float:
        """Time since the flight started [s] (what the episode runner passes to ``command``)."""
        return ns_to_seconds(stamp_ns(msg.header.stamp) - self.flight_start_ns)

    def answer(self, msg: Odometry, state: NDArray[np.float64]) -> None:
        """Compute and publish the command for ``msg``'s step (override to defer)."""
        if self.needs_reset:
            self.reset_controller(state, self.goal)
            self.needs_reset = False
        self.publish_command(msg, self.controller.command(self.time_in_flight(msg), state))

    def publish_command(self, msg: Odometry, command: NDArray[np.float64]) -> None:
        """Publish ``command`` as the answer to ``msg``'s step and remember it."""
        answer = command_message(command, msg.header.stamp)
        answer.header.frame_id = self.run_id  # the supervisor takes only this graph's answers
        self.last_answer = (stamp_ns(msg.header.stamp), answer)
        self.answers += 1
        self._cmd.publish(answer)
        if self._rollouts is not None and self.answers % ROLLOUT_EVERY == 0 and self._rollouts_watched():
            self._publish_rollouts(msg)

    def _rollouts_watched(self) -> bool:
        """Someone other than the recorder subscribes to the rollouts (a graph query only when anyone does)."""
        if self._rollouts.get_subscription_count() == 0:
            return False
        return any(info.node_name != "recorder"
                   for info in self.get_subscriptions_info_by_topic(self._rollouts.topic_name))

    def _publish_rollouts(self, msg: Odometry) -> None:
        """``ROLLOUT_COUNT`` of the step's sampled rollouts, stamped like the step's request."""
        positions, weights = self.controller.sampled_rollouts(ROLLOUT_COUNT)
        if positions.shape[0] == 0 or positions.shape[1] < 2:
            return
        if self._rollout_markers is None or self._rollout_markers.shape != positions.shape[:2]:
            self._rollout_markers = RolloutMarkers(*positions.shape[:2])
        self._rollouts.publish(self._rollout_markers.serialize(core_to_map_points(positions), weights, msg.header.stamp))
        self.rollouts_published += 1

    def diagnostic_values(self) -> dict[str, str]:
        values = {"answers": str(self.answers), "mode": str(getattr(self.controller, "mode", "")),
                  **self.step_times.diagnostic_values()}
        if self._rollouts is not None:
            values["rollouts_published"] = str(self.rollouts_published)
        return values
