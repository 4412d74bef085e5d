"""Starting, watching and stopping the graph's nodes, each its own process (no ``ros2 launch``).

Every node runs as ``python -m underground_ros.ros.nodes.<name> --ros-args --params-file ...``
in its own session (process group), with ``UNDERGROUND_ROS_PARENT_PID`` set so it asks the
kernel for SIGTERM when the launcher dies (``PR_SET_PDEATHSIG``, see ``nodes/base.py``): no
orphan survives the launcher, even a SIGKILLed one. Output lines are prefixed with the node's
name and copied to the launcher's stderr. A node that exits is restarted per its
:class:`Respawn` policy (never when it exits 2: bad configuration). Stopping sends SIGINT, then
SIGTERM, then SIGKILL to each node's process group, in the order given (the recorder last, so
the bag gets every message).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO

from underground_ros.core.paths import CONFIG_DIR
from underground_ros.ros.nodes.base import EXIT_BAD_INPUT, PARENT_PID_ENV

__all__ = ["Respawn", "NodeSpec", "string_value", "NodeProcess", "ProcessGroup", "stop_all", "node_memory_mb", "graph_environment"]


@dataclasses.dataclass(frozen=True)
class Respawn:
    """What to do when a node exits on its own.

    Attributes:
        enabled: restart it.
        max_restarts: at most this many restarts per run.
        delay_s: wait this long before a restart [s].
        required: when it exits for good, the whole graph stops (the simulator).
    """

    enabled: bool = True
    max_restarts: int = 3
    delay_s: float = 1.0
    required: bool = False


@dataclasses.dataclass(frozen=True)
class NodeSpec:
    """One node to run.

    Attributes:
        name: node (and module) name, e.g. ``simulator``.
        params_files: ``config/`` file names, in order (later files win).
        parameters: ``-p name:=value`` overrides.
        respawn: restart policy.
        stop_grace_s: seconds between SIGINT and SIGTERM when stopping.
        namespace: the node's ROS namespace (``""``: none; ``v1`` puts it and its topics in ``/v1``).
    """

    name: str
    params_files: tuple[str, ...]
    parameters: tuple[tuple[str, str], ...] = ()
    respawn: Respawn = Respawn()
    stop_grace_s: float = 5.0
    namespace: str = ""

    def command(self) -> list[str]:
        """The command line of this node."""
        command = [sys.executable, "-u", "-m", f"underground_ros.ros.nodes.{self.name}", "--ros-args"]
        for file_name in self.params_files:
            command += ["--params-file", str(CONFIG_DIR / file_name)]
        for key, value in self.parameters:
            command += ["-p", f"{key}:={value if value else repr('')}"]  # rcl cannot parse an empty value
        if self.namespace:
            command += ["-r", f"__ns:=/{self.namespace}"]
        return command


def string_value(text: str) -> str:
    """``text`` as a ``-p name:=value`` value that rcl reads as a string.

    rcl parses override values as YAML, so ``5``, ``true`` or ``1e3`` would arrive as an int, a
    bool or a float and fail a string parameter's declaration; single quotes keep them text.
    """
    return "'" + str(text).replace("'", "''") + "'"


def graph_environment(domain_id: int | None) -> dict[str, str]:
    """The environment of every node: domain, discovery limited to this host, unbuffered output."""
    env = dict(os.environ)
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"
    # An idle OpenMP thread spins briefly, then sleeps: long enough to bridge the gaps between
    # the tens of parallel operations of one control step (always sleeping made FlowMPPI's step
    # twice as slow), short enough that a waiting controller leaves the cores to the others.
    env.setdefault("GOMP_SPINCOUNT", "20000")
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    env.setdefault("RCUTILS_CONSOLE_OUTPUT_FORMAT", "[{severity}] [{name}]: {message}")
    env[PARENT_PID_ENV] = str(os.getpid())
    return env


class NodeProcess:
    """One running (or restarting) node.

    Args:
        spec: what to run.
        env: its environment.
        log: where its prefixed output goes.
    """

    def __init__(self, spec: NodeSpec, env: dict[str, str], log: IO[str]):
        self.spec = spec
        self.env = env
        self.log = log
        self.process: subprocess.Popen | None = None
        self.restarts = 0
        self.exit_code: int | None = None
        self.last_error = ""
        self._restart_at: float | None = None
        self._reader: threading.Thread | None = None

    @property
    def name(self) -> str:
        return self.spec.name

    def start(self) -> None:
        """Start the process in its own session."""
        self.exit_code = None
        self.process = subprocess.Popen(self.spec.command(), env=self.env, stdin=subprocess.DEVNULL,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
                                        text=True, bufsize=1)
        self._reader = threading.Thread(target=self._copy_output, args=(self.process,), daemon=True)
        self._reader.start()
        self.log.write(f"[launch] started {self.name} (pid {self.process.pid})\n")

    def _copy_output(self, process: subprocess.Popen) -> None:
        prefix = f"[{self.name}] "
        for line in process.stdout:
            if line.startswith("error: "):
                self.last_error = line.strip()[len("error: "):]
            try:
                self.log.write(prefix + line)
                self.log.flush()
            except ValueError:  # the log was closed at exit
                return

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def poll(self) -> str:
        """``running``, ``restarting``, ``exited`` (for good) or ``failed`` (bad configuration: exit 2).

        Restarts the node when its policy allows and the delay has passed.
        """
        if self.alive():
            return "running"
        if self._restart_at is not None:
            if time.monotonic() >= self._restart_at:
                self._restart_at = None
                self.restarts += 1
                self.log.write(f"[launch] restarting {self.name} ({self.restarts}/{self.spec.respawn.max_restarts})\n")
                self.start()
            return "restarting"
        if self.process is None:
            return "exited"
        if self.exit_code is None:
            self.exit_code = self.process.returncode
            policy = self.spec.respawn
            if self.exit_code == EXIT_BAD_INPUT:
                return "failed"
            self.log.write(f"[launch] {self.name} exited with code {self.exit_code}\n")
            if policy.enabled and self.restarts < policy.max_restarts:
                self._restart_at = time.monotonic() + policy.delay_s
                return "restarting"
        return "failed" if self.exit_code == EXIT_BAD_INPUT else "exited"

    def signal(self, signum: int) -> None:
        """Send ``signum`` to the node's whole process group."""
        if self.process is None:
            return
        try:
            os.killpg(self.process.pid, signum)
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self) -> None:
        """SIGINT, then SIGTERM after the grace time, then SIGKILL; waits until the group is gone."""
        stop_all([self])

    def finish(self) -> None:
        """After the process is gone: kill whatever it left in its group, collect its output."""
        self.signal(signal.SIGKILL)
        if self._reader is not None:
            self._reader.join(timeout=2.0)


