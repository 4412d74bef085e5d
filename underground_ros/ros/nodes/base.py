"""What every node shares: declared parameters, /diagnostics, the map subscription, ``main()``.

A node of the graph subclasses :class:`GraphNode`; its module's ``main()`` is
``run_node(TheNode)``, the ros2/demos shape (init, spin, catch KeyboardInterrupt and
ExternalShutdownException, destroy, ``try_shutdown``).
"""

from __future__ import annotations

import gc
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
import rclpy.executors
import rclpy.signals
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from std_msgs.msg import Empty, String
from underground_ros_interfaces.msg import SignedDistanceField as SdfMessage

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.processes import die_with_parent
from underground_ros.ros import topics
from underground_ros.ros.conversions import message_to_sdf, stamp_ns
from underground_ros.ros.params import declare_dataclass
from underground_ros.ros.settings import NodeSettings

__all__ = ["GraphNode", "run_node", "stamp_ns", "PARENT_PID_ENV", "EXIT_BAD_INPUT", "OK", "WARN", "ERROR"]

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
PARENT_PID_ENV = "UNDERGROUND_ROS_PARENT_PID"
"""Set by bringup: the node dies with that process (PR_SET_PDEATHSIG), even when it is SIGKILLed."""
EXIT_BAD_INPUT = 2
_START_POLL_S = 0.02
"""How often a node waiting for its run's start looks for it [s, wall]."""
DRAIN_IDLE_S = 0.3
"""A draining node stops once it has taken no message for this long [s, wall]."""


