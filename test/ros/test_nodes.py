"""The nodes in-process: one input message in, the expected output out (private context and domain)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from graph_harness import Harness, box_field
from nav_msgs.msg import Odometry
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from underground_ros_interfaces.msg import FlightStatus
from underground_ros_interfaces.msg import SignedDistanceField as SdfMessage

from underground_ros.core.mapping.frames import core_to_map_points
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.vehicle import dynamics
from underground_ros.ros import topics
from underground_ros.ros.conversions import (
    controls_to_joint_state,
    flight_status_values,
    goal_to_pose,
    joint_state_to_controls,
    odometry_to_state,
    pose_to_goal,
    seconds_to_stamp,
    state_to_odometry,
)
from underground_ros.ros.nodes.base import stamp_ns

pytestmark = pytest.mark.ros

START = np.array([2.0, 2.0, 4.0])  # [m; core NED] inside the box map
GOAL = np.array([4.0, 2.5, 4.0])
PARAMS = QuadrotorParams()


def stamp_of(step: int):
    return seconds_to_stamp(step * PARAMS.dt)


def goal_message(position_map, frame: str = "map") -> PoseStamped:
    msg = PoseStamped()
    msg.header.frame_id = frame
    msg.header.stamp.sec = 7  # the sender's stamp, echoed by /task/status
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in position_map)
    msg.pose.orientation.w = 1.0
    return msg


def start_flight(graph: Harness) -> None:
    """What the simulator sends when a flight starts: the accepted goal, then 'flying'."""
    graph.publish(topics.TASK_GOAL, goal_to_pose(GOAL, stamp_of(0)))
    graph.publish(topics.TASK_STATUS, FlightStatus(state="flying", flight=1))


# -- map server --------------------------------------------------------------------------------


def test_map_server_latches_the_sdf_for_a_late_subscriber(graph):
    from underground_ros.ros.conversions import message_to_sdf
    from underground_ros.ros.nodes.map_server import MapServerNode

    graph.add(MapServerNode, world="block")
    graph.spin_for(0.5)
    maps = graph.listen(topics.MAP_SDF, SdfMessage)  # subscribes after the map went out
    assert graph.spin_until(lambda: maps)
    field = message_to_sdf(maps[0])
    from underground_ros.core.mapping.world import load_world

    world = load_world("block")
    assert field.shape == world.sdf.shape and field.resolution == 0.2
    np.testing.assert_array_equal(field.values, world.sdf.values)
    np.testing.assert_allclose(field.origin, world.sdf.origin)


# -- simulator ---------------------------------------------------------------------------------


@pytest.fixture
def simulator(graph):
    from underground_ros.ros.nodes.simulator import SimulatorNode

    graph.publish_map(box_field())
    node = graph.add(SimulatorNode, start=core_to_map_points(START).tolist())
    assert graph.spin_until(lambda: node.ready)
    return node


@pytest.mark.parametrize(("position", "frame", "reason"), [
    ((3.0, -2.0, -4.0), "odom", "frame 'map'"),
    ((math.nan, -2.0, -4.0), "map", "finite"),
    ((30.0, -2.0, -4.0), "map", "outside the map"),
    ((0.1, -2.0, -4.0), "map", "inside an obstacle"),
    ((0.5, -2.0, -4.0), "map", "within the vehicle radius"),
])
def test_simulator_rejects_a_bad_goal_and_says_why(graph, simulator, position, frame, reason):
    statuses = graph.listen(topics.TASK_STATUS, FlightStatus)
    goals = graph.listen(topics.TASK_GOAL, PoseStamped)
    graph.publish(topics.GOAL_POSE, goal_message(position, frame))
    assert graph.spin_until(lambda: any(s.state == "rejected" for s in statuses))
    rejected = next(s for s in statuses if s.state == "rejected")
    assert reason in rejected.reason
    assert stamp_ns(rejected.goal_stamp) == 7 * 10**9 and not rejected.has_goal
    assert not goals and simulator.status == "idle"  # nothing flies; the vehicle stays where it is


def test_a_goal_at_z_0_keeps_the_altitude_when_the_simulator_is_told_to(graph):
    """RViz's 2D Goal Pose publishes z = 0: with ground_goals_keep_altitude it flies at the current altitude."""
    from underground_ros.ros.nodes.simulator import SimulatorNode

    graph.publish_map(box_field())
    node = graph.add(SimulatorNode, start=core_to_map_points(START).tolist(), ground_goals_keep_altitude=True)
    assert graph.spin_until(lambda: node.ready)
    goals = graph.listen(topics.TASK_GOAL, PoseStamped)
    x, y, _ = core_to_map_points(GOAL)
    graph.publish(topics.GOAL_POSE, goal_message((x, y, 0.0)))
    assert graph.spin_until(lambda: goals)
    np.testing.assert_allclose(pose_to_goal(goals[0]), [GOAL[0], GOAL[1], START[2]], atol=1e-12)


