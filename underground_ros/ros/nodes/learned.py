"""What the two sampling-controller nodes (MPPI, FlowMPPI) share.

They answer the supervisor's requests like every controller node (see ``controller.py``). When a
request is not for the step right after the last one answered, the controller was not flying in
between (the safety controller was): its warm start is stale and it starts afresh from this
state, as the in-process combined controller does.
"""

from __future__ import annotations

import dataclasses

import torch
from nav_msgs.msg import Odometry
from numpy.typing import NDArray

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.mppi import warm_up_flight
from underground_ros.core.vehicle.dynamics import hover_state
from underground_ros.ros.conversions import seconds_to_ns
from underground_ros.ros.nodes.base import stamp_ns
from underground_ros.ros.nodes.controller import ControllerNode
from underground_ros.ros.params import declare_dataclass, watch_dataclass
from underground_ros.ros.settings import SamplingControllerSettings

__all__ = ["SamplingControllerNode", "WRITABLE_COST"]

WRITABLE_COST = tuple(field.name for field in dataclasses.fields(CostParams)
                      if field.name not in ("goal_term", "geodesic_stride"))
"""Every cost weight but the two that shape the goal's detour field, built once per map."""


class SamplingControllerNode(ControllerNode):
    """Base of the MPPI and FlowMPPI nodes (seed and torch threads as parameters)."""

    def __init__(self, name: str, namespace: str, **kwargs):
        super().__init__(name, namespace, **kwargs)
        self.sampling = declare_dataclass(self, "", SamplingControllerSettings)
        """The run's seed and thread count (``config/mppi.yaml``, read by both sampling nodes)."""
        if self.sampling.torch_threads > 0:
            torch.set_num_threads(self.sampling.torch_threads)
        self.dt_ns = seconds_to_ns(self.quadrotor.dt)
        self.warm_starts = 0
        self.cost = declare_dataclass(self, "cost", CostParams, writable=WRITABLE_COST)
        """The trajectory cost's weights (``config/mppi.yaml``, section ``cost``); the numeric ones
        may change while flying (``ros2 param set /mppi cost.goal_weight 5.0``)."""
        watch_dataclass(self, "cost", lambda: self.cost, self._set_cost)

    def _set_cost(self, cost: CostParams) -> None:
        """New cost weights, flown from the next step."""
        self.cost = cost
        if self.controller is not None:
            self.controller.rollout_cost.set_weights(cost)
        self.get_logger().info("cost weights changed")

    def prepare(self) -> None:
        """Before reporting ready: compile the fused rollout kernel (``FusedRolloutCost.compile``)
        and fly one warm-up step (``SampledSequenceController.warm_up``, which leaves the
        controller and its generator as they were), so that a flight's first step does not pay
        the process's first calls (FlowMPPI on Tunnels, a new goal's first step: 41 and 53 ms
        without it, 34 and 42 ms after it, the rest being the goal's detour field; later steps 14-19 ms)."""
        self.controller.rollout_cost.compile()
        start, goal = warm_up_flight(self.sdf, 4.0 * self.quadrotor.radius)
        self.controller.warm_up(hover_state(start), goal)

    def generator(self) -> torch.Generator:
        """The sampling generator, seeded as the controller factory seeds it."""
        return torch.Generator().manual_seed(self.sampling.seed)

    def answer(self, msg: Odometry, state: NDArray) -> None:
        stamp = stamp_ns(msg.header.stamp)
        if not self.needs_reset and self.last_stamp is not None and stamp != self.last_stamp + self.dt_ns:
            self.controller.reset(state, self.goal)  # back after a gap: the warm start is stale
            self.warm_starts += 1
        super().answer(msg, state)
        self.last_stamp = stamp

    def on_goal(self, msg) -> None:
        super().on_goal(msg)
        self.last_stamp = None

    last_stamp: int | None = None

    def diagnostic_values(self) -> dict[str, str]:
        return {**super().diagnostic_values(), "fresh_warm_starts": str(self.warm_starts)}
