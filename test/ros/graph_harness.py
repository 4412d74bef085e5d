"""In-process harness for node tests: a private context, a probe node, and a small box map."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node

from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.ros import topics
from underground_ros.ros.conversions import sdf_to_message

__all__ = ["Harness", "box_field", "domain_for_tests"]


def domain_for_tests() -> int:
    """A ROS domain of this test process (no cross-talk with other runs on the machine)."""
    return 30 + os.getpid() % 60


def box_field() -> SignedDistanceField:
    """An 8 m box of free space inside 0.4 m of rock, 0.2 m voxels [core NED, origin (0, 0, 0)]."""
    occupied = np.ones((40, 40, 40), dtype=bool)
    occupied[2:-2, 2:-2, 2:-2] = False
    return SignedDistanceField.from_grid(VoxelGrid(occupied, origin=np.zeros(3), resolution=0.2))


class Harness:
    """Nodes under test and a probe node that publishes inputs and collects outputs."""

    def __init__(self) -> None:
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_for_tests())
        self.executor = SingleThreadedExecutor(context=self.context)
        self.probe = Node("probe", context=self.context)
        self.executor.add_node(self.probe)
        self.nodes: list[Node] = []
        self._publishers = {}

    def add(self, factory: Callable[..., Node], start_run: bool = True, **overrides) -> Node:
        """Create a node of the graph in this context with parameter overrides and, with
        ``start_run``, start its run as ``run_node`` does (with a ``run_id`` override, after
        publishing that token as bringup does); without, the caller starts it."""
        from rclpy.parameter import Parameter
        from std_msgs.msg import String

        node = factory(context=self.context,
                       parameter_overrides=[Parameter(name, value=value) for name, value in overrides.items()])
        self.nodes.append(node)
        if start_run:
            if overrides.get("run_id"):
                self.publish(topics.RUN_START, String(data=overrides["run_id"]))
            self.start(node)
        return node

    def start(self, node: Node) -> None:
        """Start ``node``'s run (``GraphNode.start_run``: it may wait for its token), then spin it with the graph."""
        from underground_ros.ros.nodes.base import GraphNode

        if isinstance(node, GraphNode):
            node.start_run()
        self.executor.add_node(node)

    def listen(self, topic: str, msg_type) -> list:
        """Collect every message on ``topic`` from now on (with the graph's QoS)."""
        received: list = []
        self.probe.create_subscription(msg_type, topic, received.append, topics.subscriber_qos(topic))
        return received

    def publish(self, topic: str, msg) -> None:
        from rclpy.qos import DurabilityPolicy

        if topic not in self._publishers:
            profile = topics.publisher_qos(topic)
            self._publishers[topic] = self.probe.create_publisher(type(msg), topic, profile)
            if profile.durability != DurabilityPolicy.TRANSIENT_LOCAL:  # latched ones reach late subscribers
                self.spin_until(lambda: self._publishers[topic].get_subscription_count() > 0, 10.0)
        self._publishers[topic].publish(msg)

    def publish_map(self, field: SignedDistanceField) -> None:
        self.publish(topics.MAP_SDF, sdf_to_message(field))

    def spin_until(self, condition: Callable[[], bool], timeout_s: float = 30.0) -> bool:
        """Spin until ``condition()`` holds (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while not condition():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        for node in self.nodes:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        self.probe.destroy_node()
        self.executor.shutdown()
        self.context.try_shutdown()
