"""The safety stack end to end on the block world: plan figures, flight, bad input, hover fallback."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from underground_ros.core.control.safety import SafetyController, SafetySettings
from underground_ros.core.errors import InputError
from underground_ros.core.evaluation.episode import EpisodeRules, fly_episode
from underground_ros.core.mapping.frames import map_to_core_points
from underground_ros.core.mapping.world import load_world
from underground_ros.core.params import QuadrotorParams, ScpParams, TrackerParams, load_params
from underground_ros.core.paths import CONFIG_DIR
from underground_ros.core.planning.astar import NoPathError
from underground_ros.core.planning.planner import SafetyPlanner
from underground_ros.core.vehicle import dynamics

ROOT = Path(__file__).resolve().parents[2]
QUAD = QuadrotorParams()
SCP = load_params(ScpParams, "scp", CONFIG_DIR / "planner.yaml")
TRACKER = load_params(TrackerParams, "tracker")
REPLANNING = load_params(SafetySettings, "replanning", CONFIG_DIR / "tracker.yaml")


def _controller(sdf, scp: ScpParams = SCP, planner=None) -> SafetyController:
    """The safety controller as the factory builds it, with its own local planner unless one is given."""
    return SafetyController(QUAD, TRACKER, REPLANNING, planner or SafetyPlanner(sdf, QUAD, scp))
# A 9 m hop past the block's corner (map frame: the block spans -7..7 m about the centre).
START_MAP = np.array([-10.0, -10.0, -9.0])
GOAL_MAP = np.array([-10.0, -1.0, -9.5])


@pytest.fixture(scope="module")
def block():
    return load_world("block", resolution=0.25)


@pytest.fixture(scope="module")
def short_plan(block):
    planner = SafetyPlanner(block.sdf, QUAD, SCP)
    world_center_map = (block.grid.lower + block.grid.upper) / 2 * np.array([1, -1, -1])
    start = map_to_core_points(world_center_map + START_MAP)
    goal = map_to_core_points(world_center_map + GOAL_MAP)
    return planner, planner.plan(dynamics.hover_state(start), goal), start, goal


def test_plan_converges_clear_of_rock_and_obeys_the_model(short_plan):
    _, plan, start, goal = short_plan
    figures = plan.figures()
    assert plan.converged and figures["scp_iterations"] >= 1
    assert plan.min_clearance_m >= QUAD.radius
    np.testing.assert_allclose(plan.states[0, :3], start, atol=1e-6)
    assert np.linalg.norm(plan.states[-1, :3] - goal) < 0.05
    assert np.all((plan.controls >= QUAD.u_min - 1e-9) & (plan.controls <= QUAD.u_max + 1e-9))
    # Each model step of the reference follows the true model (the knot defects aside).
    stepped = dynamics.step(plan.states[:-1], plan.controls, QUAD)
    substeps = plan.scp.knot_substeps
    inside_knots = np.arange(len(stepped)) % substeps != substeps - 1
    np.testing.assert_allclose(stepped[inside_knots], plan.states[1:][inside_knots], atol=1e-9)
    assert figures["max_dynamics_residual"] < 0.5


def test_plan_respects_the_speed_and_tilt_limits(short_plan):
    _, plan, _, _ = short_plan
    knots = plan.scp.states
    assert np.abs(knots[:, 6:9]).max() <= SCP.max_speed + 1e-6
    assert np.abs(knots[:, 4:6]).max() <= SCP.max_tilt_rad + 1e-6


def test_replanning_from_a_fast_state_stays_feasible(short_plan):
    planner, _, start, goal = short_plan
    fast = dynamics.hover_state(start)
    fast[6:9] = [0.0, 5.0, 0.0]  # beyond max_speed: the limits relax from it
    plan = planner.plan(fast, goal)
    assert plan.scp.status in ("converged", "max_iterations") and plan.min_clearance_m >= QUAD.radius
    assert np.abs(plan.scp.states[SCP.limit_relax_knots:, 6:9]).max() <= SCP.max_speed + 1e-6


def test_a_vehicle_that_has_spun_many_turns_plans_as_if_it_had_not(short_plan):
    planner, plan, start, goal = short_plan
    spun = dynamics.hover_state(start, yaw=10 * np.pi + 0.2)
    again = planner.plan(spun, goal)
    assert again.converged and again.min_clearance_m >= QUAD.radius
    # The plan stays on the vehicle's branch of yaw (nothing to unwind) and flies the same path.
    assert abs(again.states[0, 3] - spun[3]) < 1e-9 and np.all(np.abs(again.states[:, 3] - 10 * np.pi) < np.pi)
    assert np.max(np.abs(again.states[-1, :3] - plan.states[-1, :3])) < 0.05


def _wrapped(angle: float) -> float:
    """The angle in [-pi, pi), as a yaw read from a quaternion is."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def test_a_wrapped_yaw_gets_the_command_of_the_same_heading(short_plan, block):
    _, _, start, goal = short_plan
    near_half_turn = dynamics.hover_state(start, yaw=np.pi - 0.01)
    commands = []
    for measured_yaw in (np.pi + 0.02, np.pi + 0.02 - 2 * np.pi, np.pi + 0.02 + 6 * np.pi):
        controller = _controller(block.sdf)
        controller.reset(near_half_turn, goal)
        state = near_half_turn.copy()
        state[3] = measured_yaw
        commands.append(controller.command(0.0, state))
    np.testing.assert_allclose(commands[1], commands[0], atol=1e-9)
    np.testing.assert_allclose(commands[2], commands[0], atol=1e-9)


