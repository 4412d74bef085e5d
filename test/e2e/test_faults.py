"""Faults injected into a running graph by the test itself, and what the stack promises (docs/RELIABILITY.md).

Run alone with ``pytest -m faults``. Each run gets its own ROS domain.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from graph_processes import fresh_domain, starts, wait_gone

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.faults]

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = REPO / "scripts"
GOAL = [22.7, 23.5, 2.1]  # [m; map frame] 6 m from block's default start: a flight of several seconds




def run_script(name: str, *args: str, timeout: float = 600.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPTS / name), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


class Flight:
    """bringup.py --exit-on-done in the background, its stderr collected line by line."""

    def __init__(self, *args: str, domain_id: int | None = None):
        self.process = subprocess.Popen([sys.executable, str(SCRIPTS / "bringup.py"), *args, "--exit-on-done",
                                         "--domain-id", str(fresh_domain() if domain_id is None else domain_id)],
                                        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=lambda: self.lines.extend(iter(self.process.stderr.readline, "")),
                                        daemon=True)
        self._reader.start()

    def wait_for(self, text: str, timeout: float = 300.0) -> float:
        deadline = time.monotonic() + timeout
        while not any(text in line for line in self.lines):
            assert self.process.poll() is None, "".join(self.lines)[-3000:]
            assert time.monotonic() < deadline, f"no '{text}' in time"
            time.sleep(0.05)
        return time.monotonic()

    def pid_of(self, node: str) -> int:
        """The pid of ``node``'s first start."""
        return next(pid for name, pid in starts("".join(self.lines)) if name == node)

    def report(self, timeout: float = 600.0) -> tuple[int, dict]:
        """Exit code and JSON report; afterwards ``lines`` holds all of stderr (not ``communicate``,
        which would read stderr too, racing the reader for its lines). stdout is one JSON line, too
        little to fill its pipe while bringup runs."""
        self.process.wait(timeout=timeout)
        out = self.process.stdout.read()
        self._reader.join(timeout=30)
        return self.process.returncode, json.loads(out.strip().splitlines()[-1])


class SimClock:
    """The graph's /clock, followed from this test process (a node of its own in a private context)."""

    def __init__(self, domain_id: int):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rosgraph_msgs.msg import Clock

        from underground_ros.ros import topics

        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # as the graph's nodes
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node("fault_test_clock", context=self.context)
        self.ns = 0
        self.node.create_subscription(Clock, topics.CLOCK, self._on_clock, topics.subscriber_qos(topics.CLOCK))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        threading.Thread(target=self._spin, daemon=True).start()

    def _on_clock(self, msg) -> None:
        from underground_ros.ros.conversions import stamp_ns

        self.ns = stamp_ns(msg.clock)

    def _spin(self) -> None:
        while self.context.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def recorded_odometry(bag: Path) -> int:
    """Odometry messages the recorder has flushed so far, from the bag's metadata.yaml (0 until there is one)."""
    import yaml

    try:
        info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except (OSError, TypeError, KeyError, yaml.YAMLError):
        return 0
    return sum(t["message_count"] for t in info["topics_with_message_count"]
               if t["topic_metadata"]["name"] == "/quadrotor/odom")


