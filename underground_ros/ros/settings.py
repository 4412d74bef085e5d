"""The nodes' own settings: one frozen dataclass per node, declared as bare ROS parameters.

The core components' settings (``QuadrotorParams``, ``ScpParams``, ``MppiParams``, ...) are
sections of the ``config/*.yaml`` files (``quadrotor.mass``); what only a node needs (its
timers, its world, the run's seed) sits at the top level of the node's file (``resend_after_s``)
and is one of the dataclasses below, declared with ``declare_dataclass(node, "", cls)``. Each
field's default is the value in its YAML file (a unit test holds every file to its classes, key
by key), and its attribute docstring is the parameter's description.

Plain dataclasses, no ROS: the configuration tests read them without rclpy.
"""

from __future__ import annotations

import dataclasses
import math

from underground_ros.core.errors import InputError
from underground_ros.core.params import DEFAULT_RESOLUTION_M, check_numbers

__all__ = [
    "EXECUTORS",
    "NodeSettings",
    "MapServerSettings",
    "SimulatorSettings",
    "PlannerSettings",
    "TrackerSettings",
    "SamplingControllerSettings",
    "FlowMppiNodeSettings",
    "SupervisorNodeSettings",
    "RecorderSettings",
    "PluginControllerSettings",
    "ViewerSettings",
]


EXECUTORS = ("events", "single_threaded")
"""The executors a node can spin (``NodeSettings.executor``)."""


@dataclasses.dataclass(frozen=True)
class NodeSettings:
    """What every node of the graph has (``config/nodes.yaml``)."""

    diagnostics_period_s: float = 1.0
    """Period of the /diagnostics report [s, wall clock]."""
    run_id: str = ""
    """This graph's run token: rotor commands are taken only with header.frame_id equal to it
    ('' = any). bringup sets a fresh one per run."""
    executor: str = "events"
    """How the node takes its messages: 'events' (rclpy's C++ EventsExecutor: a lock-step step of
    the safety graph took 0.60-0.80x the wall time in five of six runs of ``bench_speed.py
    --graph-executors``, 1.15x in one) or
    'single_threaded' (rclpy's Python SingleThreadedExecutor; the recorder always uses this one,
    as its raw subscriptions need it)."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("diagnostics_period_s",))
        if self.executor not in EXECUTORS:
            raise InputError(f"executor must be one of {', '.join(EXECUTORS)}, not {self.executor!r}")


@dataclasses.dataclass(frozen=True)
class MapServerSettings:
    """Which world the map server loads (``config/map_server.yaml``)."""

    world: str = "chamber"
    """World: block, pillars, tunnels, chamber, or a mesh/point-cloud path."""
    resolution: float = DEFAULT_RESOLUTION_M
    """Voxel edge [m]."""
    free_point: str = ""
    """For scans: 'X Y Z', a point in free space in the file's own frame; '' = automatic."""
    up_axis: str = "z"
    """For scans: the file's up axis (z, or y for Blender/OBJ exports)."""
    use_cache: bool = True
    """Read and write the on-disk map cache."""
    cloud_stride: int = 1
    """Publish every n-th surface point on /map/cloud (1 = all)."""
    cloud_topic: str = ""
    """Build the map from the first PointCloud2 on this topic (a scan, in the map frame, of the
    cave's surface) instead of loading ``world``; '' = load ``world``."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("resolution", "cloud_stride"))


@dataclasses.dataclass(frozen=True)
class SimulatorSettings:
    """How the simulator steps (``config/simulator.yaml``; the task rules are its ``rules`` section)."""

    start: tuple[float, ...] = (math.nan, math.nan, math.nan)
    """Start position [m; map frame, z up]; NaN = the world's default start (its task 0)."""
    world: str = ""
    """World name, for the default start."""
    realtime: bool = False
    """Step on the wall clock with the latest command instead of lock-step."""
    resend_after_s: float = 2.0
    """Lock-step: re-publish the step's odometry when no command came for this long [s, wall]."""
    command_timeout_s: float = 0.5
    """Realtime: hover when the latest command is older than this [s, sim]."""
    realtime_start_delay_s: float = 0.5
    """Realtime: a flight whose goal comes while the vehicle waits starts this long after the goal
    is accepted [s, sim], the vehicle waiting on as between flights, so that the controllers have
    the flight's first command ready for its first step (a goal that replaces a flight in the air
    starts at once: a flying vehicle cannot wait)."""
    feedback_period_s: float = 0.25
    """Sim time between two feedback messages of the fly-to-goal action [s, sim]."""
    ground_goals_keep_altitude: bool = False
    """A /goal_pose goal at z = 0 exactly (RViz's 2D Goal Pose tool) is flown at the vehicle's
    current altitude instead (the action's goals are flown as given)."""

    def __post_init__(self) -> None:
        if len(self.start) != 3:
            raise InputError(f"SimulatorSettings.start needs three numbers, got {len(self.start)}")
        check_numbers(self, positive=("resend_after_s", "command_timeout_s", "feedback_period_s"),
                      non_negative=("realtime_start_delay_s",))


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
    """What the planner node shows (``config/planner.yaml``; SCP is its ``scp`` section)."""

    path_stride: int = 4
    """Publish every n-th plan step on /planner/path."""
    niceness: int = 10
    """The planner process's nice value (0-19; it is only ever raised): a solve takes a second or
    more of one core, and on a small computer it must not take the CPU from the 40 Hz control loop."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("path_stride",), non_negative=("niceness",))
        if self.niceness > 19:
            raise InputError(f"planner parameter niceness must be in 0..19, got {self.niceness}")


@dataclasses.dataclass(frozen=True)
class TrackerSettings:
    """How the tracker uses the planner's plans (``config/tracker.yaml``)."""

    realtime: bool = False
    """The simulator steps on the wall clock: fly the latest plan from where the vehicle is."""
    resend_after_s: float = 2.0
    """Realtime: send a plan request again when it has had no answer this long [s, wall] (in
    lock-step the supervisor's repeated request does it)."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("resend_after_s",))


@dataclasses.dataclass(frozen=True)
class SamplingControllerSettings:
    """The MPPI and FlowMPPI nodes' run settings (``config/mppi.yaml``, which both nodes read)."""

    seed: int = 0
    """Seed of the controller's sampling generator (as fly.py --seed)."""
    torch_threads: int = 0
    """Torch intra-op threads (0 = torch's default, as fly.py)."""

    def __post_init__(self) -> None:
        check_numbers(self, non_negative=("torch_threads",))


