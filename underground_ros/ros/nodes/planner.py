"""Planner: A* on the dilated map, the sphere corridor and SCP (``core.planning.SafetyPlanner``).

Answers each ``/planner/request`` (two-point trajectory: the state to plan from and the goal,
sent by the tracker on a new goal, on the supervisor's handover and on a large tracking error)
with ``/planner/trajectory`` stamped like the request, and shows the plan on ``/planner/path``
and its corridor on ``/planner/corridor``. A plan that did not converge or comes within the
vehicle radius of rock is not sent: the trajectory is then empty and the tracker hovers where
the vehicle is, as the in-process safety controller does. Parameters: ``config/planner.yaml``
(section ``scp``) and ``config/quadrotor.yaml``. The node runs at nice value ``niceness`` (10):
a plan takes a second or more of one core, and the control loop comes first.
"""

from __future__ import annotations

import os

import numpy as np
from nav_msgs.msg import Path
from trajectory_msgs.msg import MultiDOFJointTrajectory
from visualization_msgs.msg import MarkerArray

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams, ScpParams
from underground_ros.core.planning.planner import SafetyPlanner, plan_rejection
from underground_ros.ros import topics
from underground_ros.ros.conversions import ns_to_seconds
from underground_ros.ros.nodes.base import OK, WARN, GraphNode, run_node, stamp_ns
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.plan_messages import (
    corridor_markers,
    path_message,
    plan_to_trajectory,
    request_from_message,
)
from underground_ros.ros.settings import PlannerSettings

__all__ = ["PlannerNode", "main"]


class PlannerNode(GraphNode):
    """Plans on request; see the module docstring."""

    def __init__(self, **kwargs):
        super().__init__("planner", **kwargs)
        self.quadrotor = declare_dataclass(self, "quadrotor", QuadrotorParams)
        self.scp = declare_dataclass(self, "scp", ScpParams)
        self.settings = declare_dataclass(self, "", PlannerSettings)
        os.nice(max(0, self.settings.niceness - os.nice(0)))  # planning yields the CPU to the control loop
        self.planner: SafetyPlanner | None = None
        self.plans = 0
        self.failures = 0
        self.last_plan_s = 0.0
        self.last_reason = ""
        self._cache: tuple[bytes, MultiDOFJointTrajectory] | None = None
        self._trajectory = self.create_publisher(MultiDOFJointTrajectory, topics.PLANNER_TRAJECTORY,
                                                 topics.publisher_qos(topics.PLANNER_TRAJECTORY))
        self._path = self.create_publisher(Path, topics.PLANNER_PATH, topics.publisher_qos(topics.PLANNER_PATH))
        self._corridor = self.create_publisher(MarkerArray, topics.PLANNER_CORRIDOR,
                                               topics.publisher_qos(topics.PLANNER_CORRIDOR))
        self.wait_for_map(self._on_map)

    def _on_map(self, sdf: SignedDistanceField) -> None:
        self.planner = SafetyPlanner(sdf, self.quadrotor, self.scp)
        self.create_subscription(MultiDOFJointTrajectory, topics.PLANNER_REQUEST, self._on_request,
                                 topics.subscriber_qos(topics.PLANNER_REQUEST))
        self.set_status(OK, "ready")

    def _on_request(self, msg: MultiDOFJointTrajectory) -> None:
        try:
            state, goal = request_from_message(msg)
        except ValueError as error:
            self.get_logger().warning(f"ignored plan request: {error}")
            return
        key = state.tobytes() + goal.tobytes()
        if self._cache is not None and self._cache[0] == key:  # the same request again: same answer
            answer = self._cache[1]
            answer.header.stamp = msg.header.stamp
            self._trajectory.publish(answer)
            return
        answer = self.plan(state, goal, msg)
        self._cache = (key, answer)
        self._trajectory.publish(answer)

    def plan(self, state: np.ndarray, goal: np.ndarray, request: MultiDOFJointTrajectory) -> MultiDOFJointTrajectory:
        """Plan from ``state`` to ``goal`` [core frame]; the trajectory to publish (empty if unusable)."""
        stamp = request.header.stamp
        empty = MultiDOFJointTrajectory()
        empty.header = request.header
        try:
            plan = self.planner.plan(state, goal)
        except (InputError, RuntimeError, ValueError) as error:  # no path, bad start/goal, corridor too long
            return self._failed(empty, str(error))
        self.plans += 1
        self.last_plan_s = plan.plan_s
        self._path.publish(path_message(plan.states, stamp, self.settings.path_stride))
        self._corridor.publish(corridor_markers(plan.corridor.centers, plan.corridor.radii, stamp))
        reason = plan_rejection(plan, self.quadrotor.radius)
        if reason:
            return self._failed(empty, reason)
        self.get_logger().info(f"plan {self.plans} for step {ns_to_seconds(stamp_ns(stamp)):.3f} s: "
                               f"{len(plan.states)} steps, {plan.plan_s:.2f} s to plan")
        self.last_reason = ""
        self.set_status(OK, "ready")
        return plan_to_trajectory(plan.states, plan.controls, plan.dt, self.quadrotor.hover_command, stamp)

    def _failed(self, empty: MultiDOFJointTrajectory, reason: str) -> MultiDOFJointTrajectory:
        self.failures += 1
        self.last_reason = reason
        self.get_logger().warning(f"no usable plan: {reason}")
        self.set_status(WARN, f"last plan failed: {reason}")
        return empty

    def diagnostic_values(self) -> dict[str, str]:
        return {"plans": str(self.plans), "failures": str(self.failures), "last_plan_s": f"{self.last_plan_s:.3f}",
                "last_failure": self.last_reason}


def main(args=None) -> None:
    """Run the planner (``--ros-args --params-file config/planner.yaml``)."""
    run_node(PlannerNode, args)


if __name__ == "__main__":
    main()