def test_simulator_advances_only_on_the_command_stamped_for_the_step(graph, simulator):
    odometry = graph.listen(topics.ODOM, Odometry)
    goals = graph.listen(topics.TASK_GOAL, PoseStamped)
    graph.publish(topics.GOAL_POSE, goal_message(core_to_map_points(GOAL)))
    assert graph.spin_until(lambda: goals and odometry)
    assert stamp_ns(goals[0].header.stamp) == 0
    first = odometry_to_state(odometry[-1])
    np.testing.assert_allclose(first, dynamics.hover_state(START), atol=1e-12)

    command = np.array([2.6, 2.5, 2.5, 2.4])
    graph.publish(topics.CMD, controls_to_joint_state(command, stamp_of(1)))  # not this step's
    graph.spin_for(0.5)
    assert {stamp_ns(m.header.stamp) for m in odometry} == {0}
    graph.publish(topics.CMD, controls_to_joint_state(command, stamp_of(0)))
    assert graph.spin_until(lambda: stamp_ns(odometry[-1].header.stamp) == 25_000_000)
    expected = dynamics.step(dynamics.hover_state(START), command, PARAMS)
    np.testing.assert_allclose(odometry_to_state(odometry[-1]), expected, atol=1e-12)


def test_a_new_goal_during_a_flight_ends_it_with_a_preempted_status(graph, simulator):
    statuses = graph.listen(topics.TASK_STATUS, FlightStatus)
    goals = graph.listen(topics.TASK_GOAL, PoseStamped)
    odometry = graph.listen(topics.ODOM, Odometry)
    graph.publish(topics.GOAL_POSE, goal_message(core_to_map_points(GOAL)))
    assert graph.spin_until(lambda: goals and odometry)
    hover = dynamics.hover_control(PARAMS)
    for step in range(3):
        graph.publish(topics.CMD, controls_to_joint_state(hover, stamp_of(step)))
        assert graph.spin_until(lambda s=step: stamp_ns(odometry[-1].header.stamp) == (s + 1) * 25_000_000)
    second = goal_message(core_to_map_points(GOAL + [0.0, 1.0, 0.0]))
    second.header.stamp.sec = 8
    graph.publish(topics.GOAL_POSE, second)
    graph.spin_for(0.3)
    graph.publish(topics.CMD, controls_to_joint_state(hover, stamp_of(3)))
    assert graph.spin_until(lambda: len(goals) == 2)
    assert graph.spin_until(lambda: any(s.state == "preempted" for s in statuses))
    ended = flight_status_values(next(s for s in statuses if s.state == "preempted"))
    assert ended["goal_stamp_ns"] == 7 * 10**9 and ended["flight"] == 1 and ended["steps"] == 4
    assert ended["success"] is False and ended["collision"] is False
    assert stamp_ns(goals[1].header.stamp) == 4 * 25_000_000  # the next flight starts at that very step
    assert simulator.status == "flying" and simulator.flights == 2
    assert graph.spin_until(lambda: stamp_ns(odometry[-1].header.stamp) == 4 * 25_000_000)
    graph.spin_for(0.3)
    stamps = [stamp_ns(m.header.stamp) for m in odometry]
    assert stamps.count(4 * 25_000_000) == 1  # the step between the two flights is published once


def test_a_simulator_with_a_run_token_takes_only_commands_that_carry_it(graph):
    from underground_ros.ros.nodes.simulator import SimulatorNode

    graph.publish_map(box_field())
    node = graph.add(SimulatorNode, start=core_to_map_points(START).tolist(), run_id="3f9a")
    assert graph.spin_until(lambda: node.ready)
    odometry = graph.listen(topics.ODOM, Odometry)
    graph.publish(topics.GOAL_POSE, goal_message(core_to_map_points(GOAL)))
    assert graph.spin_until(lambda: odometry)
    foreign = controls_to_joint_state(np.zeros(4), stamp_of(0))  # zero thrust, the right stamp, no token
    graph.publish(topics.CMD, foreign)
    graph.spin_for(0.3)  # depth 1: one at a time
    foreign.header.frame_id = "another-run"
    graph.publish(topics.CMD, foreign)
    graph.spin_for(0.3)
    assert {stamp_ns(m.header.stamp) for m in odometry} == {0} and node.foreign_commands == 2
    ours = controls_to_joint_state(dynamics.hover_control(PARAMS), stamp_of(0))
    ours.header.frame_id = "3f9a"
    graph.publish(topics.CMD, ours)
    assert graph.spin_until(lambda: stamp_ns(odometry[-1].header.stamp) == 25_000_000)
    np.testing.assert_allclose(odometry_to_state(odometry[-1]), dynamics.hover_state(START), atol=1e-9)


