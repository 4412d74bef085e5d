"""QoS profiles of the topic table in docs/NODES.md ("Topics"), one named constant per kind.

Publishers and subscribers of a topic must use the same profile; :data:`TOPIC_QOS` says which
profile each topic of the graph uses, so a node writes ``TOPIC_QOS["/quadrotor/odom"]`` instead
of repeating the numbers.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = ["STREAM_QOS", "COMMAND_QOS", "GOAL_QOS", "LATCHED_QOS", "STATUS_QOS", "STATUS_WRITER_QOS", "DEFAULT_QOS", "TOPIC_QOS"]

STREAM_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)
"""Reliable, volatile, depth 1: the lock-step streams (/clock, odometry, requests, OOD score)."""

COMMAND_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
)
"""Reliable, volatile, depth 100: the rotor commands (/quadrotor/cmd, /controller/<ns>/cmd). A reader
drops commands without the graph's run token as it takes them; at depth 1, a flood of them
(840 messages a second) pushed the step's one real command out of the queue before it was
taken, and the lock-step flight waited for the simulator's re-publication (2 s) at each such step."""

GOAL_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)
"""Reliable, volatile, depth 10: /goal_pose (goals sent in a burst are all kept)."""

LATCHED_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)
"""Reliable, transient local, depth 1: the last message reaches late subscribers (map, plan, mode)."""

STATUS_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)
"""Reliable, transient local, depth 10: /task/status. A preempted flight's terminal status and the
next flight's 'flying' go out back to back; with depth 1 a reader that had not taken the first
would never see it. Late subscribers get the last ten, in order (readers match them by flight
number and goal stamp)."""

STATUS_WRITER_QOS = LATCHED_QOS
"""The simulator's side of /task/status: reliable, transient local, depth 1 (readers keep
:data:`STATUS_QOS`'s 10). The simulator waits for every reader's acknowledgement of a status
before it goes on, and Fast DDS 2.14's writer asks for acknowledgements with each sample only
while its history is full: with a history of 10 the first nine statuses were acknowledged only at
its periodic heartbeat, up to the simulator's 2 s wait per status (measured 0.3-2.0 s, against
6 ms at depth 1). Since the simulator waits for the acknowledgement of each status before the next,
the writer's one sample is never replaced unread; a late subscriber gets the last status."""

DEFAULT_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
)
"""The ROS 2 default (reliable, volatile, depth 10): /diagnostics."""

TOPIC_QOS: dict[str, QoSProfile] = {
    "/clock": STREAM_QOS,
    "/quadrotor/odom": STREAM_QOS,
    "/quadrotor/cmd": COMMAND_QOS,
    "/controller/safety/cmd": COMMAND_QOS,
    "/controller/learned/cmd": COMMAND_QOS,
    "/controller/mppi/cmd": COMMAND_QOS,
    "/goal_pose": GOAL_QOS,
    "/map/sdf": LATCHED_QOS,
    "/map/cloud": LATCHED_QOS,
    "/planner/trajectory": LATCHED_QOS,
    "/planner/path": LATCHED_QOS,
    "/planner/corridor": LATCHED_QOS,
    "/ood/score": STREAM_QOS,
    "/supervisor/mode": LATCHED_QOS,
    "/task/status": STATUS_QOS,
    "/diagnostics": DEFAULT_QOS,
    "/tf": STREAM_QOS,
    "/tf_static": LATCHED_QOS,
}
"""Profile of every topic in docs/NODES.md's table."""
