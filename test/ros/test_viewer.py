"""The live viewer with a real WebSocket client, and the sampling controllers' rollouts it shows.

The viewer node runs in-process on a free port; the client speaks the Foxglove SDK's WebSocket
protocol (``foxglove.sdk.v1``: JSON ``serverInfo`` / ``advertise`` / ``subscribe``, binary
message-data frames: opcode 1, subscription id u32, log time u64, then the CDR payload).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from graph_harness import box_field
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import String
from visualization_msgs.msg import Marker, MarkerArray
from websockets.sync.client import connect

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.flow_mppi import FlowMppiController, FlowMppiParams
from underground_ros.core.control.mppi import MppiController, MppiParams
from underground_ros.core.errors import InputError
from underground_ros.core.learning.flows import ContextPriorParams, ControlFlowParams
from underground_ros.core.learning.models import (
    LearnedModels,
    architecture_of,
    build_modules,
)
from underground_ros.core.learning.vae import VaeParams
from underground_ros.core.mapping.frames import core_to_map_points
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.paths import CONFIG_DIR
from underground_ros.core.vehicle import dynamics
from underground_ros.ros import topics
from underground_ros.ros.bag import BagWriter
from underground_ros.ros.conversions import goal_to_pose, seconds_to_stamp, state_to_odometry
from underground_ros.ros.nodes.controller import ROLLOUT_COUNT, ROLLOUT_EVERY
from underground_ros.ros.nodes.viewer import ViewerNode
from underground_ros.ros.settings import ViewerSettings

pytestmark = pytest.mark.ros

PROTOCOL = "foxglove.sdk.v1"
PARAMS = QuadrotorParams()
START = np.array([2.0, 2.0, 4.0])  # [m; core NED] inside the box map
GOAL = np.array([4.0, 2.5, 4.0])
SMALL_MPPI = {"mppi.samples": 64, "mppi.horizon": 10}


def _json(ws, op: str) -> dict:
    """The next JSON message with ``op`` (others, e.g. status, are skipped)."""
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        message = ws.recv(timeout=10.0)
        if isinstance(message, str) and json.loads(message)["op"] == op:
            return json.loads(message)
    raise AssertionError(f"no {op} message")


def _subscribe(ws, topic: str, subscription: int) -> dict:
    channel = next(c for c in _json(ws, "advertise")["channels"] if c["topic"] == topic)
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": subscription, "channelId": channel["id"]}]}))
    return channel


def _message(graph, ws, subscription: int) -> bytes:
    """The CDR payload of the next message-data frame (spinning the graph meanwhile)."""
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        graph.spin_for(0.05)
        try:
            frame = ws.recv(timeout=0.05)
        except TimeoutError:
            continue
        if isinstance(frame, bytes):
            assert frame[0] == 1 and int.from_bytes(frame[1:5], "little") == subscription
            return frame[13:]
    raise AssertionError("no message-data frame")


def test_a_websocket_client_subscribes_to_the_odometry_and_decodes_the_pose(graph, tmp_path):
    viewer = graph.add(ViewerNode, port=0)
    publisher = graph.probe.create_publisher(Odometry, topics.ODOM, topics.publisher_qos(topics.ODOM))
    assert graph.spin_until(lambda: topics.ODOM in viewer.channels, 10.0)
    state = dynamics.hover_state((1.5, -2.0, 3.25), yaw=0.4)
    state[6:9] = (0.5, -0.25, 0.125)
    sent = state_to_odometry(state, seconds_to_stamp(1.25))
    with connect(viewer.url, subprotocols=[PROTOCOL], open_timeout=5.0) as ws:
        assert ws.subprotocol == PROTOCOL and _json(ws, "serverInfo")["name"] == "underground_ros"
        channel = _subscribe(ws, topics.ODOM, 7)
        writer = BagWriter(tmp_path / "bag")
        writer.add_topic(topics.ODOM, "nav_msgs/msg/Odometry")
        writer.close()
        assert (channel["encoding"], channel["schemaEncoding"], channel["schemaName"]) == (
            "cdr", "ros2msg", "nav_msgs/msg/Odometry")
        assert channel["schema"] == writer.topics[topics.ODOM].msgdef  # the text the recorder writes
        assert graph.spin_until(lambda: publisher.get_subscription_count() > 0, 10.0)  # subscribed on demand
        publisher.publish(sent)
        received = deserialize_message(_message(graph, ws, 7), Odometry)
    assert received == sent
    assert received.pose.pose.position.x == 1.5 and received.pose.pose.position.z == sent.pose.pose.position.z
    # Nobody watches any more: the viewer lets go of the topic.
    assert graph.spin_until(lambda: publisher.get_subscription_count() == 0, 10.0)
    assert viewer.diagnostic_values()["forwarded"] == "1"


def test_a_latched_topic_reaches_every_client_however_late_it_subscribes(graph):
    viewer = graph.add(ViewerNode, port=0)
    graph.publish(topics.SUPERVISOR_MODE, String(data="safety"))  # latched: published before anyone watches
    assert graph.spin_until(lambda: topics.SUPERVISOR_MODE in viewer.channels, 10.0)
    with connect(viewer.url, subprotocols=[PROTOCOL], open_timeout=5.0) as first:
        _subscribe(first, topics.SUPERVISOR_MODE, 1)
        assert deserialize_message(_message(graph, first, 1), String).data == "safety"
        with connect(viewer.url, subprotocols=[PROTOCOL], open_timeout=5.0) as second:
            _subscribe(second, topics.SUPERVISOR_MODE, 2)
            assert deserialize_message(_message(graph, second, 2), String).data == "safety"


def test_bad_ports_are_one_line_errors(graph):
    with pytest.raises(InputError, match="port must be in 0..65535"):
        ViewerSettings(port=70000)
    with pytest.raises(InputError, match="not an absolute topic name"):
        ViewerSettings(topics=("quadrotor/odom",))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(InputError, match=f"127.0.0.1:{port}: the port is in use") as raised:
            graph.add(ViewerNode, port=port)
        assert "\n" not in str(raised.value)
        command = [sys.executable, "-m", "underground_ros.ros.nodes.viewer", "--ros-args",
                   "--params-file", str(CONFIG_DIR / "nodes.yaml"), "--params-file", str(CONFIG_DIR / "viewer.yaml"),
                   "-p", f"port:={port}"]
        probe = "import sys, underground_ros.ros.nodes.viewer as v; print('torch' in sys.modules)"
        finished = subprocess.run(command, capture_output=True, text=True, timeout=60,
                                  env={**os.environ, "ROS_DOMAIN_ID": "78"})
    assert finished.returncode == 2, finished.stderr[-2000:]
    errors = [line for line in finished.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "in use" in errors[0] and "Traceback" not in finished.stderr
    light = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert light.stdout.strip() == "False", light.stderr[-2000:]  # the viewer does not carry torch


# -- the rollouts -----------------------------------------------------------------------------


def _small_flow_models():
    """Small untrained networks (as test/unit/test_flow_mppi.py builds them): FlowMPPI's step, quickly."""
    architecture = architecture_of(
        VaeParams(hidden_sizes=(32,), latent_size=8),
        ControlFlowParams(horizon=10, transforms=2, hidden_sizes=(32,), context_size=32, embedding_hidden=32,
                          embedding_size=8),
        ContextPriorParams(features=20, transforms=2, hidden_sizes=(16,)),
    )
    torch.manual_seed(0)
    modules = build_modules(architecture, PARAMS)
    for module in modules.values():
        module.eval().requires_grad_(False)
    return LearnedModels(modules["vae"], modules["control_flow"], modules["ood_prior"], None, {})