def test_a_node_of_a_run_waits_for_its_run_token_and_publishes_nothing_before(graph):
    """A second graph that discovery reveals late must not have spoken: a node started with a run
    token publishes nothing of the graph's and runs no callback until bringup's start carries that
    token; another run's, latched on the same topic, does not start it."""
    from std_msgs.msg import String

    from underground_ros.ros.nodes.simulator import SimulatorNode

    graph.publish_map(box_field())
    graph.publish(topics.RUN_START, String(data="another-run"))  # latched, as a second graph's bringup leaves it
    diagnostics = graph.listen(topics.DIAGNOSTICS, DiagnosticArray)
    odometry = graph.listen(topics.ODOM, Odometry)
    node = graph.add(SimulatorNode, start_run=False, start=core_to_map_points(START).tolist(), run_id="3f9a")
    graph.spin_for(1.0)  # the probe listens; the node neither spins nor speaks
    assert not diagnostics and not odometry
    timer = threading.Timer(0.5, graph.publish, (topics.RUN_START, String(data="3f9a")))
    began = time.monotonic()
    timer.start()
    graph.start(node)
    waited = time.monotonic() - began
    timer.join()
    assert waited >= 0.5  # not started by the other run's token
    assert graph.spin_until(lambda: node.ready and odometry)
    ours = [status for array in diagnostics for status in array.status if status.name == "simulator"]
    assert ours and all(KeyValue(key="run_id", value="3f9a") in status.values for status in ours)


def test_simulator_judges_a_collision_by_the_paper_rule(graph, simulator):
    statuses = graph.listen(topics.TASK_STATUS, FlightStatus)
    odometry = graph.listen(topics.ODOM, Odometry)
    graph.publish(topics.GOAL_POSE, goal_message(core_to_map_points(GOAL)))
    assert graph.spin_until(lambda: odometry)
    step = 0
    while not any(s.state == "collided" for s in statuses) and step < 200:  # free fall onto the floor
        graph.publish(topics.CMD, controls_to_joint_state(np.zeros(4), stamp_of(step)))
        step += 1
        assert graph.spin_until(lambda s=step: stamp_ns(odometry[-1].header.stamp) == s * 25_000_000
                                or any(x.state == "collided" for x in statuses))
    final = next(s for s in statuses if s.state == "collided")
    values = flight_status_values(final)
    assert values["collision"] is True and values["success"] is False
    assert values["stale_steps"] == 0 and values["steps"] > 0  # lock-step: every step had its own command
    floor_clearance = 7.4 - odometry_to_state(odometry[-1])[2]  # free space ends at z = 7.4 m (NED)
    assert floor_clearance <= PARAMS.radius + 0.05


def test_realtime_simulator_counts_the_steps_flown_without_their_own_command(graph):
    """Commands answer every other step: the steps in between are flown with a stale command."""
    from underground_ros.ros.nodes.simulator import SimulatorNode

    graph.publish_map(box_field())
    node = graph.add(SimulatorNode, start=core_to_map_points(START).tolist(), realtime=True)
    assert graph.spin_until(lambda: node.ready)
    statuses = graph.listen(topics.TASK_STATUS, FlightStatus)
    odometry = graph.listen(topics.ODOM, Odometry)
    graph.publish(topics.GOAL_POSE, goal_message(core_to_map_points(GOAL)))
    assert graph.spin_until(lambda: odometry and node.status == "flying")
    answered: set[int] = set()

    def answer_even_steps() -> bool:
        stamp = stamp_ns(odometry[-1].header.stamp)
        step = stamp // 25_000_000
        if step % 2 == 0 and step not in answered:
            answered.add(step)
            graph.publish(topics.CMD, controls_to_joint_state(np.zeros(4), odometry[-1].header.stamp))
        return any(s.state == "collided" for s in statuses)

    assert graph.spin_until(answer_even_steps, timeout_s=30.0)  # free fall onto the floor
    final = next(s for s in statuses if s.state == "collided")
    steps, stale = int(final.steps), int(final.stale_steps)
    assert steps > 10 and 0.4 * steps <= stale < steps  # at least the odd steps; never all of them


def test_realtime_simulator_starts_a_flight_after_its_delay_and_flies_commands_sent_ahead(graph):
    """Realtime: a goal taken while the vehicle waits starts its flight ``realtime_start_delay_s``
    later, the vehicle unmoved till then, and a command that comes before its step is kept and
    flown at that step, so commands sent ahead leave no step stale."""
    from underground_ros.ros.nodes.simulator import SimulatorNode

    graph.publish_map(box_field())
    node = graph.add(SimulatorNode, start=core_to_map_points(START).tolist(), realtime=True, realtime_start_delay_s=0.25)
    assert graph.spin_until(lambda: node.ready)
    statuses = graph.listen(topics.TASK_STATUS, FlightStatus)
    goals = graph.listen(topics.TASK_GOAL, PoseStamped)
    odometry = graph.listen(topics.ODOM, Odometry)
    graph.publish(topics.GOAL_POSE, goal_message(core_to_map_points(GOAL)))
    assert graph.spin_until(lambda: goals and odometry and node.status == "flying")
    first = stamp_ns(goals[-1].header.stamp) // 25_000_000
    accepted = node.step_index
    assert first - accepted in (9, 10)  # 0.25 s ahead (the node may have ticked once since)
    sent = first - 1

    def send_ahead() -> bool:  # keep 30 commands (free fall) ahead of the latest odometry
        nonlocal sent
        latest = stamp_ns(odometry[-1].header.stamp) // 25_000_000
        while sent < max(latest, first) + 30:
            sent += 1
            graph.publish(topics.CMD, controls_to_joint_state(np.zeros(4), stamp_of(sent)))
        return any(s.state == "collided" for s in statuses)

    assert graph.spin_until(send_ahead, timeout_s=30.0)
    waiting = [m for m in odometry if stamp_ns(m.header.stamp) <= first * 25_000_000]
    assert len(waiting) >= 9
    np.testing.assert_array_equal(odometry_to_state(waiting[0]), odometry_to_state(waiting[-1]))  # unmoved
    final = next(s for s in statuses if s.state == "collided")
    assert int(final.steps) > 10 and int(final.stale_steps) == 0 and int(final.failsafe_steps) == 0