def test_an_upright_vehicle_that_looped_gets_the_command_of_the_same_attitude(short_plan, block):
    """After a loop the simulated roll and pitch are both near -pi for an upright vehicle (and the
    heading a half turn off): the tracker must not read that as errors of pi."""
    _, _, start, goal = short_plan
    upright = dynamics.hover_state(start, yaw=0.3 + np.pi)
    looped = dynamics.hover_state(start, yaw=0.3)
    looped[4:6] = -np.pi
    commands = []
    for state in (upright, looped):
        controller = _controller(block.sdf)
        controller.reset(state, goal)
        commands.append(controller.command(0.0, state))
    np.testing.assert_allclose(commands[1], commands[0], atol=1e-9)


def test_a_flight_through_the_half_turn_flies_as_with_the_unwrapped_yaw(short_plan, block):
    _, _, start, goal = short_plan
    heading = np.pi  # [rad] the plan turns from it to the goal's heading 0, through the wrap at pi

    def flight(measure) -> np.ndarray:
        controller = _controller(block.sdf)
        state = dynamics.hover_state(start, yaw=heading)
        controller.reset(state, goal)
        states = [state]
        for step in range(round(12.0 / QUAD.dt)):
            state = dynamics.step(state, controller.command(step * QUAD.dt, measure(state)), QUAD)
            states.append(state)
        return np.array(states)

    def wrapped_yaw(state):
        measured = state.copy()
        measured[3] = _wrapped(measured[3])  # as the graph's odometry gives it
        return measured

    truth, from_odometry = flight(np.copy), flight(wrapped_yaw)
    assert np.any(np.abs(_wrapped(truth[:, 3]) - truth[:, 3]) > np.pi), "no measurement was a turn off"
    np.testing.assert_allclose(from_odometry, truth, atol=1e-6)
    assert np.linalg.norm(truth[-1, :3] - goal) < QUAD.radius / 2
    assert np.all(block.sdf.query(truth[:, :3]) > QUAD.radius)


def test_bad_start_goal_are_input_errors(short_plan, block):
    planner, _, start, _ = short_plan
    centre = (block.grid.lower + block.grid.upper) / 2
    with pytest.raises(InputError, match="rock"):
        planner.plan(dynamics.hover_state(start), centre)  # goal inside the block
    with pytest.raises(InputError, match="outside"):
        planner.plan(dynamics.hover_state(start), centre + 100.0)
    assert issubclass(NoPathError, InputError)


