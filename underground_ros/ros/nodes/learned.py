"""What the two sampling-controller nodes (MPPI, FlowMPPI) share.

They answer the supervisor's requests like every controller node (see ``controller.py``). When a
request is not for the step right after the last one answered, the controller was not flying in
between (the safety controller was): its warm start is stale and it starts afresh from this
state, as the in-process combined controller does.
"""

from __future__ import annotations

import torch
from nav_msgs.msg import Odometry
from numpy.typing import NDArray

from underground_ros.ros.nodes.base import stamp_ns
from underground_ros.ros.nodes.controller import ControllerNode

__all__ = ["SamplingControllerNode"]


class SamplingControllerNode(ControllerNode):
    """Base of the MPPI and FlowMPPI nodes (seed and torch threads as parameters)."""

    def __init__(self, name: str, namespace: str, **kwargs):
        super().__init__(name, namespace, **kwargs)
        self.seed = self.declare_value("seed", 0, "Seed of the controller's sampling generator (as fly.py --seed).")
        threads = self.declare_value("torch_threads", 0, "Torch intra-op threads (0 = torch's default, as fly.py).")
        if threads > 0:
            torch.set_num_threads(threads)
        self.dt_ns = int(round(self.quadrotor.dt * 1e9))
        self.warm_starts = 0

    def generator(self) -> torch.Generator:
        """The sampling generator, seeded as the controller factory seeds it."""
        return torch.Generator().manual_seed(self.seed)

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
