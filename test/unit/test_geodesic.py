"""The goal's distance through free space and its detour field, against brute-force references."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from underground_ros.core.control.costs import CostParams, TrajectoryCost
from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField, signed_distance_transform
from underground_ros.core.mapping.sdf_torch import TorchSdf
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.planning.geodesic import GoalDetourCache, geodesic_distances, goal_detour_field

QUAD = QuadrotorParams()
RADIUS = QUAD.radius


def field_of(occupied: np.ndarray, resolution: float = 0.25) -> SignedDistanceField:
    return SignedDistanceField(signed_distance_transform(occupied, resolution), np.zeros(3), resolution)


def boxed(shape: tuple[int, int, int]) -> np.ndarray:
    occupied = np.zeros(shape, dtype=bool)
    occupied[[0, -1]] = occupied[:, [0, -1]] = occupied[:, :, [0, -1]] = True
    return occupied


def brute_force_lengths(blocked: np.ndarray, seed: tuple[int, int, int]) -> np.ndarray:
    """scipy's Dijkstra on the explicit 26-connected graph of the free nodes [node]."""
    shape = blocked.shape
    index = np.arange(blocked.size).reshape(shape)
    rows, cols, weights = [], [], []
    for offset in itertools.product((-1, 0, 1), repeat=3):
        if offset == (0, 0, 0):
            continue
        source = tuple(slice(max(0, -o), n - max(0, o)) for o, n in zip(offset, shape, strict=True))
        target = tuple(slice(max(0, o), n - max(0, -o)) for o, n in zip(offset, shape, strict=True))
        usable = ~blocked[source] & ~blocked[target]
        rows.append(index[source][usable])
        cols.append(index[target][usable])
        weights.append(np.full(int(usable.sum()), np.linalg.norm(offset)))
    graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(blocked.size,) * 2)
    return dijkstra(graph.tocsr(), indices=int(np.ravel_multi_index(seed, shape))).reshape(shape)


@pytest.mark.parametrize("seed", range(4))
def test_geodesic_lengths_equal_a_brute_force_dijkstra_on_random_caves(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in rng.integers(10, 18, size=3))
    occupied = boxed(shape)
    grid = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1)
    for _ in range(4):
        occupied |= np.linalg.norm(grid - rng.uniform(0, shape), axis=-1) < rng.uniform(1.0, 3.0)
    field = field_of(occupied)
    free = np.argwhere(field.values > 2 * RADIUS)
    goal = field.origin + free[rng.integers(len(free))] * field.resolution + rng.uniform(-0.05, 0.05, 3)
    for stride in (1, 2):
        lengths, node = geodesic_distances(field, goal, RADIUS, stride)
        blocked = field.values[::stride, ::stride, ::stride] <= RADIUS
        expected = brute_force_lengths(blocked, node) * field.resolution * stride
        np.testing.assert_allclose(lengths, expected, rtol=1e-12)


def test_the_detour_is_zero_in_open_space_and_the_way_around_behind_a_wall() -> None:
    """A wall across a room with one gap: behind it the detour is the way through the gap."""
    occupied = boxed((41, 41, 9))
    occupied[20, :, :] = True
    occupied[20, 30:35, 2:7] = False  # the gap, y in [7.5, 8.5] m at 0.25 m
    field = field_of(occupied)
    goal = np.array([2.5, 2.5, 1.0])
    detour = goal_detour_field(field, goal, RADIUS, stride=1)
    assert detour.reachable_fraction == 1.0
    assert np.all(detour.values >= 0.0)
    same_side = np.array([[1.0, 8.0, 1.0], [4.0, 1.0, 1.5], [3.0, 6.0, 1.0]])
    np.testing.assert_allclose(detour.query(same_side), 0.0, atol=1e-6)
    behind = np.array([7.5, 2.5, 1.0])  # straight through the wall: 5 m; around: via the gap
    gap = np.array([5.0, 8.0, 1.0])
    around = np.linalg.norm(behind - gap) + np.linalg.norm(gap - goal)
    straight = np.linalg.norm(behind - goal)
    # The grid path is at least the true way around and at most 8.3% longer (the 26-connected
    # metric's worst direction); the straight line here is along an axis, where it is exact.
    assert around - straight - 0.1 <= detour.query(behind) <= 1.083 * around - straight
    # The detour grows the further one stands from the gap on the far side.
    assert detour.query(np.array([7.5, 1.0, 1.0])) > detour.query(np.array([7.5, 6.0, 1.0]))


