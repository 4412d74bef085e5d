"""MPPI node: the Gaussian MPPI baseline (``core.control.mppi``) answering ``/controller/mppi/request``.

Parameters: ``config/mppi.yaml`` (sections ``mppi`` and ``cost``), ``config/quadrotor.yaml``,
``seed`` and ``torch_threads``. Built exactly as the controller factory builds it, so a
lock-step run flies the commands of ``fly.py --controller mppi`` with the same seed.
"""

from __future__ import annotations

from underground_ros.core.control.mppi import MppiController, MppiParams
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.ros.nodes.base import run_node
from underground_ros.ros.nodes.learned import SamplingControllerNode
from underground_ros.ros.params import declare_dataclass

__all__ = ["MppiNode", "main"]


class MppiNode(SamplingControllerNode):
    """The MPPI baseline as a node."""

    def __init__(self, **kwargs):
        super().__init__("mppi", "mppi", **kwargs)
        self.mppi = declare_dataclass(self, "mppi", MppiParams)

    def build(self, sdf: SignedDistanceField) -> MppiController:
        return MppiController(sdf, self.quadrotor, self.mppi, self.cost, self.generator())


def main(args=None) -> None:
    """Run the MPPI node (``--ros-args --params-file config/mppi.yaml``)."""
    run_node(MppiNode, args)


if __name__ == "__main__":
    main()
