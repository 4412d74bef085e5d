"""Faults injected into a running graph by the test itself, and what the stack promises (docs/RELIABILITY.md).

Run alone with ``pytest -m faults``. Each run gets its own ROS domain.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.faults]

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = REPO / "scripts"
GOAL = [22.7, 23.5, 2.1]  # [m; map frame] 6 m from block's default start: a flight of several seconds


def domain() -> int:
    return 1 + (os.getpid() * 17 + int(time.monotonic() * 1000)) % 100


def run_script(name: str, *args: str, timeout: float = 600.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPTS / name), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


class Flight:
    """bringup.py --exit-on-done in the background, its stderr collected line by line."""

    def __init__(self, *args: str):
        self.process = subprocess.Popen([sys.executable, str(SCRIPTS / "bringup.py"), *args, "--exit-on-done",
                                         "--domain-id", str(domain())],
                                        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        threading.Thread(target=lambda: self.lines.extend(iter(self.process.stderr.readline, "")), daemon=True).start()

    def wait_for(self, text: str, timeout: float = 300.0) -> float:
        deadline = time.monotonic() + timeout
        while not any(text in line for line in self.lines):
            assert self.process.poll() is None, "".join(self.lines)[-3000:]
            assert time.monotonic() < deadline, f"no '{text}' in time"
            time.sleep(0.05)
        return time.monotonic()

    def pid_of(self, node: str) -> int:
        prefix = f"[launch] started {node} (pid "
        line = next(line for line in self.lines if line.startswith(prefix))
        return int(line[len(prefix):].split(")")[0])

    def report(self, timeout: float = 600.0) -> tuple[int, dict]:
        out, _ = self.process.communicate(timeout=timeout)
        return self.process.returncode, json.loads(out.strip().splitlines()[-1])


def test_a_killed_recorder_leaves_a_bag_that_recovers_to_all_but_its_last_second(tmp_path):
    bag = tmp_path / "bag"
    flight = Flight("--world", "block", "--controller", "safety", "--goal", *map(str, GOAL), "--record", str(bag))
    started = flight.wait_for("flying to")
    time.sleep(3.0)
    os.kill(flight.pid_of("recorder"), signal.SIGKILL)
    killed = time.monotonic()
    code, report = flight.report()
    assert report["outcome"] == "succeeded" and not report["collision"], report  # the flight goes on
    assert code == 1 and "recover_bag.py" in report["bag_error"]  # ... and the bag is not listed as good
    recovered = run_script("recover_bag.py", str(bag), "--json", timeout=120)
    assert recovered.returncode == 0, recovered.stderr[-2000:]
    assert json.loads(recovered.stdout)["recovered"]
    analyzed = run_script("analyze_bag.py", str(bag), "--json", timeout=120)
    assert analyzed.returncode in (0, 1), analyzed.stderr[-2000:]
    figures = json.loads(analyzed.stdout)
    assert figures["outcome"] == "flying"  # the end of the flight came after the kill
    # Sim time flown before the kill, from the flight's own pace; the bag may lack the last second
    # of wall time (the flush period) and a little for the kill's own latency.
    flown_before_kill = (killed - started) * report["real_time_factor"]
    recorded = figures["steps"] * 0.025
    assert recorded >= flown_before_kill - 1.5 * report["real_time_factor"], (recorded, flown_before_kill)
    from mcap.reader import make_reader

    for path in bag.glob("*.mcap"):
        with path.open("rb") as stream:
            assert sum(1 for _ in make_reader(stream).iter_messages()) > 0


def test_a_second_graph_on_the_same_domain_is_refused(tmp_path):
    same = str(domain())
    first = subprocess.Popen([sys.executable, str(SCRIPTS / "bringup.py"), "--world", "block", "--controller", "safety",
                              "--domain-id", same], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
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
        last = second.stderr.strip().splitlines()[-1]
        assert last.startswith(f"error: another graph runs on ROS domain {same}") and "simulator" in last
        assert "[launch] started" not in second.stderr  # none of its nodes ever started
        assert first.poll() is None  # the first graph is untouched
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=120)
