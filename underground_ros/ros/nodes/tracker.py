"""Tracker: the safety controller's AL-iLQR tracking, with its plans made by the planner node.

The node runs the core :class:`~underground_ros.core.control.safety.SafetyController` unchanged
except for where its plans come from: its planner is a :class:`RemotePlanner`, which returns the
plan the planner node sent for exactly that start state and goal, or raises
:class:`PlanPending`. The node then sends ``/planner/request`` and answers the step once
``/planner/trajectory`` (stamped like the request) is in, by asking the controller to re-plan
from the same state again. So the controller decides when to re-plan (new goal, handover, large
tracking error) exactly as in-process, and a lock-step run flies the same commands as
``fly.py --controller safety``.

Topics: ``/task/goal`` (a new flight: plan at once from its first state, taken from
``/quadrotor/odom``), ``/controller/safety/request`` (answer a step), ``/controller/safety/replan``
(the supervisor's handover: re-plan from this state, then answer it), ``/planner/trajectory``;
answers on ``/controller/safety/cmd``. Parameters: ``config/tracker.yaml`` (section ``tracker``),
``config/planner.yaml`` (``scp``, for the controller's own checks) and ``config/quadrotor.yaml``.
"""

from __future__ import annotations

import dataclasses
import struct
import types

import numpy as np
from nav_msgs.msg import Odometry
from numpy.typing import NDArray
from rclpy.serialization import deserialize_message
from trajectory_msgs.msg import MultiDOFJointTrajectory

from underground_ros.core.control.safety import SafetyController
from underground_ros.core.errors import InputError
from underground_ros.core.params import ScpParams, TrackerParams
from underground_ros.core.sdf import SignedDistanceField
from underground_ros.ros import topics
from underground_ros.ros.nodes.base import run_node, stamp_ns
from underground_ros.ros.nodes.controller import ControllerNode
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.plan_messages import request_message, trajectory_to_plan

__all__ = ["TrackerNode", "RemotePlanner", "PlanPending", "ReceivedPlan", "main"]


class PlanPending(Exception):  # noqa: N818 - a signal, not an error
    """The controller asked for a plan the planner node has not sent yet.

    Attributes:
        state: (12,) start state [core frame].
        goal: (3,) goal [m; core NED].
    """

    def __init__(self, state: NDArray[np.float64], goal: NDArray[np.float64]):
        super().__init__("plan pending")
        self.state = state
        self.goal = goal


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


def _key(state: NDArray[np.float64], goal: NDArray[np.float64]) -> bytes:
    return np.asarray(state, dtype=np.float64).tobytes() + np.asarray(goal, dtype=np.float64).tobytes()