def test_a_goal_in_rock_is_refused_in_one_line() -> None:
    occupied = boxed((12, 12, 12))
    occupied[:7] = True
    field = field_of(occupied)
    with pytest.raises(InputError, match="no free node"):
        goal_detour_field(field, np.array([0.6, 1.5, 1.5]), RADIUS)


def test_the_cache_computes_each_goal_once_and_evicts_the_least_recently_used() -> None:
    field = field_of(boxed((16, 16, 16)))
    cache = GoalDetourCache(field, RADIUS, stride=2, capacity=2)
    a, b, c = np.full(3, 1.0), np.full(3, 2.0), np.full(3, 2.5)
    rows = cache.indices(np.stack([a, b, a]))
    assert rows[0] == rows[2] != rows[1] and cache.computed == 2
    cache.indices(a)
    cache.indices(c)  # evicts b, the least recently used
    assert cache.computed == 3
    cache.indices(a)
    assert cache.computed == 3
    cache.indices(b)
    assert cache.computed == 4
    with pytest.raises(ValueError, match="distinct goals"):
        cache.indices(np.stack([a, b, c]))


def _finite_difference_check(cost: TrajectoryCost, states: torch.Tensor, controls: torch.Tensor, goal: torch.Tensor,
                             detour: TorchSdf | None, index: list[int]) -> None:
    """Autograd of the running cost against central differences in the state components ``index``."""
    states = states.clone().requires_grad_(True)
    cost.running(states, controls, goal, detour).sum().backward()
    step = 1e-6
    for i in index:
        shift = torch.zeros_like(states)
        shift[..., i] = step
        with torch.no_grad():
            numeric = (cost.running(states + shift, controls, goal, detour)
                       - cost.running(states - shift, controls, goal, detour)) / (2 * step)
        np.testing.assert_allclose(states.grad[..., i].numpy(), numeric.numpy(), rtol=1e-5, atol=1e-6, err_msg=f"state {i}")


@pytest.mark.parametrize("lookahead", [False, True])
def test_the_braking_and_detour_terms_have_the_gradient_finite_differences_give(lookahead: bool) -> None:
    occupied = boxed((41, 41, 9))
    occupied[20, :30, :] = True
    field = field_of(occupied)
    goal = torch.tensor([2.5, 2.5, 1.0], dtype=torch.float64)
    params = dataclasses.replace(CostParams(brake_lookahead=lookahead), control_weight=0.0)
    cost = TrajectoryCost(TorchSdf(field, torch.float64), QUAD, params)
    detour = TorchSdf(goal_detour_field(field, goal.numpy(), RADIUS, stride=1), torch.float64)
    rng = np.random.default_rng(2)
    states = torch.zeros((64, 12), dtype=torch.float64)
    # Off the cell faces (0.25 m grid), where the trilinear interpolant is smooth.
    states[:, 0:3] = torch.as_tensor(rng.integers([4, 4, 2], [36, 36, 6], size=(64, 3)) * 0.25 + 0.125
                                     + rng.uniform(-0.08, 0.08, size=(64, 3)))
    states[:, 6:9] = torch.as_tensor(rng.normal(0.0, 3.0, size=(64, 3)))
    controls = torch.full((64, 4), QUAD.hover_command, dtype=torch.float64)
    braking = cost.running(states, controls, goal) - TrajectoryCost(
        cost.sdf, QUAD, dataclasses.replace(params, brake_weight=0.0)).running(states, controls, goal)
    assert (braking > 0).sum() >= 10  # the check exercises the term
    assert (detour.interpolate(states[:, 0:3]) > 0.1).sum() >= 10
    _finite_difference_check(cost, states, controls, goal, detour, [0, 1, 2, 6, 7, 8])


