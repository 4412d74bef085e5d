"""The node processes of a bringup run, read from its stderr, and whether they are gone."""

from __future__ import annotations

import itertools
import os
import re
import time
from collections.abc import Iterable
from pathlib import Path

_DOMAIN_CALLS = itertools.count()


def fresh_domain() -> int:
    """A ROS domain (1..100) that no earlier call in this test process returned, for the first 99
    calls, and not the in-process node tests' (30 + pid % 60): a graph that has just stopped can
    linger in discovery for a while, and bringup refuses a domain where it sees another graph's nodes."""
    harness = 30 + os.getpid() % 60
    while True:
        domain = 1 + (os.getpid() * 13 + next(_DOMAIN_CALLS) * 37) % 100  # 37 is prime to 100: all 100 in turn
        if domain != harness:
            return domain


_STARTED = re.compile(r"\[launch\] started (\w+) \(pid (\d+)\)")


def starts(stderr: str) -> list[tuple[str, int]]:
    """(node, pid) of every start bringup logged, first starts and restarts, in order."""
    return [(name, int(pid)) for name, pid in _STARTED.findall(stderr)]


def node_pids(stderr: str) -> dict[str, int]:
    """Each node's latest pid."""
    return dict(starts(stderr))


def alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    state = Path(f"/proc/{pid}/stat")
    return not (state.exists() and state.read_text().split()[2] == "Z")


def wait_gone(pids: Iterable[int], timeout: float = 20.0) -> list[int]:
    """The pids still alive after up to ``timeout`` [s] of waiting for them to end."""
    deadline = time.monotonic() + timeout
    left = list(pids)
    while left and time.monotonic() < deadline:
        left = [pid for pid in left if alive(pid)]
        time.sleep(0.2)
    return left
