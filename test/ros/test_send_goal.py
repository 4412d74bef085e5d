"""send_goal's wait for the graph: a goal reaches every subscriber of /goal_pose, however late discovery finds it."""

from __future__ import annotations

import threading
import time

import pytest
import rclpy
from geometry_msgs.msg import PoseStamped
from graph_harness import Harness, domain_for_tests
from rclpy.node import Node

from underground_ros.ros import topics
from underground_ros.ros.discovery import wait_for_subscribers

pytestmark = pytest.mark.ros

LATE_S = 0.4  # [s] the second subscriber appears this long after the sender is discovered


class Sender:
    """A publisher on /goal_pose in its own context (its own participant, as send_goal.py is)."""

    def __init__(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_for_tests())
        self.node = Node("send_goal", context=self.context)
        self.publisher = self.node.create_publisher(PoseStamped, topics.GOAL_POSE, topics.publisher_qos(topics.GOAL_POSE))

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


def spin_in_background(harness: Harness, stop: threading.Event) -> threading.Thread:
    def spin() -> None:
        while not stop.is_set():
            harness.executor.spin_once(timeout_sec=0.02)

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    return thread


def test_the_goal_waits_for_a_subscriber_that_appears_after_the_simulator():
    harness, sender, stop = Harness(), None, threading.Event()
    qos = topics.subscriber_qos(topics.GOAL_POSE)
    at_simulator: list = []
    at_recorder: list = []
    simulator = Node("simulator", context=harness.context)
    simulator.create_subscription(PoseStamped, topics.GOAL_POSE, at_simulator.append, qos)
    recorder = Node("recorder", context=harness.context)
    harness.executor.add_node(simulator)
    harness.executor.add_node(recorder)
    sender_seen_at: list[float] = []
    late: list = []

    def subscribe_late() -> None:  # runs in the executor's thread
        if not sender_seen_at and recorder.count_publishers(topics.GOAL_POSE) > 0:
            sender_seen_at.append(time.monotonic())
        if sender_seen_at and time.monotonic() - sender_seen_at[0] > LATE_S and not late:
            late.append(recorder.create_subscription(PoseStamped, topics.GOAL_POSE, at_recorder.append, qos))

    recorder.create_timer(0.02, subscribe_late)
    thread = spin_in_background(harness, stop)
    try:
        sender = Sender()
        assert wait_for_subscribers(sender.node, sender.publisher, "simulator", 20.0, settle_s=1.0)
        assert sender.publisher.get_subscription_count() == 2
        goal = PoseStamped()
        goal.header.frame_id = "map"
        goal.pose.position.x = 3.0
        sender.publisher.publish(goal)
        deadline = time.monotonic() + 10.0
        while (not at_simulator or not at_recorder) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(at_simulator) == 1 and len(at_recorder) == 1
        assert at_recorder[0].pose.position.x == 3.0
    finally:
        stop.set()
        thread.join(5.0)
        if sender is not None:
            sender.close()
        for node in (simulator, recorder):
            harness.executor.remove_node(node)
            node.destroy_node()
        harness.close()


def test_without_a_simulator_the_wait_gives_up():
    harness, sender, stop = Harness(), None, threading.Event()
    other = Node("planner", context=harness.context)
    other.create_subscription(PoseStamped, topics.GOAL_POSE, lambda _: None, topics.subscriber_qos(topics.GOAL_POSE))
    harness.executor.add_node(other)
    thread = spin_in_background(harness, stop)
    try:
        sender = Sender()
        started = time.monotonic()
        assert not wait_for_subscribers(sender.node, sender.publisher, "simulator", 2.0, settle_s=0.2)
        assert time.monotonic() - started >= 2.0
    finally:
        stop.set()
        thread.join(5.0)
        if sender is not None:
            sender.close()
        harness.executor.remove_node(other)
        other.destroy_node()
        harness.close()
