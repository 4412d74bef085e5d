"""``send_goal.py X Y Z [--wait] [--cancel-after S] [--timeout S] [--domain-id N] [--namespace NAME] --json``:
fly the graph (the one in ``/NAME`` with ``--namespace``) to a goal.

Sends the goal (``geometry_msgs/PoseStamped`` in frame ``map``, z up, stamped with the wall
clock) through the simulator's fly-to-goal action (``/fly_to_goal``). Feedback (the distance to
go, the active controller, the OOD score) is printed to stderr about once a wall second.
Without ``--wait`` it returns once the flight has started (its first feedback). With ``--wait``
it reports the outcome: exit 0 when the flight succeeded, 1 when it collided, timed out or was
preempted by a newer goal (or no answer came), 2 when the simulator rejected the goal (not
finite, not in ``map``, no unit quaternion, outside the map or inside an obstacle; the vehicle
keeps doing what it did), with the reason. ``--cancel-after S`` (S seconds of flight, sim time,
as the feedback counts them) or Ctrl-C cancels the goal:
the flight ends there with the outcome ``canceled`` and the vehicle waits where it is; a cancel
this command asked for exits 0.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

from underground_ros.cli.common import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, checked_namespace, emit
from underground_ros.core.errors import InputError

__all__ = ["main", "send_goal", "FEEDBACK_PRINT_PERIOD_S"]

FEEDBACK_PRINT_PERIOD_S = 1.0
"""Wall seconds between two feedback lines on stderr."""
_CANCEL_WAIT_S = 30.0


def _status_report(status) -> dict[str, Any]:
    """The outcome and figures of a ``FlightStatus`` (the action's result) for the JSON report."""
    from underground_ros.ros.conversions import flight_status_values

    values = flight_status_values(status)
    return {"outcome": status.state, **{k: v for k, v in values.items() if k not in ("goal", "goal_stamp_ns", "t_s")}}


def send_goal(goal: Sequence[float], frame: str, wait: bool, timeout_s: float,
              cancel_after_s: float | None = None, namespace: str = "") -> tuple[int, dict[str, Any]]:
    """Send the goal through the action and follow it. Returns (exit code, report)."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.action import ActionClient
    from underground_ros_interfaces.action import FlyToGoal

    from underground_ros.ros import topics
    from underground_ros.ros.conversions import ns_to_stamp

    rclpy.init(args=[])
    node = rclpy.create_node("send_goal", namespace="/" + namespace)
    client = ActionClient(node, FlyToGoal, topics.relative(topics.FLY_TO_GOAL))
    feedback: list[Any] = []
    last_print = [0.0]

    def on_feedback(message) -> None:
        feedback.append(message.feedback)
        now = time.monotonic()
        if now - last_print[0] >= FEEDBACK_PRINT_PERIOD_S:
            last_print[0] = now
            f = message.feedback
            print(f"[send_goal] t = {f.elapsed_s:7.2f} s  {f.distance_to_goal_m:7.2f} m to go  "
                  f"controller {f.active_controller or '-'}  ood {f.ood_score:.2f}", file=sys.stderr, flush=True)

    def spin_until(done, deadline: float) -> bool:
        while not done():
            if time.monotonic() >= deadline:
                return False
            rclpy.spin_once(node, timeout_sec=0.1)
        return True

    try:
        deadline = time.monotonic() + timeout_s
        if not client.wait_for_server(timeout_sec=min(timeout_s, 30.0)):
            return EXIT_FAILED, {"sent": False, "error": f"no simulator offers {node.resolve_topic_name(topics.relative(topics.FLY_TO_GOAL))} (is bringup running?)"}
        stamp_ns = time.time_ns()
        msg = PoseStamped()
        msg.header.frame_id = frame
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in goal)
        msg.pose.orientation.w = 1.0
        report: dict[str, Any] = {"sent": True, "goal": [float(v) for v in goal], "frame": frame, "stamp_ns": stamp_ns}
        sending = client.send_goal_async(FlyToGoal.Goal(goal=msg), feedback_callback=on_feedback)
        if not spin_until(sending.done, deadline) or not sending.result().accepted:
            return EXIT_FAILED, {**report, "accepted": False, "error": "the simulator did not take the goal"}
        handle = sending.result()
        result = handle.get_result_async()
        if not wait and cancel_after_s is None:
            spin_until(lambda: bool(feedback) or result.done(), deadline)
        else:
            try:
                cancel_at = math.inf if cancel_after_s is None else cancel_after_s
                spin_until(lambda: result.done() or (bool(feedback) and feedback[-1].elapsed_s >= cancel_at), deadline)
            except KeyboardInterrupt:
                pass
            if not result.done() and time.monotonic() < deadline:
                report["cancel_requested"] = True
                print("[send_goal] cancelling the goal", file=sys.stderr, flush=True)
                handle.cancel_goal_async()
                spin_until(result.done, time.monotonic() + _CANCEL_WAIT_S)
        report["feedback_messages"] = len(feedback)
        if feedback:
            last = feedback[-1]
            report["last_feedback"] = {"distance_to_goal_m": last.distance_to_goal_m, "elapsed_s": last.elapsed_s,
                                       "active_controller": last.active_controller, "ood_score": last.ood_score}
        if result.done():
            status = result.result().result.status
            report.update(accepted=status.state != "rejected", **_status_report(status))
            if status.state == "rejected":
                return EXIT_BAD_INPUT, report
            if status.state == "succeeded" or (status.state == "canceled" and report.get("cancel_requested")):
                return EXIT_OK, report
            return EXIT_FAILED, report
        if feedback and not wait:
            return EXIT_OK, {**report, "accepted": True}
        return EXIT_FAILED, {**report, "outcome": "no_answer", "error": f"no outcome within {timeout_s} s"}
    finally:
        client.destroy()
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
    parser.add_argument("--cancel-after", type=float, metavar="S",
                        help="cancel the goal after S seconds of flight [s, sim] (the vehicle then waits where it is)")
    parser.add_argument("--frame", default="map", help="frame_id of the pose (the simulator accepts only map)")
    parser.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID of the graph")
    parser.add_argument("--namespace", metavar="NAME", default="", help="the graph's namespace (bringup --namespace)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    goal = [args.x, args.y, args.z]
    if not all(math.isfinite(v) for v in goal):
        raise InputError(f"the goal must be three finite numbers, got {goal}")
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise InputError(f"--timeout must be a positive number of seconds, got {args.timeout}")
    if args.cancel_after is not None and not (math.isfinite(args.cancel_after) and args.cancel_after >= 0):
        raise InputError(f"--cancel-after must be a non-negative number of seconds, got {args.cancel_after}")
    if args.domain_id is not None:
        if not 0 <= args.domain_id <= 101:
            raise InputError(f"--domain-id must be in 0..101, got {args.domain_id}")
        os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    code, report = send_goal(goal, args.frame, args.wait, args.timeout, args.cancel_after, checked_namespace(args.namespace))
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
