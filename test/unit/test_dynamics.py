"""Properties of the Appendix quadrotor model (underground_ros.core.vehicle.dynamics)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from underground_ros.core.params import QuadrotorParams, load_params
from underground_ros.core.vehicle import dynamics
from underground_ros.core.vehicle.dynamics import (
    hover_control,
    hover_state,
    rollout,
    state_derivative,
    step,
    step_jacobians,
    step_jacobians_batch,
)
from underground_ros.core.vehicle.dynamics_torch import QuadrotorTorch, rollout_torch, step_torch


@pytest.fixture(scope="module")
def params() -> QuadrotorParams:
    return load_params(QuadrotorParams, "quadrotor")


def random_states(rng: np.random.Generator, count: int) -> np.ndarray:
    """States away from gimbal lock: |r_y| < 1.2 rad, moderate rates and velocities."""
    states = np.empty((count, 12))
    states[:, 0:3] = rng.uniform(-20.0, 20.0, (count, 3))
    states[:, 3] = rng.uniform(-np.pi, np.pi, count)
    states[:, 4] = rng.uniform(-1.2, 1.2, count)
    states[:, 5] = rng.uniform(-1.2, 1.2, count)
    states[:, 6:9] = rng.normal(0.0, 3.0, (count, 3))
    states[:, 9:12] = rng.normal(0.0, 2.0, (count, 3))
    return states


def random_controls(rng: np.random.Generator, count: int) -> np.ndarray:
    return rng.uniform(0.0, 4.0, (count, 4))


def test_public_api_is_declared() -> None:
    for name in dynamics.__all__:
        assert hasattr(dynamics, name), name


def test_defaults_come_from_config(params: QuadrotorParams) -> None:
    assert params.dt == pytest.approx(0.025)
    assert params.gravity == pytest.approx(9.81)
    assert (params.u_min, params.u_max) == (0.0, 4.0)


def test_derivative_matches_appendix_at_a_hand_computed_point(params: QuadrotorParams) -> None:
    """One point written out term by term from the paper's column."""
    rz, ry, rx = 0.3, -0.2, 0.4
    wx, wy, wz = 0.5, -0.7, 1.1
    u1, u2, u3, u4 = 1.0, 2.0, 3.0, 2.5
    state = np.array([1.0, 2.0, 3.0, rz, ry, rx, 0.1, 0.2, 0.3, wx, wy, wz])
    m, k, g, r, b = params.mass, params.thrust_coefficient, params.gravity, params.radius, params.yaw_drag
    ix, iy, iz = params.inertia_x, params.inertia_y, params.inertia_z
    total = k * (u1 + u2 + u3 + u4) / m
    s, c, t = np.sin, np.cos, np.tan
    expected = [
        0.1,
        0.2,
        0.3,
        wy * s(rx) / c(ry) + wz * c(rx) / c(ry),
        wy * c(rx) - wz * s(rx),
        wx + wy * s(rx) * t(ry) + wz * c(rx) * t(ry),
        -(s(rx) * s(rz) + c(rz) * c(rx) * s(ry)) * total,
        -(c(rx) * s(rz) * s(ry) - c(rz) * s(rx)) * total,
        g - c(rx) * c(ry) * total,
        ((iy - iz) * wy * wz + k * r * (u3**2 - u1**2)) / ix,
        ((iz - ix) * wx * wz + k * r * (u4**2 - u2**2)) / iy,
        ((ix - iy) * wx * wy + b * ((u2**2 + u4**2) - (u1**2 + u3**2))) / iz,
    ]
    control = np.array([u1, u2, u3, u4])
    np.testing.assert_allclose(state_derivative(state, control, params), expected, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(
        step(state, control, params), state + params.dt * np.array(expected), rtol=1e-13, atol=1e-13
    )


def test_hover_is_an_equilibrium_inside_the_bounds(params: QuadrotorParams) -> None:
    control = hover_control(params)
    assert control.shape == (4,)
    np.testing.assert_allclose(control, params.hover_command)
    assert np.all((params.u_min <= control) & (control <= params.u_max))
    for yaw in (0.0, 0.7, -2.5):
        state = hover_state((3.0, -4.0, -1.5), yaw=yaw)
        np.testing.assert_allclose(state_derivative(state, control, params), 0.0, atol=1e-12)
        np.testing.assert_allclose(step(state, control, params), state, atol=1e-12)


def test_free_fall_accelerates_down_and_matches_euler_closed_form(params: QuadrotorParams) -> None:
    state = hover_state((0.0, 0.0, -10.0))
    derivative = state_derivative(state, np.zeros(4), params)
    assert derivative[8] == pytest.approx(params.gravity)  # NED: +z is down
    np.testing.assert_allclose(np.delete(derivative, 8), 0.0, atol=1e-15)

    steps = 40
    states = rollout(state, np.zeros((steps, 4)), params)
    assert states.shape == (steps + 1, 12)
    n = np.arange(steps + 1)
    g, dt = params.gravity, params.dt
    # Explicit Euler: v_n = n g dt, z_n = z_0 + g dt^2 n (n - 1) / 2.
    np.testing.assert_allclose(states[:, 8], n * g * dt, rtol=1e-12)
    np.testing.assert_allclose(states[:, 2], -10.0 + g * dt**2 * n * (n - 1) / 2, rtol=1e-12)
    assert np.all(np.diff(states[:, 2]) >= 0)
    np.testing.assert_allclose(states[:, [0, 1, 3, 4, 5, 6, 7, 9, 10, 11]], 0.0, atol=1e-15)


@pytest.mark.parametrize(
    ("rotor", "axis"),
    [(2, 9), (3, 10)],  # u3 > u1 -> +w_x'; u4 > u2 -> +w_y'
)
def test_roll_and_pitch_torque_signs(params: QuadrotorParams, rotor: int, axis: int) -> None:
    control = hover_control(params)
    control[rotor] += 0.5
    derivative = state_derivative(hover_state(), control, params)
    assert derivative[axis] > 0
    other = {9, 10} - {axis}
    assert derivative[other.pop()] == 0.0
    control = hover_control(params)
    control[rotor] -= 0.5
    assert state_derivative(hover_state(), control, params)[axis] < 0


def test_yaw_torque_sign(params: QuadrotorParams) -> None:
    hover = params.hover_command
    spin_up = np.array([hover - 0.2, hover + 0.2, hover - 0.2, hover + 0.2])  # u2 + u4 > u1 + u3
    derivative = state_derivative(hover_state(), spin_up, params)
    assert derivative[11] > 0
    np.testing.assert_allclose(derivative[9:11], 0.0, atol=1e-15)
    spin_down = np.array([hover + 0.2, hover - 0.2, hover + 0.2, hover - 0.2])
    assert state_derivative(hover_state(), spin_down, params)[11] < 0


def test_thrust_is_linear_and_controls_are_not_clamped(params: QuadrotorParams) -> None:
    level = hover_state()
    accel = [state_derivative(level, np.full(4, u), params)[8] for u in (0.0, 2.0, 4.0, 5.0, -1.0)]
    g, k, m = params.gravity, params.thrust_coefficient, params.mass
    np.testing.assert_allclose(accel, [g - 4 * k * u / m for u in (0.0, 2.0, 4.0, 5.0, -1.0)], rtol=1e-14)


def test_numpy_accepts_leading_batch_dimensions(params: QuadrotorParams) -> None:
    rng = np.random.default_rng(1)
    states = random_states(rng, 6).reshape(2, 3, 12)
    controls = random_controls(rng, 6).reshape(2, 3, 4)
    batched = step(states, controls, params)
    looped = np.array([[step(states[i, j], controls[i, j], params) for j in range(3)] for i in range(2)])
    np.testing.assert_allclose(batched, looped, rtol=1e-14, atol=1e-14)
    with pytest.raises(ValueError):
        step(np.zeros(11), np.zeros(4), params)
    with pytest.raises(ValueError):
        step(np.zeros(12), np.zeros(3), params)


def central_differences(params: QuadrotorParams, state: np.ndarray, control: np.ndarray, h: float = 1e-6):
    a = np.empty((12, 12))
    b = np.empty((12, 4))
    for j in range(12):
        delta = np.zeros(12)
        delta[j] = h
        a[:, j] = (step(state + delta, control, params) - step(state - delta, control, params)) / (2 * h)
    for j in range(4):
        delta = np.zeros(4)
        delta[j] = h
        b[:, j] = (step(state, control + delta, params) - step(state, control - delta, params)) / (2 * h)
    return a, b


def test_analytic_jacobians_match_finite_differences(params: QuadrotorParams) -> None:
    rng = np.random.default_rng(2)
    states, controls = random_states(rng, 20), random_controls(rng, 20)
    for state, control in zip(states, controls, strict=True):
        a, b = step_jacobians(state, control, params)
        assert a.shape == (12, 12) and b.shape == (12, 4)
        a_fd, b_fd = central_differences(params, state, control)
        np.testing.assert_allclose(a, a_fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(b, b_fd, rtol=1e-6, atol=1e-8)


def test_jacobians_at_hover_have_the_expected_structure(params: QuadrotorParams) -> None:
    a, b = step_jacobians(hover_state(), hover_control(params), params)
    dt, g = params.dt, params.gravity
    np.testing.assert_allclose(a[0:3, 6:9], dt * np.eye(3))
    assert a[6, 4] == pytest.approx(-dt * g)  # pitch up (r_y > 0) accelerates toward -x
    assert a[7, 5] == pytest.approx(dt * g)  # roll right (r_x > 0) accelerates toward +y
    np.testing.assert_allclose(b[8], -dt * params.thrust_coefficient / params.mass)


def test_batched_jacobians_match_finite_differences(params: QuadrotorParams) -> None:
    rng = np.random.default_rng(3)
    states, controls = random_states(rng, 20), random_controls(rng, 20)
    a_batch, b_batch = step_jacobians_batch(states, controls, params)
    assert a_batch.shape == (20, 12, 12) and b_batch.shape == (20, 12, 4)
    for t in range(20):
        a_fd, b_fd = central_differences(params, states[t], controls[t])
        np.testing.assert_allclose(a_batch[t], a_fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(b_batch[t], b_fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize(("dtype", "tolerance"), [(torch.float64, 1e-6), (torch.float32, 1e-5)])
def test_torch_step_agrees_with_numpy(params: QuadrotorParams, dtype: torch.dtype, tolerance: float) -> None:
    rng = np.random.default_rng(4)
    states, controls = random_states(rng, 256), random_controls(rng, 256)
    expected = step(states, controls, params)
    result = step_torch(torch.as_tensor(states, dtype=dtype), torch.as_tensor(controls, dtype=dtype), params)
    assert result.dtype == dtype and result.shape == (256, 12)
    # float32: relative to the magnitude of each entry (positions up to 20 m).
    np.testing.assert_allclose(result.double().numpy(), expected, rtol=tolerance, atol=tolerance)
    derivative = QuadrotorTorch(params, dtype).derivative(
        torch.as_tensor(states, dtype=dtype), torch.as_tensor(controls, dtype=dtype)
    )
    np.testing.assert_allclose(
        derivative.double().numpy(),
        state_derivative(states, controls, params),
        rtol=tolerance,
        atol=tolerance * 10,
    )


def test_torch_batch_equals_per_sample_loop(params: QuadrotorParams) -> None:
    rng = np.random.default_rng(5)
    states = torch.as_tensor(random_states(rng, 24).reshape(2, 3, 4, 12))
    controls = torch.as_tensor(random_controls(rng, 24).reshape(2, 3, 4, 4))
    batched = step_torch(states, controls, params)
    assert batched.shape == (2, 3, 4, 12)
    flat_states, flat_controls = states.reshape(-1, 12), controls.reshape(-1, 4)
    looped = torch.stack([step_torch(s, u, params) for s, u in zip(flat_states, flat_controls, strict=True)])
    torch.testing.assert_close(batched.reshape(-1, 12), looped, rtol=1e-14, atol=1e-14)
    # One state broadcast against many controls.
    broadcast = step_torch(flat_states[0], flat_controls, params)
    torch.testing.assert_close(broadcast, step_torch(flat_states[:1].expand(24, 12), flat_controls, params))


def test_torch_rollout_matches_numpy_and_broadcasts_the_start(params: QuadrotorParams) -> None:
    rng = np.random.default_rng(6)
    start = random_states(rng, 1)[0] * 0.1
    sequences = random_controls(rng, 3 * 5 * 10).reshape(3, 5, 10, 4)
    result = rollout_torch(torch.as_tensor(start), torch.as_tensor(sequences), params)
    assert result.shape == (3, 5, 11, 12)
    torch.testing.assert_close(result[..., 0, :], torch.as_tensor(start).expand(3, 5, 12))
    np.testing.assert_allclose(
        result[1, 2].numpy(), rollout(start, sequences[1, 2], params), rtol=1e-12, atol=1e-12
    )
    np.testing.assert_allclose(result.numpy(), rollout(start, sequences, params), rtol=1e-12, atol=1e-12)
    model = QuadrotorTorch(params, torch.float32)
    result32 = model.rollout(
        torch.as_tensor(start, dtype=torch.float32), torch.as_tensor(sequences, dtype=torch.float32)
    )
    assert result32.dtype == torch.float32
    np.testing.assert_allclose(result32.double().numpy(), result.numpy(), rtol=1e-4, atol=1e-4)


def test_torch_autograd_jacobian_matches_analytic(params: QuadrotorParams) -> None:
    rng = np.random.default_rng(7)
    for state, control in zip(random_states(rng, 5), random_controls(rng, 5), strict=True):
        a_auto, b_auto = torch.autograd.functional.jacobian(
            lambda s, u: step_torch(s, u, params), (torch.as_tensor(state), torch.as_tensor(control))
        )
        a, b = step_jacobians(state, control, params)
        np.testing.assert_allclose(a_auto.numpy(), a, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(b_auto.numpy(), b, rtol=1e-10, atol=1e-12)


def test_torch_gradients_flow_in_float32(params: QuadrotorParams) -> None:
    controls = torch.full((8, 5, 4), params.hover_command, dtype=torch.float32, requires_grad=True)
    start = torch.zeros(12, dtype=torch.float32)
    trajectory = rollout_torch(start, controls, params)
    assert trajectory.dtype == torch.float32
    trajectory[..., -1, 2].sum().backward()  # final depth z [m; NED]
    assert controls.grad is not None and torch.all(torch.isfinite(controls.grad))
    assert torch.all(controls.grad[..., :-1, :] < 0)  # more thrust earlier -> higher (smaller z)


def test_torch_rejects_bad_shapes_and_mixed_dtypes(params: QuadrotorParams) -> None:
    with pytest.raises(ValueError):
        step_torch(torch.zeros(5, 11), torch.zeros(5, 4), params)
    with pytest.raises(ValueError):
        step_torch(torch.zeros(5, 12), torch.zeros(5, 4, dtype=torch.float64), params)


def test_yaw_turns_removes_whole_turns_and_nothing_else():
    rng = np.random.default_rng(3)
    for yaw, toward in rng.uniform(-40.0, 40.0, size=(500, 2)):
        turns = dynamics.yaw_turns(yaw, toward)
        assert abs(turns / (2 * np.pi) - round(turns / (2 * np.pi))) < 1e-12  # a whole number of turns
        assert abs(yaw - turns - toward) <= np.pi + 1e-12  # the same heading, within a half turn
    for toward, offset in zip(rng.uniform(-20.0, 20.0, 200), rng.uniform(-3.1, 3.1, 200), strict=True):
        assert dynamics.yaw_turns(toward + offset, toward) == 0.0  # within a half turn: exactly nothing to remove
    assert dynamics.yaw_turns(10 * np.pi + 0.2) == pytest.approx(10 * np.pi)


def test_compiled_closed_loop_rollout_equals_the_step_loop(params: QuadrotorParams) -> None:
    """The tracker's line search flies u = u_nom + alpha d + K (s - s_nom); the kernel equals stepping it."""
    rng = np.random.default_rng(11)
    steps = 30
    nominal_controls = hover_control(params) + rng.normal(0.0, 0.2, (steps, 4))
    nominal_states = dynamics.rollout(hover_state(np.array([1.0, -2.0, 3.0])), nominal_controls, params)
    gains = rng.normal(0.0, 0.05, (steps, 4, 12))
    feedforward = rng.normal(0.0, 0.1, (steps, 4))
    start = nominal_states[0] + rng.normal(0.0, 0.05, 12)
    states, controls = dynamics.closed_loop_rollout(start, nominal_states, nominal_controls, gains, feedforward, 0.5,
                                                    params)
    expected_state = start
    for t in range(steps):
        control = nominal_controls[t] + 0.5 * feedforward[t] + gains[t] @ (expected_state - nominal_states[t])
        np.testing.assert_allclose(controls[t], control, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(states[t], expected_state, rtol=1e-12, atol=1e-12)
        expected_state = step(expected_state, control, params)
    np.testing.assert_allclose(states[-1], expected_state, rtol=1e-12, atol=1e-12)


def _rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll), (..., 3, 3)."""
    cz, sz, cy, sy, cx, sx = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    return np.stack([
        np.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], -1),
        np.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], -1),
        np.stack([-sy, cy * sx, cy * cx], -1),
    ], -2)


def test_canonical_attitude_is_the_same_rotation_in_the_canonical_ranges():
    rng = np.random.default_rng(3)
    states = rng.normal(size=(500, 12))
    states[:, 3:6] = rng.uniform(-20.0, 20.0, size=(500, 3))  # several turns of each angle
    states[:4, 4:6] = [[-np.pi, -np.pi], [np.pi, 0.0], [2 * np.pi, 2 * np.pi], [0.5 * np.pi - 1e-3, np.pi]]
    canonical = dynamics.canonical_attitude(states)
    np.testing.assert_allclose(_rotation(*canonical[:, 3:6].T), _rotation(*states[:, 3:6].T), atol=1e-12)
    assert np.all(np.abs(canonical[:, 4]) <= 0.5 * np.pi) and np.all((canonical[:, 5] >= -np.pi) & (canonical[:, 5] < np.pi))
    half_turns = (canonical[:, 3] - states[:, 3]) / np.pi
    np.testing.assert_allclose(half_turns, np.round(half_turns), atol=1e-12)
    assert set(np.round(half_turns).astype(int)) <= {0, 1}  # the yaw keeps its whole turns
    np.testing.assert_array_equal(np.delete(canonical, [3, 4, 5], axis=1), np.delete(states, [3, 4, 5], axis=1))
    np.testing.assert_allclose(canonical[0, 3:6], [states[0, 3] + np.pi, 0.0, 0.0], atol=1e-12)  # a looped upright vehicle
    np.testing.assert_array_equal(dynamics.canonical_attitude(canonical), canonical)  # already canonical: unchanged
