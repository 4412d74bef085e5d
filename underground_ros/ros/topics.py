"""Topic names of the node graph and the QoS each side uses (docs/NODES.md has the table).

The shared topics (``ros/qos.py``) plus the graph's internal ones:

* ``/task/goal``: the goal the simulator accepted (latched); rejected goals never reach a controller.
* ``/controller/<name>/request``: the supervisor asks one controller for the command of one step
  by sending it the odometry to answer; ``/controller/safety/replan`` asks the safety controller
  to re-plan from that state first (the handover).
* ``/planner/request``: the tracker asks the planner for a plan (two-point trajectory: the state
  to plan from and the goal).
* ``/controller/<name>/rollouts``: a few of a sampling controller's sampled rollouts (for viewers),
  published only while something other than the recorder listens.
* ``/_run/start`` (hidden, latched ``std_msgs/String``): bringup's run token, once discovery shows
  each of its nodes once, and each as its own; a node started with a ``run_id`` waits for it
  before it does anything. ``/_run/members_<run_id>``: where each node of the run shows itself
  (a publisher that never publishes).

Namespaces: the names here are absolute, as they read in a graph without a namespace and in
every bag. Nodes hand them to rclpy through :func:`relative` (``GraphNode`` does it for its
publishers and subscriptions, ``/clock`` included), so a graph started with
``bringup.py --namespace NAME`` (every node in ``/NAME``) has ``/NAME/quadrotor/odom``,
``/NAME/clock``, ``/NAME/tf`` and ``/NAME/fly_to_goal``, and two vehicles on one machine do
not cross.

Publishers of the volatile streams keep a deeper history than the table's depth 1 (depth is not
part of QoS matching): a reliable writer with depth 1 discards a sample that a slow reader (the
recorder) has not acknowledged yet, and the recorder must see every message.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, QoSProfile

from underground_ros.ros.qos import LATCHED_QOS, STATUS_WRITER_QOS, STREAM_QOS, TOPIC_QOS

__all__ = [
    "CLOCK", "ODOM", "CMD", "GOAL_POSE", "TASK_GOAL", "TASK_STATUS", "MAP_SDF", "MAP_CLOUD",
    "PLANNER_REQUEST", "PLANNER_TRAJECTORY", "PLANNER_PATH", "PLANNER_CORRIDOR", "OOD_SCORE",
    "SUPERVISOR_MODE", "DIAGNOSTICS", "RUN_START", "run_members", "TF", "TF_STATIC", "FLY_TO_GOAL", "FLY_TO_GOAL_STATUS", "controller_cmd", "controller_request", "controller_rollouts", "SAFETY_REPLAN",
    "LEARNED_CONTROLLERS", "learned_namespace", "relative", "in_namespace", "GRAPH_QOS", "publisher_qos", "subscriber_qos", "RECORDER_DEPTH",
]

CLOCK = "/clock"
ODOM = "/quadrotor/odom"
CMD = "/quadrotor/cmd"
GOAL_POSE = "/goal_pose"
TASK_GOAL = "/task/goal"
TASK_STATUS = "/task/status"
MAP_SDF = "/map/sdf"
MAP_CLOUD = "/map/cloud"
PLANNER_REQUEST = "/planner/request"
PLANNER_TRAJECTORY = "/planner/trajectory"
PLANNER_PATH = "/planner/path"
PLANNER_CORRIDOR = "/planner/corridor"
OOD_SCORE = "/ood/score"
SUPERVISOR_MODE = "/supervisor/mode"
DIAGNOSTICS = "/diagnostics"
TF = "/tf"
TF_STATIC = "/tf_static"
FLY_TO_GOAL = "/fly_to_goal"
"""The simulator's fly-to-goal action (``underground_ros_interfaces/action/FlyToGoal``)."""
FLY_TO_GOAL_STATUS = f"{FLY_TO_GOAL}/_action/status"
"""The action's status topic (its goal, result and cancel travel as services, which bags do not hold; its
feedback topic is left out of bags: see the recorder)."""
SAFETY_REPLAN = "/controller/safety/replan"
RUN_START = "/_run/start"
"""Bringup's run token (``std_msgs/String``, latched): the go of every node started with that
``run_id`` (hidden from ``ros2 topic list``, not recorded)."""