def test_safety_controller_flies_a_short_task(short_plan, block):
    _, _, start, goal = short_plan
    controller = _controller(block.sdf)
    result = fly_episode(controller, start, goal, block.sdf, QUAD, EpisodeRules(time_limit_s=30.0))
    assert result.success, result.outcome
    assert np.all(block.sdf.query(result.states[:, :3]) > QUAD.radius)
    assert controller.status == "tracking"


def test_unconverged_plan_is_never_flown_the_controller_hovers(short_plan, block):
    _, _, start, goal = short_plan
    controller = _controller(block.sdf, dataclasses.replace(SCP, max_iterations=1, min_improvement=0.0))
    result = fly_episode(controller, start, goal, block.sdf, QUAD, EpisodeRules(time_limit_s=20.0))
    assert controller.status.startswith("hover")
    assert np.max(np.linalg.norm(result.states[:, :3] - start, axis=1)) < 0.1
    # It planned at the start and retried after 2, 6 and 14 s (the wait doubles), none flown,
    # each plan solved in every corridor the planner tries.
    assert len(controller.plans) == 4 and not any(plan.converged for plan in controller.plans)
    assert all(plan.attempts == SCP.refused_plan_retries + 1 for plan in controller.plans)


def test_a_refused_plan_is_solved_again_in_a_narrower_corridor_and_a_passing_one_is_kept(short_plan):
    """Pillars task 1 from rest: SCP does not converge in the paper-like corridor (so a hovering
    vehicle would ask for the same refused plan all flight); 0.05 m further from the rock it does."""
    from underground_ros.core.evaluation.tasks import load_tasks
    from underground_ros.core.planning.planner import plan_rejection

    _, plan, _, _ = short_plan
    assert plan.attempts == 1 and plan.corridor_buffer_m == SCP.corridor_buffer  # a plan that passes is not redone
    pillars = load_world("pillars")
    task = load_tasks("pillars")[1]
    start = dynamics.hover_state(task.start)
    once = SafetyPlanner(pillars.sdf, QUAD, dataclasses.replace(SCP, refused_plan_retries=0)).plan(start, task.goal)
    assert plan_rejection(once, QUAD.radius) and once.attempts == 1
    solves = []

    class Recording(SafetyPlanner):
        def _solve(self, *args):
            solves.append(super()._solve(*args))
            return solves[-1]

    retried = Recording(pillars.sdf, QUAD, SCP).plan(start, task.goal)
    assert not plan_rejection(retried, QUAD.radius) and retried.min_clearance_m >= QUAD.radius
    assert retried.attempts == len(solves) == 2 and plan_rejection(solves[0], QUAD.radius)
    assert retried.corridor_buffer_m == pytest.approx(SCP.corridor_buffer + SCP.refused_plan_buffer_step)
    assert retried.scp_s == pytest.approx(sum(solve.scp_s for solve in solves))  # both solves are in its time
    assert retried.corridor_s == pytest.approx(sum(solve.corridor_s for solve in solves))


class _FailsFirst:
    """A planner whose first plan does not converge; later plans come from the real one."""

    def __init__(self, failing: SafetyPlanner, working: SafetyPlanner):
        self.failing, self.working, self.calls = failing, working, 0

    def plan(self, state, goal):
        self.calls += 1
        return (self.failing if self.calls == 1 else self.working).plan(state, goal)


