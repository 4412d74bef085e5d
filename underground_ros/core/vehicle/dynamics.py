"""The quadrotor model of the paper's Appendix ("Dynamics"), in numpy and batched torch.

The model is the paper's equation exactly, integrated with explicit Euler::

    s_{t+1} = s_t + dt * f(s_t, u_t)

State ``s`` (12,) in the core frame (world NED, z down; body FRD; Euler angles Z-Y-X)::

    [x, y, z, r_z, r_y, r_x, vx, vy, vz, w_x, w_y, w_z]
     position [m]  Euler [rad]  velocity [m/s]  body rates [rad/s]

Control ``u`` (4,): the dimensionless rotor commands u_1..u_4 of the paper, nominally in
[u_min, u_max] = [0, 4]. With S = sum_i u_i, k thrust coefficient, m mass, r arm length,
b yaw drag and (I_x, I_y, I_z) the inertias, ``f`` is::

    x'   = vx,  y' = vy,  z' = vz
    r_z' = (w_y sin r_x + w_z cos r_x) / cos r_y
    r_y' =  w_y cos r_x - w_z sin r_x
    r_x' =  w_x + (w_y sin r_x + w_z cos r_x) tan r_y
    vx'  = -(sin r_x sin r_z + cos r_z cos r_x sin r_y) k S / m
    vy'  = -(cos r_x sin r_z sin r_y - cos r_z sin r_x) k S / m
    vz'  =  g - cos r_x cos r_y k S / m
    w_x' = ((I_y - I_z) w_y w_z + k r (u_3^2 - u_1^2)) / I_x
    w_y' = ((I_z - I_x) w_x w_z + k r (u_4^2 - u_2^2)) / I_y
    w_z' = ((I_x - I_y) w_x w_y + b ((u_2^2 + u_4^2) - (u_1^2 + u_3^2))) / I_z

As written in the paper, thrust is linear in ``u`` and the torques are quadratic in ``u``.

Controls are NOT clamped here: the model evaluates whatever it is given, so that Jacobians
and gradients are those of the smooth equation. Callers (controllers, the simulator) clamp
commands to [params.u_min, params.u_max] before applying them.

The Euler-rate rows are singular at r_y = +-pi/2 (gimbal lock); the model does not guard
against it.

numpy functions take float64 (anything array-like is converted) and accept extra leading
batch dimensions. The batched, differentiable torch model is in
:mod:`underground_ros.core.vehicle.dynamics_torch` (this module does not import torch, so the nodes
that need no network stay light).
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.params import QuadrotorParams

__all__ = [
    "STATE_DIM",
    "CONTROL_DIM",
    "STATE_NAMES",
    "POSITION",
    "EULER",
    "VELOCITY",
    "BODY_RATES",
    "state_derivative",
    "step",
    "rollout",
    "closed_loop_rollout",
    "step_jacobians",
    "step_jacobians_batch",
    "derivative_into",
    "kernel_constants",
    "hover_control",
    "hover_state",
    "yaw_turns",
    "canonical_attitude",
    "euler_zyx_to_matrix",
]

STATE_DIM = 12
"""Length of the state vector."""
CONTROL_DIM = 4
"""Number of rotor commands."""
STATE_NAMES = ("x", "y", "z", "r_z", "r_y", "r_x", "vx", "vy", "vz", "w_x", "w_y", "w_z")
"""Names of the state entries, in order."""
POSITION = slice(0, 3)
"""Position [m; world NED]."""
EULER = slice(3, 6)
"""Euler angles (r_z, r_y, r_x) [rad], Z-Y-X (yaw, pitch, roll)."""
VELOCITY = slice(6, 9)
"""Velocity [m/s; world NED]."""
BODY_RATES = slice(9, 12)
"""Body angular rates (w_x, w_y, w_z) [rad/s; body FRD]."""


def _check_shapes(states: tuple[int, ...], controls: tuple[int, ...]) -> None:
    if len(states) < 1 or states[-1] != STATE_DIM:
        raise ValueError(f"state must have shape (..., {STATE_DIM}), got {tuple(states)}")
    if len(controls) < 1 or controls[-1] != CONTROL_DIM:
        raise ValueError(f"control must have shape (..., {CONTROL_DIM}), got {tuple(controls)}")


def _as_arrays(state: ArrayLike, control: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    state_array = np.asarray(state, dtype=np.float64)
    control_array = np.asarray(control, dtype=np.float64)
    _check_shapes(state_array.shape, control_array.shape)
    return state_array, control_array


# ----------------------------------------------------------------------------------------------
# numpy
# ----------------------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def derivative_into(state: NDArray[np.float64], u1: float, u2: float, u3: float, u4: float,
                    constants: NDArray[np.float64], out: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """f(s, u) of one state (12,) and rotor commands u1..u4 into ``out`` (12,); see the module docstring.

    The one compiled copy of the equation (:func:`derivative_trig_into`, here with the state's
    own sines and cosines): the batched numpy model and the fused rollout-and-cost kernel
    (:mod:`underground_ros.core.control.rollout_kernel`) both inline it. ``constants`` is
    :func:`kernel_constants`.
    """
    rz, ry, rx = state[3], state[4], state[5]
    derivative_trig_into(state, math.sin(rz), math.cos(rz), math.sin(ry), math.cos(ry), math.sin(rx), math.cos(rx),
                         u1, u2, u3, u4, constants, out)


@numba.njit(cache=True, inline="always")
def derivative_trig_into(state: NDArray[np.float64], sz: float, cz: float, sy: float, cy: float, sx: float, cx: float,
                         u1: float, u2: float, u3: float, u4: float,
                         constants: NDArray[np.float64], out: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """:func:`derivative_into` with the sines and cosines of the state's Euler angles given
    (``sz = sin(state[3])``, ``cy = cos(state[4])``, ...): the rollout kernel computes them once
    per state and reuses the cosines in its attitude cost."""
    m, k, g, ix, iy, iz, kr, b = constants[0], constants[1], constants[2], constants[3], constants[4], constants[5], constants[6], constants[7]
    wx, wy, wz = state[9], state[10], state[11]
    thrust = k * (u1 + u2 + u3 + u4) / m
    coupled = wy * sx + wz * cx
    out[0] = state[6]
    out[1] = state[7]
    out[2] = state[8]
    out[3] = coupled / cy
    out[4] = wy * cx - wz * sx
    out[5] = wx + coupled * sy / cy
    out[6] = -(sx * sz + cz * cx * sy) * thrust
    out[7] = -(cx * sz * sy - cz * sx) * thrust
    out[8] = g - cx * cy * thrust
    out[9] = ((iy - iz) * wy * wz + kr * (u3 * u3 - u1 * u1)) / ix
    out[10] = ((iz - ix) * wx * wz + kr * (u4 * u4 - u2 * u2)) / iy
    out[11] = ((ix - iy) * wx * wy + b * ((u2 * u2 + u4 * u4) - (u1 * u1 + u3 * u3))) / iz


@numba.njit(cache=True)
def _derivative_kernel(states: NDArray[np.float64], controls: NDArray[np.float64], constants: NDArray[np.float64],
                       out: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """f(s, u) for (N, 12) states and (N, 4) controls into ``out`` (N, 12).

    Compiled so that a single state costs microseconds: the trackers and planners call it
    thousands of times per second on one state at a time.
    """
    for n in range(states.shape[0]):
        derivative_into(states[n], controls[n, 0], controls[n, 1], controls[n, 2], controls[n, 3], constants, out[n])


@numba.njit(cache=True)
def _closed_loop_kernel(state0: NDArray[np.float64], nominal_states: NDArray[np.float64],
                        nominal_controls: NDArray[np.float64], gains: NDArray[np.float64],
                        feedforward: NDArray[np.float64], alpha: float, constants: NDArray[np.float64], dt: float,
                        states: NDArray[np.float64], controls: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """The closed-loop rollout of :func:`closed_loop_rollout` into ``states`` (T, 12), ``controls`` (T-1, 4)."""
    derivative = np.empty(STATE_DIM)
    states[0] = state0
    for t in range(nominal_controls.shape[0]):
        for i in range(CONTROL_DIM):
            value = nominal_controls[t, i] + alpha * feedforward[t, i]
            for j in range(STATE_DIM):
                value += gains[t, i, j] * (states[t, j] - nominal_states[t, j])
            controls[t, i] = value
        derivative_into(states[t], controls[t, 0], controls[t, 1], controls[t, 2], controls[t, 3], constants, derivative)
        for j in range(STATE_DIM):
            states[t + 1, j] = states[t, j] + dt * derivative[j]


def closed_loop_rollout(state0: ArrayLike, nominal_states: ArrayLike, nominal_controls: ArrayLike, gains: ArrayLike,
                        feedforward: ArrayLike, alpha: float,
                        quadrotor: QuadrotorParams) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Fly ``u_t = u_nom_t + alpha d_t + K_t (s_t - s_nom_t)`` from ``state0`` (compiled; the tracker's line search).

    Args:
        state0: (12,) initial state [core frame].
        nominal_states: (T, 12) the nominal trajectory the feedback is about.
        nominal_controls: (T-1, 4) its rotor commands [-].
        gains: K_t (T-1, 4, 12).
        feedforward: d_t (T-1, 4).
        alpha: step length on the feedforward.
        quadrotor: model constants.

    Returns:
        states (T, 12) with ``states[0] = state0``, and the commands applied (T-1, 4), not clamped.
    """
    nominal_controls = np.ascontiguousarray(nominal_controls, dtype=np.float64)
    steps = nominal_controls.shape[0]
    states = np.empty((steps + 1, STATE_DIM))
    controls = np.empty((steps, CONTROL_DIM))
    _closed_loop_kernel(np.ascontiguousarray(state0, dtype=np.float64), np.ascontiguousarray(nominal_states, dtype=np.float64),
                        nominal_controls, np.ascontiguousarray(gains, dtype=np.float64),
                        np.ascontiguousarray(feedforward, dtype=np.float64), float(alpha), kernel_constants(quadrotor),
                        float(quadrotor.dt), states, controls)
    return states, controls