def run_members(run_id: str) -> str:
    """``/_run/members_<run_id>``: every node of the run holds a publisher here that never
    publishes (``std_msgs/Empty``), so discovery tells bringup which node of a name is its own."""
    return f"/_run/members_{run_id}"

LEARNED_CONTROLLERS = {"combined": "learned", "flowmppi": "learned", "mppi": "mppi"}
"""Controller policy -> the topic namespace of its learned controller (``/controller/<ns>/...``);
a plugin controller's namespace is its name (:func:`learned_namespace`)."""


def learned_namespace(policy: str) -> str:
    """The topic namespace of ``policy``'s learned controller (``learned``, ``mppi``, a plugin's name)."""
    return LEARNED_CONTROLLERS.get(policy, policy)


def relative(name: str) -> str:
    """``name`` without its leading slash: resolved in the node's namespace (``/`` when there is none)."""
    return name[1:] if name.startswith("/") else name


def in_namespace(full_name: str, namespace: str) -> str | None:
    """The graph name (as in bags: ``/quadrotor/odom``) of a fully qualified topic name of the
    graph in ``namespace`` (``/`` or ``/NAME``), or None when the topic is outside it."""
    if namespace in ("", "/"):
        return full_name
    prefix = namespace.rstrip("/") + "/"
    return "/" + full_name[len(prefix):] if full_name.startswith(prefix) else None


_PUBLISHER_DEPTH = 100
RECORDER_DEPTH = 1000
"""History depth of the recorder's subscriptions: it must not lose a message while it writes."""


def controller_cmd(namespace: str) -> str:
    """``/controller/<namespace>/cmd`` (namespace: safety, learned, mppi)."""
    return f"/controller/{namespace}/cmd"


def controller_request(namespace: str) -> str:
    """``/controller/<namespace>/request`` (the odometry whose command the supervisor wants)."""
    return f"/controller/{namespace}/request"


def controller_rollouts(namespace: str) -> str:
    """``/controller/<namespace>/rollouts`` (visualization_msgs/MarkerArray: sampled rollouts, map frame)."""
    return f"/controller/{namespace}/rollouts"


GRAPH_QOS: dict[str, QoSProfile] = {
    **TOPIC_QOS,
    TASK_GOAL: LATCHED_QOS,
    PLANNER_REQUEST: LATCHED_QOS,  # a restarted planner still answers the pending request
    SAFETY_REPLAN: STREAM_QOS,
    RUN_START: LATCHED_QOS,
    FLY_TO_GOAL_STATUS: LATCHED_QOS,  # rclpy's action status profile: reliable, transient local, depth 1
    **{controller_request(ns): STREAM_QOS for ns in ("safety", "learned", "mppi")},
    **{controller_rollouts(ns): STREAM_QOS for ns in ("learned", "mppi")},
}
"""Profile of every topic of the graph (subscriber side)."""


def _profile(topic: str) -> QoSProfile:
    """``topic``'s profile; a plugin controller's ``/controller/<name>/...`` has the built-in ones'."""
    if topic not in GRAPH_QOS and topic.startswith("/controller/"):
        kind = topic.rsplit("/", 1)[-1]
        return GRAPH_QOS[controller_cmd("mppi") if kind == "cmd" else controller_request("mppi")]
    return GRAPH_QOS[topic]


def subscriber_qos(topic: str) -> QoSProfile:
    """The profile a node subscribes ``topic`` with."""
    return _profile(topic)


def publisher_qos(topic: str) -> QoSProfile:
    """The profile a node publishes ``topic`` with: the topic's, with a deeper history when volatile
    (/task/status: :data:`~underground_ros.ros.qos.STATUS_WRITER_QOS`)."""
    if topic == TASK_STATUS:
        return STATUS_WRITER_QOS
    profile = _profile(topic)
    if profile.durability == DurabilityPolicy.TRANSIENT_LOCAL or profile.depth >= _PUBLISHER_DEPTH:
        return profile
    return QoSProfile(reliability=profile.reliability, durability=profile.durability,
                      history=profile.history, depth=_PUBLISHER_DEPTH)