class GraphNode(Node):
    """A node with declared parameters, periodic /diagnostics and a latched-map helper.

    Args:
        name: node name.
        **kwargs: passed to :class:`rclpy.node.Node` (``context``, ``parameter_overrides`` in tests).
    """

    takes_raw_messages = False
    """The node subscribes raw (serialised) messages: it spins rclpy's Python executor whatever
    its ``executor`` setting says, as the EventsExecutor of this rclpy fails on them
    ("SystemError: null argument to internal routine")."""

    def __init__(self, name: str, **kwargs: Any):
        super().__init__(name, **kwargs)  # its TimeSource subscribes /clock through create_subscription below
        self.steady_clock = Clock(clock_type=ClockType.STEADY_TIME)
        """Wall-clock timers: they run while sim time stands still (lock-step between flights)."""
        self._level = WARN
        self._message = "starting"
        self._diagnostics = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS,
                                                  topics.subscriber_qos(topics.DIAGNOSTICS))
        self.node_settings = declare_dataclass(self, "", NodeSettings)
        """What every node has (``config/nodes.yaml``)."""
        self.run_id = self.node_settings.run_id
        self._run_started = not self.run_id
        if self.run_id:  # shows bringup, through discovery alone, that this node is of its run
            self._member = self.create_publisher(Empty, topics.run_members(self.run_id), 1)
        self.foreign_commands = 0
        """Commands refused because they did not carry this graph's run token."""
        self.create_timer(self.node_settings.diagnostics_period_s, self.publish_diagnostics, clock=self.steady_clock)
        self._map_subscription = None

    def start_run(self) -> None:
        """Wait until bringup starts this node's run, then :meth:`on_run_started` and the first
        /diagnostics; called once, after the constructor and before the node spins (``run_node``).

        With a ``run_id``, the run starts with that token on the latched /_run/start, which
        bringup gives once discovery shows each of its nodes once, each as a member of its run
        (``topics.run_members``), and no second graph's node of the same name. Until then
        the node has published nothing of the graph's (constructors only prepare: load models,
        create publishers and subscriptions; their /diagnostics are held back) and taken nothing
        (its callbacks run only when it spins), so a second graph that discovery reveals late ends
        without its map, clock, odometry or diagnostics ever reaching the first graph. Another
        run's token, latched on the same topic, is skipped; a respawned node finds its run's at
        once. SIGTERM ends the wait (bringup stopping). Without a ``run_id`` it starts at once.
        """
        if self.run_id:
            subscription = self.create_subscription(String, topics.RUN_START, lambda _: None,
                                                    topics.subscriber_qos(topics.RUN_START))
            try:
                while self.context.ok():
                    # Taken straight from the subscription (as rclpy's wait_for_message does): an
                    # executor would also run the node's other callbacks, which must wait.
                    with subscription.handle:
                        taken = subscription.handle.take_message(String, False)
                    if taken is None:
                        time.sleep(_START_POLL_S)
                    elif taken[0].data == self.run_id:
                        break
            finally:
                self.destroy_subscription(subscription)
        self._run_started = True
        self.on_run_started()
        self.publish_diagnostics()

    def on_run_started(self) -> None:
        """Publish what the node publishes of itself once its run has started (override: the map
        server's map, the simulator's static transform)."""

    # -- diagnostics -------------------------------------------------------------------------

    def set_status(self, level: int, message: str) -> None:
        """Set this node's diagnostic level and message and publish them at once."""
        changed = (level, message) != (self._level, self._message)
        self._level, self._message = level, message
        if changed and level == OK and message == "ready":
            freeze_heap()
        if changed:
            self.publish_diagnostics()

    @property
    def ready(self) -> bool:
        """The node reported itself ready (``set_status(OK, "ready")``)."""
        return self._level == OK

    def diagnostic_values(self) -> dict[str, str]:
        """Key/values for /diagnostics (override)."""
        return {}

    def publish_diagnostics(self) -> None:
        """Publish this node's status on /diagnostics (from the start of its run: :meth:`start_run`)."""
        if not self._run_started:
            return
        status = DiagnosticStatus(level=self._level, name=self.get_name(), message=self._message,
                                  hardware_id="underground_ros")
        try:
            values = self.diagnostic_values()
        except AttributeError:  # reported while the subclass is still being constructed
            values = {}
        if self.run_id:  # bringup takes readiness only from its own run's nodes
            values = {"run_id": self.run_id, **values}
        status.values = [KeyValue(key=key, value=str(value)) for key, value in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diagnostics.publish(array)

    # -- map -----------------------------------------------------------------------------------

    def create_publisher(self, msg_type, topic: str, *args: Any, **kwargs: Any):
        """rclpy's, with ``topic`` resolved in the node's namespace (``topics.relative``)."""
        return super().create_publisher(msg_type, topics.relative(topic), *args, **kwargs)

    def create_subscription(self, msg_type, topic: str, *args: Any, **kwargs: Any):
        """rclpy's, with ``topic`` resolved in the node's namespace (``topics.relative``)."""
        return super().create_subscription(msg_type, topics.relative(topic), *args, **kwargs)

    def wait_for_map(self, on_map: Callable[[SignedDistanceField], None]) -> None:
        """Call ``on_map(sdf)`` once with the latched /map/sdf, then drop the subscription."""

        def received(msg: SdfMessage) -> None:
            if self._map_subscription is None:
                return
            self.destroy_subscription(self._map_subscription)
            self._map_subscription = None
            try:
                field = message_to_sdf(msg)
            except ValueError as error:
                self.set_status(ERROR, f"bad /map/sdf: {error}")
                return
            on_map(field)

        self.set_status(WARN, "waiting for /map/sdf")
        self._map_subscription = self.create_subscription(
            SdfMessage, topics.MAP_SDF, received, topics.subscriber_qos(topics.MAP_SDF))

    def accepts_command(self, msg: Any) -> bool:
        """Whether a rotor command (``JointState``) comes from this graph: it carries ``run_id`` in
        ``header.frame_id``. A token on the wire keeps out stray publishers and other runs, not an
        attacker on the same network. Refusals are counted and the first is logged."""
        if not self.run_id or msg.header.frame_id == self.run_id:
            return True
        self.foreign_commands += 1
        if self.foreign_commands == 1:
            self.get_logger().warning("ignored a rotor command without this graph's run token (counted from now on)")
        return False

    def close(self) -> None:
        """Release resources before the node is destroyed (override; the recorder closes its bag)."""

    def idle_s(self) -> float:
        """Seconds since this node last took a message (override where a drain at shutdown matters)."""
        return math.inf


def _die_with_parent() -> None:
    """Ask the kernel for SIGTERM when bringup dies; exit now if it already has."""
    parent = os.environ.get(PARENT_PID_ENV)
    if parent:
        die_with_parent(int(parent))


def _make_executor(kind: str) -> rclpy.executors.Executor:
    """A new executor of ``kind`` (``NodeSettings.executor``: 'events' or 'single_threaded')."""
    if kind == "events":
        return EventsExecutor()
    return rclpy.executors.SingleThreadedExecutor()


def _spin_until_signalled(node: GraphNode, drain_s: float) -> None:
    """Spin until SIGINT or SIGTERM; with ``drain_s`` > 0, then keep taking what is already queued
    until the node has been idle for ``DRAIN_IDLE_S`` (at most ``drain_s`` [s]), so nothing sent
    before the stop is lost.

    The signals only set a flag (rclpy's own handlers are off, ``run_node``): a callback running
    when the stop comes finishes, where rclpy's handler would raise KeyboardInterrupt inside it
    (the EventsExecutor then logs the callback as failed, e.g. the simulator's wait for the
    readers of its final status). ``spin_once`` with a timeout rather than ``spin``: with the
    EventsExecutor of this rclpy, the node's wall-clock timers never fired under ``spin`` (its
    /diagnostics went silent).
    """
    stopping: list[float] = []

    def stop(signum: int, frame: object) -> None:
        del signum, frame
        if not stopping:
            stopping.append(time.monotonic())

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    executor = _make_executor("single_threaded" if node.takes_raw_messages else node.node_settings.executor)
    executor.add_node(node)
    try:
        while not stopping:
            executor.spin_once(timeout_sec=0.1)
        while time.monotonic() - stopping[0] < drain_s and node.idle_s() < DRAIN_IDLE_S:
            executor.spin_once(timeout_sec=0.05)
    finally:
        executor.remove_node(node)


def freeze_heap() -> None:
    """Collect, then exempt every object alive now from Python's garbage collector (``gc.freeze``).

    A node is ready with a heap of ~10^5 long-lived objects (modules, compiled kernels, the map):
    a full collection scanned them all and paused the node for 150-230 ms (measured in the
    tracker), six control steps at 40 Hz, which the supervisor rightly calls a stale controller.
    What is allocated per step is still collected as before.
    """
    gc.collect()
    gc.freeze()


def run_node(factory: Callable[..., GraphNode], args: Sequence[str] | None = None, drain_s: float = 0.0) -> None:
    """The ros2/demos ``main()``: init, spin, clean shutdown on Ctrl-C / SIGTERM.

    ``drain_s`` > 0 (the recorder): on the signal, messages already queued are still taken, until
    the node reports itself idle (:meth:`GraphNode.idle_s`) or ``drain_s`` [s] have passed.
    """
    _die_with_parent()
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    # No rclpy signal handlers: the node's own stop flag (_spin_until_signalled) ends the spin.
    # Before it spins, SIGINT is Python's KeyboardInterrupt and SIGTERM ends the process.
    rclpy.init(args=args, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = None
    code = 0
    try:
        node = factory()
        node.start_run()
        _spin_until_signalled(node, drain_s)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except InputError as error:  # bad configuration: bringup does not respawn a node that exits 2
        print(f"error: {error}", file=sys.stderr)
        code = EXIT_BAD_INPUT
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    # End without the C++ static destructors: Fast DDS 2.14's participant factory can busy-wait
    # forever in them (seen once: a simulator orphaned by a SIGKILLed bringup spun a core for 30
    # minutes in DomainParticipantImpl::disable -> set_listener, after Python had finished and
    # with it faulthandler's watchdog). The node and rclpy are shut down; only flushing is left.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