def test_a_killed_recorder_leaves_a_bag_that_recovers_to_all_but_its_last_second(tmp_path):
    bag = tmp_path / "bag"
    same = fresh_domain()
    clock = SimClock(same)
    try:
        # Realtime: the kill two seconds in comes mid-flight (a lock-step flight at 7x real time
        # had ended in two of four runs before the recorder's first flush).
        flight = Flight("--world", "block", "--controller", "safety", "--goal", *map(str, GOAL), "--record", str(bag),
                        "--realtime", domain_id=same)
        flight.wait_for("flight 1 to")  # the simulator's log: "... (map) at t = <its first step> s"
        started = next(line for line in flight.lines if "flight 1 to" in line)
        start_ns = int(round(float(started.split("at t = ")[1].split()[0]) * 1e9))
        deadline = time.monotonic() + 120
        while recorded_odometry(bag) < 3:  # the recorder is matched and has flushed the flight's start
            assert time.monotonic() < deadline and flight.process.poll() is None, "".join(flight.lines)[-3000:]
            time.sleep(0.05)
        while clock.ns < start_ns + 2_000_000_000:  # two seconds into the flight (realtime sim time runs from the start)
            assert time.monotonic() < deadline and flight.process.poll() is None, "".join(flight.lines)[-3000:]
            time.sleep(0.01)
        flushed = recorded_odometry(bag)  # what the last flush before the kill made durable
        os.kill(flight.pid_of("recorder"), signal.SIGKILL)
        code, report = flight.report()
    finally:
        clock.close()
    assert report["outcome"] == "succeeded" and not report["collision"], report  # the flight goes on
    assert code == 1 and "recover_bag.py" in report["bag_error"]  # ... and the bag is not listed as good
    recovered = run_script("recover_bag.py", str(bag), "--json", timeout=120)
    assert recovered.returncode == 0, recovered.stderr[-2000:]
    assert json.loads(recovered.stdout)["recovered"]
    analyzed = run_script("analyze_bag.py", str(bag), "--json", timeout=120)
    assert analyzed.returncode in (0, 1), analyzed.stderr[-2000:]
    figures = json.loads(analyzed.stdout)
    assert figures["outcome"] == "flying"  # the end of the flight came after the kill
    # Everything up to the recorder's last flush is in the recovered bag (a flush between the
    # reading above and the kill only adds to it). How far the last flush lags the graph is not
    # bounded here: on two busy cores the recorder's intake can fall seconds behind a lock-step
    # flight racing at several times real time (docs/RELIABILITY.md).
    assert recorded_odometry(bag) >= flushed >= 3, (recorded_odometry(bag), flushed)
    from mcap.reader import make_reader

    for path in bag.glob("*.mcap"):
        with path.open("rb") as stream:
            assert sum(1 for _ in make_reader(stream).iter_messages()) > 0


# (controller, the nodes SIGKILLed one after another, the nodes SIGSTOPped one after another)
VICTIMS = {
    "safety": ("safety", ("map_server", "planner", "tracker", "supervisor"), ("tracker", "supervisor")),
    "learned": ("combined", ("flow_mppi",), ("flow_mppi",)),
}


@pytest.mark.parametrize("fault", ["kill", "stop"])
@pytest.mark.parametrize("mode", ["lock-step", "realtime"])
@pytest.mark.parametrize("graph", sorted(VICTIMS))
def test_nodes_killed_or_stopped_mid_flight_end_it_without_a_collision(graph, mode, fault):
    """One node after another, a second apart, each SIGKILLed (and restarted) or SIGSTOPped for
    3 s: with the safety controller the map server, planner, tracker and supervisor (stopped: the
    tracker and the supervisor); with the combined controller its FlowMPPI node, which the
    supervisor drops (realtime: a stale answer; lock-step: a node gone or its heartbeat) while the
    safety controller flies. In realtime the failsafe hold flies while no command comes; in
    lock-step sim time waits."""
    controller, killed, stopped = VICTIMS[graph]
    flight = Flight("--world", "block", "--controller", controller, "--goal", *map(str, GOAL), "--time-limit", "60",
                    *(["--realtime"] if mode == "realtime" else []))
    flight.wait_for("flying to")
    victims = killed if fault == "kill" else stopped
    for node in victims:
        time.sleep(1.0)
        assert flight.process.poll() is None, "".join(flight.lines)[-3000:]
        pid = flight.pid_of(node)
        if fault == "kill":
            os.kill(pid, signal.SIGKILL)
        else:
            os.kill(pid, signal.SIGSTOP)
            time.sleep(3.0)
            os.kill(pid, signal.SIGCONT)
    code, report = flight.report()
    log = "".join(flight.lines)
    assert not report["collision"], (report, log[-3000:])
    # Lock-step flies the same flight as without the faults; in realtime the held steps may, on
    # a slow machine, leave too little of the 60 s (all four safety runs here succeeded in 8-21 s).
    expected = ("succeeded",) if mode == "lock-step" else ("succeeded", "timed_out")
    assert report["outcome"] in expected and code == (0 if report["outcome"] == "succeeded" else 1), (report, log[-3000:])
    if fault == "kill":
        assert all(f"restarting {node} (1/3)" in log for node in victims), log[-3000:]
    started = [pid for _, pid in starts(log)]
    assert started and not wait_gone(started, 5.0)  # every node, first start or restart, is gone


