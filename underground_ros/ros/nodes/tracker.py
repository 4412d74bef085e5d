"""Tracker: the safety controller's AL-iLQR tracking, with its plans made by the planner node.

The node runs the core :class:`~underground_ros.core.control.safety.SafetyController` with a
:class:`RemotePlanner` as its plan source: the plan the planner node sent for exactly that start
state and goal, or "pending" (``None``). A step whose plan is pending gets no command yet
(``command`` returns ``None``, and the controller holds the request in ``pending_plan``): the
node sends ``/planner/request`` and answers the step once ``/planner/trajectory`` (stamped like
the request) is in, by asking the controller for the same step again. So the controller decides
when to re-plan (new goal, handover, large tracking error) exactly as in-process, and a
lock-step run flies the same commands as ``fly.py --controller safety``.

In realtime the simulator does not wait, so neither does the tracker: the controller flies
every step while the plan is made (``fly_while_planning``: on along the previous plan, or a
hover where the flight began) and joins the plan when it is in, and every step is answered at
once, so the supervisor never sees the safety controller go stale for want of a plan.

Retries are the supervisor's: when it asks again for a step that waits for its plan, the node
sends the plan request again (the planner answers a repeated request from its cache), so a lost
request or trajectory costs one resend period, not the flight.

Topics: ``/task/goal`` (a new flight: plan at once from its first state, taken from
``/quadrotor/odom``), ``/controller/safety/request`` (answer a step), ``/controller/safety/replan``
(the supervisor's handover: re-plan from this state, then answer it), ``/planner/trajectory``;
answers on ``/controller/safety/cmd``. Parameters: ``config/tracker.yaml`` (sections ``tracker``,
``replanning`` and ``righting``, and the node's ``realtime``) and ``config/quadrotor.yaml``.
"""

from __future__ import annotations

import dataclasses
import struct
import types

import numpy as np
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
from numpy.typing import NDArray
from rclpy.serialization import deserialize_message
from trajectory_msgs.msg import MultiDOFJointTrajectory

from underground_ros.core.control.righting import RightingParams
from underground_ros.core.control.safety import SafetyController, SafetySettings
from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import TrackerParams
from underground_ros.ros import topics
from underground_ros.ros.conversions import seconds_to_ns
from underground_ros.ros.nodes.base import run_node, stamp_ns
from underground_ros.ros.nodes.controller import ControllerNode
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.plan_messages import (
    request_message,
    serialized_stamp_ns,
    serialized_trajectory_to_plan,
)
from underground_ros.ros.settings import TrackerSettings

__all__ = ["TrackerNode", "RemotePlanner", "ReceivedPlan", "main"]


@dataclasses.dataclass(frozen=True, eq=False)
class ReceivedPlan:
    """The parts of a :class:`~underground_ros.core.planning.planner.SafetyPlan` the tracker uses.

    Attributes:
        states: (N, 12) reference states at the model rate [core frame].
        controls: (N-1, 4) reference rotor commands [-].
        min_clearance_m: smallest signed distance along the plan [m] (measured on this node's map).
    """

    states: NDArray[np.float64]
    controls: NDArray[np.float64]
    min_clearance_m: float
    converged: bool = True  # the planner sends converged plans only
    scp: object = dataclasses.field(default_factory=lambda: types.SimpleNamespace(status="converged"))


def _bytes(values: NDArray[np.float64]) -> bytes:
    return np.asarray(values, dtype=np.float64).tobytes()