def test_braking_charges_flying_at_rock_and_spares_flying_along_it() -> None:
    field = field_of(boxed((41, 41, 41)))
    cost = TrajectoryCost(TorchSdf(field, torch.float64), QUAD, CostParams())
    state = torch.zeros((2, 12), dtype=torch.float64)
    state[:, 0:3] = torch.tensor([1.0, 5.0, 5.0])  # 0.875 m from the wall at x = 0.125
    state[0, 6] = -4.0  # at the wall
    state[1, 7] = 4.0  # along it
    controls = torch.full((2, 4), QUAD.hover_command, dtype=torch.float64)
    goal = torch.tensor([1.0, 9.0, 5.0], dtype=torch.float64)
    toward, along = cost.running(state, controls, goal)
    no_brake = TrajectoryCost(cost.sdf, QUAD, dataclasses.replace(CostParams(), brake_weight=0.0)).running(state, controls, goal)
    assert along == pytest.approx(float(no_brake[1]))
    # v_n = 4 m/s: 0.8 m reacting + 2 m braking against 0.625 m of room.
    shortfall = 4.0 * 0.2 + 16.0 / 8.0 - (0.875 - RADIUS)
    assert float(toward - no_brake[0]) == pytest.approx(50.0 * shortfall**2, rel=0.02)


def test_the_look_ahead_charges_the_rock_ahead_that_is_not_the_nearest() -> None:
    """Down a corridor at a wall 3 m ahead: the nearest rock is the side wall, which the plain
    braking term spares; the look-ahead charges the stopping point's depth in the end wall."""
    occupied = boxed((41, 41, 41))
    field = field_of(occupied)  # walls at 0.125 and 9.875 m along each axis (0.25 m cells)
    state = torch.zeros((1, 12), dtype=torch.float64)
    state[0, 0:3] = torch.tensor([1.0, 6.875, 5.0])  # 0.875 m from the side wall, 3 m from the end wall
    state[0, 7] = 6.0  # towards the end wall at y = 9.875
    controls = torch.full((1, 4), QUAD.hover_command, dtype=torch.float64)
    goal = torch.tensor([1.0, 1.0, 5.0], dtype=torch.float64)

    def braking(lookahead: bool) -> float:
        with_brake = TrajectoryCost(TorchSdf(field, torch.float64), QUAD, CostParams(brake_lookahead=lookahead))
        without = TrajectoryCost(with_brake.sdf, QUAD, CostParams(brake_weight=0.0))
        return float(with_brake.running(state, controls, goal) - without.running(state, controls, goal))

    assert braking(False) == pytest.approx(0.0)
    # Stopping from 6 m/s takes 1.2 m reacting + 4.5 m braking: 2.7 m into the wall, plus r.
    assert braking(True) == pytest.approx(50.0 * (5.7 - 3.0 + RADIUS) ** 2, rel=0.02)


def test_head_on_at_a_flat_wall_the_look_ahead_equals_the_plain_braking_term() -> None:
    field = field_of(boxed((41, 41, 41)))
    state = torch.zeros((3, 12), dtype=torch.float64)
    state[:, 0:3] = torch.tensor([5.0, 5.0, 2.0])  # 1.875 m above the floor at z = 0.125
    state[:, 8] = -torch.tensor([4.0, 5.0, 6.0])  # head-on at it; the stopping points lie beyond the grid (rock)
    controls = torch.full((3, 4), QUAD.hover_command, dtype=torch.float64)
    goal = torch.tensor([5.0, 5.0, 5.0], dtype=torch.float64)
    plain, ahead = (TrajectoryCost(TorchSdf(field, torch.float64), QUAD, CostParams(brake_lookahead=flag))
                    .running(state, controls, goal) for flag in (False, True))
    assert (plain > 10.0).all()
    np.testing.assert_allclose(ahead.numpy(), plain.numpy(), rtol=1e-6)