def test_after_a_failed_plan_the_hovering_controller_plans_again_and_flies_on(short_plan, block):
    planner, _, start, goal = short_plan
    failing = SafetyPlanner(block.sdf, QUAD, dataclasses.replace(SCP, max_iterations=1, min_improvement=0.0))
    controller = _controller(block.sdf, planner=_FailsFirst(failing, planner))
    result = fly_episode(controller, start, goal, block.sdf, QUAD, EpisodeRules(time_limit_s=30.0))
    assert result.success, result.outcome
    assert not controller.plans[0].converged and controller.plans[1].converged
    # It held the hover until the retry (2 s), then planned once more and tracked that plan.
    assert controller.planner.calls == 2 and controller.status == "tracking"
    retry_step = round(controller.settings.hover_retry_interval_s / QUAD.dt)
    assert np.max(np.linalg.norm(result.states[:retry_step, :3] - start, axis=1)) < 0.1


def _script(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / name), *args], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


def test_plan_script_contract():
    result = _script("plan.py", "--world", "block", "--task", "0", "--json")
    assert result.returncode in (0, 1), result.stderr  # 1: the job ran, SCP did not converge
    figures = json.loads(result.stdout)
    assert figures["converged"] == (result.returncode == 0)
    for key in ("converged", "scp_iterations", "plan_s", "astar_s", "scp_s", "astar_length_m", "n_spheres",
                "min_clearance_m", "max_dynamics_residual"):
        assert key in figures
    assert figures["min_clearance_m"] >= QUAD.radius


@pytest.mark.parametrize("args", [["--task", "100"], ["--start", "0", "0", "0", "--goal", "1", "1", "1"],
                                  ["--start", "15", "15", "15", "--goal", "1", "1", "nan"]])
def test_fly_script_bad_input_exits_2(args):
    result = _script("fly.py", "--world", "block", *args, "--json")
    assert result.returncode == 2, result.stderr
    assert result.stderr.strip().startswith("error:") or "error:" in result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("limits", [(1, 1), (2, 3)])
def test_the_tracker_runs_the_configured_iteration_limits(short_plan, block, limits):
    """tracker.yaml's max_iterations and max_outer_iterations bound every step's AL-iLQR solve."""
    planner, _, start, goal = short_plan
    inner, outer = limits
    tracker = dataclasses.replace(TRACKER, max_iterations=inner, max_outer_iterations=outer)
    controller = SafetyController(QUAD, tracker, REPLANNING, planner)
    state = dynamics.hover_state(start)
    controller.reset(state, goal)
    seen = []
    for step in range(40):
        state = dynamics.step(state, controller.command(step * QUAD.dt, state), QUAD)
        seen.append((controller._previous.iterations, controller._previous.outer_iterations))
    assert all(1 <= outer_count <= outer and count <= inner * outer_count for count, outer_count in seen)
    assert max(count for count, _ in seen) == inner  # the inner limit is reached, and is the one set


class _PendingFirst:
    """A plan source that answers "pending" until ``ready`` is set, as the planner node's client does before its answer."""

    def __init__(self, planner: SafetyPlanner):
        self.planner, self.ready = planner, False

    def plan(self, state, goal):
        return self.planner.plan(state, goal) if self.ready else None


def test_a_pending_plan_gives_no_command_then_the_in_process_one(short_plan, block):
    planner, _, start, goal = short_plan
    state = dynamics.hover_state(start)
    source = _PendingFirst(planner)
    controller = _controller(block.sdf, planner=source)
    controller.reset(state, goal)
    assert controller.pending_plan is not None and controller.status == "plan pending"
    assert controller.command(0.0, state) is None and controller.command(0.0, state) is None
    source.ready = True
    reference = _controller(block.sdf, planner=planner)
    reference.reset(state, goal)
    np.testing.assert_array_equal(controller.command(0.0, state), reference.command(0.0, state))
    assert controller.pending_plan is None and controller.status == "tracking"


