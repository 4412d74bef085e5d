"""``bringup.py --world W [--controller combined|flowmppi|mppi|safety|PLUGIN] [--goal X Y Z | --task I]
[--start X Y Z] [--model DIR] [--record DIR] [--viewer [--viewer-port N]] [--realtime] [--exit-on-done]
[--timeout S] [--domain-id N] [--namespace NAME] [--params-file FILE]... [-p NAME:=VALUE]...``: the whole graph.

Starts every node as its own process (``ros/launch.py``), waits until each reports ready on
/diagnostics, then flies the goal: ``--task I`` flies task I of the world's stored set (its start
and goal), ``--goal X Y Z`` (map frame, z up) flies from ``--start`` or the world's default start
(its task 0's start). With ``--exit-on-done`` it prints one JSON object when that flight ends
and exits 0 on success, 1 on failure (collision, timeout, no graph), 2 on bad input (a rejected
goal among them). Without it, it keeps running and the simulator flies every goal that arrives
on /goal_pose (``send_goal.py``, RViz), until Ctrl-C or SIGTERM, which stop every node (SIGINT,
SIGTERM, SIGKILL; the recorder last). ``--viewer`` also starts the live viewer, a Foxglove
WebSocket server (``ros/nodes/viewer.py``; port 8765 or ``--viewer-port N``), whose URL the log
and the JSON report give. Discovery stays on this host
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) unless the environment says otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import secrets
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from underground_ros.cli.common import (
    EXIT_BAD_INPUT,
    EXIT_FAILED,
    EXIT_OK,
    add_time_limit_argument,
    add_world_arguments,
    checked_namespace,
    emit,
)
from underground_ros.core.errors import InputError

__all__ = ["main", "graph_specs", "resolve_flight", "GraphMonitor", "graph_controllers", "parameter_override"]


def graph_controllers() -> tuple[str, ...]:
    """What ``--controller`` may name: the supervisor's policies, then the installed plugins."""
    from underground_ros.core.control.plugins import controller_plugins
    from underground_ros.core.control.supervisor import POLICIES

    return (*POLICIES, *controller_plugins())

_DISCOVERY_S = 2.0
"""How long bringup listens for another graph on its domain at least before its nodes start
their run [s] (``--discovery-wait``): they come up meanwhile, but publish nothing until then.
Another graph found later still ends the run (discovery can be slower on a loaded machine)."""
_POLL_S = 0.05
_VIEWER_PORT = 8765
"""The viewer's port without --viewer-port (``config/viewer.yaml``'s)."""


def resolve_flight(args: argparse.Namespace) -> tuple[list[float], list[float] | None, int | None]:
    """Start and goal [m; map frame] and the task index from ``--task`` / ``--start`` / ``--goal``.

    Raises:
        InputError: unknown world or task, non-finite coordinates, or no start for a world without tasks.
    """
    from underground_ros.core.evaluation.tasks import load_tasks
    from underground_ros.core.mapping.frames import core_to_map_points
    from underground_ros.core.mapping.world import check_world_spec

    check_world_spec(args.world)
    for name in ("start", "goal"):
        values = getattr(args, name)
        if values is not None and not all(math.isfinite(v) for v in values):
            raise InputError(f"--{name} must be three finite numbers")
    if args.task is not None:
        if args.goal is not None:
            raise InputError("give --task I or --goal X Y Z, not both")
        tasks = load_tasks(_world_key(args.world))
        if not 0 <= args.task < len(tasks):
            raise InputError(f"task {args.task} does not exist: {args.world} has tasks 0..{len(tasks) - 1}")
        task = tasks[args.task]
        return core_to_map_points(task.start).tolist(), core_to_map_points(task.goal).tolist(), args.task
    if args.start is not None:
        start = list(args.start)
    else:
        try:
            start = core_to_map_points(load_tasks(_world_key(args.world))[0].start).tolist()
        except InputError:
            raise InputError(f"{args.world} has no stored tasks: give --start X Y Z") from None
    return start, (list(args.goal) if args.goal is not None else None), None


def _world_key(world: str) -> str:
    return Path(world).stem if Path(world).suffix else world


def _check_models(controller: str, world: str, model_dir: Path | None) -> None:
    """Fail early, with one line, when a learned controller has no usable model."""
    if controller not in ("flowmppi", "combined"):
        return
    from underground_ros.core.learning.models import default_model_dir, load_models

    load_models(model_dir if model_dir is not None else default_model_dir(_world_key(world)))


