"""The fused rollout-and-cost kernel against the torch reference model and cost."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from underground_ros.core.control.costs import CostParams, TrajectoryCost
from underground_ros.core.control.rollout_kernel import FusedRolloutCost
from underground_ros.core.mapping.sdf import SignedDistanceField, signed_distance_transform
from underground_ros.core.mapping.sdf_torch import TorchSdf
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.planning.geodesic import goal_detour_field
from underground_ros.core.vehicle.dynamics import hover_state
from underground_ros.core.vehicle.dynamics_torch import QuadrotorTorch

QUAD = QuadrotorParams()


def random_field(rng: np.random.Generator) -> SignedDistanceField:
    """A box of random size and resolution with rock walls and a few random spherical boulders."""
    resolution = float(rng.choice([0.2, 0.25, 0.5]))
    shape = tuple(int(n) for n in rng.integers(16, 40, size=3))
    index = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1)
    occupied = np.zeros(shape, dtype=bool)
    occupied[[0, -1]] = occupied[:, [0, -1]] = occupied[:, :, [0, -1]] = True
    for _ in range(int(rng.integers(1, 6))):
        centre = rng.uniform(0, shape)
        occupied |= np.linalg.norm(index - centre, axis=-1) < rng.uniform(1.5, 5.0)
    origin = rng.uniform(-5.0, 5.0, size=3)
    return SignedDistanceField(signed_distance_transform(occupied, resolution), origin, resolution)


def reference(field: SignedDistanceField, cost_params: CostParams, starts: np.ndarray, controls: np.ndarray,
              goals: np.ndarray, dtype: torch.dtype) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Costs, clearances and the closest approach to the collision threshold, by the torch model and cost."""
    count = len(controls)
    rows = np.arange(count) % len(starts)
    model = QuadrotorTorch(QUAD, dtype)
    sdf = TorchSdf(field, dtype)
    cost = TrajectoryCost(sdf, QUAD, cost_params)
    state = torch.as_tensor(starts[rows], dtype=dtype)
    sequences = torch.as_tensor(controls, dtype=dtype)
    trajectories = model.rollout(state, sequences)[:, 1:]
    costs = torch.empty(count, dtype=dtype)
    for context, goal in enumerate(goals):  # one goal, and its detour field, at a time
        detour = None
        if cost_params.geodesic:
            detour = TorchSdf(goal_detour_field(field, goal, QUAD.radius, cost_params.geodesic_stride), dtype)
        mine = torch.as_tensor(rows == context)
        costs[mine] = cost(trajectories[mine], sequences[mine], torch.as_tensor(goal, dtype=dtype), detour)
    clearance = sdf.query(trajectories[..., 0:3]) - QUAD.radius
    return (torch.nan_to_num(costs, nan=float("inf")).double().numpy(), clearance.min(-1).values.double().numpy(),
            clearance.abs().min(-1).values.double().numpy())


def random_problem(rng: np.random.Generator, field: SignedDistanceField, contexts: int, count: int, horizon: int,
                   goal_distance: float = 2.0 * QUAD.radius):
    """Random starts, commands and goals whose distance to rock exceeds ``goal_distance`` [m] (2r: geodesic goals must be free)."""
    low, high = field.lower, field.upper
    span = high - low
    # Starts anywhere in the box and up to 10% beyond it (the field outside the grid is rock).
    starts = np.stack([hover_state(rng.uniform(low - 0.1 * span, high + 0.1 * span)) for _ in range(contexts)])
    starts[:, 3:6] += rng.normal(0.0, 0.2, size=(contexts, 3))
    starts[:, 6:9] = rng.normal(0.0, 2.0, size=(contexts, 3))
    starts[:, 9:12] = rng.normal(0.0, 0.5, size=(contexts, 3))
    candidates = rng.uniform(low, high, size=(200 * contexts, 3))
    goals = candidates[field.query(candidates) > goal_distance][:contexts]
    assert len(goals) == contexts
    controls = np.clip(QUAD.hover_command + rng.normal(0.0, 0.4, size=(count, horizon, 4)), QUAD.u_min, QUAD.u_max)
    return starts, controls.astype(np.float32), goals