def test_attitude_terms_are_periodic_in_roll_and_pitch_and_quadratic_near_upright() -> None:
    """The Euler angles are not wrapped: after a full roll an upright vehicle costs what it did before."""
    field = field_of(boxed((41, 41, 41)))
    params = CostParams(tilt_weight=200.0, tilt_limit=0.5)
    cost = TrajectoryCost(TorchSdf(field, torch.float64), QUAD, params)
    goal = torch.tensor([5.0, 5.0, 5.0], dtype=torch.float64)
    rng = np.random.default_rng(4)
    states = torch.zeros((32, 12), dtype=torch.float64)
    states[:, 0:3] = goal + torch.as_tensor(rng.uniform(-0.5, 0.5, size=(32, 3)))  # inside R_stop
    states[:, 4:6] = torch.as_tensor(rng.uniform(-1.5, 1.5, size=(32, 2)))
    controls = torch.full((32, 4), QUAD.hover_command, dtype=torch.float64)
    turns = torch.as_tensor(rng.integers(-3, 4, size=(32, 2)) * 2.0 * np.pi)
    flipped = states.clone()
    flipped[:, 4:6] += turns
    np.testing.assert_allclose(cost.running(flipped, controls, goal).numpy(), cost.running(states, controls, goal).numpy(),
                               rtol=1e-9)
    # Near upright the attitude part is w_att (r_x^2 + r_y^2), as before it was made periodic.
    level = states.clone()
    level[:, 4:6] = 0.0
    small = level.clone()
    small[:, 4:6] = torch.as_tensor(rng.uniform(-0.01, 0.01, size=(32, 2)))
    smoothed_distance = torch.sqrt((level[:, 0:3] - goal).square().sum(-1) + params.goal_smoothing**2)
    gate = torch.clamp(1.0 - smoothed_distance / params.stop_radius, min=0.0)
    difference = cost.running(small, controls, goal) - cost.running(level, controls, goal)
    np.testing.assert_allclose(difference.numpy(), (gate * small[:, 4:6].square().sum(-1) * params.attitude_weight).numpy(),
                               rtol=1e-3, atol=1e-12)


def test_the_tilt_term_charges_only_beyond_the_limit_with_the_gradient_finite_differences_give() -> None:
    field = field_of(boxed((41, 41, 41)))
    params = dataclasses.replace(CostParams(tilt_weight=200.0, tilt_limit=0.6), control_weight=0.0)
    cost = TrajectoryCost(TorchSdf(field, torch.float64), QUAD, params)
    untilted = TrajectoryCost(cost.sdf, QUAD, dataclasses.replace(params, tilt_weight=0.0))
    goal = torch.tensor([5.0, 5.0, 5.0], dtype=torch.float64)
    states = torch.zeros((64, 12), dtype=torch.float64)
    states[:, 0:3] = torch.tensor([2.0, 2.0, 2.0])  # far from the goal: no stop terms
    rng = np.random.default_rng(7)
    states[:, 4:6] = torch.as_tensor(rng.uniform(-2.0, 2.0, size=(64, 2)))
    controls = torch.full((64, 4), QUAD.hover_command, dtype=torch.float64)
    tilt = torch.arccos(torch.cos(states[:, 4]) * torch.cos(states[:, 5]))
    charged = cost.running(states, controls, goal) - untilted.running(states, controls, goal)
    expected = 200.0 * torch.clamp(np.cos(0.6) - torch.cos(tilt), min=0.0).square()
    np.testing.assert_allclose(charged.numpy(), expected.numpy(), rtol=1e-9, atol=1e-12)
    assert (charged[tilt < 0.6] == 0).all() and (charged[tilt > 0.7] > 0).all()
    _finite_difference_check(cost, states, controls, goal, None, [4, 5])