def test_a_plan_that_arrives_for_an_earlier_step_is_not_flown_from_a_later_one(short_plan, block):
    """The supervisor moved on while the plan was made: the controller plans again from where it is."""
    planner, _, start, goal = short_plan
    source = _PendingFirst(planner)
    controller = _controller(block.sdf, planner=source)
    asked_from = dynamics.hover_state(start)
    controller.reset(asked_from, goal)
    later = dynamics.hover_state(start + np.array([0.3, 0.0, 0.0]))
    source.ready = True
    command = controller.command(1.0, later)
    assert command is not None and controller.status == "tracking"
    assert len(controller.plans) == 2
    np.testing.assert_allclose(controller.plans[-1].states[0, :3], later[:3], atol=1e-9)


def _realtime_controller(sdf, source) -> SafetyController:
    return SafetyController(QUAD, TRACKER, REPLANNING, source, fly_while_planning=True)


def test_flying_while_planning_hovers_at_the_start_then_joins_the_plan_where_the_vehicle_is(short_plan, block):
    """Realtime: every step gets a command; the plan that arrives later is flown from where the vehicle is, not re-made."""
    planner, _, start, goal = short_plan
    source = _PendingFirst(planner)
    controller = _realtime_controller(block.sdf, source)
    state = dynamics.hover_state(start)
    controller.reset(state, goal)
    for step in range(40):  # one second of waiting for the planner
        command = controller.command(step * QUAD.dt, state)
        assert command is not None and np.all(np.isfinite(command))
        state = dynamics.step(state, command, QUAD)
    assert controller.status == "plan pending" and np.linalg.norm(state[:3] - start) < 0.05
    source.ready = True
    for step in range(40, 200):
        state = dynamics.step(state, controller.command(step * QUAD.dt, state), QUAD)
    assert len(controller.plans) == 1 and controller.status == "tracking"
    np.testing.assert_allclose(controller.plans[0].states[0, :3], start, atol=1e-9)  # the plan asked for at the start
    assert np.linalg.norm(state[:3] - goal) < np.linalg.norm(start - goal) - 3.0  # and flown on from there


def test_flying_while_planning_follows_the_old_plan_while_a_replan_is_pending(short_plan, block):
    planner, _, start, goal = short_plan
    source = _PendingFirst(planner)
    source.ready = True
    controller = _realtime_controller(block.sdf, source)
    state = dynamics.hover_state(start)
    controller.reset(state, goal)
    for step in range(40):
        state = dynamics.step(state, controller.command(step * QUAD.dt, state), QUAD)
    source.ready = False
    controller.request_replan()
    asked_from = state.copy()
    reference = controller.plans[0].states
    for step in range(40, 80):
        command = controller.command(step * QUAD.dt, state)
        assert command is not None
        state = dynamics.step(state, command, QUAD)
    assert controller.status == "plan pending"
    assert np.linalg.norm(state[:3] - reference[80, :3]) < 0.3  # still on the first plan, one second later
    source.ready = True
    controller.command(80 * QUAD.dt, state)
    assert len(controller.plans) == 2 and controller.status == "tracking"
    np.testing.assert_allclose(controller.plans[1].states[0, :3], asked_from[:3], atol=1e-6)  # asked at the request


def test_a_handover_far_from_the_old_plan_hovers_where_the_vehicle_is_until_the_new_plan_is_in(short_plan, block):
    """Realtime handover: the tracker was not asked while the learned controller flew, so its old
    reference is wherever it was left; it must not pull the vehicle back there."""
    planner, _, start, goal = short_plan
    source = _PendingFirst(planner)
    source.ready = True
    controller = _realtime_controller(block.sdf, source)
    controller.reset(dynamics.hover_state(start), goal)
    controller.command(0.0, dynamics.hover_state(start))
    source.ready = False
    elsewhere = dynamics.hover_state(start + np.array([0.0, 2.5, 0.0]))  # 2.5 m off the plan's first point
    elsewhere[6:9] = (0.0, 1.0, 0.0)  # still moving away from it at 1 m/s
    controller.request_replan()
    state = elsewhere
    for step in range(1, 81):
        command = controller.command(step * QUAD.dt, state)
        assert command is not None
        state = dynamics.step(state, command, QUAD)
    assert controller.status == "plan pending"
    assert np.linalg.norm(state[6:9]) < 0.2  # braked into a hover
    assert np.linalg.norm(state[:3] - elsewhere[:3]) < 1.5  # near the handover, not back on the old plan
    assert np.linalg.norm(state[:3] - start) > 2.0


