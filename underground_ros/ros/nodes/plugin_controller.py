"""The node that runs a controller from another package (a ``ControllerPlugin``).

It answers the supervisor's requests on ``/controller/<name>/request`` with the commands of
the plugin's core controller, as every controller node does (one answer per step, a repeated
request gets the same answer, the controller is reset at each new flight). The
supervisor flies it with the policy of the same name, the safety controller catching it when
it fails. Parameters: ``config/plugin_controller.yaml`` (``controller``, ``seed``,
``torch_threads``) and ``config/quadrotor.yaml``.
"""

from __future__ import annotations

import torch

from underground_ros.core.control.plugins import controller_plugins
from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.ros.nodes.base import run_node
from underground_ros.ros.nodes.controller import ControllerNode
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.settings import PluginControllerSettings

__all__ = ["PluginControllerNode", "main"]


class PluginControllerNode(ControllerNode):
    """A plugin's controller as a node; its topic namespace is the plugin's name."""

    def __init__(self, **kwargs):
        super().__init__("plugin_controller", None, **kwargs)
        if self.settings.torch_threads > 0:
            torch.set_num_threads(self.settings.torch_threads)

    def topic_namespace(self) -> str:
        """The plugin's name (parameter ``controller``), checked against the installed plugins."""
        self.settings = declare_dataclass(self, "", PluginControllerSettings)
        plugins = controller_plugins()
        if self.settings.controller not in plugins:
            known = ", ".join(plugins) or "none installed"
            raise InputError(f"no controller plugin named '{self.settings.controller}' (plugins: {known})")
        self.plugin = plugins[self.settings.controller]
        return self.settings.controller

    def build(self, sdf: SignedDistanceField):
        return self.plugin.build(sdf, self.quadrotor, self.settings.seed)

    def diagnostic_values(self) -> dict[str, str]:
        return {**super().diagnostic_values(), "controller": self.namespace}


def main(args=None) -> None:
    """Run the plugin controller node (``--ros-args --params-file config/plugin_controller.yaml``)."""
    run_node(PluginControllerNode, args)


if __name__ == "__main__":
    main()
