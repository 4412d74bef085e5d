"""AL-iLQR against reference solutions: finite-horizon LQR, a cvxpy QP, scipy on a nonlinear system."""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np
import pytest
import scipy.optimize

from underground_ros.core.control.ilqr import (
    AlIlqr,
    DiscreteDynamics,
    IlqrSettings,
    _Subproblem,
    shift_sequence,
    tracking_weights,
)
from underground_ros.core.control.riccati import riccati_pass
from underground_ros.core.errors import InputError
from underground_ros.core.params import TrackerParams

HORIZON = 25  # states s_1..s_T


def random_system(
    rng: np.random.Generator, n_state: int = 5, n_control: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """A random (A, B) with spectral radius 0.95."""
    a_matrix = rng.normal(size=(n_state, n_state))
    a_matrix *= 0.95 / np.max(np.abs(np.linalg.eigvals(a_matrix)))
    return a_matrix, rng.normal(size=(n_state, n_control))


def random_weights(rng: np.random.Generator, n_state: int, n_control: int) -> tuple[np.ndarray, ...]:
    """Dense symmetric positive definite Q, Q_T, R (not diagonal, to catch transposes)."""

    def spd(size: int, scale: float) -> np.ndarray:
        root = rng.normal(size=(size, size))
        return scale * (root @ root.T / size + 0.5 * np.eye(size))

    return spd(n_state, 1.0), spd(n_state, 10.0), spd(n_control, 0.5)


def lqr_reference(a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference):
    """Time-varying affine LQR with the paper's conventions (no 1/2 on l_t, 1/2 on l_T).

    V_t(s) = s'P s + 2 p's + const; P_T = Q_T / 2, p_T = -Q_T r_T / 2;
    u_t = K_t s_t + k_t with K = -H^-1 B'PA, k = -H^-1 B'p, H = R + B'PB;
    P <- Q + A'PA + A'PB K, p <- -Q r_t + (A + B K)' p.
    """
    horizon = reference.shape[0]
    p_matrix = 0.5 * q_final
    p_vector = -0.5 * q_final @ reference[-1]
    gains, offsets = [], []
    for t in range(horizon - 2, -1, -1):
        hessian = r_matrix + b_matrix.T @ p_matrix @ b_matrix
        gain = -np.linalg.solve(hessian, b_matrix.T @ p_matrix @ a_matrix)
        offset = -np.linalg.solve(hessian, b_matrix.T @ p_vector)
        p_vector = -q_matrix @ reference[t] + (a_matrix + b_matrix @ gain).T @ p_vector
        p_matrix = q_matrix + a_matrix.T @ p_matrix @ a_matrix + a_matrix.T @ p_matrix @ b_matrix @ gain
        p_matrix = 0.5 * (p_matrix + p_matrix.T)
        gains.append(gain)
        offsets.append(offset)
    gains, offsets = gains[::-1], offsets[::-1]
    state = state0.copy()
    controls = []
    for gain, offset in zip(gains, offsets, strict=True):
        control = gain @ state + offset
        controls.append(control)
        state = a_matrix @ state + b_matrix @ control
    return np.array(controls), np.array(gains)


def qp_reference(a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference, u_min=None, u_max=None):
    """The same problem as a cvxpy QP solved with Clarabel."""
    horizon, n_state = reference.shape
    n_control = b_matrix.shape[1]
    states = cp.Variable((horizon, n_state))
    controls = cp.Variable((horizon - 1, n_control))
    root_q = np.linalg.cholesky(q_matrix)
    root_final = np.linalg.cholesky(q_final)
    root_r = np.linalg.cholesky(r_matrix)
    objective = (
        cp.sum_squares((states[:-1] - reference[:-1]) @ root_q)
        + cp.sum_squares(controls @ root_r)
        + 0.5 * cp.sum_squares((states[-1] - reference[-1]) @ root_final)
    )
    constraints = [states[0] == state0, states[1:] == states[:-1] @ a_matrix.T + controls @ b_matrix.T]
    if u_min is not None:
        constraints += [controls >= u_min, controls <= u_max]
    problem = cp.Problem(cp.Minimize(objective), constraints)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*CPP backend.*")
        problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert problem.status == cp.OPTIMAL
    return controls.value, problem.value


def relative_error(value: np.ndarray, reference: np.ndarray) -> float:
    return float(np.linalg.norm(value - reference) / np.linalg.norm(reference))


@pytest.fixture(scope="module")
def lti_problem():
    rng = np.random.default_rng(7)
    a_matrix, b_matrix = random_system(rng)
    q_matrix, q_final, r_matrix = random_weights(rng, 5, 2)
    state0 = rng.normal(size=5)
    reference = np.cumsum(rng.normal(scale=0.3, size=(HORIZON, 5)), axis=0)
    return a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference


def double_integrator(dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Two decoupled double integrators: state [x, y, vx, vy], control [ax, ay]."""
    a_matrix = np.eye(4)
    a_matrix[0, 2] = a_matrix[1, 3] = dt
    b_matrix = np.zeros((4, 2))
    b_matrix[2, 0] = b_matrix[3, 1] = dt
    return a_matrix, b_matrix


@pytest.fixture(scope="module")
def constrained_problem():
    """A double integrator asked to jump 3 m in 2.5 s with |a| <= 1.5: saturates for many steps."""
    a_matrix, b_matrix = double_integrator()
    q_matrix = np.diag([4.0, 4.0, 0.2, 0.2])
    q_final = np.diag([50.0, 50.0, 5.0, 5.0])
    r_matrix = 0.05 * np.eye(2)
    state0 = np.zeros(4)
    reference = np.zeros((HORIZON, 4))
    reference[:, 0] = 3.0
    reference[:, 1] = -1.0
    bounds = (np.array([-1.5, -0.8]), np.array([1.5, 0.8]))
    return a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference, bounds


def test_unconstrained_lti_matches_lqr_and_qp(lti_problem):
    a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference = lti_problem
    solver = AlIlqr(DiscreteDynamics.linear(a_matrix, b_matrix), q_matrix, q_final, r_matrix, -1e6, 1e6)
    result = solver.solve(state0, reference, np.zeros((HORIZON - 1, 2)))

    lqr_controls, lqr_gains = lqr_reference(
        a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference
    )
    qp_controls, qp_cost = qp_reference(a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference)
    assert relative_error(lqr_controls, qp_controls) < 1e-6  # the two references agree
    assert relative_error(result.controls, lqr_controls) < 1e-8
    assert relative_error(result.controls, qp_controls) < 1e-6
    assert result.cost == pytest.approx(qp_cost, rel=1e-7)
    # The feedback gains are the LQR gains, and the feedforward is spent.
    np.testing.assert_allclose(result.feedback_gains, lqr_gains, rtol=1e-8, atol=1e-10)
    assert np.max(np.abs(result.feedforward)) < 1e-8
    # A linear-quadratic problem is solved by one Newton step (the second pass only confirms it).
    assert result.converged and result.iterations == 2 and result.outer_iterations == 1
    assert result.max_violation == 0.0


def test_paper_cost_convention(lti_problem):
    """l_t has no 1/2 and l_T has one, exactly as the paper writes them."""
    a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference = lti_problem
    solver = AlIlqr(DiscreteDynamics.linear(a_matrix, b_matrix), q_matrix, q_final, r_matrix, -1.0, 1.0)
    rng = np.random.default_rng(1)
    controls = rng.uniform(-1.0, 1.0, size=(HORIZON - 1, 2))
    states = solver.dynamics.rollout(state0, controls)
    expected = sum(
        (states[t] - reference[t]) @ q_matrix @ (states[t] - reference[t])
        + controls[t] @ r_matrix @ controls[t]
        for t in range(HORIZON - 1)
    ) + 0.5 * (states[-1] - reference[-1]) @ q_final @ (states[-1] - reference[-1])
    zeros = np.zeros((HORIZON - 1, 2))
    assert solver.tracking_cost(states, controls, reference, zeros) == pytest.approx(expected, rel=1e-12)
    # Inside the box with zero multipliers the AL terms vanish; outside they are
    # lambda'c + mu/2 |c|^2 on the violated components.
    assert solver.augmented_cost(
        states, controls, reference, zeros, np.zeros((HORIZON - 1, 4)), 3.0
    ) == pytest.approx(expected, rel=1e-12)
    pushed = controls.copy()
    pushed[0, 0] = 1.5
    states = solver.dynamics.rollout(state0, pushed)
    lam = np.zeros((HORIZON - 1, 4))
    lam[0, 0] = 2.0
    base = solver.tracking_cost(states, pushed, reference, zeros)
    assert solver.augmented_cost(states, pushed, reference, zeros, lam, 3.0) == pytest.approx(
        base + 2.0 * 0.5 + 0.5 * 3.0 * 0.5**2, rel=1e-12
    )


def test_active_bounds_match_constrained_qp(constrained_problem):
    a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference, (u_min, u_max) = constrained_problem
    settings = IlqrSettings(max_iterations=20, max_outer_iterations=8)
    solver = AlIlqr(
        DiscreteDynamics.linear(a_matrix, b_matrix), q_matrix, q_final, r_matrix, u_min, u_max, settings
    )
    result = solver.solve(state0, reference, np.zeros((HORIZON - 1, 2)))

    qp_controls, qp_cost = qp_reference(
        a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference, u_min, u_max
    )
    saturated = np.isclose(qp_controls, u_min, atol=1e-6) | np.isclose(qp_controls, u_max, atol=1e-6)
    assert saturated.any(axis=1).sum() >= 5  # the bounds really are active
    assert result.converged
    assert result.max_violation <= settings.constraint_tolerance
    assert np.all(result.controls >= u_min) and np.all(result.controls <= u_max)
    assert relative_error(result.controls, qp_controls) < 1e-4
    assert result.cost == pytest.approx(qp_cost, rel=1e-5)
    # Complementarity: multipliers only on the saturated bounds.
    upper, lower = result.multipliers[:, :2], result.multipliers[:, 2:]
    assert np.all(upper[~np.isclose(qp_controls, u_max, atol=1e-3)] == 0.0)
    assert np.all(lower[~np.isclose(qp_controls, u_min, atol=1e-3)] == 0.0)
    # The policy reproduces the nominal on the nominal and never leaves the box.
    np.testing.assert_allclose(result.policy(0, state0), result.controls[0], atol=1e-6)
    far = result.policy(3, result.states[3] + 100.0)
    assert np.all(far >= u_min) and np.all(far <= u_max)


def pendulum(dt: float = 0.05) -> DiscreteDynamics:
    """Damped pendulum, state [theta, omega], torque u: theta'' = -10 sin(theta) - 0.1 omega + u."""

    def step(state: np.ndarray, control: np.ndarray) -> np.ndarray:
        theta, omega = state
        return np.array([theta + dt * omega, omega + dt * (-10.0 * np.sin(theta) - 0.1 * omega + control[0])])

    def jacobians_batch(states: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        count = states.shape[0]
        a_batch = np.zeros((count, 2, 2))
        a_batch[:, 0, 0] = 1.0
        a_batch[:, 0, 1] = dt
        a_batch[:, 1, 0] = -10.0 * dt * np.cos(states[:, 0])
        a_batch[:, 1, 1] = 1.0 - 0.1 * dt
        b_batch = np.zeros((count, 2, 1))
        b_batch[:, 1, 0] = dt
        return a_batch, b_batch

    return DiscreteDynamics(step=step, jacobians_batch=jacobians_batch)


def test_nonlinear_pendulum_monotone_and_matches_scipy():
    dynamics = pendulum()
    horizon = 40
    reference = np.zeros((horizon, 2))
    reference[:, 0] = 1.0  # swing to 1 rad and hold (10 sin 1 = 8.4): the start saturates
    q_matrix, q_final, r_matrix = np.diag([10.0, 0.1]), np.diag([100.0, 1.0]), np.array([[0.01]])
    u_min, u_max = -9.0, 9.0
    settings = IlqrSettings(max_iterations=30, max_outer_iterations=8)
    solver = AlIlqr(dynamics, q_matrix, q_final, r_matrix, u_min, u_max, settings)
    result = solver.solve(np.zeros(2), reference, np.zeros((horizon - 1, 1)))

    for costs in result.cost_history:
        assert np.all(np.diff(costs) <= 1e-12 * max(1.0, abs(costs[0])))  # L_A never increases
    assert result.cost_history[0][-1] < 0.5 * result.cost_history[0][0]
    assert result.converged
    assert np.all(result.controls >= u_min) and np.all(result.controls <= u_max)
    saturated = np.isclose(result.controls, u_max, atol=1e-3)
    assert 3 <= saturated.sum() < horizon - 10  # the bound is active, but not everywhere
    np.testing.assert_allclose(result.states, dynamics.rollout(np.zeros(2), result.controls), atol=1e-12)

    # Reference: the same bounded problem by single shooting with L-BFGS-B.
    zeros = np.zeros((horizon - 1, 1))

    def objective(flat: np.ndarray) -> float:
        controls = flat.reshape(horizon - 1, 1)
        return solver.tracking_cost(dynamics.rollout(np.zeros(2), controls), controls, reference, zeros)

    reference_solution = scipy.optimize.minimize(
        objective,
        np.zeros(horizon - 1),
        method="L-BFGS-B",
        bounds=[(u_min, u_max)] * (horizon - 1),
        options={"maxiter": 5000, "maxfun": 100_000, "ftol": 1e-15, "gtol": 1e-11},
    )
    assert result.cost <= reference_solution.fun * (1.0 + 1e-7)
    assert relative_error(result.controls.ravel(), reference_solution.x) < 1e-4


def test_warm_start_needs_fewer_iterations(constrained_problem):
    a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference, (u_min, u_max) = constrained_problem
    dynamics = DiscreteDynamics.linear(a_matrix, b_matrix)
    settings = IlqrSettings(max_iterations=20, max_outer_iterations=8)
    solver = AlIlqr(dynamics, q_matrix, q_final, r_matrix, u_min, u_max, settings)
    cold = solver.solve(state0, reference, np.zeros((HORIZON - 1, 2)))
    again = solver.solve(state0, reference, cold.controls, multipliers=cold.multipliers, penalty=cold.penalty)
    assert again.converged and again.iterations < cold.iterations and again.outer_iterations == 1
    np.testing.assert_allclose(again.controls, cold.controls, atol=1e-6)

    # Receding horizon: apply the first control, shift everything by one step.
    state1 = dynamics.step(state0, cold.controls[0])
    shifted_reference = shift_sequence(reference)
    cold_shifted = solver.solve(state1, shifted_reference, np.zeros((HORIZON - 1, 2)))
    warm_shifted = solver.solve(
        state1,
        shifted_reference,
        shift_sequence(cold.controls),
        multipliers=shift_sequence(cold.multipliers),
        penalty=cold.penalty,
    )
    assert warm_shifted.converged and cold_shifted.converged
    assert warm_shifted.iterations < cold_shifted.iterations
    np.testing.assert_allclose(warm_shifted.controls, cold_shifted.controls, atol=1e-3)


def test_single_iteration_knob_and_clipping(constrained_problem):
    a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference, (u_min, u_max) = constrained_problem
    solver = AlIlqr(DiscreteDynamics.linear(a_matrix, b_matrix), q_matrix, q_final, r_matrix, u_min, u_max)
    result = solver.solve(
        state0, reference, np.zeros((HORIZON - 1, 2)), max_iterations=1, max_outer_iterations=1
    )
    assert result.iterations == 1 and result.outer_iterations == 1 and not result.converged
    assert result.max_violation > 0.0  # one penalised step overshoots the bounds ...
    assert np.all(result.controls >= u_min) and np.all(result.controls <= u_max)  # ... clipped away
    np.testing.assert_allclose(result.states, solver.dynamics.rollout(state0, result.controls), atol=1e-12)
    assert result.penalty == pytest.approx(10.0)  # multipliers and penalty advanced for the next call
    assert np.any(result.multipliers > 0.0)


def test_tracking_weights_are_table_ii():
    q_matrix, q_final, r_matrix = tracking_weights(TrackerParams())
    np.testing.assert_array_equal(np.diag(q_matrix), [5.0] * 3 + [1.0] * 9)
    np.testing.assert_array_equal(np.diag(q_final), [100.0] * 3 + [10.0] * 9)
    np.testing.assert_array_equal(r_matrix, np.eye(4))
    assert np.count_nonzero(q_matrix - np.diag(np.diag(q_matrix))) == 0
    settings = IlqrSettings.from_params(TrackerParams())
    assert (settings.max_iterations, settings.max_outer_iterations) == (3, 2)  # per control step, warm-started
    assert (settings.penalty_initial, settings.penalty_scaling, settings.constraint_tolerance) == (
        1.0,
        10.0,
        1e-4,
    )


def test_shift_sequence_and_input_checks(lti_problem):
    values = np.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(shift_sequence(values), [[2, 3], [4, 5], [4, 5]])
    np.testing.assert_array_equal(shift_sequence(values, 0), values)
    a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference = lti_problem
    solver = AlIlqr(DiscreteDynamics.linear(a_matrix, b_matrix), q_matrix, q_final, r_matrix, -1.0, 1.0)
    with pytest.raises(InputError):
        solver.solve(state0, reference, np.zeros((HORIZON, 2)))
    with pytest.raises(InputError):
        AlIlqr(solver.dynamics, q_matrix, q_final, r_matrix, 1.0, -1.0)
    controls = np.zeros((len(reference) - 1, 2))
    bad_reference = reference.copy()
    bad_reference[3, 0] = np.nan
    with pytest.raises(InputError, match="finite"):
        solver.solve(state0, bad_reference, controls)
    with pytest.raises(InputError, match="u_ref"):
        solver.solve(state0, reference, controls, u_ref=np.zeros(3))


def test_regularised_backward_pass_reduces_to_riccati(lti_problem):
    """The full (Tassa) update used when rho > 0 equals the exact Riccati update as rho -> 0."""
    a_matrix, b_matrix, q_matrix, q_final, r_matrix, state0, reference = lti_problem
    solver = AlIlqr(DiscreteDynamics.linear(a_matrix, b_matrix), q_matrix, q_final, r_matrix, -0.5, 0.5)
    controls = np.random.default_rng(3).uniform(-1.0, 1.0, size=(HORIZON - 1, 2))  # some violate
    states = solver.dynamics.rollout(state0, controls)
    lam = np.zeros((HORIZON - 1, 4))
    lam[::3, 1] = 0.7
    problem = _Subproblem(state0, reference, np.zeros((HORIZON - 1, 2)), lam, 5.0)
    exact_gains, exact_ff, exact_expected, rho = solver._backward(states, controls, problem, 0.0)
    assert rho == 0.0
    tiny_gains, tiny_ff, tiny_expected, _ = solver._backward(states, controls, problem, 1e-12)
    np.testing.assert_allclose(tiny_gains, exact_gains, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(tiny_ff, exact_ff, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(tiny_expected, exact_expected, rtol=1e-8)
    # Predicted decrease of a Newton step on a quadratic model: dV2 = -dV1 / 2 < 0 < -dV1.
    assert exact_expected[0] < 0.0 and exact_expected[1] == pytest.approx(-0.5 * exact_expected[0])


@pytest.mark.parametrize("rho", [0.0, 0.3])
def test_compiled_riccati_pass_equals_the_textbook_recursion(rho):
    """The compiled backward pass against Tassa et al.'s update, written out in numpy, on a time-varying system."""
    rng = np.random.default_rng(5)
    steps, n_state, n_control = 17, 6, 3
    a_batch = np.eye(n_state) + rng.normal(scale=0.1, size=(steps, n_state, n_state))
    b_batch = rng.normal(scale=0.3, size=(steps, n_state, n_control))
    cost_terms = np.zeros((steps, n_state + n_control, n_state + 1))
    for t in range(steps):
        root = rng.normal(size=(n_state, n_state))
        cost_terms[t, :n_state, :n_state] = root @ root.T / n_state
    cost_terms[:, :, n_state] = rng.normal(size=(steps, n_state + n_control))
    cost_terms[:, n_state:, :n_state] = rng.normal(scale=0.05, size=(steps, n_control, n_state))  # l_ux
    cost_uu = np.stack([np.diag(rng.uniform(0.5, 2.0, n_control)) for _ in range(steps)])
    value_final = np.concatenate([2.0 * np.eye(n_state), rng.normal(size=(n_state, 1))], axis=1)

    solutions = np.empty((steps, n_control, n_state + 1))
    ok, dv1, dv2 = riccati_pass(a_batch, b_batch, cost_terms, cost_uu, value_final, rho, solutions)

    v_xx, v_x = value_final[:, :n_state], value_final[:, n_state]
    expected_dv1 = expected_dv2 = 0.0
    for t in range(steps - 1, -1, -1):
        a, b = a_batch[t], b_batch[t]
        q_xx = cost_terms[t, :n_state, :n_state] + a.T @ v_xx @ a
        q_x = cost_terms[t, :n_state, n_state] + a.T @ v_x
        q_ux = cost_terms[t, n_state:, :n_state] + b.T @ v_xx @ a
        q_u = cost_terms[t, n_state:, n_state] + b.T @ v_x
        q_uu = cost_uu[t] + b.T @ v_xx @ b
        regularised = np.linalg.inv(q_uu + rho * np.eye(n_control))
        gain, feedforward = -regularised @ q_ux, -regularised @ q_u
        np.testing.assert_allclose(-solutions[t, :, :n_state], gain, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(-solutions[t, :, n_state], feedforward, rtol=1e-9, atol=1e-11)
        v_x = q_x + gain.T @ q_uu @ feedforward + gain.T @ q_u + q_ux.T @ feedforward
        v_xx = q_xx + gain.T @ q_uu @ gain + gain.T @ q_ux + q_ux.T @ gain
        v_xx = 0.5 * (v_xx + v_xx.T)
        expected_dv1 += feedforward @ q_u
        expected_dv2 += 0.5 * feedforward @ q_uu @ feedforward
    assert ok
    assert dv1 == pytest.approx(expected_dv1, rel=1e-9) and dv2 == pytest.approx(expected_dv2, rel=1e-9)


def test_the_riccati_pass_reports_an_indefinite_q_uu():
    steps, n_state, n_control = 4, 2, 1
    solutions = np.empty((steps, n_control, n_state + 1))
    cost_uu = np.full((steps, 1, 1), -1.0)  # negative curvature in u: not positive definite
    ok, _, _ = riccati_pass(np.tile(np.eye(2), (steps, 1, 1)), np.zeros((steps, 2, 1)),
                            np.zeros((steps, 3, 3)), cost_uu, np.zeros((2, 3)), 0.0, solutions)
    assert not ok
    ok, _, _ = riccati_pass(np.tile(np.eye(2), (steps, 1, 1)), np.zeros((steps, 2, 1)),
                            np.zeros((steps, 3, 3)), cost_uu, np.zeros((2, 3)), 2.0, solutions)
    assert ok  # rho = 2 makes Q_uu + rho I = 1