# -- the hover after a failed plan, taken up at speed -------------------------------------------


def _open_room(wall_x: float | None = None):
    """A 20 m room of free space centred on the origin (core frame), with a wall across x >= wall_x."""
    from underground_ros.core.mapping.sdf import SignedDistanceField
    from underground_ros.core.mapping.voxels import VoxelGrid

    resolution, lower = 0.2, np.full(3, -10.0)
    occupied = np.ones((100, 100, 100), dtype=bool)
    occupied[5:95, 5:95, 5:95] = False
    if wall_x is not None:
        occupied[int(round((wall_x - lower[0]) / resolution)):, :, :] = True
    return SignedDistanceField.from_grid(VoxelGrid(occupied, lower, resolution))


def test_a_braking_reference_stops_straight_ahead_at_the_deceleration():
    """Against the closed form: from v = 7 m/s at a = 4 m/s^2 it stops v^2 / 2a = 6.125 m on, in v / a = 1.75 s,
    level and at the heading; its positions move at its velocities; at rest it is the hover where the vehicle is."""
    from underground_ros.core.control.braking import braking_reference

    state = dynamics.hover_state(np.array([1.0, 2.0, -3.0]), yaw=0.7)
    direction = np.array([0.6, 0.8, 0.0])
    state[6:9] = 7.0 * direction
    state[4:6] = (0.3, -0.2)
    states = braking_reference(state, 4.0, QUAD.dt)
    np.testing.assert_allclose(states[0, 0:3], state[0:3])
    np.testing.assert_allclose(states[0, 6:9], state[6:9])
    np.testing.assert_allclose(states[-1, 0:3], state[0:3] + 6.125 * direction, atol=1e-9)
    np.testing.assert_allclose(states[-1, 6:12], 0.0, atol=1e-9)
    assert len(states) == int(np.ceil(1.75 / QUAD.dt)) + 1
    assert np.all(states[:, 3] == 0.7) and np.all(states[:, 4:6] == 0.0)
    midpoint_velocity = 0.5 * (states[1:, 6:9] + states[:-1, 6:9])
    np.testing.assert_allclose(np.diff(states[:, 0:3], axis=0), midpoint_velocity * QUAD.dt, atol=1e-9)
    speeds = np.linalg.norm(states[:, 6:9], axis=1)
    assert np.all(np.diff(speeds) <= 1e-12) and np.all(-np.diff(speeds) <= 4.0 * QUAD.dt + 1e-9)
    at_rest = braking_reference(dynamics.hover_state(np.zeros(3), yaw=0.2), 4.0, QUAD.dt)
    np.testing.assert_allclose(at_rest, dynamics.hover_state(np.zeros(3), yaw=0.2)[None, :])


def _fly_failed_handover(field, speed: float, seconds: float = 4.0) -> np.ndarray:
    """Take over a vehicle flying +x at ``speed`` [m/s] with a planner whose plans never converge;
    the states (N, 12) of ``seconds`` of flight."""
    failing = SafetyPlanner(field, QUAD, dataclasses.replace(SCP, max_iterations=1, min_improvement=0.0))
    controller = SafetyController(QUAD, TRACKER, REPLANNING, failing, field=field)
    state = dynamics.hover_state(np.array([-6.0, 0.0, 0.0]))
    state[6] = speed
    controller.reset(state, np.array([-6.0, 6.0, 0.0]))
    assert controller.status.startswith("hover")
    states = [state]
    for step in range(int(round(seconds / QUAD.dt))):
        states.append(dynamics.step(states[-1], controller.command(step * QUAD.dt, states[-1]), QUAD))
    return np.array(states)


