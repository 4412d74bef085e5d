"""FlowMPPI node: MPPI with the learned flow proposal, answering ``/controller/learned/request``.

Parameters: ``config/flow_mppi.yaml`` (section ``flow_mppi``), ``config/mppi.yaml`` (section
``cost``, the cost the flow was trained with), ``config/quadrotor.yaml``, ``world`` and
``model_dir`` (the trained model; default: the shipped model of the world's pair), ``seed`` and
``torch_threads``. A missing or corrupt model stops the node with a one-line error (exit 2).
"""

from __future__ import annotations

from pathlib import Path

from underground_ros.core.control.flow_mppi import FlowMppiController, FlowMppiParams
from underground_ros.core.learning.models import default_model_dir, load_models
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.ros.nodes.base import run_node
from underground_ros.ros.nodes.learned import SamplingControllerNode
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.settings import FlowMppiNodeSettings

__all__ = ["FlowMppiNode", "main", "model_directory"]


def model_directory(model_dir: str, world: str) -> Path:
    """The model directory a node uses: ``model_dir`` when set, else the world's shipped model.

    Raises:
        ModelError: neither is available.
    """
    return Path(model_dir) if model_dir else default_model_dir(world)


class FlowMppiNode(SamplingControllerNode):
    """FlowMPPI as a node."""

    def __init__(self, **kwargs):
        super().__init__("flow_mppi", "learned", **kwargs)
        self.settings = declare_dataclass(self, "", FlowMppiNodeSettings)
        self.params = declare_dataclass(self, "flow_mppi", FlowMppiParams)
        self.models = load_models(model_directory(self.settings.model_dir, self.settings.world), self.quadrotor)

    def build(self, sdf: SignedDistanceField) -> FlowMppiController:
        return FlowMppiController(sdf, self.quadrotor, self.params, self.cost, self.models, self.generator())

    def diagnostic_values(self) -> dict[str, str]:
        return {**super().diagnostic_values(), "model": str(self.models.directory)}


def main(args=None) -> None:
    """Run the FlowMPPI node (``--ros-args --params-file config/flow_mppi.yaml``)."""
    run_node(FlowMppiNode, args)


if __name__ == "__main__":
    main()