def test_a_second_graph_on_the_same_domain_is_refused(tmp_path):
    """The second graph's nodes come up and are stopped before their run starts: nothing of theirs
    (map, clock, odometry, static transform, diagnostics) reaches the first graph, whose bag holds
    only its own."""
    from underground_ros.ros import topics
    from underground_ros.ros.bag import read_messages

    same = str(fresh_domain())
    first = subprocess.Popen([sys.executable, str(SCRIPTS / "bringup.py"), "--world", "block", "--controller", "safety",
                              "--domain-id", same, "--record", str(tmp_path / "bag")],
                             cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(first.stderr.readline, "")), daemon=True).start()
    try:
        deadline = time.monotonic() + 300
        while not any("[launch] running" in line for line in lines):
            assert first.poll() is None and time.monotonic() < deadline, "".join(lines)[-3000:]
            time.sleep(0.1)
        second = run_script("bringup.py", "--world", "pillars", "--controller", "safety", "--domain-id", same,
                            "--exit-on-done", "--goal", "1", "2", "3", timeout=120)
        assert second.returncode == 2
        errors = [line for line in second.stderr.splitlines() if line.startswith("error: ")]
        assert errors and errors[0].startswith(f"error: another graph runs on ROS domain {same} (nodes "), second.stderr[-2000:]
        assert "[launch] started map_server" in second.stderr  # its nodes did come up
        assert "flying to" not in second.stderr  # it never flew
        assert first.poll() is None  # the first graph is still up
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=120)
    counts: dict[str, int] = {}
    tokens: set[str] = set()
    for topic, _, msg, _ in read_messages(tmp_path / "bag", [topics.MAP_SDF, topics.TF_STATIC, topics.ODOM,
                                                             topics.CLOCK, topics.DIAGNOSTICS, topics.TASK_STATUS]):
        counts[topic] = counts.get(topic, 0) + 1
        if topic == topics.DIAGNOSTICS:
            tokens |= {value.value for status in msg.status for value in status.values if value.key == "run_id"}
            assert all(any(value.key == "run_id" for value in status.values) for status in msg.status)
    # The first graph's latched map and static transform, once each (the second graph's would have
    # reached the recorder as long as that graph lived), and at most the first graph's one idle
    # odometry and clock (volatile: sent once at the start, the recorder may not have matched yet).
    assert [counts.get(topic) for topic in (topics.MAP_SDF, topics.TF_STATIC)] == [1, 1], counts
    assert counts.get(topics.ODOM, 0) <= 1 and counts.get(topics.CLOCK, 0) <= 1, counts
    assert len(tokens) == 1 and counts.get(topics.TASK_STATUS) == 1, (tokens, counts)


def test_commands_from_outside_the_graph_never_reach_the_rotors(tmp_path):
    """Zero thrust, stamped for the live step, on the rotor topic and a controller's: the flight flies on."""
    from sensor_msgs.msg import JointState

    from underground_ros.ros import topics
    from underground_ros.ros.conversions import controls_to_joint_state, seconds_to_stamp

    same = fresh_domain()
    clock = SimClock(same)
    try:
        publishers = [clock.node.create_publisher(JointState, topic, topics.publisher_qos(topic))
                      for topic in (topics.CMD, topics.controller_cmd("safety"))]
        flight = Flight("--world", "block", "--controller", "safety", "--goal", *map(str, GOAL), domain_id=same)
        flight.wait_for("flying to")
        deadline = time.monotonic() + 120
        while clock.ns < 500_000_000:
            assert time.monotonic() < deadline and flight.process.poll() is None, "".join(flight.lines)[-3000:]
            time.sleep(0.01)
        sent = 0
        flood_until = time.monotonic() + 3.0
        while time.monotonic() < flood_until and flight.process.poll() is None:
            stamp = seconds_to_stamp(clock.ns * 1e-9)
            for publisher in publishers:
                publisher.publish(controls_to_joint_state([0.0, 0.0, 0.0, 0.0], stamp))
                sent += 1
            time.sleep(0.002)
        code, report = flight.report()
    finally:
        clock.close()
    assert sent > 100
    assert code == 0 and report["outcome"] == "succeeded" and not report["collision"], report
    assert report["foreign_commands"] > 0  # the simulator saw them and refused them
    # The real command of each step was not pushed out of a reader's queue by the flood (at depth 1
    # it was: the step waited for the simulator's re-publication, 2 s later).
    resent = [int(m.group(1)) for m in map(re.compile(r"no command for step (\d+)").search, flight.lines) if m]
    assert not [step for step in resent if step >= 20], "".join(flight.lines)[-3000:]
