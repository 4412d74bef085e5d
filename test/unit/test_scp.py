"""SCP against references: finite differences, stock cvxpy, a fresh compile, scipy on the true model."""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import numpy as np
import pytest
import scipy.optimize

from underground_ros.core.errors import InputError
from underground_ros.core.params import QuadrotorParams, ScpParams
from underground_ros.core.planning.corridor import sphere_signed_distance
from underground_ros.core.planning.scp import (
    ConvexSubproblem,
    ScpPlanner,
    initial_guess,
    jacobian_sparsity,
    knot_count,
    knot_jacobians,
    knot_step,
    resample_path,
    to_control_rate,
)
from underground_ros.core.vehicle.dynamics import hover_control, hover_state, rollout, step, step_jacobians

MODEL = QuadrotorParams()
SCP = ScpParams()
K = SCP.knot_substeps
HUGE_SPHERE = (np.zeros((1, 3)), np.array([1000.0]))  # contains everything: no navigation limit
# Two spheres whose union is an L-shaped corridor (z = 0 plane, NED): the straight line from
# START_L to GOAL_L leaves it, the polyline PATH_L stays inside.
CENTERS_L = np.array([[1.0, 0.0, 0.0], [2.0, 2.0, 0.0]])
RADII_L = np.array([1.2, 1.2])
START_L, GOAL_L = np.zeros(3), np.array([2.0, 3.0, 0.0])
PATH_L = np.array([START_L, [1.0, 0.0, 0.0], [1.5, 1.0, 0.0], [2.0, 2.0, 0.0], GOAL_L])


