"""The node graph: one module per node, each with a ``main()`` (see docs/NODES.md).

simulator, map_server, planner, tracker, flow_mppi, mppi, supervisor, recorder.
"""

NODE_NAMES = ("simulator", "map_server", "planner", "tracker", "flow_mppi", "mppi", "supervisor", "recorder")
"""Every node of the graph, by its ROS node name (also its module and its config/<name>.yaml)."""

__all__ = ["NODE_NAMES"]
