"""Bag writing: rosbag2 layout, split by size, readable by rosbags and by mcap + mcap-ros2-support."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64

from underground_ros.core.vehicle import dynamics
from underground_ros.ros import topics
from underground_ros.ros.bag import BagWriter, bag_topics, read_messages
from underground_ros.ros.conversions import seconds_to_stamp, state_to_odometry


def write_bag(path, split_bytes=0, count=300):
    writer = BagWriter(path, split_bytes=split_bytes, compression="none", custom_data={"world": "block"})
    writer.add_topic("/quadrotor/odom", "nav_msgs/msg/Odometry", [topics.publisher_qos(topics.ODOM)])
    writer.add_topic("/ood/score", "std_msgs/msg/Float64", [topics.publisher_qos(topics.OOD_SCORE)])
    writer.add_topic("/task/goal", "geometry_msgs/msg/PoseStamped", [topics.publisher_qos(topics.TASK_GOAL)])
    for index in range(count):
        stamp_ns = index * 25_000_000
        state = dynamics.hover_state([index * 0.01, 0.0, -2.0])
        writer.write("/quadrotor/odom", stamp_ns, serialize_message(state_to_odometry(state, seconds_to_stamp(stamp_ns * 1e-9))))
        writer.write("/ood/score", stamp_ns, serialize_message(Float64(data=float(index))))
    writer.close()
    return writer


def test_split_bag_lists_every_file_and_reads_back_in_order(tmp_path):
    bag = tmp_path / "bag"
    writer = write_bag(bag, split_bytes=50_000)
    files = sorted(p.name for p in bag.glob("*.mcap"))
    assert len(files) >= 2 and len(writer.files) == len(files)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["storage_identifier"] == "mcap" and info["version"] == 9
    assert sorted(info["relative_file_paths"]) == files
    assert info["message_count"] == 600 and info["custom_data"] == {"world": "block"}
    assert bag_topics(bag)["/quadrotor/odom"] == {"type": "nav_msgs/msg/Odometry", "count": 300}
    assert bag_topics(bag)["/task/goal"]["count"] == 0
    qos = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"] for t in info["topics_with_message_count"]}
    assert qos["/task/goal"][0]["durability"] == "transient_local"
    assert qos["/quadrotor/odom"][0]["reliability"] == "reliable"

    scores = [(t, m.data) for topic, t, m, _ in read_messages(bag, ["/ood/score"]) if topic == "/ood/score"]
    assert [value for _, value in scores] == [float(i) for i in range(300)]
    positions = [m.pose.pose.position.x for _, _, m, _ in read_messages(bag, ["/quadrotor/odom"])]
    np.testing.assert_allclose(positions, np.arange(300) * 0.01)


def test_mcap_ros2_reader_decodes_every_file(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag = tmp_path / "bag"
    write_bag(bag, split_bytes=50_000, count=100)
    seen = {}
    for path in sorted(bag.glob("*.mcap")):
        with path.open("rb") as stream:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            assert reader.get_header().profile == "ros2"
            for schema, channel, _, decoded in reader.iter_decoded_messages():
                assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
                assert "offered_qos_profiles" in channel.metadata
                seen[channel.topic] = seen.get(channel.topic, 0) + 1
                if channel.topic == "/quadrotor/odom":
                    assert decoded.header.frame_id == "map"
    assert seen == {"/quadrotor/odom": 100, "/ood/score": 100}


def test_writer_refuses_an_existing_folder_and_unknown_types(tmp_path):
    (tmp_path / "bag").mkdir()
    with pytest.raises(FileExistsError):
        BagWriter(tmp_path / "bag")
    writer = BagWriter(tmp_path / "other")
    with pytest.raises(KeyError):
        writer.add_topic("/x", "no_such_msgs/msg/Thing")
    writer.close()
    assert (tmp_path / "other" / "metadata.yaml").is_file()


def test_a_killed_recorder_loses_only_what_came_after_its_last_flush(tmp_path):
    """Snapshot the folder while the writer is still open, as kill -9 leaves it, then recover it."""
    import shutil

    from underground_ros.ros.bag import recover_bag

    bag = tmp_path / "bag"
    writer = BagWriter(bag, compression="zstd", custom_data={"world": "block"})
    writer.add_topic("/ood/score", "std_msgs/msg/Float64", [topics.publisher_qos(topics.OOD_SCORE)])
    for index in range(500):
        writer.write("/ood/score", index * 25_000_000, serialize_message(Float64(data=float(index))))
        if index % 40 == 39:
            writer.flush()  # the recorder flushes every second
    flushed = 480
    killed = tmp_path / "killed"
    shutil.copytree(bag, killed)  # what is on disk now, the open chunk not among it
    writer.close()

    from rosbags.highlevel import AnyReader

    with pytest.raises(Exception):  # noqa: B017 - the cut file has no summary: readers refuse it
        with AnyReader([killed]) as reader:
            list(reader.messages())
    report = recover_bag(killed)
    assert report["recovered"] and report["messages"] == flushed
    assert (tmp_path / "killed.cut").is_dir()  # the files as found are kept
    values = [m.data for topic, _, m, _ in read_messages(killed, ["/ood/score"])]
    assert values == [float(i) for i in range(flushed)]
    info = yaml.safe_load((killed / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["message_count"] == flushed and info["custom_data"] == {"world": "block"}
    qos = info["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"]
    assert qos[0]["reliability"] == "reliable"
    assert recover_bag(bag) == {"recovered": False, "messages": 500, "files": 1, "kept": None}  # a whole bag is left alone


def test_recovering_a_folder_without_bag_files_is_a_one_line_error(tmp_path):
    from underground_ros.core.errors import InputError
    from underground_ros.ros.bag import recover_bag

    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no MCAP file"):
        recover_bag(tmp_path / "empty")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "junk_0.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    with pytest.raises(InputError, match="no complete message"):
        recover_bag(tmp_path / "junk")


def test_an_actions_feedback_topic_is_written_with_its_full_schema_and_reads_back(tmp_path):
    """/fly_to_goal/_action/feedback (pkg/action/FlyToGoal_FeedbackMessage): the schema rosbag2 writes for it
    (the UUID and pkg/FlyToGoal_Feedback), no type hash (see BagWriter.add_topic_entries), and the
    messages back through rosbags."""
    from underground_ros_interfaces.action import FlyToGoal

    from underground_ros.ros.bag import message_class

    msgtype = "underground_ros_interfaces/action/FlyToGoal_FeedbackMessage"
    assert message_class(msgtype) is FlyToGoal.Impl.FeedbackMessage
    bag = tmp_path / "bag"
    writer = BagWriter(bag, compression="none")
    writer.add_topic("/fly_to_goal/_action/feedback", msgtype)
    for index in range(3):
        msg = FlyToGoal.Impl.FeedbackMessage()
        msg.goal_id.uuid = np.arange(16, dtype=np.uint8) + index
        msg.feedback.distance_to_goal_m = 5.0 - index
        msg.feedback.active_controller = "safety"
        msg.feedback.elapsed_s = 0.25 * index
        writer.write("/fly_to_goal/_action/feedback", index * 250_000_000, serialize_message(msg))
    writer.close()
    schema = writer.topics["/fly_to_goal/_action/feedback"].msgdef
    assert schema.startswith("unique_identifier_msgs/UUID goal_id\nunderground_ros_interfaces/FlyToGoal_Feedback feedback\n")
    assert "MSG: underground_ros_interfaces/FlyToGoal_Feedback\nfloat64 distance_to_goal_m\nstring active_controller" in schema
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    [entry] = info["topics_with_message_count"]
    assert entry["topic_metadata"]["type_description_hash"] == ""
    back = [m for _, _, m, _ in read_messages(bag, ["/fly_to_goal/_action/feedback"])]
    assert [m.feedback.distance_to_goal_m for m in back] == [5.0, 4.0, 3.0]
    assert [m.feedback.active_controller for m in back] == ["safety"] * 3
    assert list(back[2].goal_id.uuid) == list(range(2, 18))


@pytest.mark.parametrize("seed", range(5))
def test_sequence_gaps_count_exactly_what_one_publisher_lost(seed):
    from underground_ros.ros.nodes.recorder import SequenceGaps

    rng = np.random.default_rng(seed)
    published = np.arange(1, 2001)
    received = published[rng.uniform(size=len(published)) < 0.7]
    received = received[received >= received[0]]  # what came before the first received is not counted
    gaps = SequenceGaps(streams=1)
    for number in received:
        gaps.observe(int(number))
    assert gaps.lost == received[-1] - received[0] + 1 - len(received)


def test_sequence_gaps_follow_a_restarted_publisher_and_two_apart():
    from underground_ros.ros.nodes.recorder import SequenceGaps

    gaps = SequenceGaps(streams=1)
    for number in (1, 2, 5, 6, 1, 2, 3, 10):  # lost 3 and 4; restarted; lost 4 to 9
        gaps.observe(number)
    assert gaps.lost == 2 + 6
    two = SequenceGaps(streams=2)  # a goal publisher far along and one that just started, interleaved
    for number in (500, 1, 501, 2, 504, 3, 505, 7):
        two.observe(number)
    assert two.lost == 2 + 3