def stop_all(nodes: Sequence[NodeProcess]) -> None:
    """Stop several nodes at once: SIGINT to all, SIGTERM to those still there after their grace, then SIGKILL."""
    for node in nodes:
        node._restart_at = None
    running = [node for node in nodes if node.alive()]
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        for node in running:
            node.signal(signum)
        deadline = time.monotonic() + (max((n.spec.stop_grace_s for n in running), default=0.0)
                                       if signum == signal.SIGINT else 3.0)
        while running and time.monotonic() < deadline:
            running = [node for node in running if node.alive()]
            time.sleep(0.05)
        if not running:
            break
    for node in nodes:
        if node.process is not None:
            try:
                node.process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
        node.finish()


class ProcessGroup:
    """The graph's processes, started in order and stopped in the order given."""

    def __init__(self, specs: Sequence[NodeSpec], env: dict[str, str], log: IO[str] = sys.stderr):
        self.nodes = [NodeProcess(spec, env, log) for spec in specs]
        self.log = log

    def __getitem__(self, name: str) -> NodeProcess:
        return next(node for node in self.nodes if node.name == name)

    def start(self) -> None:
        for node in self.nodes:
            node.start()

    def poll(self, any_exit: bool = False) -> tuple[str, NodeProcess] | None:
        """``("failed" | "exited", node)`` for the first node that ends the run, else None.

        A node ends the run when it failed (exit 2), or exited for good and is required (or
        ``any_exit``: while the graph comes up, every node is needed).
        """
        for node in self.nodes:
            state = node.poll()
            if state == "failed" or (state == "exited" and (any_exit or node.spec.respawn.required)):
                return state, node
        return None

    def stop(self, stages: Sequence[Sequence[str]]) -> None:
        """Stop the nodes stage by stage (the nodes of one stage together); unnamed nodes go with the last stage."""
        by_name = {node.name: node for node in self.nodes}
        named = {name for stage in stages for name in stage}
        plan = [[by_name[name] for name in stage if name in by_name] for stage in stages]
        plan[-1] += [node for node in self.nodes if node.name not in named]
        for stage in plan:
            started = time.monotonic()
            stop_all(stage)
            if stage:
                self.log.write(f"[launch] stopped {', '.join(n.name for n in stage)} in {time.monotonic() - started:.1f} s\n")

    def pids(self) -> list[int]:
        return [node.pid for node in self.nodes if node.alive() and node.pid is not None]


def node_memory_mb(pids: Sequence[int]) -> dict[str, float]:
    """Total resident (RSS) and proportional (PSS: shared pages split between processes) memory [MB]."""
    rss = pss = 0.0
    for pid in pids:
        status = Path(f"/proc/{pid}/status")
        rollup = Path(f"/proc/{pid}/smaps_rollup")
        try:
            for line in status.read_text().splitlines():
                if line.startswith("VmRSS:"):
                    rss += float(line.split()[1]) / 1024.0
            for line in rollup.read_text().splitlines():
                if line.startswith("Pss:"):
                    pss += float(line.split()[1]) / 1024.0
        except OSError:
            continue
    return {"rss_total_mb": round(rss, 1), "pss_total_mb": round(pss, 1)}