def random_points(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Generic states (angles within 0.6 rad, moderate rates) and commands in (0.5, 3.5)."""
    scale = np.r_[np.full(3, 5.0), np.full(3, 0.6), np.full(3, 2.0), np.full(3, 1.0)]
    return rng.uniform(-1, 1, size=(count, 12)) * scale, rng.uniform(0.5, 3.5, size=(count, 4))


# ----------------------------------------------------------------------------------------------
# (e) knot model
# ----------------------------------------------------------------------------------------------


def test_knot_step_is_the_composition_of_model_steps():
    states, controls = random_points(np.random.default_rng(1), 6)
    expected = states.copy()
    for _ in range(K):
        expected = step(expected, controls, MODEL)
    np.testing.assert_array_equal(knot_step(states, controls, MODEL, K), expected)
    next_states, _, _ = knot_jacobians(states, controls, MODEL, K)
    np.testing.assert_array_equal(next_states, expected)


@pytest.mark.parametrize("substeps", [1, 4])
def test_knot_jacobians_match_central_differences(substeps):
    states, controls = random_points(np.random.default_rng(2), 5)
    _, a_matrices, b_matrices = knot_jacobians(states, controls, MODEL, substeps)
    eps = 1e-6
    for index in range(len(states)):
        s, u = states[index], controls[index]
        a_fd = np.stack(
            [
                (knot_step(s + eps * e, u, MODEL, substeps) - knot_step(s - eps * e, u, MODEL, substeps))
                / (2 * eps)
                for e in np.eye(12)
            ],
            axis=1,
        )
        b_fd = np.stack(
            [
                (knot_step(s, u + eps * e, MODEL, substeps) - knot_step(s, u - eps * e, MODEL, substeps))
                / (2 * eps)
                for e in np.eye(4)
            ],
            axis=1,
        )
        np.testing.assert_allclose(a_matrices[index], a_fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(b_matrices[index], b_fd, rtol=1e-6, atol=1e-8)


def test_jacobian_sparsity_covers_every_nonzero():
    pattern = jacobian_sparsity(MODEL, K)
    states, controls = random_points(np.random.default_rng(3), 200)
    _, a_matrices, b_matrices = knot_jacobians(states, controls, MODEL, K)
    joint = np.concatenate([a_matrices, b_matrices], axis=2)
    assert not np.any(joint[:, ~pattern])
    assert pattern.sum() < pattern.size  # the model's structure leaves zeros to exploit


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------


def test_horizon_follows_the_path_length_and_is_clipped():
    assert knot_count(50.0, SCP, MODEL) == 251  # 50 m at 2 m/s in 0.1 s knots, plus one
    assert knot_count(1.0, SCP, MODEL) == SCP.min_knots
    assert knot_count(1e4, SCP, MODEL) == SCP.max_knots
    with pytest.raises(InputError):
        knot_count(-1.0, SCP, MODEL)


def test_initial_guess_is_the_resampled_path_at_hover():
    path = np.array([[0.0, 0, 0], [3.0, 0, 0], [3.0, 4.0, 0]])
    points = resample_path(path, 8)
    np.testing.assert_allclose(np.linalg.norm(np.diff(points, axis=0), axis=1), 1.0)
    start, goal = hover_state(path[0]), hover_state(path[-1])
    states, controls = initial_guess(path, start, goal, 8, MODEL)
    np.testing.assert_allclose(states[:, :3], points)
    assert not np.any(states[:, 3:])
    np.testing.assert_allclose(controls, np.tile(hover_control(MODEL), (7, 1)))


def test_sphere_signed_distance_is_the_papers_D():
    distance = sphere_signed_distance(np.array([[1.0, 0.0, 0.0], [2.0, 3.0, 0.0]]), CENTERS_L, RADII_L)
    np.testing.assert_allclose(distance, [[1.2, 1.2 - np.sqrt(5.0)], [1.2 - np.sqrt(10.0), 0.2]])


def test_bad_inputs_are_refused():
    planner = ScpPlanner(SCP, MODEL)
    with pytest.raises(InputError):
        planner.plan(np.zeros(3), np.ones(3), PATH_L, CENTERS_L, RADII_L)  # start must be (12,)
    with pytest.raises(InputError):
        planner.plan(hover_state(START_L), GOAL_L, PATH_L, CENTERS_L, RADII_L[:1])
    with pytest.raises(InputError):
        planner.optimize(np.zeros((5, 12)), np.zeros((5, 4)), CENTERS_L, RADII_L)


# ----------------------------------------------------------------------------------------------
# (b) the compiled problem
# ----------------------------------------------------------------------------------------------


def test_fast_cone_formatting_gives_stock_cvxpy_problem_data():
    """ScpClarabel's O(nnz) re-ordering against cvxpy's own, entry for entry."""
    pattern = jacobian_sparsity(MODEL, K)
    ours = ConvexSubproblem(7, 3, SCP, proximal_weight=0.1, jacobian_pattern=pattern)
    stock = ConvexSubproblem(7, 3, SCP, proximal_weight=0.1, jacobian_pattern=pattern, solver=cp.CLARABEL)
    rng = np.random.default_rng(4)
    for mine, theirs in zip(ours.problem.parameters(), stock.problem.parameters(), strict=True):
        assert mine.name() == theirs.name()
        mine.value = theirs.value = rng.uniform(0.1, 1.0, size=mine.shape)
    data_ours, _, _ = ours.problem.get_problem_data(ours.solver)
    data_stock, _, _ = stock.problem.get_problem_data(cp.CLARABEL)
    for key in ("A", "b", "c", "P"):
        left, right = data_ours[key], data_stock[key]
        left = left.toarray() if hasattr(left, "toarray") else np.asarray(left)
        right = right.toarray() if hasattr(right, "toarray") else np.asarray(right)
        np.testing.assert_array_equal(left, right)
    assert str(data_ours["dims"]) == str(data_stock["dims"])


def test_compiled_problem_is_dpp_and_a_resolve_matches_a_fresh_build():
    scp = dataclasses.replace(SCP, max_iterations=3)
    horizon = 12
    cached = ScpPlanner(scp, MODEL)
    first = cached.plan(
        hover_state([0.0, 0.0, 0.0]),
        [1.0, 0.5, 0.0],
        np.array([[0.0, 0, 0], [1.0, 0.5, 0]]),
        *HUGE_SPHERE,
        horizon=horizon,
    )
    subproblem, reused = cached.subproblem(horizon)
    assert reused and subproblem.is_dpp()
    assert first.compile_s > 0 and not first.reused_compiled
    assert subproblem.problem._cache.param_prog is not None  # cvxpy's compiled parameter map

    # A different task of the same horizon: new start, goal, corridor, so every parameter changes.
    start, goal = hover_state([0.0, 0.0, 0.0]), np.array([0.8, -0.6, -0.4])
    centers, radii = np.array([[0.0, 0.0, 0.0], [0.8, -0.6, -0.4]]), np.array([0.9, 0.9])
    path = np.stack([start[:3], goal])
    again = cached.plan(start, goal, path, centers, radii, horizon=horizon)
    fresh = ScpPlanner(scp, MODEL).plan(start, goal, path, centers, radii, horizon=horizon)
    assert again.reused_compiled and again.compile_s == 0.0 and not fresh.reused_compiled
    assert cached.cached_horizons() == [horizon]
    np.testing.assert_allclose(again.objective_history, fresh.objective_history, rtol=1e-6)
    scale = np.abs(fresh.states).max()
    np.testing.assert_allclose(again.states, fresh.states, rtol=1e-6, atol=1e-6 * scale)
    np.testing.assert_allclose(again.controls, fresh.controls, rtol=1e-6, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# (a) no obstacles: constraints, dynamics, and the optimum of the true nonlinear problem
# ----------------------------------------------------------------------------------------------


def shooting_reference(start: np.ndarray, goal: np.ndarray, horizon: int) -> float:
    """min_u J over the TRUE model: single shooting with SLSQP, exact gradients, s_T = s_goal.

    Decision variables are the (T-1) x 4 knot controls, each held for K model steps, so this is
    the SCP problem without slacks, trust regions or linearisation (the huge sphere makes the
    corridor inactive, and its nav term is constant). Gradients come from the provided
    ``dynamics.step_jacobians`` by forward sensitivities, independently of the SCP module.
    """
    goal_state, start_state = hover_state(goal), hover_state(start)

    def shoot(flat):
        controls = flat.reshape(horizon - 1, 4)
        state, sensitivity = start_state.copy(), np.zeros((12, flat.size))
        states, sensitivities = [state], [sensitivity]
        for knot in range(horizon - 1):
            for _ in range(K):
                a_matrix, b_matrix = step_jacobians(state, controls[knot], MODEL)
                sensitivity = a_matrix @ sensitivity
                sensitivity[:, 4 * knot : 4 * knot + 4] += b_matrix
                state = step(state, controls[knot], MODEL)
            states.append(state)
            sensitivities.append(sensitivity)
        return np.array(states), np.array(sensitivities)

    memo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def evaluate(flat):
        key = flat.tobytes()
        if key not in memo:
            memo.clear()
            memo[key] = shoot(flat)
        return memo[key]

    def objective(flat):
        states, _ = evaluate(flat)
        return SCP.weight_distance * np.sum((states - goal_state) ** 2) + SCP.weight_control * np.sum(flat**2)

    def gradient(flat):
        states, sensitivities = evaluate(flat)
        return (
            2 * SCP.weight_distance * np.einsum("ti,tij->j", states - goal_state, sensitivities)
            + 2 * SCP.weight_control * flat
        )

    terminal = {
        "type": "eq",
        "fun": lambda flat: evaluate(flat)[0][-1] - goal_state,
        "jac": lambda flat: evaluate(flat)[1][-1],
    }
    start_controls = np.tile(hover_control(MODEL), (horizon - 1, 1)).ravel()
    solution = scipy.optimize.minimize(
        objective,
        start_controls,
        jac=gradient,
        method="SLSQP",
        bounds=[(MODEL.u_min, MODEL.u_max)] * start_controls.size,
        constraints=[terminal],
        options={"maxiter": 500, "ftol": 1e-12},
    )
    assert solution.success, solution.message
    assert np.abs(terminal["fun"](solution.x)).max() < 1e-8
    return float(solution.fun)


def test_obstacle_free_plan_is_feasible_and_matches_the_nonlinear_optimum():
    start, goal, horizon = np.zeros(3), np.array([2.0, 1.0, -0.5]), 15
    # Run to a tight optimum, without the (extra) speed and tilt limits, so that the comparison
    # with the paper's unconstrained nonlinear reference is meaningful.
    params = dataclasses.replace(SCP, min_improvement=1e-6, max_speed=100.0, max_tilt_rad=3.0)
    result = ScpPlanner(params, MODEL).plan(
        hover_state(start), goal, np.stack([start, goal]), *HUGE_SPHERE, horizon=horizon
    )
    assert result.converged and result.status == "converged"
    assert result.states.shape == (horizon, 12) and result.controls.shape == (horizon - 1, 4)
    # Constraints: fixed ends, control bounds, corridor, slack bound and its schedule.
    np.testing.assert_allclose(result.states[0], hover_state(start), atol=1e-7)
    np.testing.assert_allclose(result.states[-1], hover_state(goal), atol=1e-7)
    assert np.all(result.controls >= MODEL.u_min) and np.all(result.controls <= MODEL.u_max)
    assert result.corridor_violation_m == 0.0
    assert max(result.slack_excess_history[-1:]) <= 1e-7
    assert (
        result.max_dynamics_slack
        <= SCP.max_dynamics_slack * SCP.max_dynamics_slack_decay ** (result.iterations - 1) + 1e-8
    )
    # The plan is (nearly) exact for the true model with piecewise-constant controls.
    assert result.max_knot_defect < 1e-4
    assert result.max_position_residual < 1e-3
    # The paper's J (without the constant nav floor and the slack) against scipy on the TRUE
    # model from hover: the same local optimum (the SCP's knots carry a 1e-5 slack).
    goal_state = hover_state(goal)
    achieved = SCP.weight_distance * np.sum((result.states - goal_state) ** 2) + SCP.weight_control * np.sum(
        result.controls**2
    )
    reference = shooting_reference(start, goal, horizon)
    assert achieved == pytest.approx(reference, rel=1e-3)


# ----------------------------------------------------------------------------------------------
# (c) an L-shaped two-sphere corridor
# ----------------------------------------------------------------------------------------------


def test_l_corridor_plan_stays_in_the_union_of_spheres():
    straight = np.linspace(START_L, GOAL_L, 50)
    assert (
        sphere_signed_distance(straight, CENTERS_L, RADII_L).max(axis=1).min() < -0.05
    )  # the shortcut leaves it
    assert sphere_signed_distance(resample_path(PATH_L, 200), CENTERS_L, RADII_L).max(axis=1).min() > 0.0

    planner = ScpPlanner(SCP, MODEL)
    start = hover_state(START_L)
    result = planner.plan(start, GOAL_L, PATH_L, CENTERS_L, RADII_L)
    assert result.horizon == SCP.min_knots
    np.testing.assert_allclose(result.states[0], start, atol=1e-7)
    np.testing.assert_allclose(result.states[-1], hover_state(GOAL_L), atol=1e-7)
    inside = sphere_signed_distance(result.states[:, :3], CENTERS_L, RADII_L).max(axis=1)
    tolerance = np.log(planner.local_spheres) / SCP.navigation_sigma + 1e-6  # smooth-max slack
    assert inside.min() >= -tolerance
    assert result.max_knot_defect < 1e-2

    # Without the corridor the same task cuts the corner: the constraint is what kept it inside.
    free = planner.plan(start, GOAL_L, PATH_L, *HUGE_SPHERE)
    assert sphere_signed_distance(free.states[:, :3], CENTERS_L, RADII_L).max(axis=1).min() < -0.05


# ----------------------------------------------------------------------------------------------
# (d) non-convergence, and the model-rate expansion
# ----------------------------------------------------------------------------------------------


def test_one_iteration_is_flagged_not_converged():
    planner = ScpPlanner(dataclasses.replace(SCP, max_iterations=1), MODEL)
    result = planner.plan(hover_state(START_L), GOAL_L, PATH_L, CENTERS_L, RADII_L)
    assert not result.converged and result.status == "max_iterations"
    assert result.iterations == result.returned_iteration == 1
    assert len(result.objective_history) == len(result.solve_s) == 1
    assert result.max_knot_defect > 1e-3  # one iteration is far from dynamically feasible


def test_to_control_rate_expands_the_plan():
    start, goal = np.zeros(3), np.array([1.0, 0.0, -0.5])
    result = ScpPlanner(dataclasses.replace(SCP, max_iterations=4), MODEL).plan(
        hover_state(start), goal, np.stack([start, goal]), *HUGE_SPHERE, horizon=10
    )
    states, controls = to_control_rate(result, MODEL)
    assert states.shape == ((result.horizon - 1) * K + 1, 12) and controls.shape == (
        (result.horizon - 1) * K,
        4,
    )
    np.testing.assert_array_equal(controls[::K], result.controls)
    np.testing.assert_array_equal(states[::K], result.states)
    for knot in range(result.horizon - 1):  # inside an interval, exact model steps from its knot
        piece = rollout(result.states[knot], controls[knot * K : (knot + 1) * K], MODEL)
        np.testing.assert_allclose(states[knot * K : (knot + 1) * K], piece[:-1])
    open_loop, _ = to_control_rate(result, MODEL, from_knots=False)
    np.testing.assert_allclose(open_loop, rollout(result.states[0], controls, MODEL))
    assert np.abs(open_loop[::K] - result.states).max() == pytest.approx(result.max_dynamics_residual)


def test_an_infeasible_first_subproblem_returns_the_initial_guess_flagged():
    """The start lies outside every sphere: the navigation constraint cannot hold at knot 1."""
    start, goal = np.zeros(3), np.array([1.0, 0.0, 0.0])
    result = ScpPlanner(SCP, MODEL).plan(
        hover_state(start), goal, np.stack([start, goal]), [[5.0, 0.0, 0.0]], [1.0], horizon=10
    )
    assert not result.converged and result.status == "solver_infeasible"
    assert result.iterations == result.returned_iteration == 0 and np.isnan(result.objective)
    np.testing.assert_allclose(result.states[:, :3], resample_path(np.stack([start, goal]), 10))