def _sampling_controller(kind: str, field):
    generator = torch.Generator().manual_seed(5)
    if kind == "mppi":
        return MppiController(field, PARAMS, MppiParams(samples=64, horizon=10), CostParams(), generator)
    return FlowMppiController(field, PARAMS, FlowMppiParams(samples=64), CostParams(), _small_flow_models(), generator)


@pytest.mark.parametrize("kind", ["mppi", "flowmppi"])
def test_sampled_rollouts_start_at_the_state_and_leave_the_flight_unchanged(kind):
    field = box_field()
    controllers = [_sampling_controller(kind, field) for _ in range(2)]
    commands: list[list[np.ndarray]] = [[], []]
    for index, controller in enumerate(controllers):
        state = dynamics.hover_state(START)
        controller.reset(state, GOAL)
        assert controller.sampled_rollouts(ROLLOUT_COUNT)[0].shape[0] == 0  # nothing sampled yet
        for step in range(6):
            command = controller.command(step * PARAMS.dt, state)
            commands[index].append(command)
            if index == 1:  # only the second one is watched
                positions, weights = controller.sampled_rollouts(ROLLOUT_COUNT)
                assert positions.shape == (ROLLOUT_COUNT, 11, 3) and weights.shape == (ROLLOUT_COUNT,)
                np.testing.assert_array_equal(positions[:, 0], np.broadcast_to(state[0:3], (ROLLOUT_COUNT, 3)))
                assert np.all(np.isfinite(positions)) and np.all(weights >= 0) and weights.sum() <= 1.0 + 1e-12
                assert np.any(positions[:, -1] != positions[:1, -1])  # different samples, not one copied
            state = dynamics.step(state, command, PARAMS)
    np.testing.assert_array_equal(np.array(commands[0]), np.array(commands[1]))  # bit for bit