@functools.lru_cache(maxsize=32)
def kernel_constants(quadrotor: QuadrotorParams) -> NDArray[np.float64]:
    """(m, k, g, I_x, I_y, I_z, k r, b) (8,): the model constants as :func:`derivative_into` reads them (read-only)."""
    constants = np.array([quadrotor.mass, quadrotor.thrust_coefficient, quadrotor.gravity, quadrotor.inertia_x, quadrotor.inertia_y,
                     quadrotor.inertia_z, quadrotor.thrust_coefficient * quadrotor.radius, quadrotor.yaw_drag])
    constants.flags.writeable = False  # shared by every caller through the cache
    return constants


def state_derivative(state: ArrayLike, control: ArrayLike, quadrotor: QuadrotorParams) -> NDArray[np.float64]:
    """Continuous-time state derivative f(s, u) of the Appendix equation.

    Args:
        state: (12,) state [core frame; see module docstring]; extra leading dimensions
            (..., 12) are allowed and broadcast against ``control``.
        control: (4,) rotor commands [-], or (..., 4). Not clamped.
        quadrotor: model constants.

    Returns:
        (..., 12) float64 time derivative of the state (units of the state per second).
    """
    s, u = _as_arrays(state, control)
    batch = np.broadcast_shapes(s.shape[:-1], u.shape[:-1])
    if s.shape[:-1] != batch:
        s = np.broadcast_to(s, batch + (STATE_DIM,))
    if u.shape[:-1] != batch:
        u = np.broadcast_to(u, batch + (CONTROL_DIM,))
    flat_s = np.ascontiguousarray(s.reshape(-1, STATE_DIM))
    flat_u = np.ascontiguousarray(u.reshape(-1, CONTROL_DIM))
    out = np.empty_like(flat_s)
    _derivative_kernel(flat_s, flat_u, kernel_constants(quadrotor), out)
    return out.reshape(batch + (STATE_DIM,))