@pytest.mark.parametrize("seed", range(6))
def test_fused_costs_equal_the_torch_reference_on_random_maps(seed: int) -> None:
    rng = np.random.default_rng(seed)
    field = random_field(rng)
    cost_params = CostParams(yaw_rate_weight=float(rng.choice([0.0, 5.0])), goal_term=str(rng.choice(["geodesic", "euclidean"])),
                             brake_weight=float(rng.choice([0.0, 50.0])), brake_lookahead=seed % 2 == 1,
                             tilt_weight=200.0 if seed % 3 == 0 else 0.0, goal_relative_barrier=seed % 3 != 1)
    # Euclidean goals may lie closer to rock than the barrier's margin, where the goal-relative
    # barrier narrows it, down to its floor.
    goal_distance = 2.0 * QUAD.radius if cost_params.geodesic else QUAD.radius + 0.02
    starts, controls, goals = random_problem(rng, field, contexts=4, count=256, horizon=int(rng.integers(5, 51)),
                                             goal_distance=goal_distance)
    costs, clearances = FusedRolloutCost(field, QUAD, cost_params).costs_and_clearances(starts, controls, goals)
    # The kernel computes in float64: against the float64 reference it agrees to rounding; the
    # float32 reference carries its own rounding (positions off by up to 1e-5 m after 50 steps,
    # which the steep barrier turns into relative cost errors of a few 1e-5; the braking term
    # reads the field's gradient, which jumps at cell faces, so a rollout that grazes a face
    # within that rounding may differ by a few 1e-4, and by up to about 1e-3 with the look-ahead,
    # which reads the field a second away along the velocity).
    float32_tolerance = (2e-3 if cost_params.brake_lookahead else 1e-3) if cost_params.brake_weight > 0 else 1e-4
    for dtype, tolerance in ((torch.float64, 1e-8), (torch.float32, float32_tolerance)):
        expected, expected_clearance, closest = reference(field, cost_params, starts, controls, goals, dtype)
        # The collision term is a step function of the clearance: a rollout that passes within
        # rounding of the threshold may legitimately count one step more or less.
        decided = closest > 1e-4
        assert decided.mean() > 0.9
        np.testing.assert_allclose(costs[decided], expected[decided], rtol=tolerance)
        if dtype == torch.float64:
            np.testing.assert_allclose(clearances, expected_clearance, rtol=tolerance, atol=tolerance)
    assert np.median(np.abs(costs[decided] / expected[decided] - 1.0)) < 1e-5  # float32: typically far below


def test_costs_are_periodic_in_roll_and_pitch() -> None:
    """The Euler angles are not wrapped (a vehicle that looped has r_x near 2 pi): the same rollout costs the same."""
    rng = np.random.default_rng(12)
    field = random_field(rng)
    starts, controls, goals = random_problem(rng, field, contexts=4, count=256, horizon=30)
    looped = starts.copy()
    looped[:, 4:6] += rng.integers(-2, 3, size=(4, 2)) * 2.0 * np.pi
    fused = FusedRolloutCost(field, QUAD, CostParams(tilt_weight=200.0, tilt_limit=0.3, brake_lookahead=True))
    costs, looped_costs = fused(starts, controls, goals), fused(looped, controls, goals)
    finite = np.isfinite(costs)
    assert finite.mean() > 0.9 and (np.isfinite(looped_costs) == finite).all()
    np.testing.assert_allclose(looped_costs[finite], costs[finite], rtol=1e-6)


def test_float64_controls_give_the_same_costs_as_float32_ones() -> None:
    rng = np.random.default_rng(11)
    field = random_field(rng)
    starts, controls, goals = random_problem(rng, field, contexts=1, count=64, horizon=20)
    fused = FusedRolloutCost(field, QUAD, CostParams())
    np.testing.assert_array_equal(fused(starts, controls, goals), fused(starts, controls.astype(np.float64), goals))


def test_sequences_pair_with_contexts_by_index_modulo_the_context_count() -> None:
    rng = np.random.default_rng(3)
    field = random_field(rng)
    starts, controls, goals = random_problem(rng, field, contexts=3, count=12, horizon=15)
    fused = FusedRolloutCost(field, QUAD, CostParams())
    together = fused(starts, controls, goals)
    for row in range(3):
        alone = fused(starts[row], controls[row::3], goals[row])
        np.testing.assert_array_equal(together[row::3], alone)


def test_a_diverged_rollout_costs_infinity_and_a_clear_one_is_finite() -> None:
    rng = np.random.default_rng(5)
    field = random_field(rng)
    starts, controls, goals = random_problem(rng, field, contexts=1, count=2, horizon=30)
    controls = controls.astype(np.float64)
    controls[1] = 1e200  # the squared commands overflow: the body rates leave the finite numbers
    costs, clearances = FusedRolloutCost(field, QUAD, CostParams()).costs_and_clearances(starts, controls, goals)
    assert np.isfinite(costs[0]) and costs[1] == np.inf and clearances[1] == -np.inf


def test_each_weight_reaches_the_kernel() -> None:
    """Doubling any one weight changes the cost exactly as the reference says it should."""
    rng = np.random.default_rng(8)
    field = random_field(rng)
    starts, controls, goals = random_problem(rng, field, contexts=2, count=32, horizon=25)
    base = CostParams(yaw_rate_weight=1.0, tilt_weight=1.0, brake_lookahead=True)
    for name in [field.name for field in dataclasses.fields(CostParams) if field.type == "float"]:
        changed = dataclasses.replace(base, **{name: 2.0 * getattr(base, name)})
        costs = FusedRolloutCost(field, QUAD, changed)(starts, controls, goals)
        expected, _, closest = reference(field, changed, starts, controls, goals, torch.float64)
        decided = closest > 1e-4
        np.testing.assert_allclose(costs[decided], expected[decided], rtol=1e-8, err_msg=name)


def test_mismatched_shapes_are_refused() -> None:
    field = random_field(np.random.default_rng(0))
    fused = FusedRolloutCost(field, QUAD, CostParams())
    with pytest.raises(ValueError):
        fused(np.zeros((2, 12)), np.zeros((3, 5, 4)), np.zeros((2, 3)))
    with pytest.raises(ValueError):
        fused(np.zeros(12), np.zeros((3, 5)), np.zeros(3))