# -- supervisor --------------------------------------------------------------------------------


@pytest.fixture
def supervisor_for(graph):
    from underground_ros.ros.nodes.supervisor import SupervisorNode

    def make(policy: str, **overrides):
        graph.publish_map(box_field())
        node = graph.add(SupervisorNode, policy=policy, score_all_modes=False, **overrides)
        assert graph.spin_until(lambda: node.ready)
        return node

    return make


def answer(graph, namespace: str, step: int, command) -> None:
    graph.publish(topics.controller_cmd(namespace), controls_to_joint_state(command, stamp_of(step))
                  if np.all(np.isfinite(command)) else _nan_command(step))


def _nan_command(step: int) -> JointState:
    return JointState(name=["rotor_1", "rotor_2", "rotor_3", "rotor_4"], velocity=[math.nan] * 4,
                      header=controls_to_joint_state(np.zeros(4), stamp_of(step)).header)


def test_supervisor_asks_the_safety_controller_and_forwards_its_answer(graph, supervisor_for):
    supervisor_for("safety")
    requests = graph.listen(topics.controller_request("safety"), Odometry)
    forwarded = graph.listen(topics.CMD, JointState)
    modes = graph.listen(topics.SUPERVISOR_MODE, String)
    start_flight(graph)
    graph.spin_for(0.2)
    graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(0)))
    assert graph.spin_until(lambda: requests)
    assert stamp_ns(requests[0].header.stamp) == 0
    answer(graph, "safety", 0, [1.0, 2.0, 3.0, 4.0])
    assert graph.spin_until(lambda: forwarded and modes)
    assert stamp_ns(forwarded[0].header.stamp) == 0
    np.testing.assert_array_equal(joint_state_to_controls(forwarded[0]), [1.0, 2.0, 3.0, 4.0])
    assert modes[0].data == "safety"


def test_supervisor_keeps_flying_when_a_preempted_flight_ends_after_the_next_one_began(graph, supervisor_for):
    """The end of flight 1 taken after flight 2's goal (two topics keep no order) must not stop flight 2."""
    supervisor_for("safety")
    requests = graph.listen(topics.controller_request("safety"), Odometry)
    graph.publish(topics.TASK_STATUS, FlightStatus(state="flying", flight=1))
    graph.spin_for(0.2)
    graph.publish(topics.TASK_GOAL, goal_to_pose(GOAL, stamp_of(4)))  # flight 2's goal first
    graph.spin_for(0.2)
    graph.publish(topics.TASK_STATUS, FlightStatus(state="preempted", flight=1))
    graph.publish(topics.TASK_STATUS, FlightStatus(state="flying", flight=2))
    graph.spin_for(0.3)
    graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(4)))
    assert graph.spin_until(lambda: requests, timeout_s=5.0), "flight 2 was taken for over"
    assert stamp_ns(requests[0].header.stamp) == 4 * 25_000_000


def test_supervisor_drops_a_non_finite_learned_command_and_hands_over(graph, supervisor_for):
    supervisor_for("mppi")
    learned = graph.listen(topics.controller_request("mppi"), Odometry)
    graph.listen(topics.controller_request("safety"), Odometry)  # a safety controller is there
    replans = graph.listen(topics.SAFETY_REPLAN, Odometry)
    forwarded = graph.listen(topics.CMD, JointState)
    modes = graph.listen(topics.SUPERVISOR_MODE, String)
    start_flight(graph)
    graph.spin_for(0.2)
    graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(0)))
    assert graph.spin_until(lambda: learned)
    answer(graph, "mppi", 0, [math.nan] * 4)
    assert graph.spin_until(lambda: replans)  # a handover: the safety controller re-plans from here
    assert stamp_ns(replans[0].header.stamp) == 0 and not forwarded
    answer(graph, "safety", 0, [2.0, 2.0, 2.0, 2.0])
    assert graph.spin_until(lambda: forwarded and modes)
    np.testing.assert_array_equal(joint_state_to_controls(forwarded[0]), [2.0] * 4)
    assert [m.data for m in modes] == ["safety"]