class RemotePlanner:
    """The controller's plan source in the graph: plans the planner node sent (a :class:`PlanSource`).

    Args:
        exact: a plan is used only from exactly the state it was asked for (lock-step). In
            realtime the vehicle moves on while the planner works, so the latest plan to the
            goal is used from wherever the vehicle is by then.
    """

    def __init__(self, exact: bool = True) -> None:
        self.exact = exact
        self._delivered: tuple[bytes, bytes, ReceivedPlan | InputError] | None = None
        """(start state bytes, goal bytes, the answer) of the planner node's last answer."""

    def deliver(self, state: NDArray[np.float64], goal: NDArray[np.float64], result: ReceivedPlan | InputError) -> None:
        """Keep the planner node's answer for a start state (12,) and goal (3,)."""
        self._delivered = (_bytes(state), _bytes(goal), result)

    def plan(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> ReceivedPlan | None:
        """The delivered plan from ``state`` to ``goal`` (any state, in realtime), or ``None`` (pending).

        Raises:
            InputError: the planner found no usable plan.
        """
        if self._delivered is None or self._delivered[1] != _bytes(goal):
            return None
        if self.exact and self._delivered[0] != _bytes(state):
            return None
        result = self._delivered[2]
        if not self.exact:  # in realtime a plan is flown once; the next re-plan asks afresh
            self._delivered = None
        if isinstance(result, InputError):
            raise result
        return result


class TrackerNode(ControllerNode):
    """The safety controller as a node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("tracker", "safety", **kwargs)
        self.tracker = declare_dataclass(self, "tracker", TrackerParams)
        self.replanning = declare_dataclass(self, "replanning", SafetySettings)
        self.righting = declare_dataclass(self, "righting", RightingParams)
        self.settings = declare_dataclass(self, "", TrackerSettings)
        self.remote = RemotePlanner(exact=not self.settings.realtime)
        self.asked: tuple[Time, NDArray[np.float64], NDArray[np.float64]] | None = None
        """(stamp, state, goal) of the plan request the planner node has not answered yet."""
        self.asked_at_ns = 0
        """When it was last sent [ns, steady clock]."""
        self.deferred: Odometry | None = None
        """The step that waits for that answer."""
        self.plans_received = 0
        self._request = self.create_publisher(MultiDOFJointTrajectory, topics.PLANNER_REQUEST,
                                              topics.publisher_qos(topics.PLANNER_REQUEST))

    def build(self, sdf: SignedDistanceField) -> SafetyController:
        return SafetyController(self.quadrotor, self.tracker, self.replanning, self.remote,
                                fly_while_planning=self.settings.realtime, field=sdf, righting=self.righting)

    def prepare(self) -> None:
        """Load the tracker's compiled kernels before reporting ready (``SafetyController.compile``)."""
        self.controller.compile()

    def subscribe_requests(self) -> None:
        super().subscribe_requests()
        self.create_subscription(Odometry, topics.SAFETY_REPLAN, self.on_replan, topics.subscriber_qos(topics.SAFETY_REPLAN))
        # Raw: a plan is decoded from its bytes (plan_messages.serialized_trajectory_to_plan), 40x
        # faster than through rclpy's message objects.
        self.create_subscription(MultiDOFJointTrajectory, topics.PLANNER_TRAJECTORY, self.on_trajectory,
                                 topics.subscriber_qos(topics.PLANNER_TRAJECTORY), raw=True)
        # Raw: only the flight's first state is decoded, the other steps cost a stamp read.
        self.create_subscription(Odometry, topics.ODOM, self.on_odom_raw, topics.subscriber_qos(topics.ODOM), raw=True)

    # -- planning ---------------------------------------------------------------------------------

    def _ask_planner(self, msg: Odometry) -> None:
        """Send the controller's pending plan request, stamped with ``msg``'s step."""
        state, goal = self.controller.pending_plan
        self.asked = (msg.header.stamp, state, goal)
        self._send_request()

    def _send_request(self) -> None:
        """(Re)send the outstanding plan request (the planner answers a repeat from its cache)."""
        stamp, state, goal = self.asked
        self.asked_at_ns = self.steady_clock.now().nanoseconds
        self._request.publish(request_message(state, goal, stamp))

    def reset_controller(self, state: NDArray[np.float64], goal: NDArray[np.float64], msg: Odometry | None = None) -> None:
        try:
            self.controller.reset(state, goal)
        except InputError as error:  # an answer already in for this very state: the first step holds
            self.controller.request_replan()
            self.get_logger().warning(f"no plan: {error}")
            return
        if self.controller.pending_plan is not None:
            self._ask_planner(msg)

    def on_goal(self, msg) -> None:
        super().on_goal(msg)
        self.deferred = None
        self.asked = None

    def on_odom_raw(self, data: bytes) -> None:
        """Plan at once when a flight starts (the planner plans on each new goal)."""
        if not self.needs_reset or self.goal is None:
            return
        # CDR: a 4-byte encapsulation header, then header.stamp (int32 sec, uint32 nanosec).
        sec, nanosec = struct.unpack_from("<iI" if data[1] == 1 else ">iI", data, 4)
        if sec * 1_000_000_000 + nanosec == self.flight_start_ns:
            self._reset_from(deserialize_message(data, Odometry))

    def _reset_from(self, msg: Odometry) -> None:
        from underground_ros.ros.conversions import odometry_to_state

        self.needs_reset = False
        self.reset_controller(odometry_to_state(msg), self.goal, msg)

    def on_trajectory(self, data: bytes) -> None:
        """The planner's answer to our request (serialized): hand it to the controller, answer the waiting step."""
        try:
            stamp = serialized_stamp_ns(data)
        except ValueError:
            return
        if self.asked is None or stamp != stamp_ns(self.asked[0]):
            return
        _, state, goal = self.asked
        self.asked = None
        try:
            _, states, controls = serialized_trajectory_to_plan(data)
        except ValueError as error:
            result: ReceivedPlan | InputError = InputError(f"bad trajectory: {error}")
        else:
            if len(states):
                clearance = float(self.sdf.query(states[:, :3]).min())
                result = ReceivedPlan(states, controls, clearance)
                self.plans_received += 1
            else:
                result = InputError("the planner found no usable plan")
        self.remote.deliver(state, goal, result)
        if self.deferred is not None:
            deferred, self.deferred = self.deferred, None
            self.on_request(deferred)

    # -- answers ----------------------------------------------------------------------------------

    def on_request(self, msg: Odometry) -> None:
        if self.deferred is not None and stamp_ns(self.deferred.header.stamp) == stamp_ns(msg.header.stamp):
            if self.asked is not None:  # asked again: the request or its answer may be lost, so resend it
                self._send_request()
            return
        super().on_request(msg)

    def on_replan(self, msg: Odometry) -> None:
        """The supervisor's handover: re-plan from this step's state, then answer it."""
        stamp = stamp_ns(msg.header.stamp)
        if self.goal is None or stamp < self.flight_start_ns:
            return
        if not (self.last_answer is not None and self.last_answer[0] == stamp):
            self.controller.request_replan()
        self.on_request(msg)

    def answer(self, msg: Odometry, state: NDArray[np.float64]) -> None:
        if self.needs_reset:
            self._reset_from(msg)
        if self.asked is not None:  # the planner has not answered yet
            if not self.settings.realtime:  # lock-step: this step waits for the plan
                self.deferred = msg
                return
            waited = self.steady_clock.now().nanoseconds - self.asked_at_ns
            if waited >= seconds_to_ns(self.settings.resend_after_s):  # realtime: no repeated request comes
                self._send_request()
        command = self.controller.command(self.time_in_flight(msg), state)
        if command is None:  # lock-step: this step needs a plan: ask for it, answer when it is in
            self._ask_planner(msg)
            self.deferred = msg
            return
        if self.asked is None and self.controller.pending_plan is not None:  # realtime: fly on, plan meanwhile
            self._ask_planner(msg)
        self.publish_command(msg, command)

    def diagnostic_values(self) -> dict[str, str]:
        status = self.controller.status if self.controller is not None else "starting"
        return {**super().diagnostic_values(), "status": status, "plans_received": str(self.plans_received)}


def main(args=None) -> None:
    """Run the tracker (``--ros-args --params-file config/tracker.yaml``)."""
    run_node(TrackerNode, args)


if __name__ == "__main__":
    main()
