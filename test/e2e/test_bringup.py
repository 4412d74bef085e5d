"""The whole graph in subprocesses: short block flights, their bags, determinism against fly.py, shutdown.

Flights are a few metres from block's default start (its task 0's start) so the suite stays short.
Each run gets its own ROS domain; discovery stays on this host.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from graph_processes import fresh_domain, node_pids, wait_gone

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = REPO / "scripts"
GOAL = [25.7, 23.5, 2.1]  # [m; map frame] 3 m from block's default start (28.7, 23.5, 2.1)
ROCK = [15.0, 15.0, 15.0]  # inside block's central cube
FIGURES = ("success", "collision", "outcome", "t_done_s", "mean_speed", "path_length_m", "mean_thrust_n", "steps")


def run_script(name: str, *args: str, timeout: float = 900.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPTS / name), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def fly(tmp_path: Path, controller: str, bag: str = "bag") -> tuple[dict, subprocess.CompletedProcess]:
    result = run_script("bringup.py", "--world", "block", "--controller", controller, "--goal", *map(str, GOAL),
                        "--record", str(tmp_path / bag), "--exit-on-done", "--timeout", "600",
                        "--domain-id", str(fresh_domain()))
    assert result.stdout.strip(), result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1]), result


def fly_in_process(controller: str) -> dict:
    start = ["28.7", "23.5", "2.1"]
    result = run_script("fly.py", "--world", "block", "--start", *start, "--goal", *map(str, GOAL),
                        "--controller", controller, "--json")
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout)


def analyze(bag: Path) -> dict:
    result = run_script("analyze_bag.py", str(bag), "--json")
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout)


def read_with_mcap(bag: Path):
    """(topic, log_time, decoded) of every message, file by file, with the mcap reader (independent of ours).

    An action's feedback (schema ``pkg/action/Name_FeedbackMessage``) comes undecoded (``None``):
    mcap-ros2-support's parser (0.6.0, the latest) refuses that rosidl-generated name in any bag,
    rosbag2's included. Our reader (rosbags) decodes it; the tests check it there."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    decoders: dict[int, object] = {}
    files = sorted(bag.glob("*.mcap"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
    for path in files:
        with path.open("rb") as stream:
            reader = make_reader(stream)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                if schema.name.endswith("_FeedbackMessage"):
                    yield channel.topic, message.log_time, None
                    continue
                if schema.id not in decoders:
                    decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
                yield channel.topic, message.log_time, decoders[schema.id](message.data)


def _pose(position, orientation) -> tuple[float, ...]:
    return (position.x, position.y, position.z, orientation.x, orientation.y, orientation.z, orientation.w)


def check_tf(poses: dict[int, tuple], transforms: dict[int, tuple], statics: list) -> None:
    """/tf's odom -> base_link equals the odometry's pose at every stamp; /tf_static is map -> odom."""
    assert transforms.keys() == poses.keys(), "one /tf per odometry stamp"
    for stamp, pose in poses.items():
        assert transforms[stamp] == pose, f"/tf differs from the odometry at {stamp} ns"
    assert statics and all(edges == [("map", "odom", (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))] for edges in statics)


def check_bag(bag: Path, steps: int, request_topic: str | None, goal_topic: str = "/goal_pose") -> dict[str, int]:
    """Topics, counts and stamps of a one-flight bag, read with mcap + mcap-ros2-support."""
    counts: dict[str, int] = {}
    log_times: list[int] = []
    odom_stamps: list[int] = []
    cmd_stamps: set[int] = set()
    poses: dict[int, tuple] = {}
    transforms: dict[int, tuple] = {}
    statics: list = []
    for topic, log_time, msg in read_with_mcap(bag):
        counts[topic] = counts.get(topic, 0) + 1
        log_times.append(log_time)
        if topic == "/quadrotor/odom":
            odom_stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
            poses[odom_stamps[-1]] = _pose(msg.pose.pose.position, msg.pose.pose.orientation)
        elif topic == "/quadrotor/cmd":
            cmd_stamps.add(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        elif topic == "/tf":
            for edge in msg.transforms:
                assert (edge.header.frame_id, edge.child_frame_id) == ("odom", "base_link")
                transforms[edge.header.stamp.sec * 10**9 + edge.header.stamp.nanosec] = _pose(
                    edge.transform.translation, edge.transform.rotation)
        elif topic == "/tf_static":
            statics.append([(e.header.frame_id, e.child_frame_id, _pose(e.transform.translation, e.transform.rotation))
                            for e in msg.transforms])
    assert log_times == sorted(log_times), "log times go backwards"
    distinct = sorted(set(odom_stamps))
    assert odom_stamps == sorted(odom_stamps), "odometry stamps go backwards"
    assert distinct == [i * 25_000_000 for i in range(steps + 1)], "one odometry per step, 25 ms apart"
    assert sorted(cmd_stamps) == distinct[:-1], "one command per step (a re-sent one repeats its stamp)"
    assert counts["/supervisor/mode"] == steps  # one mode per forwarded step
    # A request is re-sent when its answer is slow to come (the first steps warm up), never skipped.
    assert request_topic is None or counts.get(request_topic, 0) >= steps
    for topic in ("/clock", "/map/sdf", "/map/cloud", "/task/goal", "/task/status", "/planner/trajectory",
                  "/planner/path", "/planner/corridor", "/diagnostics", goal_topic):
        assert counts.get(topic, 0) >= 1, topic
    check_tf(poses, transforms, statics)
    assert (bag / "metadata.yaml").is_file()
    return counts


def test_safety_flight_is_deterministic_and_recorded(tmp_path):
    report, result = fly(tmp_path, "safety")
    assert result.returncode == 0, result.stderr[-3000:]
    assert report["success"] and report["mode_fractions"] == {"safety": 1.0} and report["switches"] == 0
    assert report["real_time_factor"] > 0 and report["memory"]["rss_total_mb"] > 0
    reference = fly_in_process("safety")
    from_bag = analyze(tmp_path / "bag")
    for key in FIGURES:
        assert from_bag[key] == reference[key] == report[key], key
    assert from_bag["mode_fractions"] == reference["mode_fractions"]
    check_bag(tmp_path / "bag", reference["steps"], "/controller/safety/request")
    assert not wait_gone(node_pids(result.stderr).values(), 5.0), "a node outlived bringup"


def test_mppi_flight_is_deterministic(tmp_path):
    report, result = fly(tmp_path, "mppi")
    assert result.returncode == 0, result.stderr[-3000:]
    reference = fly_in_process("mppi")
    from_bag = analyze(tmp_path / "bag")
    for key in FIGURES:
        assert from_bag[key] == reference[key] == report[key], key
    assert from_bag["mode_fractions"] == reference["mode_fractions"] == {"mppi": 1.0}
    check_bag(tmp_path / "bag", reference["steps"], "/controller/mppi/request")


def _shipped_block_model() -> bool:
    return (REPO / "models" / "block" / "manifest.json").is_file()


@pytest.mark.skipif(not _shipped_block_model(), reason="no shipped block model (models/block)")
def test_combined_flight_succeeds_and_scores_every_step(tmp_path):
    report, result = fly(tmp_path, "combined")
    assert result.returncode == 0, result.stderr[-3000:]
    assert report["success"] and set(report["mode_fractions"]) <= {"learned", "safety", "hover"}
    from_bag = analyze(tmp_path / "bag")
    assert from_bag["success"] and from_bag["ood_score"]["steps"] == from_bag["steps"]
    reference = fly_in_process("combined")  # the in-process combined controller, same model and seed
    for key in FIGURES:
        assert from_bag[key] == report[key] == reference[key], key
    assert from_bag["mode_fractions"] == reference["mode_fractions"]
    counts = check_bag(tmp_path / "bag", from_bag["steps"], None)
    assert counts.get("/ood/score") == from_bag["steps"]


def test_bad_input_exits_2_with_one_line():
    result = run_script("bringup.py", "--world", "block", "--task", "9999", "--exit-on-done", timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1].startswith("error: task 9999 does not exist")
    if not _shipped_block_model():
        result = run_script("bringup.py", "--world", "block", "--controller", "combined", "--goal", *map(str, GOAL),
                            "--exit-on-done", timeout=120)
        assert result.returncode == 2 and "error: " in result.stderr and "model" in result.stderr


class Graph:
    """bringup.py running in the background (no --exit-on-done), its stderr collected."""

    def __init__(self, *args: str):
        self.domain = fresh_domain()
        self.process = subprocess.Popen([sys.executable, str(SCRIPTS / "bringup.py"), *args, "--domain-id", str(self.domain)],
                                        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stderr:
            self.lines.append(line)

    @property
    def stderr(self) -> str:
        return "".join(self.lines)

    def wait_for(self, text: str, timeout: float = 300.0) -> None:
        deadline = time.monotonic() + timeout
        while text not in self.stderr:
            assert self.process.poll() is None, self.stderr[-3000:]
            assert time.monotonic() < deadline, f"no '{text}' in time:\n{self.stderr[-3000:]}"
            time.sleep(0.2)

    def send_goal(self, goal) -> subprocess.CompletedProcess:
        return run_script("send_goal.py", *map(str, goal), "--wait", "--json", "--timeout", "600",
                          "--domain-id", str(self.domain))

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()


def test_goals_from_send_goal_rejection_and_sigterm_leave_a_complete_bag(tmp_path):
    graph = Graph("--world", "block", "--controller", "safety", "--record", str(tmp_path / "bag"))
    try:
        graph.wait_for("[launch] running")
        rejected = graph.send_goal(ROCK)
        assert rejected.returncode == 2, rejected.stderr
        report = json.loads(rejected.stdout)
        assert report["outcome"] == "rejected" and "inside an obstacle" in report["reason"]
        flown = graph.send_goal(GOAL)
        assert flown.returncode == 0, flown.stderr + graph.stderr[-2000:]
        assert json.loads(flown.stdout)["outcome"] == "succeeded"
        pids = node_pids(graph.stderr)
        graph.process.send_signal(signal.SIGTERM)
        assert graph.process.wait(timeout=120) == 0
    finally:
        graph.kill()
    assert not wait_gone(pids.values(), 5.0), "a node outlived bringup"
    from_bag = analyze(tmp_path / "bag")
    assert from_bag["success"] and from_bag["flights"] == 1
    check_bag(tmp_path / "bag", from_bag["steps"], "/controller/safety/request", goal_topic="/fly_to_goal/_action/status")


def test_send_goal_follows_the_action_and_a_cancel_ends_the_flight(tmp_path):
    """The fly-to-goal action: feedback while flying, a cancel ends the flight (the next one flies
    on from where it stopped), and the action's topics, the map and tf are in the bag with schemas
    the mcap reader decodes."""
    graph = Graph("--world", "block", "--controller", "safety", "--record", str(tmp_path / "bag"))
    far = [4.7, 23.3, 10.1]  # block's task 0 goal, 25 m away: still flying when the cancel comes
    try:
        graph.wait_for("[launch] running")
        cancelled = run_script("send_goal.py", *map(str, far), "--wait", "--cancel-after", "3", "--json",
                               "--timeout", "600", "--domain-id", str(graph.domain))
        assert cancelled.returncode == 0, cancelled.stderr + graph.stderr[-2000:]
        report = json.loads(cancelled.stdout)
        assert report["outcome"] == "canceled" and report["cancel_requested"] and not report["success"]
        assert report["feedback_messages"] >= 1 and "m to go" in cancelled.stderr
        assert report["last_feedback"]["active_controller"] == "safety"
        assert report["last_feedback"]["elapsed_s"] >= 3.0 and report["duration_s"] == pytest.approx(
            report["last_feedback"]["elapsed_s"], abs=0.1)
        assert 0.0 < report["last_feedback"]["distance_to_goal_m"] < 26.0
        flown = graph.send_goal(GOAL)
        assert flown.returncode == 0, flown.stderr + graph.stderr[-2000:]
        assert json.loads(flown.stdout)["outcome"] == "succeeded"
        graph.process.send_signal(signal.SIGTERM)
        assert graph.process.wait(timeout=120) == 0
    finally:
        graph.kill()
    from_bag = analyze(tmp_path / "bag")
    assert from_bag["flights"] == 2 and from_bag["success"]
    counts: dict[str, int] = {}
    poses: dict[int, tuple] = {}
    transforms: dict[int, tuple] = {}
    statics: list = []
    outcomes = []
    for topic, _, msg in read_with_mcap(tmp_path / "bag"):
        counts[topic] = counts.get(topic, 0) + 1
        if topic == "/quadrotor/odom":
            poses[msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec] = _pose(msg.pose.pose.position,
                                                                                  msg.pose.pose.orientation)
        elif topic == "/tf":
            for edge in msg.transforms:
                transforms[edge.header.stamp.sec * 10**9 + edge.header.stamp.nanosec] = _pose(
                    edge.transform.translation, edge.transform.rotation)
        elif topic == "/tf_static":
            statics.append([(e.header.frame_id, e.child_frame_id, _pose(e.transform.translation, e.transform.rotation))
                            for e in msg.transforms])
        elif topic == "/task/status":
            outcomes.append(msg.state)
        elif topic == "/map/sdf":
            assert msg.header.frame_id == "map" and len(msg.data) == msg.size_x * msg.size_y * msg.size_z
    check_tf(poses, transforms, statics)
    assert counts.get("/fly_to_goal/_action/status", 0) >= 1 and counts.get("/fly_to_goal/_action/feedback", 0) >= 1
    assert outcomes.count("canceled") == 1 and outcomes.count("succeeded") == 1
    from underground_ros.ros.bag import read_messages

    feedback = [m.feedback for _, _, m, _ in read_messages(tmp_path / "bag", ["/fly_to_goal/_action/feedback"])]
    assert len(feedback) == counts["/fly_to_goal/_action/feedback"]  # both flights went through the action
    assert max(f.elapsed_s for f in feedback) >= 3.0 and {f.active_controller for f in feedback} <= {"", "safety"}
    assert all(0.0 <= f.distance_to_goal_m < 30.0 for f in feedback)


def test_two_namespaced_vehicles_fly_at_once_on_one_domain(tmp_path):
    """--namespace: two graphs on one domain, each flying its own goal; neither crosses the other
    (the first flies exactly what fly.py flies, and its bag holds its own flight only)."""
    domain_id = str(fresh_domain())
    goals = {"v1": GOAL, "v2": [28.7, 26.5, 2.1]}  # both 3 m from block's default start
    processes = {}
    for namespace, goal in goals.items():
        record = ["--record", str(tmp_path / "bag")] if namespace == "v1" else []
        processes[namespace] = subprocess.Popen(
            [sys.executable, str(SCRIPTS / "bringup.py"), "--world", "block", "--controller", "safety",
             "--goal", *map(str, goal), "--namespace", namespace, "--exit-on-done", "--timeout", "600",
             "--domain-id", domain_id, *record], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        outputs = {namespace: process.communicate(timeout=900) for namespace, process in processes.items()}
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
    reports = {}
    for namespace, (out, err) in outputs.items():
        assert processes[namespace].returncode == 0, err[-3000:]
        reports[namespace] = json.loads(out.strip().splitlines()[-1])
        assert reports[namespace]["success"] and reports[namespace]["namespace"] == f"/{namespace}"
    reference = fly_in_process("safety")
    for key in FIGURES:
        assert reports["v1"][key] == reference[key], key
    from_bag = analyze(tmp_path / "bag")
    assert from_bag["flights"] == 1 and from_bag["success"] and from_bag["steps"] == reference["steps"]
    topics_in_bag = {topic for topic, _, _ in read_with_mcap(tmp_path / "bag")}
    assert "/quadrotor/odom" in topics_in_bag and not any(topic.startswith(("/v1", "/v2")) for topic in topics_in_bag)


def test_no_node_outlives_a_killed_bringup():
    graph = Graph("--world", "block", "--controller", "safety")
    try:
        graph.wait_for("[launch] running")
        pids = node_pids(graph.stderr)
        assert set(pids) == {"map_server", "simulator", "planner", "tracker", "supervisor"}
        graph.process.kill()  # SIGKILL: bringup cannot clean up; the kernel tells the nodes
        graph.process.wait(timeout=30)
    finally:
        graph.kill()
    assert not wait_gone(pids.values(), 30.0), "orphaned nodes"


def test_a_task_flight_is_recorded_with_its_task_index(tmp_path):
    """--task 5 --record: the index reaches the recorder's string parameter as text (it used to crash it)."""
    import yaml

    graph = Graph("--world", "block", "--controller", "safety", "--task", "5", "--record", str(tmp_path / "bag"))
    try:
        graph.wait_for("flying to")
        time.sleep(2.0)
        graph.process.send_signal(signal.SIGTERM)
        graph.process.wait(timeout=120)
    finally:
        graph.kill()
    assert "recorder exited" not in graph.stderr and "InvalidParameterType" not in graph.stderr, graph.stderr[-3000:]
    metadata = yaml.safe_load((tmp_path / "bag" / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["custom_data"]["task"] == "5"
    assert metadata["message_count"] > 0


def test_realtime_safety_flight_succeeds(tmp_path):
    result = run_script("bringup.py", "--world", "block", "--controller", "safety", "--goal", *map(str, GOAL),
                        "--realtime", "--exit-on-done", "--timeout", "600", "--domain-id", str(fresh_domain()))
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert result.returncode == 0 and report["success"], result.stderr[-3000:]
    assert report["mode"] == "realtime" and report["mode_fractions"].get("safety", 0) > 0.5