def test_supervisor_hands_over_when_the_learned_node_stops_its_heartbeat(graph, supervisor_for):
    """A hung or killed controller node (its subscription still matched) is dropped within the heartbeat timeout."""
    supervisor_for("mppi", heartbeat_timeout_s=0.5, answer_timeout_s=60.0)
    learned = graph.listen(topics.controller_request("mppi"), Odometry)
    graph.listen(topics.controller_request("safety"), Odometry)
    replans = graph.listen(topics.SAFETY_REPLAN, Odometry)
    beat = DiagnosticArray(status=[DiagnosticStatus(name="mppi", message="ready")])
    graph.publish(topics.DIAGNOSTICS, beat)  # alive once, then silent: hung
    start_flight(graph)
    graph.spin_for(0.2)
    graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(0)))
    assert graph.spin_until(lambda: learned)
    asked = time.monotonic()
    assert graph.spin_until(lambda: replans, timeout_s=10.0)  # the safety controller takes over
    assert time.monotonic() - asked < 5.0  # within the heartbeat timeout, not the 60 s answer timeout


def test_supervisor_with_a_run_token_ignores_foreign_answers_and_stamps_its_own(graph, supervisor_for):
    supervisor = supervisor_for("safety", run_id="3f9a")
    requests = graph.listen(topics.controller_request("safety"), Odometry)
    forwarded = graph.listen(topics.CMD, JointState)
    start_flight(graph)
    graph.spin_for(0.2)
    graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(0)))
    assert graph.spin_until(lambda: requests)
    answer(graph, "safety", 0, [0.0, 0.0, 0.0, 0.0])  # a stray publisher with the right stamp, no token
    graph.spin_for(0.5)
    assert not forwarded and supervisor.foreign_commands == 1
    ours = controls_to_joint_state([2.0, 2.0, 2.0, 2.0], stamp_of(0))
    ours.header.frame_id = "3f9a"
    graph.publish(topics.controller_cmd("safety"), ours)
    assert graph.spin_until(lambda: forwarded)
    assert forwarded[0].header.frame_id == "3f9a"
    np.testing.assert_array_equal(joint_state_to_controls(forwarded[0]), [2.0] * 4)


def test_realtime_supervisor_tries_a_late_controller_on_probation_with_doubling_waits(graph, supervisor_for):
    """In realtime a controller too slow for the period is not given the vehicle back every
    retry: it is asked beside the flying one and flies only once it has answered 8 steps in a
    row, each before the next step came; each stale drop in a row doubles the wait (10, 20, 40
    steps, then capped at 60), and the wait falls back once it has flown as long as it last
    waited. Stamps are sim time, so the steps are exact."""
    supervisor_for("mppi", realtime=True, retry_after_s=0.25, retry_after_max_s=1.5, probation_steps=8,
                   ask_one_step_ahead=False)
    learned = graph.listen(topics.controller_request("mppi"), Odometry)
    safety = graph.listen(topics.controller_request("safety"), Odometry)
    replans = graph.listen(topics.SAFETY_REPLAN, Odometry)
    modes = graph.listen(topics.SUPERVISOR_MODE, String)  # one per forwarded command
    start_flight(graph)
    graph.spin_for(0.2)
    flown: dict[int, str] = {}
    # How the learned controller answers the steps it is asked for: in time, or late (after the
    # next step's odometry). 38-69: every other step, in time; 110-141: every step, the odd ones late.
    in_time = set(range(38, 70, 2)) | set(range(110, 142, 2)) | set(range(202, 220)) | set(range(284, 360))
    late = set(range(111, 142, 2))
    missed = set(range(120, 126))  # steps whose odometry the supervisor never gets
    owed: int | None = None  # a late answer to send at the next step

    def steps(messages) -> set[int]:
        return {stamp_ns(m.header.stamp) // 25_000_000 for m in messages}

    for step in sorted(set(range(385)) - missed):
        graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(step)))
        assert graph.spin_until(lambda k=step: k in steps(learned) | steps(safety) | steps(replans), timeout_s=5.0)
        graph.spin_for(0.02)  # both requests of a step go out in one callback
        asked = step in steps(learned)
        if owed is not None:
            answer(graph, "mppi", owed, [1.0] * 4)
            graph.spin_for(0.05)  # taken before the next answer (the answers' queue holds one)
        owed = step if asked and step in late else None
        if asked and step in in_time:
            answer(graph, "mppi", step, [1.0] * 4)
        safety_asked = step in steps(safety) | steps(replans)
        if safety_asked:
            answer(graph, "safety", step, [2.0] * 4)
        if safety_asked or asked and step in in_time:
            assert graph.spin_until(lambda: len(modes) > len(flown), timeout_s=5.0)  # one mode per forward
            flown[step] = modes[-1].data

    # Stale at 4 (0.1 s without an answer). Probed after 10 steps: stale at 18. After 20: every
    # other step answered, dropped at 70, 32 steps (4 x 8) without keeping up. After 40: every
    # other answer late, six steps missed (not held against it), dropped at 142. After 60 (80, capped):
    # keeps up 202-209, flies 210-219, stale at 224; having flown less than its wait, it waits
    # 60 again (160, capped): keeps up 284-291, flies 292-359, stale at 364; having flown
    # longer than its wait, it waits 10 again and is stale at 378.
    expected = {*range(0, 5), *range(14, 18), *range(38, 70), *range(110, 120), *range(126, 142),
                *range(202, 225), *range(284, 365), *range(374, 378)}
    assert steps(learned) == expected
    assert steps(replans) == {4, 224, 364}  # probes hand nothing over: the safety plan is not restarted
    for first, last, mode in ((4, 209, "safety"), (210, 219, "learned"), (224, 291, "safety"),
                              (292, 359, "learned"), (364, 384, "safety")):
        assert {flown[k] for k in range(first, last + 1) if k not in missed} == {mode}, (first, last)