def test_the_rollout_markers_are_the_message_rclpy_would_build():
    from builtin_interfaces.msg import Duration
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA

    from underground_ros.ros.rollout_markers import RolloutMarkers, rollout_colors

    rng = np.random.default_rng(4)
    positions, weights = rng.normal(size=(3, 5, 3)), np.array([0.1, 0.7, 0.2])
    positions[2, 3] = np.nan  # a diverged rollout: drawn as a point at its start, without weight
    stamp = seconds_to_stamp(12.5)
    data = RolloutMarkers(3, 5, width_m=0.03, lifetime_s=1.5).serialize(positions, weights, stamp)
    marker = Marker(type=Marker.LINE_LIST, action=Marker.ADD, ns="rollouts", id=0)
    marker.header.frame_id, marker.header.stamp = "map", stamp
    marker.pose.orientation.w, marker.scale.x = 1.0, 0.03
    marker.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
    marker.lifetime = Duration(sec=1, nanosec=500_000_000)
    drawn = positions.copy()
    drawn[2] = drawn[2, 0]
    colors = rollout_colors([0.1, 0.7, 0.0])
    for rollout in range(3):
        for index in range(4):
            for point in (drawn[rollout, index], drawn[rollout, index + 1]):
                marker.points.append(Point(x=point[0], y=point[1], z=point[2]))
                marker.colors.append(ColorRGBA(r=float(colors[rollout, 0]), g=float(colors[rollout, 1]),
                                               b=float(colors[rollout, 2]), a=float(colors[rollout, 3])))
    assert deserialize_message(data, MarkerArray) == MarkerArray(markers=[marker])  # (padding bytes may differ)
    assert np.isclose(colors[1, 3], 0.95) and colors[2, 3] < colors[0, 3] < colors[1, 3]  # weight shows


def _request(graph, state, step: int) -> None:
    graph.publish(topics.controller_request("mppi"), state_to_odometry(state, seconds_to_stamp(step * PARAMS.dt)))


