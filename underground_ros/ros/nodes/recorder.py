"""Recorder: every topic into a rosbag2-layout MCAP bag (``ros/bag.py``), nothing dropped.

Subscriptions are raw (the serialised bytes go to the file untouched) with a deep history
(``topics.RECORDER_DEPTH``) and the durability of the topic's publishers (transient_local for
the latched ones, so the map and the plan are in the bag however late they were published). The
graph's own topics are subscribed at start-up; any other topic (``/rosout``,
``/parameter_events``, a user's) is picked up when it appears. In a namespaced graph
(``bringup.py --namespace NAME``) only the topics in ``/NAME`` are recorded, under their names
without it (``/quadrotor/odom``), so the bag reads like any other; its ``custom_data`` names the
namespace. Log times are sim time (the
node uses ``use_sim_time``), like ``ros2 bag record --use-sim-time``, so a replay runs at the
flight's pace. On SIGINT or SIGTERM the recorder first takes what is already queued (until it
has been idle for 0.3 s, at most 5 s), then closes the bag (``metadata.yaml`` written); it is
flushed every ``flush_period_s`` (chunk written, file synced, metadata
rewritten), so a recorder killed with SIGKILL loses at most that last second:
``scripts/recover_bag.py DIR`` then rebuilds the files' index. When the disk fills or fails, the
recorder stops writing, reports ERROR on ``/diagnostics`` with the reason and stays up; the
flight goes on, and bringup's JSON says the bag failed. Parameters: ``config/recorder.yaml``.
"""

from __future__ import annotations

import json
import time
from collections import OrderedDict
from pathlib import Path

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from underground_ros.core.errors import InputError
from underground_ros.ros import topics
from underground_ros.ros.bag import BagWriter, message_class
from underground_ros.ros.nodes.base import ERROR, OK, GraphNode, run_node
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.settings import RecorderSettings

__all__ = ["RecorderNode", "SequenceGaps", "main", "GRAPH_TYPES"]

GRAPH_TYPES = {
    topics.CLOCK: "rosgraph_msgs/msg/Clock",
    topics.ODOM: "nav_msgs/msg/Odometry",
    topics.CMD: "sensor_msgs/msg/JointState",
    topics.GOAL_POSE: "geometry_msgs/msg/PoseStamped",
    topics.TASK_GOAL: "geometry_msgs/msg/PoseStamped",
    topics.TASK_STATUS: "underground_ros_interfaces/msg/FlightStatus",
    topics.MAP_SDF: "underground_ros_interfaces/msg/SignedDistanceField",
    topics.MAP_CLOUD: "sensor_msgs/msg/PointCloud2",
    topics.PLANNER_REQUEST: "trajectory_msgs/msg/MultiDOFJointTrajectory",
    topics.PLANNER_TRAJECTORY: "trajectory_msgs/msg/MultiDOFJointTrajectory",
    topics.PLANNER_PATH: "nav_msgs/msg/Path",
    topics.PLANNER_CORRIDOR: "visualization_msgs/msg/MarkerArray",
    topics.OOD_SCORE: "std_msgs/msg/Float64",
    topics.SUPERVISOR_MODE: "std_msgs/msg/String",
    topics.DIAGNOSTICS: "diagnostic_msgs/msg/DiagnosticArray",
    topics.TF: "tf2_msgs/msg/TFMessage",
    topics.TF_STATIC: "tf2_msgs/msg/TFMessage",
    topics.FLY_TO_GOAL_STATUS: "action_msgs/msg/GoalStatusArray",
    topics.SAFETY_REPLAN: "nav_msgs/msg/Odometry",
    **{topics.controller_cmd(ns): "sensor_msgs/msg/JointState" for ns in ("safety", "learned", "mppi")},
    **{topics.controller_request(ns): "nav_msgs/msg/Odometry" for ns in ("safety", "learned", "mppi")},
}
"""Every topic of the graph and its type (subscribed from the start)."""


class SequenceGaps:
    """Messages one subscription never received, counted from the publication sequence numbers of
    those it did.

    Each publisher numbers its messages 1, 2, 3, ...; a message whose number is more than one past
    its publisher's last received one means the ones between were lost. rclpy gives the number
    but not the publisher, so each message is taken to continue the *stream* whose last number is
    the highest below its own (a number at or below every stream's last starts a new stream: a
    new or restarted publisher). With one publisher that is exact; with several it is an
    estimate. At most ``streams`` streams are kept (the least recently continued one is dropped).
    """

    def __init__(self, streams: int = 1) -> None:
        self.streams = max(int(streams), 1)
        """How many publishers the topic has (the recorder updates it from discovery)."""
        self.lost = 0
        """Messages lost so far."""
        self._last: OrderedDict[int, int] = OrderedDict()  # stream id -> its last number, least recent first
        self._next_id = 0

    def observe(self, number: int) -> int:
        """Take the publication sequence number of a received message; returns the messages newly counted lost."""
        below = [(last, stream) for stream, last in self._last.items() if last < number]
        if not below:
            self._last[self._next_id] = number
            self._next_id += 1
            while len(self._last) > self.streams:
                self._last.popitem(last=False)
            return 0
        last, stream = max(below)
        self._last[stream] = number
        self._last.move_to_end(stream)
        self.lost += number - last - 1
        return number - last - 1


def _recording_qos(durability: DurabilityPolicy, reliability: ReliabilityPolicy) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=topics.RECORDER_DEPTH,
                      durability=durability, reliability=reliability)