def test_realtime_supervisor_asks_one_step_ahead_from_the_predicted_state(graph, supervisor_for):
    """Realtime, one step ahead: the odometry of a waiting vehicle asks for the flight's first
    step from that state; step k's odometry asks for step k+1 from the state the model predicts
    with the command forwarded for k (else the latest before it); an answer after its step's
    odometry but before the next one is still forwarded, stamped for its step."""
    supervisor_for("mppi", realtime=True)
    requests = graph.listen(topics.controller_request("mppi"), Odometry)
    forwarded = graph.listen(topics.CMD, JointState)
    graph.publish(topics.TASK_GOAL, goal_to_pose(GOAL, stamp_of(10)))  # the flight starts at step 10
    graph.publish(topics.TASK_STATUS, FlightStatus(state="flying", flight=1))
    graph.spin_for(0.2)
    waiting = dynamics.hover_state(START)
    graph.publish(topics.ODOM, state_to_odometry(waiting, stamp_of(3)))
    assert graph.spin_until(lambda: requests)
    assert stamp_ns(requests[-1].header.stamp) == stamp_ns(stamp_of(10))
    np.testing.assert_allclose(odometry_to_state(requests[-1]), waiting, atol=1e-12)
    command = np.array([2.6, 2.4, 2.6, 2.4])
    answer(graph, "mppi", 10, command)
    assert graph.spin_until(lambda: forwarded)
    assert stamp_ns(forwarded[-1].header.stamp) == stamp_ns(stamp_of(10))

    moving = waiting.copy()
    moving[6:9] = [1.0, -0.5, 0.2]
    graph.publish(topics.ODOM, state_to_odometry(moving, stamp_of(10)))
    assert graph.spin_until(lambda: len(requests) == 2)
    assert stamp_ns(requests[-1].header.stamp) == stamp_ns(stamp_of(11))
    np.testing.assert_allclose(odometry_to_state(requests[-1]), dynamics.step(moving, command, PARAMS), atol=1e-9)

    graph.publish(topics.ODOM, state_to_odometry(moving, stamp_of(11)))  # step 11's answer not in yet
    assert graph.spin_until(lambda: len(requests) == 3)
    assert stamp_ns(requests[-1].header.stamp) == stamp_ns(stamp_of(12))
    np.testing.assert_allclose(odometry_to_state(requests[-1]), dynamics.step(moving, command, PARAMS), atol=1e-9)
    late = np.array([3.0, 3.0, 3.0, 3.0])
    answer(graph, "mppi", 11, late)  # before step 11 is flown: in time
    assert graph.spin_until(lambda: len(forwarded) == 2)
    assert stamp_ns(forwarded[-1].header.stamp) == stamp_ns(stamp_of(11))
    np.testing.assert_array_equal(joint_state_to_controls(forwarded[-1]), late)


def test_realtime_combined_handover_flies_the_learned_controller_until_the_safety_plan_is_in(graph, supervisor_for):
    """Realtime, combined: when the score hands the flight over, the safety controller is asked to
    re-plan from that step, but the learned controller flies on (its answers forwarded as
    'learned') until the planner's trajectory for that handover is in; then the safety controller flies."""
    from rclpy.parameter import Parameter
    from std_msgs.msg import Header
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from underground_ros.core.paths import MODELS_DIR

    node = supervisor_for("combined", realtime=True, model_dir=str(MODELS_DIR / "block"))
    node.set_parameters([Parameter("supervisor.threshold", Parameter.Type.DOUBLE, 1e9)])  # all in distribution
    learned = graph.listen(topics.controller_request("learned"), Odometry)
    safety = graph.listen(topics.controller_request("safety"), Odometry)
    replans = graph.listen(topics.SAFETY_REPLAN, Odometry)
    forwarded = graph.listen(topics.CMD, JointState)
    modes = graph.listen(topics.SUPERVISOR_MODE, String)
    graph.publish(topics.TASK_GOAL, goal_to_pose(GOAL, stamp_of(10)))
    graph.publish(topics.TASK_STATUS, FlightStatus(state="flying", flight=1))
    graph.spin_for(0.2)
    flown: dict[int, tuple[str, float]] = {}

    def steps(messages) -> set[int]:
        return {stamp_ns(m.header.stamp) // 25_000_000 for m in messages}

    def fly(odometry_step: int, target: int) -> None:
        graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(odometry_step)))
        assert graph.spin_until(lambda: target in steps(learned) | steps(safety) | steps(replans), timeout_s=5.0)
        graph.spin_for(0.02)
        if target in steps(learned):
            answer(graph, "learned", target, [1.0] * 4)
        if target in steps(safety) | steps(replans):
            answer(graph, "safety", target, [2.0] * 4)
        assert graph.spin_until(lambda: len(modes) > len(flown), timeout_s=5.0)
        flown[target] = (modes[-1].data, joint_state_to_controls(forwarded[-1])[0])

    fly(3, 10)  # the waiting vehicle's odometry decides the first step
    for step in range(10, 15):
        fly(step, step + 1)
    node.set_parameters([Parameter("supervisor.threshold", Parameter.Type.DOUBLE, -1e9)])  # all out of it
    for step in range(15, 18):
        fly(step, step + 1)
    graph.publish(topics.PLANNER_TRAJECTORY, MultiDOFJointTrajectory(header=Header(stamp=stamp_of(16))))
    graph.spin_for(0.1)
    for step in range(18, 20):
        fly(step, step + 1)
    assert steps(replans) == {16}  # the handover's re-plan, asked at once
    assert steps(safety) == {17, 18, 19, 20}  # asked beside the learned controller while it plans, then flying
    assert flown == {**{k: ("learned", 1.0) for k in range(10, 19)},
                     19: ("safety", 2.0), 20: ("safety", 2.0)}