def step(state: ArrayLike, control: ArrayLike, quadrotor: QuadrotorParams) -> NDArray[np.float64]:
    """One explicit-Euler step s + dt f(s, u) of length ``params.dt``.

    Args:
        state: (12,) state [core frame], or (..., 12).
        control: (4,) rotor commands [-], or (..., 4), held for the step. Not clamped.
        quadrotor: model constants.

    Returns:
        (..., 12) float64 next state.
    """
    s = np.asarray(state, dtype=np.float64)
    return s + quadrotor.dt * state_derivative(s, control, quadrotor)


def rollout(state: ArrayLike, controls: ArrayLike, quadrotor: QuadrotorParams) -> NDArray[np.float64]:
    """Apply a control sequence from ``state``.

    Args:
        state: (12,) initial state [core frame], or (..., 12).
        controls: (N, 4) rotor commands [-], ``controls[t]`` applied from step t to t + 1,
            or (..., N, 4). Not clamped.
        quadrotor: model constants.

    Returns:
        (N + 1, 12) float64 states (or (..., N + 1, 12)); ``states[0]`` is ``state``.
    """
    s = np.asarray(state, dtype=np.float64)
    u = np.asarray(controls, dtype=np.float64)
    if u.ndim < 2:
        raise ValueError(f"controls must have shape (..., N, {CONTROL_DIM}), got {u.shape}")
    _check_shapes(s.shape, u.shape)
    batch = np.broadcast_shapes(s.shape[:-1], u.shape[:-2])
    current = np.broadcast_to(s, batch + (STATE_DIM,)).copy()
    states = [current]
    for t in range(u.shape[-2]):
        current = step(current, u[..., t, :], quadrotor)
        states.append(current)
    return np.stack(states, axis=-2)