@dataclasses.dataclass(frozen=True)
class FlowMppiNodeSettings:
    """Which trained model the FlowMPPI node loads (``config/flow_mppi.yaml``)."""

    world: str = ""
    """World name: picks the shipped model when model_dir is empty."""
    model_dir: str = ""
    """Trained model directory ('' = the world's shipped model)."""


@dataclasses.dataclass(frozen=True)
class SupervisorNodeSettings:
    """Who flies, and how the supervisor waits for answers (``config/supervisor.yaml``).

    The supervisor is the one layer that retries a controller: it re-asks after
    ``resend_after_s`` (a controller answers a repeated request with the same command, and the
    tracker re-sends its plan request), drops a controller after ``answer_timeout_s`` or
    ``heartbeat_timeout_s``, and tries a dropped one again after ``retry_after_s``. In realtime
    a controller dropped for stale commands waits twice as long after each such drop in a row, up
    to ``retry_after_max_s``, and is tried beside the one that flies until it answers in time.
    """

    policy: str = "combined"
    """Who may fly: combined, flowmppi, mppi, safety, or a controller plugin's name."""
    world: str = ""
    """World name: picks the OOD monitor's shipped model when model_dir is empty."""
    model_dir: str = ""
    """Trained model directory ('' = the world's shipped model)."""
    score_all_modes: bool = False
    """Publish the OOD score in every policy when a model is available, in lock-step (the combined
    policy always scores; in realtime a policy that does not switch on the score never spends the
    period on it). Off by default: the score is on each step's path (about 4 ms of the supervisor's
    step on a 2-core machine) and loads torch into the supervisor."""
    realtime: bool = False
    """The simulator steps on the wall clock (else lock-step)."""
    torch_threads: int = 1
    """Torch threads of the OOD monitor (one: the controllers need the cores)."""
    answer_timeout_s: float = 60.0
    """Lock-step: drop a controller that has not answered in this long [s, wall] (plans take seconds)."""
    heartbeat_timeout_s: float = 10.0
    """Drop a controller whose node has sent no /diagnostics for this long: dead, or hung longer
    than any step [s, wall]. A busy step blocks its node's heartbeat too (3 s dropped MPPI in an
    end-to-end flight)."""
    resend_after_s: float = 2.0
    """Lock-step: ask again after this long without an answer [s, wall]."""
    retry_after_s: float = 1.0
    """A dropped controller is tried again after this long [s, sim]."""
    retry_after_max_s: float = 16.0
    """Realtime: the longest wait before a controller dropped for stale commands is tried again
    [s, sim; at least ``retry_after_s``]; the wait doubles from ``retry_after_s`` with each stale drop in a row."""
    probation_steps: int = 8
    """Realtime: a controller tried again after a stale drop flies only once it has answered this
    many steps in a row, each in time (dropped again after four times as many)."""
    ask_one_step_ahead: bool = True
    """Realtime: step k's odometry asks for step k+1's command, from the state the model predicts
    for step k+1 (step k's state and the command forwarded for it), so that a controller has two
    periods for its answer instead of one; an answer is in time when it comes before its step is
    flown. Off: step k's odometry asks for step k's command, due within the one period."""
    handover_plan_wait_s: float = 3.0
    """Realtime, combined: after a handover the learned controller flies on until the safety
    controller's plan for it is in (the planner's answer on /planner/trajectory), at most this
    long [s, sim]; the safety controller flies once its plan is in, or at once when the learned
    one is dropped. 0: the safety controller flies at once, a braking hover while it plans."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("answer_timeout_s", "heartbeat_timeout_s", "resend_after_s", "retry_after_s",
                                      "retry_after_max_s", "probation_steps"),
                      non_negative=("torch_threads", "handover_plan_wait_s"))


@dataclasses.dataclass(frozen=True)
class RecorderSettings:
    """Where and how the recorder writes the bag (``config/recorder.yaml``)."""

    path: str = ""
    """Bag folder to create (must not exist); bringup passes --record's."""
    split_mb: float = 512.0
    """Start a new MCAP file past this size [MB] (0 = never)."""
    compression: str = "zstd"
    """MCAP chunk compression: zstd, lz4 or none."""
    exclude: tuple[str, ...] = ("",)
    """Topics not to record ('' entries are ignored: ROS parameters cannot be empty lists)."""
    discovery_period_s: float = 0.5
    """How often to look for new topics [s, wall]."""
    flush_period_s: float = 1.0
    """How often the bag is made durable: a crash loses at most this much [s, wall]."""
    world: str = ""
    """Stored in metadata.yaml custom_data (bringup passes the run's)."""
    controller: str = ""
    """Stored in metadata.yaml custom_data (bringup passes the run's)."""
    task: str = ""
    """Stored in metadata.yaml custom_data (bringup passes the run's)."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("discovery_period_s", "flush_period_s"), non_negative=("split_mb",))


@dataclasses.dataclass(frozen=True)
class PluginControllerSettings:
    """Which plugin controller the generic controller node runs (``config/plugin_controller.yaml``)."""

    controller: str = ""
    """The plugin's name (its entry point in ``underground_ros.controllers``); bringup passes --controller's."""
    seed: int = 0
    """The run's seed, passed to the plugin's build (as fly.py --seed)."""
    torch_threads: int = 0
    """Torch intra-op threads (0 = torch's default)."""

    def __post_init__(self) -> None:
        check_numbers(self, non_negative=("torch_threads",))


@dataclasses.dataclass(frozen=True)
class ViewerSettings:
    """What the live viewer serves, and where (``config/viewer.yaml``)."""

    host: str = "127.0.0.1"
    """Address the Foxglove WebSocket server listens on (0.0.0.0: every interface, open to the network)."""
    port: int = 8765
    """Its TCP port (0 = any free one, which the node logs)."""
    topics: tuple[str, ...] = (
        "/quadrotor/odom", "/map/cloud", "/planner/path", "/planner/corridor", "/planner/trajectory",
        "/controller/learned/rollouts", "/controller/mppi/rollouts", "/ood/score", "/supervisor/mode",
        "/task/status", "/tf", "/tf_static",
    )
    """Topics offered to viewers, each once it has a publisher ('' entries are ignored: ROS
    parameters cannot be empty lists)."""
    discovery_period_s: float = 0.5
    """How often to look for the topics' publishers [s, wall]."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("discovery_period_s",))
        if not 0 <= self.port <= 65535:
            raise InputError(f"ViewerSettings.port must be in 0..65535, got {self.port}")
        if not self.host:
            raise InputError("ViewerSettings.host must name an address (127.0.0.1, 0.0.0.0, a host name)")
        for topic in self.topics:
            if topic and not topic.startswith("/"):
                raise InputError(f"ViewerSettings.topics: {topic!r} is not an absolute topic name (/...)")