def test_supervisor_hovers_when_neither_controller_answers_finitely(graph, supervisor_for):
    supervisor_for("mppi")
    graph.listen(topics.controller_request("mppi"), Odometry)
    graph.listen(topics.controller_request("safety"), Odometry)
    replans = graph.listen(topics.SAFETY_REPLAN, Odometry)
    forwarded = graph.listen(topics.CMD, JointState)
    modes = graph.listen(topics.SUPERVISOR_MODE, String)
    start_flight(graph)
    graph.spin_for(0.2)
    graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(0)))
    graph.spin_for(0.3)
    answer(graph, "mppi", 0, [math.nan] * 4)
    assert graph.spin_until(lambda: replans)
    answer(graph, "safety", 0, [math.nan] * 4)
    assert graph.spin_until(lambda: forwarded and modes)
    np.testing.assert_allclose(joint_state_to_controls(forwarded[0]), [PARAMS.hover_command] * 4)
    assert modes[-1].data == "hover"


# -- controllers -------------------------------------------------------------------------------


def request_step(graph, namespace: str, state, step: int) -> None:
    graph.publish(topics.controller_request(namespace), state_to_odometry(state, stamp_of(step)))


def test_tracker_with_the_planner_node_flies_the_in_process_safety_command(graph):
    from underground_ros.core.control.factory import build_safety_controller
    from underground_ros.ros.nodes.planner import PlannerNode
    from underground_ros.ros.nodes.tracker import TrackerNode

    field = box_field()
    graph.publish_map(field)
    planner = graph.add(PlannerNode)
    tracker = graph.add(TrackerNode)
    assert graph.spin_until(lambda: planner.ready and tracker.ready)
    answers = graph.listen(topics.controller_cmd("safety"), JointState)
    plan_requests = graph.listen(topics.PLANNER_REQUEST, type(_trajectory()))
    state = dynamics.hover_state(START)
    graph.publish(topics.TASK_GOAL, goal_to_pose(GOAL, stamp_of(0)))
    graph.spin_for(0.2)
    graph.publish(topics.ODOM, state_to_odometry(state, stamp_of(0)))  # the flight's first state: plan now
    assert graph.spin_until(lambda: plan_requests)
    request_step(graph, "safety", state, 0)
    assert graph.spin_until(lambda: answers, 120.0)

    reference = build_safety_controller(field, PARAMS)
    reference.reset(state.copy(), GOAL.copy())
    expected = reference.command(0.0, state.copy())
    np.testing.assert_allclose(joint_state_to_controls(answers[0]), expected, atol=1e-7)
    assert stamp_ns(answers[0].header.stamp) == 0 and len(plan_requests) == 1


def _trajectory():
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    return MultiDOFJointTrajectory()