class RemotePlanner:
    """Stands in for ``SafetyPlanner`` inside the controller: plans come from the planner node.

    Args:
        exact: a plan is used only from exactly the state it was asked for (lock-step). In
            realtime the vehicle moves on while the planner works, so the latest plan to the
            goal is used from wherever the vehicle is by then.
    """

    def __init__(self, exact: bool = True) -> None:
        self.exact = exact
        self._results: dict[bytes, ReceivedPlan | InputError] = {}
        self._latest: dict[bytes, ReceivedPlan | InputError] = {}

    def deliver(self, state: NDArray[np.float64], goal: NDArray[np.float64], result: ReceivedPlan | InputError) -> None:
        """Store the planner node's answer for a start state and goal (only the latest few are kept)."""
        self._results[_key(state, goal)] = result
        self._latest = {np.asarray(goal, dtype=np.float64).tobytes(): result}
        while len(self._results) > 4:
            self._results.pop(next(iter(self._results)))

    def plan(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> ReceivedPlan:
        """The delivered plan from exactly ``state`` to ``goal``.

        Raises:
            PlanPending: none was delivered yet.
            InputError: the planner found no usable plan.
        """
        result = self._results.get(_key(state, goal))
        if result is None and not self.exact:
            result = self._latest.pop(np.asarray(goal, dtype=np.float64).tobytes(), None)
        if result is None:
            raise PlanPending(np.array(state, dtype=np.float64), np.array(goal, dtype=np.float64))
        if isinstance(result, InputError):
            raise result
        return result


class TrackerNode(ControllerNode):
    """The safety controller as a node; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("tracker", "safety", **kwargs)
        self.scp = declare_dataclass(self, "scp", ScpParams)
        self.tracker = declare_dataclass(self, "tracker", TrackerParams)
        realtime = self.declare_value("realtime", False, "The simulator steps on the wall clock: fly the latest plan from where the vehicle is.")
        self.remote = RemotePlanner(exact=not realtime)
        self.plan_missing = False
        self.waiting: tuple[int, NDArray[np.float64], NDArray[np.float64]] | None = None  # stamp, state, goal
        self.pending: Odometry | None = None
        self.plans_received = 0
        self._request = self.create_publisher(MultiDOFJointTrajectory, topics.PLANNER_REQUEST,
                                              topics.publisher_qos(topics.PLANNER_REQUEST))

    def build(self, sdf: SignedDistanceField) -> SafetyController:
        controller = SafetyController(sdf, self.quadrotor, self.scp, self.tracker)
        controller.planner = self.remote
        return controller

    def subscribe_requests(self) -> None:
        super().subscribe_requests()
        self.create_subscription(Odometry, topics.SAFETY_REPLAN, self.on_replan, topics.subscriber_qos(topics.SAFETY_REPLAN))
        self.create_subscription(MultiDOFJointTrajectory, topics.PLANNER_TRAJECTORY, self.on_trajectory,
                                 topics.subscriber_qos(topics.PLANNER_TRAJECTORY))
        # Raw: only the flight's first state is decoded, the other steps cost a stamp read.
        self.create_subscription(Odometry, topics.ODOM, self.on_odom_raw, topics.subscriber_qos(topics.ODOM), raw=True)

    # -- planning ---------------------------------------------------------------------------------

    def _ask_planner(self, pending: PlanPending, msg: Odometry) -> None:
        self.plan_missing = True
        stamp = stamp_ns(msg.header.stamp)
        if self.waiting is not None and _key(self.waiting[1], self.waiting[2]) == _key(pending.state, pending.goal):
            return  # already asked for this one
        self.waiting = (stamp, pending.state, pending.goal)
        self._request.publish(request_message(pending.state, pending.goal, msg.header.stamp))

    def reset_controller(self, state: NDArray[np.float64], goal: NDArray[np.float64], msg: Odometry | None = None) -> None:
        try:
            self.controller.reset(state, goal)
        except PlanPending as pending:
            self._ask_planner(pending, msg)
        except InputError as error:  # a delivered failure for this very state: the next answer holds
            self.plan_missing = True
            self.get_logger().warning(f"no plan: {error}")

    def on_goal(self, msg) -> None:
        super().on_goal(msg)
        self.pending = None
        self.waiting = None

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

    def on_trajectory(self, msg: MultiDOFJointTrajectory) -> None:
        """The planner's answer to our request: hand it to the controller, answer a waiting step."""
        if self.waiting is None or stamp_ns(msg.header.stamp) != self.waiting[0]:
            return
        _, state, goal = self.waiting
        self.waiting = None
        if msg.points:
            try:
                states, controls = trajectory_to_plan(msg)
            except ValueError as error:
                result: ReceivedPlan | InputError = InputError(f"bad trajectory: {error}")
            else:
                clearance = float(self.sdf.query(states[:, :3]).min())
                result = ReceivedPlan(states, controls, clearance)
                self.plans_received += 1
        else:
            result = InputError("the planner found no usable plan")
        self.remote.deliver(state, goal, result)
        if self.pending is not None:
            pending, self.pending = self.pending, None
            self.on_request(pending)

    # -- answers ----------------------------------------------------------------------------------

    def on_request(self, msg: Odometry) -> None:
        if self.pending is not None and stamp_ns(self.pending.header.stamp) == stamp_ns(msg.header.stamp):
            return  # still waiting for this step's plan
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
        if self.waiting is not None:
            self.pending = msg
            return
        if self.plan_missing:
            self.controller.request_replan()
        try:
            command = self.controller.command(self.time_in_flight(msg), state)
        except PlanPending as pending:
            self._ask_planner(pending, msg)
            self.pending = msg
            return
        self.plan_missing = False
        self.publish_command(msg, command)

    def diagnostic_values(self) -> dict[str, str]:
        status = self.controller.status if self.controller is not None else "starting"
        return {**super().diagnostic_values(), "status": status, "plans_received": str(self.plans_received)}


def main(args=None) -> None:
    """Run the tracker (``--ros-args --params-file config/tracker.yaml``)."""
    run_node(TrackerNode, args)


if __name__ == "__main__":
    main()