def test_a_hover_taken_up_at_speed_brakes_ahead_and_stays_upright():
    """A handover at 7 m/s whose plan fails: the vehicle brakes to rest about v^2 / 2a ahead with
    moderate tilt. Holding the point where the hover began instead pitched vehicles through 90
    degrees and into the floor (Pillars task 6, Tunnels tasks 8 and 12 of the benchmark)."""
    field = _open_room()
    states = _fly_failed_handover(field, 7.0)
    tilt = np.arccos(np.clip(np.cos(states[:, 4]) * np.cos(states[:, 5]), -1.0, 1.0))
    assert tilt.max() < 0.8
    assert field.query(states[:, 0:3]).min() > QUAD.radius
    assert np.linalg.norm(states[-1, 6:9]) < 0.3
    stop = -6.0 + 7.0**2 / (2 * REPLANNING.brake_deceleration)
    assert abs(states[-1, 0] - stop) < 1.0 and np.abs(states[-1, 1:3]).max() < 0.5


def test_a_braking_line_into_rock_brakes_harder_and_stops_before_it():
    """A wall 4.5 m ahead of a 7 m/s handover, inside the 6.1 m the configured deceleration needs:
    the line taken is a harder one that stops clear of it."""
    field = _open_room(wall_x=-1.5)
    states = _fly_failed_handover(field, 7.0)
    assert field.query(states[:, 0:3]).min() > QUAD.radius
    assert states[:, 0].max() < -1.5 - QUAD.radius
    assert np.linalg.norm(states[-1, 6:9]) < 0.3


# -- the hover after a refused plan, close to rock ----------------------------------------------


def _slot(half_width: float):
    """Rock everywhere but a slot |x| < ``half_width`` [m] (core frame) inside a 20 m box."""
    from underground_ros.core.mapping.sdf import SignedDistanceField
    from underground_ros.core.mapping.voxels import VoxelGrid

    resolution, lower = 0.1, np.full(3, -5.0)
    occupied = np.ones((100, 100, 100), dtype=bool)
    centres = lower[0] + (np.arange(100) + 0.5) * resolution
    occupied[np.abs(centres) < half_width, 5:95, 5:95] = False
    return SignedDistanceField.from_grid(VoxelGrid(occupied, lower, resolution))


def test_a_backoff_reference_climbs_the_clearance_to_the_wanted_one_or_the_widest_point():
    """Up the gradient at BACKOFF_SPEED with rising clearance, ending at rest: at the wanted clearance
    where there is room, at the middle of a slot too narrow for it, at once where it is already met."""
    from underground_ros.core.control.braking import BACKOFF_SPEED, backoff_reference

    field = _open_room(wall_x=0.0)
    hover = dynamics.hover_state(np.array([-0.3, 0.5, -1.0]), yaw=0.4)
    wanted = float(field.query(hover[:3])) + 0.2
    states = backoff_reference(hover, field, wanted, 1.0, QUAD.dt)
    clearance = field.query(states[:, :3])
    assert np.all(np.diff(clearance) > 0) and clearance[-1] >= wanted > clearance[-2]
    steps = np.linalg.norm(np.diff(states[:, :3], axis=0), axis=1)
    np.testing.assert_allclose(steps, BACKOFF_SPEED * QUAD.dt)
    assert np.all(np.diff(states[:, 0]) < 0) and np.abs(states[:, 1:3] - hover[1:3]).max() < 1e-6  # straight off the wall
    np.testing.assert_allclose(states[:-1, 6:9], np.diff(states[:, :3], axis=0) / QUAD.dt)
    np.testing.assert_allclose(states[-1, 6:12], 0.0)
    assert np.all(states[:, 3] == 0.4) and np.all(states[:, 4:6] == 0.0)
    short = backoff_reference(hover, field, wanted, 0.05, QUAD.dt)  # the distance bound
    assert len(short) == int(0.05 / (BACKOFF_SPEED * QUAD.dt)) + 1
    np.testing.assert_allclose(backoff_reference(states[-1], field, wanted, 1.0, QUAD.dt), states[-1:])

    slot = _slot(0.3)
    in_slot = dynamics.hover_state(np.array([-0.2, 0.0, 0.0]))
    stuck = backoff_reference(in_slot, slot, 0.45, 1.0, QUAD.dt)
    across = np.stack([np.linspace(-0.3, 0.3, 61), np.zeros(61), np.zeros(61)], axis=1)
    widest = float(slot.query(across).max())
    assert widest < 0.45 and float(slot.query(stuck[-1, :3])) == pytest.approx(widest)  # it stops where it is widest
    assert np.all(np.diff(slot.query(stuck[:, :3])) > 0)


