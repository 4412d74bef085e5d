"""Gaussian MPPI (Algorithm 1) and the shared trajectory cost."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from underground_ros.core.control.costs import CostParams, TrajectoryCost
from underground_ros.core.control.mppi import MppiController, MppiParams
from underground_ros.core.evaluation.episode import EpisodeRules, fly_episode
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.sdf_torch import TorchSdf
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.params import QuadrotorParams, load_params
from underground_ros.core.paths import CONFIG_DIR
from underground_ros.core.vehicle import dynamics

QUAD = QuadrotorParams()
CONFIG = CONFIG_DIR / "mppi.yaml"


@pytest.fixture(scope="module")
def room() -> SignedDistanceField:
    """A 10 m cube of free space centred on the origin, 0.2 m voxels."""
    occupied = np.ones((60, 60, 60), dtype=bool)
    occupied[5:55, 5:55, 5:55] = False
    return SignedDistanceField.from_grid(VoxelGrid(occupied, np.full(3, -5.9), 0.2))


@pytest.fixture(scope="module")
def cost(room) -> TrajectoryCost:
    return TrajectoryCost(TorchSdf(room), QUAD, load_params(CostParams, "cost", CONFIG))


def test_config_loads_table_ii_values():
    params = load_params(MppiParams, "mppi", CONFIG)
    assert (params.samples, params.horizon, params.temperature) == (1024, 50, 20.0)
    assert params.variance_fraction == 0.25


def test_cost_shapes_and_leading_dimensions(cost):
    states = torch.zeros(7, 5, 12)
    controls = torch.full((7, 5, 4), QUAD.hover_command)
    goal = torch.tensor([1.0, 0.0, 0.0])
    assert cost(states, controls, goal).shape == (7,)
    assert cost.running(states, controls, goal).shape == (7, 5)
    assert cost(states[None], controls[None], goal).shape == (1, 7)


def test_goal_term_vanishes_at_rest_at_the_goal_and_grows_with_distance(cost):
    hover = torch.full((1, 1, 4), QUAD.hover_command)
    goal = torch.tensor([1.0, 2.0, -1.0])
    at_goal = torch.zeros(1, 1, 12)
    at_goal[..., :3] = goal
    assert float(cost(at_goal, hover, goal)) == pytest.approx(0.0, abs=1e-5)
    away = at_goal.clone()
    away[..., 0] += 2.0
    farther = at_goal.clone()
    farther[..., 0] += 3.0
    assert 0 < float(cost(away, hover, goal)) < float(cost(farther, hover, goal))
    moving = at_goal.clone()
    moving[..., 6] = 1.0
    assert float(cost(moving, hover, goal)) > 0.0  # it must want to stop there


def test_collision_penalty_inside_the_radius_and_barrier_near_it(cost):
    params = cost.params
    hover = torch.full((3, 1, 4), QUAD.hover_command)
    goal = torch.zeros(3)
    states = torch.zeros(3, 1, 12)
    # The wall face is at x = 4.9 (free voxels 5..54 with centres -4.9 .. 4.9, edges +-0.1 beyond).
    wall = float(cost.sdf.query(torch.tensor([0.0, 0.0, 0.0]))) + 0.0  # distance from the centre
    states[0, 0, 0] = wall - QUAD.radius - 0.5 * params.barrier_margin  # inside the barrier band
    states[1, 0, 0] = wall - 0.5 * QUAD.radius  # closer than r: collision
    states[2, 0, 0] = 0.0
    goal_terms = params.goal_weight * (torch.sqrt(states[:, 0, 0] ** 2 + params.goal_smoothing**2) - params.goal_smoothing)
    extra = cost(states, hover, goal) - goal_terms
    assert float(extra[2]) == pytest.approx(0.0, abs=1e-4)
    assert 0.0 < float(extra[0]) < params.barrier_weight
    assert float(extra[1]) >= params.collision_cost


def test_cost_is_differentiable_through_the_barrier(cost):
    states = torch.zeros(1, 1, 12)
    states[0, 0, 0] = 4.5
    states.requires_grad_(True)
    cost(states, torch.full((1, 1, 4), QUAD.hover_command), torch.zeros(3)).sum().backward()
    assert torch.isfinite(states.grad).all() and float(states.grad[0, 0, 0]) > 0  # pushed away from the wall


def _controller(room, seed, samples=256):
    params = MppiParams(samples=samples, horizon=20)
    return MppiController(room, QUAD, params, load_params(CostParams, "cost", CONFIG), torch.Generator().manual_seed(seed))


def test_same_seed_gives_the_same_commands_and_all_stay_in_bounds(room):
    goal = np.array([2.0, 0.0, 0.0])
    runs = []
    for seed in (3, 3, 4):
        controller = _controller(room, seed)
        state = dynamics.hover_state(np.zeros(3))
        controller.reset(state, goal)
        commands = []
        for step_index in range(15):
            command = controller.command(step_index * QUAD.dt, state)
            assert command.shape == (4,)
            assert np.all(command >= QUAD.u_min) and np.all(command <= QUAD.u_max)
            commands.append(command)
            state = dynamics.step(state, command, QUAD)
        runs.append(np.array(commands))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])


def test_reset_restores_the_hover_warm_start(room):
    controller = _controller(room, 0, samples=64)
    state = dynamics.hover_state(np.zeros(3))
    controller.reset(state, np.array([2.0, 0.0, 0.0]))
    controller.command(0.0, state)
    controller.reset(state, np.array([2.0, 0.0, 0.0]))
    np.testing.assert_allclose(controller._mean.numpy(), QUAD.hover_command, rtol=1e-6)


def test_mppi_flies_a_short_hop_in_an_open_room(room):
    params = load_params(MppiParams, "mppi", CONFIG)
    controller = MppiController(room, QUAD, params, load_params(CostParams, "cost", CONFIG), torch.Generator().manual_seed(0))
    start, goal = np.array([-3.5, 0.0, 0.0]), np.array([3.5, 0.0, 1.0])
    result = fly_episode(controller, start, goal, room, QUAD, EpisodeRules(time_limit_s=20.0))
    assert not result.collision
    assert result.success, result.metrics()


def test_yaw_rate_term_charges_only_the_excess_over_the_free_rate(room):
    base = load_params(CostParams, "cost", CONFIG)
    assert base.yaw_rate_weight == 0.0  # off in the shipped config (the results were flown so)
    weighted = TrajectoryCost(TorchSdf(room), QUAD, dataclasses.replace(base, yaw_rate_weight=5.0, yaw_rate_free=1.0))
    unweighted = TrajectoryCost(TorchSdf(room), QUAD, base)
    goal = torch.tensor([4.0, 0.0, 0.0])  # beyond the stop radius: c_stop does not see the rates
    rates = torch.tensor([0.0, 0.5, -1.0, 1.5, -3.0, 8.0], dtype=torch.float64)
    states = torch.zeros(len(rates), 1, 12, dtype=torch.float64)
    states[:, 0, 11] = rates
    controls = torch.full((len(rates), 1, 4), QUAD.hover_command, dtype=torch.float64)
    extra = weighted(states, controls, goal) - unweighted(states, controls, goal)
    expected = 5.0 * torch.clamp(rates.abs() - 1.0, min=0.0) ** 2
    torch.testing.assert_close(extra, expected, atol=1e-9, rtol=0.0)
    spun = states.clone()
    spun[:, 0, 11] = 50.0
    torch.testing.assert_close(unweighted(spun, controls, goal), unweighted(states, controls, goal))  # off: yaw is free


def test_with_the_yaw_rate_term_mppi_flies_the_hop_without_spinning(room):
    params = load_params(MppiParams, "mppi", CONFIG)
    cost = dataclasses.replace(load_params(CostParams, "cost", CONFIG), yaw_rate_weight=5.0, yaw_rate_free=1.0)
    controller = MppiController(room, QUAD, params, cost, torch.Generator().manual_seed(0))
    start, goal = np.array([-3.5, 0.0, 0.0]), np.array([3.5, 0.0, 1.0])
    result = fly_episode(controller, start, goal, room, QUAD, EpisodeRules(time_limit_s=20.0))
    assert result.success and not result.collision, result.metrics()
    assert np.abs(result.states[:, 11]).max() < 2.0  # [rad/s]


# A goal in a corner of the room, 2r from both walls as stored tasks' goals may be (the walls' faces
# are 0.5125 m away by the field's interpolant).
CORNER_GOAL = np.array([4.45, 4.45, 0.0])


def test_the_hover_cost_is_lowest_at_a_goal_near_rock(room):
    """With the goal-relative barrier the cost of hovering has its minimum at the goal itself; a plain
    barrier margin puts the minimum away from the walls (the mutation check)."""
    base = load_params(CostParams, "cost", CONFIG)
    offsets = np.linspace(-0.2, 0.2, 41)
    grid_x, grid_y = (axis.ravel() for axis in np.meshgrid(offsets, offsets, indexing="ij"))
    states = torch.zeros(len(grid_x), 1, 12, dtype=torch.float64)
    states[:, 0, 0] = torch.as_tensor(CORNER_GOAL[0] + grid_x)
    states[:, 0, 1] = torch.as_tensor(CORNER_GOAL[1] + grid_y)
    hover = torch.full((len(grid_x), 1, 4), QUAD.hover_command, dtype=torch.float64)
    lowest = {}
    for relative in (True, False):
        cost = TrajectoryCost(TorchSdf(room, torch.float64), QUAD, dataclasses.replace(base, goal_relative_barrier=relative))
        best = int(cost(states, hover, torch.as_tensor(CORNER_GOAL)).argmin())
        lowest[relative] = np.hypot(grid_x[best], grid_y[best])
    assert lowest[True] == pytest.approx(0.0, abs=1e-9)
    assert lowest[False] > 0.03


def _settled_fraction(room, settle_radius: float) -> float:
    """The share of the last 3 s of a 6 s hover on CORNER_GOAL spent within the r/2 success radius."""
    params = MppiParams(samples=256, horizon=50, settle_radius=settle_radius)
    controller = MppiController(room, QUAD, params, load_params(CostParams, "cost", CONFIG), torch.Generator().manual_seed(0))
    state = dynamics.hover_state(CORNER_GOAL)
    controller.reset(state, CORNER_GOAL)
    distances = []
    for step in range(240):
        state = dynamics.step(state, controller.command(step * QUAD.dt, state), QUAD)
        distances.append(np.linalg.norm(state[0:3] - CORNER_GOAL))
    return float((np.array(distances[120:]) <= 0.5 * QUAD.radius).mean())


def test_mppi_settles_on_a_goal_near_rock_with_its_settling_variance(room):
    """Within settle_radius the proposal narrows; at the paper's sigma = 1 throughout, the samples that reach
    the walls weigh the hover away from them (the mutation check)."""
    assert _settled_fraction(room, settle_radius=0.5) > 0.95
    assert _settled_fraction(room, settle_radius=0.0) < 0.8