def test_the_mppi_node_publishes_rollouts_only_while_someone_but_the_recorder_listens(graph):
    from underground_ros.ros.nodes.mppi import MppiNode

    graph.publish_map(box_field())
    node = graph.add(MppiNode, seed=3, **SMALL_MPPI)
    assert graph.spin_until(lambda: node.ready)
    graph.publish(topics.TASK_GOAL, goal_to_pose(GOAL, seconds_to_stamp(0.0)))
    graph.spin_for(0.2)
    state = dynamics.hover_state(START)
    topic = topics.controller_rollouts("mppi")
    recorder = Node("recorder", context=graph.context)  # a bag alone does not switch the rollouts on
    graph.executor.add_node(recorder)
    try:
        recorded: list = []
        recorder.create_subscription(MarkerArray, topic, recorded.append, topics.subscriber_qos(topic))
        assert graph.spin_until(lambda: node._rollouts.get_subscription_count() == 1, 10.0)
        unwatched = 2 * ROLLOUT_EVERY
        for step in range(unwatched):
            _request(graph, state, step)
            assert graph.spin_until(lambda s=step: node.answers == s + 1, 30.0)
        assert node.rollouts_published == 0 and not recorded
        shown = graph.listen(topic, MarkerArray)
        assert graph.spin_until(lambda: node._rollouts.get_subscription_count() == 2, 10.0)
        for step in range(unwatched, unwatched + ROLLOUT_EVERY):
            _request(graph, state, step)
            assert graph.spin_until(lambda s=step: node.answers == s + 1, 30.0)
        assert graph.spin_until(lambda: len(shown) == 1 and len(recorded) == 1, 10.0)
    finally:
        recorder.destroy_node()
    assert node.rollouts_published == 1
    marker = shown[0].markers[0]
    horizon = SMALL_MPPI["mppi.horizon"]
    assert (marker.header.frame_id, marker.type, marker.ns) == ("map", Marker.LINE_LIST, "rollouts")
    assert marker.header.stamp == seconds_to_stamp((unwatched + ROLLOUT_EVERY - 1) * PARAMS.dt)
    assert len(marker.points) == len(marker.colors) == 2 * ROLLOUT_COUNT * horizon
    starts = np.array([[p.x, p.y, p.z] for p in marker.points[::2 * horizon]])
    np.testing.assert_allclose(starts, np.broadcast_to(core_to_map_points(START), (ROLLOUT_COUNT, 3)), atol=1e-9)
    # Each segment starts where the one before ended: a strip per rollout.
    points = np.array([[p.x, p.y, p.z] for p in marker.points]).reshape(ROLLOUT_COUNT, horizon, 2, 3)
    np.testing.assert_array_equal(points[:, 1:, 0], points[:, :-1, 1])


def test_the_shipped_viewer_configs_show_only_topics_the_viewer_serves():
    served = set(ViewerSettings().topics)
    assert {topics.controller_rollouts("learned"), topics.controller_rollouts("mppi"), topics.ODOM,
            topics.MAP_CLOUD, topics.PLANNER_PATH, topics.PLANNER_CORRIDOR, topics.OOD_SCORE} <= served
    layout = json.loads((CONFIG_DIR / "viewers" / "underground_ros.foxglove.json").read_text())
    panels = layout["configById"]
    shown = set(panels["3D!flight"]["topics"]) | {panels["RawMessages!status"]["topicPath"]}
    shown |= {path["value"].split(".")[0] for name in ("Plot!ood", "StateTransitions!mode") for path in panels[name]["paths"]}
    assert shown <= served, shown - served
    rviz = yaml.safe_load(Path(CONFIG_DIR / "viewers" / "underground_ros.rviz").read_text())
    displays = rviz["Visualization Manager"]["Displays"]
    subscribed = {display["Topic"]["Value"] for display in displays if "Topic" in display}
    assert subscribed <= served | {topics.GOAL_POSE} and rviz["Visualization Manager"]["Global Options"]["Fixed Frame"] == "map"


def test_bringup_runs_the_viewer_only_when_asked_on_the_port_given(monkeypatch):
    from underground_ros.cli import bringup

    graphs: list[list] = []

    def capture(args, start, goal, task):
        graphs.append(bringup.graph_specs(args, start))
        return 0

    monkeypatch.setattr(bringup, "_run", capture)
    assert bringup.main(["--world", "block", "--controller", "mppi", "--viewer-port", "8799"]) == 0
    assert bringup.main(["--world", "block", "--controller", "mppi", "--viewer"]) == 0
    assert bringup.main(["--world", "block", "--controller", "mppi"]) == 0
    viewers = [[spec for spec in specs if spec.name == "viewer"] for specs in graphs]
    assert [len(found) for found in viewers] == [1, 1, 0]
    assert viewers[0][0].params_files == ("nodes.yaml", "viewer.yaml") and ("port", "8799") in viewers[0][0].parameters
    assert not any(name == "port" for name, _ in viewers[1][0].parameters)  # config/viewer.yaml's 8765
    with pytest.raises(InputError, match="--viewer-port must be in 1..65535"):
        bringup.main(["--world", "block", "--viewer-port", "0"])