@numba.njit(cache=True)
def _step_jacobians_kernel(states: NDArray[np.float64], controls: NDArray[np.float64], constants: NDArray[np.float64],
                           dt: float, a_out: NDArray[np.float64], b_out: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """A = I + dt df/ds (N, 12, 12) and B = dt df/du (N, 12, 4) of (N, 12) states and (N, 4) controls.

    ``a_out`` and ``b_out`` must come in zeroed: only the structurally non-zero entries are written.
    """
    m, k, ix, iy, iz, kr, b = constants[0], constants[1], constants[3], constants[4], constants[5], constants[6], constants[7]
    for n in range(states.shape[0]):
        rz, ry, rx = states[n, 3], states[n, 4], states[n, 5]
        wx, wy, wz = states[n, 9], states[n, 10], states[n, 11]
        u1, u2, u3, u4 = controls[n, 0], controls[n, 1], controls[n, 2], controls[n, 3]
        sz, cz, sy, cy, sx, cx = math.sin(rz), math.cos(rz), math.sin(ry), math.cos(ry), math.sin(rx), math.cos(rx)
        ty = sy / cy
        thrust = k * (u1 + u2 + u3 + u4) / m
        coupled = wy * sx + wz * cx  # d/dr_x of it is wy cx - wz sx
        coupled_rx = wy * cx - wz * sx
        fs = a_out[n]
        fs[0, 6] = fs[1, 7] = fs[2, 8] = 1.0
        # r_z' = coupled / cy
        fs[3, 4] = coupled * ty / cy
        fs[3, 5] = coupled_rx / cy
        fs[3, 10] = sx / cy
        fs[3, 11] = cx / cy
        # r_y' = wy cx - wz sx
        fs[4, 5] = -wy * sx - wz * cx
        fs[4, 10] = cx
        fs[4, 11] = -sx
        # r_x' = wx + coupled ty
        fs[5, 4] = coupled / (cy * cy)
        fs[5, 5] = coupled_rx * ty
        fs[5, 9] = 1.0
        fs[5, 10] = sx * ty
        fs[5, 11] = cx * ty
        # vx' = -(sx sz + cz cx sy) T
        fs[6, 3] = -(sx * cz - sz * cx * sy) * thrust
        fs[6, 4] = -(cz * cx * cy) * thrust
        fs[6, 5] = -(cx * sz - cz * sx * sy) * thrust
        # vy' = -(cx sz sy - cz sx) T
        fs[7, 3] = -(cx * cz * sy + sz * sx) * thrust
        fs[7, 4] = -(cx * sz * cy) * thrust
        fs[7, 5] = (sx * sz * sy + cz * cx) * thrust
        # vz' = g - cx cy T
        fs[8, 4] = cx * sy * thrust
        fs[8, 5] = sx * cy * thrust
        # body rates
        fs[9, 10] = (iy - iz) * wz / ix
        fs[9, 11] = (iy - iz) * wy / ix
        fs[10, 9] = (iz - ix) * wz / iy
        fs[10, 11] = (iz - ix) * wx / iy
        fs[11, 9] = (ix - iy) * wy / iz
        fs[11, 10] = (ix - iy) * wx / iz
        for i in range(STATE_DIM):
            for j in range(STATE_DIM):
                fs[i, j] *= dt
            fs[i, i] += 1.0
        fu = b_out[n]
        for j in range(CONTROL_DIM):
            fu[6, j] = -(sx * sz + cz * cx * sy) * (k / m) * dt
            fu[7, j] = -(cx * sz * sy - cz * sx) * (k / m) * dt
            fu[8, j] = -(cx * cy) * (k / m) * dt
        fu[9, 0] = -2.0 * kr * u1 / ix * dt
        fu[9, 2] = 2.0 * kr * u3 / ix * dt
        fu[10, 1] = -2.0 * kr * u2 / iy * dt
        fu[10, 3] = 2.0 * kr * u4 / iy * dt
        fu[11, 0] = -2.0 * b * u1 / iz * dt
        fu[11, 1] = 2.0 * b * u2 / iz * dt
        fu[11, 2] = -2.0 * b * u3 / iz * dt
        fu[11, 3] = 2.0 * b * u4 / iz * dt


def step_jacobians(
    state: ArrayLike, control: ArrayLike, quadrotor: QuadrotorParams
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Analytic Jacobians of the discrete step at (s, u).

    ``A = d step / d s = I + dt df/ds`` and ``B = d step / d u = dt df/du``, so that
    ``step(s + ds, u + du) ~= step(s, u) + A ds + B du``.

    Args:
        state: (12,) state [core frame].
        control: (4,) rotor commands [-] (not clamped).
        quadrotor: model constants.

    Returns:
        ``(A, B)``: float64 arrays of shape (12, 12) and (12, 4). Leading batch dimensions
        of the inputs, if any, are kept (see :func:`step_jacobians_batch`).
    """
    s, u = _as_arrays(state, control)
    batch = np.broadcast_shapes(s.shape[:-1], u.shape[:-1])
    flat_s = np.ascontiguousarray(np.broadcast_to(s, batch + (STATE_DIM,)).reshape(-1, STATE_DIM))
    flat_u = np.ascontiguousarray(np.broadcast_to(u, batch + (CONTROL_DIM,)).reshape(-1, CONTROL_DIM))
    a_matrices = np.zeros((flat_s.shape[0], STATE_DIM, STATE_DIM))
    b_matrices = np.zeros((flat_s.shape[0], STATE_DIM, CONTROL_DIM))
    _step_jacobians_kernel(flat_s, flat_u, kernel_constants(quadrotor), float(quadrotor.dt), a_matrices, b_matrices)
    return (a_matrices.reshape(batch + (STATE_DIM, STATE_DIM)), b_matrices.reshape(batch + (STATE_DIM, CONTROL_DIM)))


def step_jacobians_batch(
    states: ArrayLike, controls: ArrayLike, quadrotor: QuadrotorParams
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Analytic discrete-step Jacobians along a trajectory (one compiled pass over T).

    Args:
        states: (T, 12) states [core frame] (any leading dimensions (..., 12) work).
        controls: (T, 4) rotor commands [-], ``controls[t]`` paired with ``states[t]``.
        quadrotor: model constants.

    Returns:
        ``(A, B)`` of shapes (T, 12, 12) and (T, 12, 4): ``A[t] = I + dt df/ds(s_t, u_t)``,
        ``B[t] = dt df/du(s_t, u_t)``.
    """
    return step_jacobians(states, controls, quadrotor)  # step_jacobians takes any leading dimensions


def hover_control(quadrotor: QuadrotorParams) -> NDArray[np.float64]:
    """(4,) rotor commands [-] that hold a level vehicle at rest: m g / (4 k) on each rotor."""
    return np.full(CONTROL_DIM, quadrotor.hover_command)


def hover_state(position: ArrayLike = (0.0, 0.0, 0.0), yaw: float = 0.0) -> NDArray[np.float64]:
    """(12,) level state at rest at ``position`` [m; world NED] with yaw ``r_z`` [rad]."""
    state = np.zeros(STATE_DIM)
    state[POSITION] = np.asarray(position, dtype=np.float64).reshape(3)
    state[3] = yaw
    return state


def yaw_turns(yaw: float, toward: float = 0.0) -> float:
    """The whole turns [rad, a multiple of 2 pi] that separate ``yaw`` from ``toward`` [rad].

    ``yaw - yaw_turns(yaw, toward)`` is the same heading within pi of ``toward``. The state's
    yaw is not wrapped (the simulated vehicle may have turned many times) while one read from a
    quaternion is, so whatever compares two yaws removes the whole turns first. The result is
    exactly 0.0 when they are already within pi, so subtracting it changes nothing then.
    """
    return 2.0 * math.pi * round((float(yaw) - float(toward)) / (2.0 * math.pi))


def canonical_attitude(state: ArrayLike) -> NDArray[np.float64]:
    """A copy of ``state`` (..., 12) whose Euler angles name the same attitude canonically.

    The model integrates the Euler angles without wrapping them, so a vehicle that looped may
    be upright with roll and pitch both near -pi: the same rotation as roll = pitch = 0 with the
    heading turned by pi (Z-Y-X angles (r_z, r_y, r_x) and (r_z + pi, pi - r_y, r_x + pi) are one
    rotation). A controller that compares angles (a tracker's error, an LQR hold) must see
    the canonical pair: pitch in [-pi/2, pi/2] and roll in [-pi, pi), as a quaternion read
    gives them. Yaw keeps its whole turns (only the half turn of the other pair is added), and
    position, velocity (world) and body rates are unchanged.
    """
    result = np.array(state, dtype=np.float64, copy=True)
    pitch = (result[..., 4] + math.pi) % (2.0 * math.pi) - math.pi
    roll = (result[..., 5] + math.pi) % (2.0 * math.pi) - math.pi
    flipped = np.abs(pitch) > 0.5 * math.pi
    result[..., 3] = np.where(flipped, result[..., 3] + math.pi, result[..., 3])
    result[..., 4] = np.where(flipped, np.copysign(math.pi, pitch) - pitch, pitch)
    result[..., 5] = np.where(flipped, (roll + 2.0 * math.pi) % (2.0 * math.pi) - math.pi, roll)
    return result


def euler_zyx_to_matrix(yaw: float, pitch: float, roll: float) -> NDArray[np.float64]:
    """Rotation matrix ``Rz(yaw) @ Ry(pitch) @ Rx(roll)``, shape (3, 3).

    For the model's angles (r_z, r_y, r_x) this is ``R_ned_frd``: it maps vectors in body FRD to
    world NED, and its third column is the body z axis along which the thrust acts (reversed).
    """
    cz, sz = math.cos(yaw), math.sin(yaw)
    cy, sy = math.cos(pitch), math.sin(pitch)
    cx, sx = math.cos(roll), math.sin(roll)
    return np.array(
        [
            [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
            [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
            [-sy, cy * sx, cy * cx],
        ]
    )
