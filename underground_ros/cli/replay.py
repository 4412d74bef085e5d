"""``replay.py BAG [--rate R] [--domain-id N] [--exclude TOPIC ...] --json``: play a bag back.

Republishes every recorded topic (serialised, as recorded) at the pace of its log times (sim
time) divided by ``--rate``, with the QoS it was recorded with (latched topics stay latched),
like ``ros2 bag play``. The bag's own /clock goes out with it, so nodes and viewers with
``use_sim_time`` follow the recorded time; a bag without /clock gets one made from its log
times. ``/rosout`` and ``/parameter_events`` are left out unless ``--exclude`` says otherwise.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from underground_ros.cli.common import EXIT_OK, emit
from underground_ros.core.errors import InputError

__all__ = ["main", "replay"]


def _profiles(path: Path):
    """Topic -> (msgtype, QoS profile to publish with) from metadata.yaml."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    out = {}
    for item in info["topics_with_message_count"]:
        meta = item["topic_metadata"]
        offered = meta.get("offered_qos_profiles") or []
        if isinstance(offered, str):
            offered = yaml.safe_load(offered) or []
        latched = bool(offered) and all(q.get("durability") == "transient_local" for q in offered)
        reliable = not offered or all(q.get("reliability") == "reliable" for q in offered)
        out[meta["name"]] = (meta["type"], QoSProfile(
            depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT))
    return out


def replay(path: Path, rate: float, exclude: set[str]) -> dict[str, Any]:
    """Publish the bag at ``rate`` times its recorded pace; returns what was published."""
    import rclpy
    from rosgraph_msgs.msg import Clock

    from underground_ros.ros.bag import message_class, read_messages
    from underground_ros.ros.conversions import ns_to_seconds, ns_to_stamp

    profiles = _profiles(path)
    rclpy.init(args=[])
    node = rclpy.create_node("replay")
    counts: dict[str, int] = {}
    started = time.monotonic()
    try:
        publishers = {name: node.create_publisher(message_class(msgtype), name, profile)
                      for name, (msgtype, profile) in profiles.items() if name not in exclude}
        own_clock = "/clock" not in profiles
        clock = node.create_publisher(Clock, "/clock", 10) if own_clock else None
        time.sleep(0.5)  # let subscribers match before the first message
        first: int | None = None
        wall0 = time.monotonic()
        for topic, log_time, data, _ in read_messages(path, list(publishers), raw=True):
            first = log_time if first is None else first
            delay = wall0 + ns_to_seconds(log_time - first) / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if clock is not None:
                stamp = Clock()
                stamp.clock = ns_to_stamp(log_time)
                clock.publish(stamp)
            publishers[topic].publish(data)
            counts[topic] = counts.get(topic, 0) + 1
        time.sleep(0.5)  # let the last messages go out
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return {"bag": str(path), "rate": rate, "messages": sum(counts.values()), "topics": dict(sorted(counts.items())),
            "wall_s": round(time.monotonic() - started, 3)}


def main(argv: Sequence[str] | None = None) -> int:
    """Play the bag back once."""
    parser = argparse.ArgumentParser(prog="replay.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=Path, help="the bag folder (metadata.yaml + .mcap)")
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed, times the recorded pace")
    parser.add_argument("--exclude", nargs="*", default=["/rosout", "/parameter_events"], help="topics not to play")
    parser.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID to publish on")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if not (args.rate > 0):
        raise InputError(f"--rate must be positive, got {args.rate}")
    if not (args.bag / "metadata.yaml").is_file():
        raise InputError(f"{args.bag} is not a bag folder (no metadata.yaml)")
    if args.domain_id is not None:
        os.environ["ROS_DOMAIN_ID"] = str(args.domain_id)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    emit(replay(args.bag, args.rate, set(args.exclude)), args.json)
    return EXIT_OK


def run() -> None:
    """``scripts/replay.py``, ``python -m underground_ros.cli.replay`` and the installed
    ``underground_ros_replay``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