class _AskedFrom:
    """A planner whose plans never converge, recording the states they were asked from."""

    def __init__(self, field):
        self.planner = SafetyPlanner(field, QUAD, dataclasses.replace(SCP, max_iterations=1, min_improvement=0.0,
                                                                     refused_plan_retries=0))
        self.states: list[np.ndarray] = []

    def plan(self, state, goal):
        self.states.append(state.copy())
        return self.planner.plan(state, goal)


def _hover_after_refusals(field, start, replanning=REPLANNING, seconds: float = 2.5):
    """Fly ``seconds`` from rest at ``start`` with plans that are always refused; (states, asked-from states)."""
    planner = _AskedFrom(field)
    controller = SafetyController(QUAD, TRACKER, replanning, planner, field=field)
    states = [dynamics.hover_state(start)]
    controller.reset(states[0], start + np.array([-3.0, 3.0, 0.0]))
    for step in range(int(round(seconds / QUAD.dt))):
        states.append(dynamics.step(states[-1], controller.command(step * QUAD.dt, states[-1]), QUAD))
    return np.array(states), planner.states


def test_the_hover_after_a_refused_plan_near_rock_moves_clear_of_it_and_plans_again_from_there():
    """At rest 0.06 m beyond the radius from a wall, the plan refused: the vehicle hovers its way
    to the margin beyond the radius, straight off the wall and upright, and the retry after 2 s is
    asked from there. Far from rock, or with the back-off turned off, it hovers where it is."""
    field = _open_room(wall_x=0.0)
    start = np.array([-0.35, 0.5, -1.0])
    start[0] += float(field.query(start)) - (QUAD.radius + 0.06)  # 0.06 m beyond r
    wanted = QUAD.radius + REPLANNING.hover_margin_m
    states, asked = _hover_after_refusals(field, start)
    assert len(asked) == 2  # the first plan and the retry after hover_retry_interval_s
    assert float(field.query(asked[0][:3])) == pytest.approx(QUAD.radius + 0.06, abs=1e-6)
    assert float(field.query(asked[1][:3])) > wanted - 0.03
    assert np.linalg.norm(asked[1][6:9]) < 0.1
    assert np.linalg.norm(asked[1][:3] - start) < REPLANNING.hover_margin_m + 0.05  # no further than it needed
    assert np.abs(states[:, 1:3] - start[1:3]).max() < 0.03
    assert field.query(states[:, :3]).min() > QUAD.radius
    tilt = np.arccos(np.clip(np.cos(states[:, 4]) * np.cos(states[:, 5]), -1.0, 1.0))
    assert tilt.max() < 0.15

    _, asked_kept = _hover_after_refusals(field, start, dataclasses.replace(REPLANNING, hover_backoff_max_m=0.0))
    assert np.linalg.norm(asked_kept[1][:3] - start) < 0.02
    far = np.array([-5.0, 0.5, -1.0])
    states_far, asked_far = _hover_after_refusals(field, far)
    assert np.linalg.norm(asked_far[1][:3] - far) < 0.02 and np.abs(states_far[:, :3] - far).max() < 0.02