def test_mppi_node_answers_each_step_once_like_the_seeded_controller(graph):
    from underground_ros.core.control.factory import build_controller
    from underground_ros.ros.nodes.mppi import MppiNode

    field = box_field()
    graph.publish_map(field)
    node = graph.add(MppiNode, seed=3)
    assert graph.spin_until(lambda: node.ready)
    answers = graph.listen(topics.controller_cmd("mppi"), JointState)
    graph.publish(topics.TASK_GOAL, goal_to_pose(GOAL, stamp_of(0)))
    graph.spin_for(0.2)
    reference = build_controller("mppi", field, PARAMS, seed=3)
    state = dynamics.hover_state(START)
    reference.reset(state.copy(), GOAL.copy())
    expected = [reference.command(0.0, state.copy())]
    request_step(graph, "mppi", state, 0)
    assert graph.spin_until(lambda: len(answers) == 1)
    request_step(graph, "mppi", state, 0)  # asked again: the same answer, the generator untouched
    assert graph.spin_until(lambda: len(answers) == 2)
    state_1 = dynamics.step(state, expected[0], PARAMS)
    expected.append(reference.command(PARAMS.dt, state_1.copy()))
    request_step(graph, "mppi", state_1, 1)
    assert graph.spin_until(lambda: len(answers) == 3)
    got = [joint_state_to_controls(msg) for msg in answers]
    np.testing.assert_array_equal(got[0], got[1])
    np.testing.assert_allclose(got[0], expected[0], atol=1e-6)
    np.testing.assert_allclose(got[2], expected[1], atol=1e-5)
    # Its /diagnostics time the two computed answers, not the repeated one.
    values = node.diagnostic_values()
    assert node.step_times.count == 2
    assert 0.0 < float(values["step_ms_mean"]) <= float(values["step_ms_max"])
    assert float(values["step_ms_last"]) <= float(values["step_ms_max"])


# -- recorder ----------------------------------------------------------------------------------


def test_recorder_keeps_every_message_and_the_latched_ones(graph, tmp_path):
    from underground_ros.ros.bag import bag_topics, read_messages
    from underground_ros.ros.nodes.recorder import RecorderNode

    graph.publish(topics.TASK_GOAL, goal_to_pose(GOAL, stamp_of(0)))  # latched before the recorder starts
    recorder = graph.add(RecorderNode, path=str(tmp_path / "bag"))
    graph.spin_for(0.5)
    for step in range(200):  # a burst, faster than one spin per message
        graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START + [0.01 * step, 0, 0]), stamp_of(step)))
    assert graph.spin_until(lambda: recorder.writer.topics[topics.ODOM].count == 200)
    recorder.close()
    counts = {name: info["count"] for name, info in bag_topics(tmp_path / "bag").items()}
    assert counts[topics.ODOM] == 200 and counts[topics.TASK_GOAL] == 1
    stamps = [stamp_ns(m.header.stamp) for _, _, m, _ in read_messages(tmp_path / "bag", [topics.ODOM])]
    assert stamps == [step * 25_000_000 for step in range(200)]


def test_the_recorder_counts_what_overflowed_its_history_and_bringup_can_read_it(graph, tmp_path):
    from underground_ros.ros.bag import bag_lost_messages, bag_topics
    from underground_ros.ros.nodes.recorder import RecorderNode

    # Its own /diagnostics, recorded too, would come every second and keep it from a second's idle.
    recorder = graph.add(RecorderNode, path=str(tmp_path / "bag"), diagnostics_period_s=60.0)
    graph.spin_for(0.5)
    graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(0)))
    assert graph.spin_until(lambda: recorder.writer.topics[topics.ODOM].count == 1)
    burst = topics.RECORDER_DEPTH + 300
    for step in range(1, burst + 1):  # no spin in between: the recorder's history keeps the last RECORDER_DEPTH
        graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(step)))
    assert graph.spin_until(lambda: recorder.idle_s() > 1.0)  # everything it kept is taken
    recorded = recorder.writer.topics[topics.ODOM].count
    assert recorded < burst + 1  # the burst did overflow it
    assert recorder.lost_messages() == {topics.ODOM: burst + 1 - recorded}
    recorder.close()
    assert bag_topics(tmp_path / "bag")[topics.ODOM]["count"] == recorded
    assert bag_lost_messages(tmp_path / "bag") == {topics.ODOM: burst + 1 - recorded}


def test_a_full_disk_stops_the_recording_with_an_error_and_keeps_what_was_flushed(graph, tmp_path):
    import errno

    from underground_ros.ros.bag import read_messages, recover_bag
    from underground_ros.ros.nodes.recorder import RecorderNode

    recorder = graph.add(RecorderNode, path=str(tmp_path / "bag"), flush_period_s=0.2)
    diagnostics = graph.listen(topics.DIAGNOSTICS, DiagnosticArray)
    graph.spin_for(0.5)
    for step in range(50):
        graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(step)))
    assert graph.spin_until(lambda: recorder.writer.topics[topics.ODOM].count == 50)
    graph.spin_for(0.5)  # a flush

    def full(*_args, **_kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    recorder.writer.write = full
    for step in range(50, 60):
        graph.publish(topics.ODOM, state_to_odometry(dynamics.hover_state(START), stamp_of(step)))

    def failed() -> bool:
        return any(s.name == "recorder" and s.level == DiagnosticStatus.ERROR and "No space left" in s.message
                   for d in diagnostics for s in d.status)

    assert graph.spin_until(failed)
    assert recorder.failure is not None and "No space left on device" in recorder.failure
    recorder.close()  # a failed bag is left as it is on disk, never half-closed
    recover_bag(tmp_path / "bag")
    stamps = [stamp_ns(m.header.stamp) for _, _, m, _ in read_messages(tmp_path / "bag", [topics.ODOM])]
    assert stamps == [step * 25_000_000 for step in range(50)]