REALTIME_TORCH_THREADS = 1
"""Torch threads of the sampling nodes in ``--realtime``: on a 2-core machine shared with five
other processes, two threads made the learned node's answers late (first answers up to 290 ms
against 86 ms with one; stale steps in README "Speed"), while lock-step runs keep torch's default."""


def graph_specs(args: argparse.Namespace, start: list[float], run_id: str = "") -> list:
    """The nodes of this run, in start order (the recorder first, so it misses nothing)."""
    from underground_ros.ros.launch import NodeSpec, Respawn, string_value

    world = str(args.world)
    realtime = "true" if args.realtime else "false"
    model = (("model_dir", string_value(str(args.model))),) if args.model is not None else ()
    start_text = "[" + ",".join(repr(float(v)) for v in start) + "]"
    world_params = [("world", string_value(world)), ("resolution", repr(float(args.resolution))),
                    ("up_axis", string_value(args.up_axis)), ("use_cache", "false" if args.no_cache else "true")]
    if args.free_point is not None:
        world_params.append(("free_point", string_value(" ".join(repr(float(v)) for v in args.free_point))))
    specs = []
    if args.record is not None:
        specs.append(NodeSpec("recorder", ("nodes.yaml", "recorder.yaml"),
                              (("path", string_value(str(args.record))), ("world", string_value(world)),
                               ("controller", string_value(args.controller)),
                               ("task", "" if args.task is None else string_value(str(args.task)))),
                              Respawn(enabled=False), stop_grace_s=15.0))
    if getattr(args, "viewer", False):
        port = (("port", str(args.viewer_port)),) if args.viewer_port is not None else ()
        specs.append(NodeSpec("viewer", ("nodes.yaml", "viewer.yaml"), port))
    specs += [
        NodeSpec("map_server", ("nodes.yaml", "map_server.yaml"), tuple(world_params)),
        NodeSpec("simulator", ("nodes.yaml", "quadrotor.yaml", "failsafe.yaml", "simulator.yaml"),
                 (("start", start_text), ("world", string_value(_world_key(world))), ("realtime", realtime),
                  ("rules.time_limit_s", repr(float(args.time_limit)))),
                 Respawn(enabled=False, required=True)),
        NodeSpec("planner", ("nodes.yaml", "quadrotor.yaml", "planner.yaml")),
        NodeSpec("tracker", ("nodes.yaml", "quadrotor.yaml", "tracker.yaml"), (("realtime", realtime),)),
    ]
    seed = ("seed", str(args.seed))
    # Realtime: one torch thread per sampling node (REALTIME_TORCH_THREADS); -p torch_threads:=N wins.
    threads = (("torch_threads", str(REALTIME_TORCH_THREADS)),) if args.realtime else ()
    if args.controller == "mppi":
        specs.append(NodeSpec("mppi", ("nodes.yaml", "quadrotor.yaml", "mppi.yaml"), (seed, *threads)))
    if args.controller in ("flowmppi", "combined"):
        specs.append(NodeSpec("flow_mppi", ("nodes.yaml", "quadrotor.yaml", "mppi.yaml", "flow_mppi.yaml"),
                              (seed, *threads, ("world", string_value(_world_key(world))), *model)))
    if args.controller not in ("mppi", "flowmppi", "combined", "safety"):  # a plugin's controller
        specs.append(NodeSpec("plugin_controller", ("nodes.yaml", "quadrotor.yaml", "plugin_controller.yaml"),
                              (seed, ("controller", string_value(args.controller)))))
    specs.append(NodeSpec("supervisor", ("nodes.yaml", "quadrotor.yaml", "failsafe.yaml", "supervisor.yaml"),
                          (("policy", string_value(args.controller)), ("world", string_value(_world_key(world))), *model, ("realtime", realtime))))
    # The user's own files and -p values come last, so they win over config/ and bringup's own.
    extra_files = tuple(str(Path(path).resolve()) for path in args.params_file)
    extra_values = tuple(parameter_override(text) for text in args.param)
    if extra_files or extra_values:
        specs = [dataclasses.replace(spec, params_files=(*spec.params_files, *extra_files),
                                     parameters=(*spec.parameters, *extra_values)) for spec in specs]
    if getattr(args, "namespace", None):
        specs = [dataclasses.replace(spec, namespace=args.namespace) for spec in specs]
    if run_id:  # every node of this graph takes rotor commands only with this token
        specs = [dataclasses.replace(spec, parameters=(*spec.parameters, ("run_id", string_value(run_id))))
                 for spec in specs]
    return specs