class RecorderNode(GraphNode):
    """Writes every topic to a bag; see the module docstring."""

    takes_raw_messages = True

    def __init__(self, **kwargs):
        super().__init__("recorder", **kwargs)
        settings = declare_dataclass(self, "", RecorderSettings)
        path = settings.path
        self.exclude = set(settings.exclude)
        custom = {"world": settings.world, "controller": settings.controller, "task": settings.task,
                  "namespace": self.get_namespace() if self.get_namespace() != "/" else ""}
        if not path:
            raise InputError("recorder needs parameter path (the bag folder to create)")
        if Path(path).exists():
            raise InputError(f"bag folder {path} exists already")
        self.bag_path = Path(path)
        self.writer = BagWriter(self.bag_path, split_bytes=int(settings.split_mb * 1e6), compression=settings.compression,
                                custom_data={key: value for key, value in custom.items() if value})
        self.subscribed: set[str] = set()
        self.gaps: dict[str, SequenceGaps] = {}
        """Per recorded topic: the messages it never received (see :class:`SequenceGaps`)."""
        self._recording: dict[str, object] = {}
        self.closed = False
        self.last_message = time.monotonic()
        self.failure: str | None = None
        """Why recording stopped (a full or failing disk); the node stays up, the flight goes on."""
        for name, msgtype in GRAPH_TYPES.items():
            profile = topics.GRAPH_QOS[name]
            self._subscribe(name, msgtype, _recording_qos(profile.durability, profile.reliability), [profile])
        self.create_timer(settings.discovery_period_s, self._discover, clock=self.steady_clock)
        self.create_timer(settings.flush_period_s, self._flush, clock=self.steady_clock)
        self.started = time.monotonic()
        self.set_status(OK, "ready")

    def _subscribe(self, name: str, msgtype: str, profile: QoSProfile, offered) -> None:
        if name in self.subscribed or name in self.exclude:
            return
        try:
            cls = message_class(msgtype)
            self.writer.add_topic(name, msgtype, offered)
        except (ImportError, AttributeError, KeyError, ValueError) as error:
            self.get_logger().warning(f"cannot record {name} ({msgtype}): {error}")
            self.exclude.add(name)
            return
        writer = self.writer
        clock = self.get_clock()
        gaps = self.gaps[name] = SequenceGaps()

        def received(data: bytes, info: dict, topic: str = name) -> None:
            self.last_message = time.monotonic()
            number = info.get("publication_sequence_number")
            if number:  # 0 or None: the middleware gave none
                gaps.observe(number)
            if not self.closed and self.failure is None:
                try:
                    writer.write(topic, clock.now().nanoseconds, data)
                except OSError as error:
                    self._fail(error)

        self._recording[name] = self.create_subscription(cls, name, received, profile, raw=True)
        self.subscribed.add(name)

    def _discover(self) -> None:
        for name, subscription in self._recording.items():
            self.gaps[name].streams = max(self.count_publishers(subscription.topic_name), 1)
        for full_name, types in self.get_topic_names_and_types():
            name = topics.in_namespace(full_name, self.get_namespace())  # a namespaced graph's bag reads as any other
            if name is None or name in self.subscribed or name in self.exclude or not types:
                continue
            publishers = self.get_publishers_info_by_topic(full_name)
            if not publishers:
                continue
            offered = [info.qos_profile for info in publishers]
            transient = all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in offered)
            reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
            self._subscribe(name, types[0],
                            _recording_qos(DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
                                           ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT),
                            offered)

    def idle_s(self) -> float:
        return time.monotonic() - self.last_message

    def lost_messages(self) -> dict[str, int]:
        """Messages never received so far, per topic that lost any."""
        return {name: gaps.lost for name, gaps in sorted(self.gaps.items()) if gaps.lost}

    def _note_losses(self) -> None:
        """Put the loss counts into the bag's metadata (written at the next flush or close)."""
        self.writer.custom_data["lost_messages"] = json.dumps(self.lost_messages())

    def _flush(self) -> None:
        if self.closed or self.failure is not None:
            return
        try:
            self._note_losses()
            self.writer.flush()
        except OSError as error:
            self._fail(error)

    def _fail(self, error: OSError) -> None:
        """Stop recording for good: say so on /diagnostics (ERROR), keep what is on disk, let the flight go on."""
        self.failure = f"recording stopped: {error.strerror or error}"
        self.get_logger().error(f"bag {self.bag_path}: {self.failure}; the bag holds what was flushed before "
                                f"(scripts/recover_bag.py {self.bag_path}, or underground_ros_recover_bag, makes it readable)")
        self.set_status(ERROR, self.failure)

    def close(self) -> None:
        if self.failure is not None:
            self.closed = True
            return
        if not self.closed:
            self.closed = True
            self._note_losses()
            self.writer.close()
            lost = sum(self.lost_messages().values())
            self.get_logger().info(f"bag {self.bag_path}: {self.writer.message_count} messages in "
                                   f"{len(self.writer.files)} file(s)" + (f", {lost} lost" if lost else ""))

    def diagnostic_values(self) -> dict[str, str]:
        values = {"path": str(self.bag_path), "messages": str(self.writer.message_count),
                  "files": str(len(self.writer.files)), "topics": str(len(self.subscribed)),
                  "lost_messages": json.dumps(self.lost_messages())}
        if self.failure is not None:
            values["failure"] = self.failure
        return values


def main(args=None) -> None:
    """Run the recorder (``--ros-args --params-file config/recorder.yaml -p path:=DIR``)."""
    run_node(RecorderNode, args, drain_s=5.0)  # within bringup's 15 s stop grace


if __name__ == "__main__":
    main()
