"""``send_goal.py X Y Z [--wait] [--timeout S] [--domain-id N] --json``: fly the graph to a goal.

Publishes a ``geometry_msgs/PoseStamped`` in frame ``map`` (z up) on /goal_pose, stamped with the
wall clock so the simulator's /task/status can say which goal it answers. With ``--wait`` it
reports the outcome: exit 0 when the flight succeeded, 1 when it collided, timed out or was
preempted by a newer goal (or no answer came), 2 when the simulator rejected the goal (not
finite, not in ``map``, no unit quaternion, outside the map or inside an obstacle; the vehicle
keeps hovering), with the reason. The goal goes out once
every subscriber of /goal_pose the graph knows (the recorder among them) is matched.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

from underground_ros.cli.common import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, emit
from underground_ros.core.errors import InputError

__all__ = ["main", "send_goal"]


def send_goal(goal: Sequence[float], frame: str, wait: bool, timeout_s: float) -> tuple[int, dict[str, Any]]:
    """Publish the goal; with ``wait``, follow /task/status until its outcome. Returns (exit code, report)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from geometry_msgs.msg import PoseStamped

    from underground_ros.core.evaluation.episode import Outcome
    from underground_ros.ros import topics
    from underground_ros.ros.conversions import diagnostic_values, ns_to_stamp
    from underground_ros.ros.discovery import wait_for_subscribers

    rclpy.init(args=[])
    node = rclpy.create_node("send_goal")
    statuses: list[DiagnosticStatus] = []
    try:
        node.create_subscription(DiagnosticStatus, topics.TASK_STATUS, statuses.append,
                                 topics.subscriber_qos(topics.TASK_STATUS))
        publisher = node.create_publisher(PoseStamped, topics.GOAL_POSE, topics.publisher_qos(topics.GOAL_POSE))
        if not wait_for_subscribers(node, publisher, topics.GOAL_POSE, "simulator", min(timeout_s, 30.0)):
            return EXIT_FAILED, {"sent": False, "error": "no simulator subscribes to /goal_pose (is bringup running?)"}
        stamp_ns = time.time_ns()
        msg = PoseStamped()
        msg.header.frame_id = frame
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in goal)
        msg.pose.orientation.w = 1.0
        publisher.publish(msg)
        report: dict[str, Any] = {"sent": True, "goal": [float(v) for v in goal], "frame": frame, "stamp_ns": stamp_ns}
        deadline = time.monotonic() + timeout_s
        sent_at, answered = time.monotonic(), False
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
            if not answered and time.monotonic() - sent_at > 2.0:
                # A just-matched simulator may miss the first copy; it ignores repeats.
                publisher.publish(msg)
                sent_at = time.monotonic()
            while statuses:
                status = statuses.pop(0)
                values = diagnostic_values(status)
                if status.message == "rejected" and values.get("rejected_goal_stamp_ns") == stamp_ns:
                    answered = True
                    return EXIT_BAD_INPUT, {**report, "accepted": False, "outcome": "rejected", "reason": values.get("reason")}
                if values.get("goal_stamp_ns") != stamp_ns:
                    continue
                answered = True
                report["accepted"] = True
                if not wait:
                    return EXIT_OK, report
                if Outcome.ends_flight(status.message):
                    figures = {k: v for k, v in values.items() if k not in ("goal_stamp_ns", "goal")}
                    report.update(outcome=status.message, **figures)
                    return (EXIT_OK if status.message == Outcome.SUCCEEDED else EXIT_FAILED), report
        return EXIT_FAILED, {**report, "outcome": "no_answer", "error": f"no outcome within {timeout_s} s"}
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def main(argv: Sequence[str] | None = None) -> int:
    """Send one goal; report its outcome with --wait."""
    parser = argparse.ArgumentParser(prog="send_goal.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    # Three positionals rather than one with nargs=3: argparse cannot format a tuple metavar for
    # a positional, and --help and every usage error would end in a traceback.
    for axis in "xyz":
        parser.add_argument(axis, type=float, metavar=axis.upper(), help=f"goal {axis} [m; map frame, z up]")
    parser.add_argument("--wait", action="store_true", help="wait for the flight's outcome")
    parser.add_argument("--timeout", type=float, default=900.0, help="wall seconds to wait for the outcome")
    parser.add_argument("--frame", default="map", help="frame_id of the pose (the simulator accepts only map)")
    parser.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID of the graph")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    goal = [args.x, args.y, args.z]
    if not all(math.isfinite(v) for v in goal):
        raise InputError(f"the goal must be three finite numbers, got {goal}")
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise InputError(f"--timeout must be a positive number of seconds, got {args.timeout}")
    if args.domain_id is not None:
        if not 0 <= args.domain_id <= 101:
            raise InputError(f"--domain-id must be in 0..101, got {args.domain_id}")
        os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    code, report = send_goal(goal, args.frame, args.wait, args.timeout)
    if code == EXIT_BAD_INPUT:
        print(f"error: goal rejected: {report.get('reason')}", file=sys.stderr)
    emit(report, args.json)
    return code


def run() -> None:
    """``scripts/send_goal.py``, ``python -m underground_ros.cli.send_goal`` and the installed
    ``underground_ros_send_goal``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