def _check_params_file(path: Path) -> None:
    """A readable ROS 2 params file (``/**: ros__parameters: ...`` or per-node sections).

    Raises:
        InputError: missing, not YAML, or not a mapping of node names to ``ros__parameters``.
    """
    import yaml

    try:
        document = yaml.safe_load(path.read_text())
    except OSError:
        raise InputError(f"--params-file {path}: not found or unreadable") from None
    except yaml.YAMLError as error:
        raise InputError(f"--params-file {path} is not valid YAML: {str(error).splitlines()[0]}") from None
    if not isinstance(document, dict) or not all(isinstance(v, dict) and "ros__parameters" in v
                                                 for v in document.values()):
        raise InputError(f"--params-file {path}: expected NODE: {{ros__parameters: {{...}}}} sections")


def parameter_override(text: str) -> tuple[str, str]:
    """``NAME:=VALUE`` (as ``ros2 run ... -p``) as a (name, value) pair.

    Raises:
        InputError: not of that form.
    """
    name, separator, value = text.partition(":=")
    if not separator or not name or not value:
        raise InputError(f"-p takes NAME:=VALUE (as ros2 run does), got {text!r}")
    return name, value


class GraphMonitor:
    """Bringup's own node: readiness from /diagnostics, the flight from /task/status and /supervisor/mode.

    Args:
        names: the node names to wait for.
        learned_name: what the supervisor's ``learned`` mode is called in the figures (mppi, flowmppi).
        namespace: the graph's namespace (``""``: none).
        run_id: the graph's run token: readiness comes only from nodes that carry it in their
            /diagnostics, and :meth:`start_run` gives it to them on /_run/start (``""``: nodes
            started without one, which neither wait nor carry it).
        context: the rclpy context of its node (default: the global one).
    """

    def __init__(self, names: Sequence[str], learned_name: str, namespace: str = "", run_id: str = "",
                 context: Any = None):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import String
        from underground_ros_interfaces.msg import FlightStatus

        from underground_ros.ros import topics

        self.node = Node("bringup", namespace="/" + namespace, context=context)
        self.namespace = self.node.get_namespace()
        self.names = set(names)
        self.run_id = run_id
        self.run_started = False
        """The run token has gone out on /_run/start."""
        self.learned_name = learned_name
        self.ready: set[str] = set()
        self.recorder_failure: str | None = None
        """The recorder's ERROR message (a full disk) once it stopped recording."""
        self.statuses: list[Any] = []
        self.modes: list[str] = []
        self.counting = False
        deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        relative = topics.relative  # names in the graph's namespace
        self.node.create_subscription(DiagnosticArray, relative(topics.DIAGNOSTICS), self._on_diagnostics, deep)
        self.node.create_subscription(FlightStatus, relative(topics.TASK_STATUS), self._on_status,
                                      topics.subscriber_qos(topics.TASK_STATUS))
        self.node.create_subscription(String, relative(topics.SUPERVISOR_MODE), self._on_mode, deep)
        self.clock_ns = -1
        """The latest /clock [ns, sim]: the simulator publishes a flight's final state after its status."""
        self.node.create_subscription(Clock, relative(topics.CLOCK), self._on_clock, topics.subscriber_qos(topics.CLOCK))
        self.goal_publisher = self.node.create_publisher(PoseStamped, relative(topics.GOAL_POSE),
                                                         topics.publisher_qos(topics.GOAL_POSE))
        self.start_publisher = self.node.create_publisher(String, relative(topics.RUN_START),
                                                          topics.publisher_qos(topics.RUN_START))

    def _on_diagnostics(self, msg) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus

        for status in msg.status:
            if self.run_id and not any(v.key == "run_id" and v.value == self.run_id for v in status.values):
                continue  # another run's node of the same name
            if status.name in self.names and status.level == DiagnosticStatus.OK:
                self.ready.add(status.name)
            if status.name == "recorder" and status.level == DiagnosticStatus.ERROR:
                self.recorder_failure = status.message

    def _on_status(self, msg) -> None:
        self.statuses.append(msg)

    def _on_clock(self, msg) -> None:
        from underground_ros.ros.conversions import stamp_ns

        self.clock_ns = stamp_ns(msg.clock)

    def _on_mode(self, msg) -> None:
        if self.counting:
            self.modes.append(msg.data)

    def _names_here(self) -> list[str]:
        """The names of the nodes discovery shows in this graph's namespace (ours among them)."""
        return [name for name, namespace in self.node.get_node_names_and_namespaces() if namespace == self.namespace]

    def named_twice(self) -> list[str]:
        """Graph node names (ours, and "bringup") that discovery now shows more than once in this
        namespace: a second graph."""
        names = self._names_here()
        return sorted(name for name in self.names | {"bringup"} if names.count(name) > 1)

    def run_up(self) -> bool:
        """Discovery shows each of this graph's nodes (and bringup) exactly once in this namespace,
        and each as a member of this run (``topics.run_members``): what it sees is not another
        graph's node of the same name before its own has come up."""
        from underground_ros.ros import topics

        names = self._names_here()
        members = {info.node_name for info in self.node.get_publishers_info_by_topic(
            topics.relative(topics.run_members(self.run_id))) if info.node_namespace == self.namespace}
        return names.count("bringup") == 1 and all(names.count(name) == 1 and name in members for name in self.names)

    def start_run(self) -> None:
        """Give the run token to the graph's waiting nodes (latched: a respawned node takes it too)."""
        from std_msgs.msg import String

        self.start_publisher.publish(String(data=self.run_id))
        self.run_started = True

    def spin(self, seconds: float) -> None:
        import rclpy

        rclpy.spin_once(self.node, timeout_sec=seconds)

    def send_goal(self, goal_map: Sequence[float]) -> int:
        """Publish a goal [m; map frame]; returns its stamp [ns], which /task/status echoes."""
        from geometry_msgs.msg import PoseStamped

        from underground_ros.ros.conversions import ns_to_stamp

        stamp_ns = time.time_ns()
        msg = PoseStamped()
        msg.header.frame_id = "map"
        msg.header.stamp = ns_to_stamp(stamp_ns)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in goal_map)
        msg.pose.orientation.w = 1.0
        self.modes.clear()
        self.counting = True
        self.goal_message = msg
        self.goal_publisher.publish(msg)
        return stamp_ns

    def resend_goal(self) -> None:
        """Publish the goal again (a just-matched simulator may miss the first copy; it ignores repeats)."""
        self.goal_publisher.publish(self.goal_message)

    def mode_figures(self, steps: int) -> dict[str, Any]:
        """Mode fractions (controller names) and switches over the flight's steps."""
        from underground_ros.core.evaluation.episode import supervised_mode_figures

        return supervised_mode_figures(self.modes[:steps] if steps else self.modes, self.learned_name)




