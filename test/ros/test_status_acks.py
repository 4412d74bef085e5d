"""The simulator waits for every reader's acknowledgement of each /task/status: it must come at once.

With Fast DDS 2.14 a reliable writer asks for acknowledgements with each sample only while its
history is full; at the readers' depth of 10 the first statuses were acknowledged only at the
periodic heartbeat, so each wait ran into the simulator's 2 s timeout (and the lock-step flight
waited with it). The reader runs in another process: within one process the middleware delivers
without the acknowledgement protocol.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import rclpy
from graph_harness import domain_for_tests
from rclpy.duration import Duration
from underground_ros_interfaces.msg import FlightStatus

from underground_ros.ros import topics

_READER = textwrap.dedent("""
    import sys, time
    import rclpy
    from underground_ros_interfaces.msg import FlightStatus
    from underground_ros.ros import topics
    rclpy.init(domain_id=int(sys.argv[1]))
    node = rclpy.create_node("status_reader")
    node.create_subscription(FlightStatus, topics.TASK_STATUS, lambda msg: None, topics.subscriber_qos(topics.TASK_STATUS))
    end = time.monotonic() + float(sys.argv[2])
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    rclpy.try_shutdown()
""")


def test_each_status_is_acknowledged_by_a_reader_in_another_process_well_within_the_wait():
    domain = domain_for_tests()
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    reader = subprocess.Popen([sys.executable, "-c", _READER, str(domain), "30"], env=env)
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = rclpy.create_node("status_writer", context=context)
        publisher = node.create_publisher(FlightStatus, topics.TASK_STATUS, topics.publisher_qos(topics.TASK_STATUS))
        deadline = time.monotonic() + 20.0
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert publisher.get_subscription_count() == 1, "the reader process never matched"
        time.sleep(0.5)  # discovery settles both ways
        acknowledged = []
        for flight in range(1, 5):
            publisher.publish(FlightStatus(state="flying", flight=flight))
            acknowledged.append(publisher.wait_for_all_acked(Duration(seconds=0.5)))
        assert all(acknowledged), f"statuses not acknowledged within 0.5 s: {acknowledged}"
    finally:
        rclpy.try_shutdown(context=context)
        reader.kill()
        reader.wait()
