"""Bringup's view of the graph: it starts its run only when every node it sees is its own."""

from __future__ import annotations

import os
import time

import rclpy
from graph_harness import domain_for_tests
from rclpy.node import Node
from std_msgs.msg import Empty

from underground_ros.cli.bringup import GraphMonitor
from underground_ros.ros import topics

RUN = "ab12"


def _eventually(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


def test_the_run_starts_only_when_each_node_seen_is_a_member_of_it():
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_for_tests())
    nodes: list[Node] = []

    def node(name: str, member: bool) -> Node:
        created = Node(name, context=context)
        if member:  # as GraphNode does with a run_id
            created.create_publisher(Empty, topics.run_members(RUN), 1)
        nodes.append(created)
        return created

    try:
        monitor = GraphMonitor(["map_server", "planner"], "mppi", "", run_id=RUN, context=context)
        nodes.append(monitor.node)
        node("planner", member=True)
        foreign = node("map_server", member=False)  # another graph's, found before ours came up
        assert _eventually(lambda: {"map_server", "planner"} <= set(monitor._names_here()))
        time.sleep(0.5)
        assert not monitor.run_up() and not monitor.named_twice()
        nodes.remove(foreign)
        foreign.destroy_node()
        node("map_server", member=True)
        assert _eventually(monitor.run_up)
        node("planner", member=False)  # a second graph's node, now beside ours
        assert _eventually(lambda: monitor.named_twice() == ["planner"])
        assert not monitor.run_up()
    finally:
        for created in nodes:
            created.destroy_node()
        rclpy.try_shutdown(context=context)