class _Stop:
    """SIGINT / SIGTERM set a flag; the main loop stops the graph."""

    def __init__(self) -> None:
        self.signum: int | None = None
        for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(signum, self._handle)

    def _handle(self, signum, frame) -> None:  # noqa: ARG002
        self.signum = signum

    def __bool__(self) -> bool:
        return self.signum is not None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the graph; with --exit-on-done, fly one goal and report it."""
    parser = argparse.ArgumentParser(prog="bringup.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_world_arguments(parser)
    parser.add_argument("--controller", choices=graph_controllers(), default="combined")
    parser.add_argument("--task", type=int, help="fly task I of the world's stored set")
    parser.add_argument("--goal", type=float, nargs=3, metavar=("X", "Y", "Z"), help="goal [m; map frame, z up]")
    parser.add_argument("--start", type=float, nargs=3, metavar=("X", "Y", "Z"),
                        help="start [m; map frame] (default: the world's default start, its task 0's)")
    parser.add_argument("--model", type=Path, help="trained model directory (default: the world's shipped model)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sampling controllers")
    parser.add_argument("--record", type=Path, metavar="DIR", help="record every topic into this new bag folder")
    parser.add_argument("--viewer", action="store_true",
                        help="also start the live viewer: a Foxglove WebSocket server (ws://127.0.0.1:8765)")
    parser.add_argument("--viewer-port", type=int, metavar="N", help="the viewer's port (implies --viewer)")
    parser.add_argument("--realtime", action="store_true", help="step on the wall clock instead of lock-step")
    parser.add_argument("--exit-on-done", action="store_true", help="print one JSON object when the flight ends and exit")
    add_time_limit_argument(parser)
    parser.add_argument("--timeout", type=float, help="give up after this many wall seconds (exit 1)")
    parser.add_argument("--startup-timeout", type=float, default=300.0, help="wall seconds for the graph to come up")
    parser.add_argument("--domain-id", type=int, help="ROS_DOMAIN_ID of the graph (0-101)")
    parser.add_argument("--discovery-wait", type=float, default=_DISCOVERY_S, metavar="S",
                        help="seconds to listen for another graph on the domain, at least, before this one's "
                             "nodes start their run (they come up meanwhile, but publish nothing)")
    parser.add_argument("--namespace", metavar="NAME",
                        help="put every node and topic in /NAME (/NAME/quadrotor/odom, /NAME/clock, ...), "
                             "so several vehicles fly on one domain")
    parser.add_argument("--json", action="store_true", help="accepted for symmetry: the report is always JSON")
    parser.add_argument("--params-file", action="append", default=[], metavar="FILE",
                        help="a ROS 2 params file given to every node after config/'s (its values win over "
                             "config/'s; bringup's own options, passed as -p, win over it); repeatable")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                        help="a parameter for every node that has it (supervisor.threshold:=4.0), after every file; "
                             "repeatable")
    args = parser.parse_args(argv)
    if args.domain_id is not None and not 0 <= args.domain_id <= 101:
        raise InputError(f"--domain-id must be in 0..101, got {args.domain_id}")
    args.namespace = checked_namespace(args.namespace)
    if args.exit_on_done and args.goal is None and args.task is None:
        raise InputError("--exit-on-done needs a flight: give --goal X Y Z or --task I")
    if not (math.isfinite(args.time_limit) and args.time_limit > 0):
        raise InputError(f"--time-limit must be positive, got {args.time_limit}")
    if args.record is not None and args.record.exists():
        raise InputError(f"--record {args.record} exists already: give a new folder")
    if args.viewer_port is not None:
        if not 1 <= args.viewer_port <= 65535:
            raise InputError(f"--viewer-port must be in 1..65535, got {args.viewer_port}")
        args.viewer = True
    if not (math.isfinite(args.discovery_wait) and args.discovery_wait >= 0.0):
        raise InputError(f"--discovery-wait must be a finite number of seconds >= 0, got {args.discovery_wait}")
    for path in args.params_file:
        _check_params_file(Path(path))
    for text in args.param:
        parameter_override(text)
    start, goal, task = resolve_flight(args)
    _check_models(args.controller, args.world, args.model)
    return _run(args, start, goal, task)


def _run(args: argparse.Namespace, start: list[float], goal: list[float] | None, task: int | None) -> int:

    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from underground_ros.ros.launch import ProcessGroup, graph_environment, node_memory_mb

    launched = time.monotonic()
    run_id = secrets.token_hex(8)
    specs = graph_specs(args, start, run_id)
    env = graph_environment(args.domain_id)
    for key in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        if key in env:
            os.environ[key] = env[key]
    stop = _Stop()
    group = ProcessGroup(specs, env)
    from underground_ros.core.control.supervisor import learned_mode_name

    # Mode fractions read like fly.py's: its combined controller says learned / safety / hover.
    learned_name = learned_mode_name(args.controller)
    report: dict[str, Any] = {"world": str(args.world), "controller": args.controller, "task": task,
                              "namespace": "/" + args.namespace,
                              "start": start, "goal": goal}
    if args.viewer:
        from underground_ros.ros.nodes.viewer import viewer_url

        report["viewer"] = viewer_url("127.0.0.1", args.viewer_port or _VIEWER_PORT)
    code = EXIT_OK
    rclpy.init(args=[], signal_handler_options=SignalHandlerOptions.NO)
    monitor = None
    try:
        monitor = GraphMonitor([spec.name for spec in specs], learned_name, args.namespace, run_id)
        group.start()  # the nodes prepare, but wait for the run's start (_wait_until_up) to do anything
        code, message = _wait_until_up(monitor, group, stop, args, launched)
        report["startup_s"] = round(time.monotonic() - launched, 2)
        if code == EXIT_OK and args.viewer:
            print(f"[launch] viewer: open {report['viewer']} in Foxglove (Open connection, Foxglove WebSocket)",
                  file=sys.stderr)
        if code != EXIT_OK:
            report["error"] = message
            print(f"error: {message}", file=sys.stderr)
        elif goal is not None:
            print(f"[launch] graph up after {report['startup_s']} s; flying to {goal} (map)", file=sys.stderr)
            code = _fly(monitor, group, stop, goal, args, report, launched, node_memory_mb)
        if code == EXIT_OK and not args.exit_on_done and not stop:
            print("[launch] running: send goals with send_goal.py X Y Z; Ctrl-C stops", file=sys.stderr)
            code = _keep_running(monitor, group, stop)
    finally:
        recorder = next((node for node in group.nodes if node.name == "recorder"), None)
        if recorder is not None and recorder.process is not None and monitor is not None \
                and recorder.poll() in ("exited", "failed"):
            monitor.recorder_failure = (f"the recorder died mid-run (exit code {recorder.exit_code}): "
                                        f"scripts/recover_bag.py (underground_ros_recover_bag) makes the bag readable")
        # The simulator first (nothing moves any more), then the rest, the recorder last (it drains).
        others = [spec.name for spec in specs if spec.name not in ("simulator", "recorder")]
        group.stop([["simulator"], others, ["recorder"]])
        if monitor is not None:
            monitor.node.destroy_node()
        rclpy.try_shutdown()
    if args.record is not None:
        report["bag"] = str(args.record)
        lost = _bag_losses(args.record)
        if lost is not None:
            report["bag_lost_messages"] = lost
            if lost:
                print(f"warning: the recorder never received {sum(lost.values())} message(s): "
                      f"{', '.join(f'{topic} {count}' for topic, count in lost.items())}", file=sys.stderr)
        if monitor is not None and monitor.recorder_failure is not None:
            report["bag_error"] = monitor.recorder_failure  # the bag holds what was flushed before it
            print(f"error: {monitor.recorder_failure} ({args.record})", file=sys.stderr)
            code = code or EXIT_FAILED
    if args.exit_on_done:
        emit(report, True)
    return code


def _bag_losses(path: Path) -> dict[str, int] | None:
    """The recorder's count of messages it never received (topic -> count), or None when the bag
    has no readable metadata (a recorder that died: ``bag_error`` says so)."""
    import yaml

    from underground_ros.ros.bag import bag_lost_messages

    try:
        return bag_lost_messages(path)
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return None


def _wait_until_up(monitor, group, stop, args: argparse.Namespace, launched: float) -> tuple[int, str]:
    """Start the run once discovery has had ``--discovery-wait`` seconds and shows each of our
    nodes once, as ours; refuse when a node name shows twice (another graph); then wait until every
    node reports itself ready. An exit code and an error message ("" when up)."""
    deadline = launched + args.startup_timeout
    timeout = args.timeout
    while True:
        if stop:
            return EXIT_FAILED, "interrupted before the graph came up"
        failure = group.poll(any_exit=True)
        if failure is not None:
            state, node = failure
            if state == "failed":
                return EXIT_BAD_INPUT, f"{node.name}: {node.last_error or 'bad configuration'}"
            return EXIT_FAILED, f"{node.name} exited with code {node.exit_code}"
        twice = monitor.named_twice()
        if twice:  # another graph: ours have published nothing yet (or, found after the start, will stop)
            return EXIT_BAD_INPUT, (f"another graph runs on ROS domain {os.environ.get('ROS_DOMAIN_ID', '0')} "
                                    f"(nodes {', '.join(twice)} twice): give this one its own --domain-id or --namespace")
        if not monitor.run_started and time.monotonic() - launched >= args.discovery_wait and monitor.run_up():
            monitor.start_run()
        if monitor.ready >= monitor.names:
            time.sleep(0.5)  # let the last subscriptions match before the first odometry
            return EXIT_OK, ""
        now = time.monotonic()
        if now > deadline or (timeout is not None and now - launched > timeout):
            missing = ", ".join(sorted(monitor.names - monitor.ready))
            return EXIT_FAILED, f"the graph did not come up: waiting for {missing}"
        monitor.spin(_POLL_S)


def _fly(monitor, group, stop, goal, args, report: dict[str, Any], launched: float, memory) -> int:
    from underground_ros.core.evaluation.episode import Outcome
    from underground_ros.ros.conversions import flight_status_values
    from underground_ros.ros.discovery import wait_for_subscribers

    # Every node is up, but the recorder's /goal_pose subscription may not be matched yet (the
    # middleware announces a process's readers apart from its writers): let it, so the bag has
    # the goal. Should it not settle, the goal goes out anyway (and is re-sent below).
    wait_for_subscribers(monitor.node, monitor.goal_publisher, "simulator", 10.0)
    goal_stamp = monitor.send_goal(goal)
    sent_at = time.monotonic()
    flight_started: float | None = None
    answered = False
    while True:
        monitor.spin(_POLL_S)
        if not answered and time.monotonic() - sent_at > 2.0:
            monitor.resend_goal()
            sent_at = time.monotonic()
        if stop:
            report.update(success=False, outcome="interrupted")
            return EXIT_FAILED
        failure = group.poll()
        if failure is not None:
            report.update(success=False, outcome="node_failed", error=f"{failure[1].name} exited")
            return EXIT_FAILED
        if args.timeout is not None and time.monotonic() - launched > args.timeout:
            report.update(success=False, outcome="wall_timeout", error=f"no outcome after {args.timeout} s")
            return EXIT_FAILED
        while monitor.statuses:
            status = monitor.statuses.pop(0)
            values = flight_status_values(status)
            if status.state == "rejected" and values["goal_stamp_ns"] == goal_stamp:
                report.update(success=False, outcome="rejected", error=values.get("reason"))
                print(f"error: goal rejected: {values.get('reason')}", file=sys.stderr)
                return EXIT_BAD_INPUT
            if values.get("goal_stamp_ns") != goal_stamp:
                continue
            answered = True
            if status.state == Outcome.FLYING and flight_started is None:
                flight_started = time.monotonic()
            if Outcome.ends_flight(status.state):
                return _finish(monitor, group, status, values, report, flight_started, memory, args)


def _finish(monitor, group, status, values, report, flight_started, memory, args) -> int:
    from underground_ros.ros.conversions import seconds_to_ns

    wall = time.monotonic() - (flight_started or time.monotonic())
    report["memory"] = memory(group.pids())
    deadline = time.monotonic() + 0.5
    while len(monitor.modes) < int(values.get("steps") or 0) and time.monotonic() < deadline:
        monitor.spin(_POLL_S)  # the last modes may still be on their way
    # The simulator publishes the final state once every reader has the status: stopping the
    # graph before it is out would leave the flight's last odometry out of the bag.
    final_ns = seconds_to_ns(float(values.get("t_s") or 0.0))
    deadline = time.monotonic() + 3.0
    while monitor.clock_ns < final_ns and time.monotonic() < deadline:
        monitor.spin(_POLL_S)
    monitor.counting = False
    sim_s = float(values.get("duration_s") or 0.0)
    report.update({
        "success": bool(values.get("success")),
        "collision": bool(values.get("collision")),
        "outcome": status.state,
        "t_done_s": values.get("t_done_s"),
        "mean_speed": values.get("mean_speed"),
        "path_length_m": values.get("path_length_m"),
        "mean_thrust_n": values.get("mean_thrust_n"),
        "steps": values.get("steps"),
        "stale_steps": values.get("stale_steps"),
        "foreign_commands": values.get("foreign_commands"),
        **monitor.mode_figures(int(values.get("steps") or 0)),
        "wall_s": round(wall, 3),
        "real_time_factor": round(sim_s / wall, 3) if wall > 0 else None,
        "mode": "realtime" if args.realtime else "lock-step",
    })
    print(f"[launch] flight {status.state}: {json.dumps({k: report[k] for k in ('t_done_s', 'wall_s', 'real_time_factor', 'stale_steps')})}",
          file=sys.stderr)
    return EXIT_OK if report["success"] else EXIT_FAILED


def _keep_running(monitor, group, stop) -> int:
    from underground_ros.ros.conversions import flight_status_values

    while not stop:
        monitor.spin(0.2)
        failure = group.poll()
        if failure is not None:
            print(f"error: {failure[1].name} stopped for good", file=sys.stderr)
            return EXIT_FAILED
        while monitor.statuses:
            status = monitor.statuses.pop(0)
            values = flight_status_values(status)
            print(f"[launch] task {status.state}: "
                  f"{json.dumps({k: v for k, v in values.items() if k != 'goal_stamp_ns'})}",
                  file=sys.stderr)
        monitor.modes.clear()
    return EXIT_OK


def run() -> None:
    """``scripts/bringup.py``, ``python -m underground_ros.cli.bringup`` and the installed
    ``underground_ros_bringup``: :func:`main` under the command-line contract (exit codes, one-line errors)."""
    from underground_ros.cli.common import run_main

    run_main(main)


if __name__ == "__main__":
    run()
