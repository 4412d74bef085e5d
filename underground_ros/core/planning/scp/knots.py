r"""The knot-to-knot model, its Jacobians, the horizon and the paper's initial guess.

Knots and the knot-to-knot model
--------------------------------
The trajectory has ``T`` knots ``s_1..s_T`` spaced ``h = K dt`` apart (``K = knot_substeps``,
default 4 x 0.025 s = 0.1 s), with the control ``u_t`` held constant from knot ``t`` to knot
``t + 1``. The knot map is the exact composition of ``K`` explicit-Euler model steps::

    F(s, u) = step(... step(step(s, u), u) ..., u)                  (K times; dynamics.step)
    A = dF/ds = a_K ... a_2 a_1,    B = dF/du = sum_k a_K ... a_{k+1} b_k        (chain rule)

with ``(a_k, b_k)`` the step Jacobians at the k-th sub-step. A plan with
``s_{t+1} = F(s_t, u_t)`` is therefore exact for the true discrete model with piecewise-constant
controls (:func:`~underground_ros.core.planning.scp.result.to_control_rate` expands it to the
model rate). The horizon for an A* path of length ``L`` is
``T = clip(ceil(L / cruise_speed / h) + 1, min_knots, max_knots)``.

Initial guess (the paper's): positions = the A* path resampled uniformly by arc length to ``T``
points, every other state entry zero, controls = hover everywhere; the first and last rows are
set to ``s_init`` and ``s_goal`` so that the trust region holds at the fixed ends.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.errors import InputError
from underground_ros.core.params import QuadrotorParams, ScpParams
from underground_ros.core.vehicle.dynamics import (
    CONTROL_DIM,
    STATE_DIM,
    hover_control,
    step,
    step_jacobians_batch,
)

__all__ = [
    "knot_step",
    "knot_jacobians",
    "max_knot_defect",
    "jacobian_sparsity",
    "knot_count",
    "resample_path",
    "initial_guess",
]

Array = NDArray[np.float64]


def knot_step(states: ArrayLike, controls: ArrayLike, quadrotor: QuadrotorParams, substeps: int) -> Array:
    """``F(s, u)``: ``substeps`` explicit-Euler model steps with the control held.

    Args:
        states: (..., 12) states [core frame].
        controls: (..., 4) rotor commands [-], held for all sub-steps. Not clamped.
        quadrotor: model constants.
        substeps: ``K`` >= 1.

    Returns:
        (..., 12) states one knot (``K dt`` seconds) later.
    """
    current = np.asarray(states, dtype=np.float64)
    for _ in range(int(substeps)):
        current = step(current, controls, quadrotor)
    return current


def knot_jacobians(
    states: ArrayLike, controls: ArrayLike, quadrotor: QuadrotorParams, substeps: int
) -> tuple[Array, Array, Array]:
    """``F(s, u)`` and its Jacobians by the chain rule over the sub-steps, vectorised over knots.

    Args:
        states: (T, 12) states [core frame] (any leading dimensions).
        controls: (T, 4) rotor commands [-], ``controls[t]`` held from ``states[t]``.
        quadrotor: model constants.
        substeps: ``K`` >= 1.

    Returns:
        ``(next_states (T, 12), A (T, 12, 12), B (T, 12, 4))`` with ``A = dF/ds``, ``B = dF/du``.
    """
    current = np.asarray(states, dtype=np.float64)
    control = np.asarray(controls, dtype=np.float64)
    batch = np.broadcast_shapes(current.shape[:-1], control.shape[:-1])
    current = np.broadcast_to(current, batch + (STATE_DIM,))
    control = np.broadcast_to(control, batch + (CONTROL_DIM,))
    state_jacobian = np.broadcast_to(np.eye(STATE_DIM), batch + (STATE_DIM, STATE_DIM)).copy()
    control_jacobian = np.zeros(batch + (STATE_DIM, CONTROL_DIM))
    for _ in range(int(substeps)):
        a_step, b_step = step_jacobians_batch(current, control, quadrotor)
        state_jacobian = a_step @ state_jacobian
        control_jacobian = a_step @ control_jacobian + b_step
        current = step(current, control, quadrotor)
    return current, state_jacobian, control_jacobian


def max_knot_defect(states: Array, controls: Array, quadrotor: QuadrotorParams, substeps: int) -> float:
    """The true knot defect ``max |F(s_t, u_t) - s_{t+1}|`` over knots and entries.

    Args:
        states: (T, 12) knot states [core frame].
        controls: (T-1, 4) rotor commands [-].
        quadrotor: model constants.
        substeps: ``K`` >= 1.

    Returns:
        The largest one-knot model error (state units).
    """
    return float(np.max(np.abs(knot_step(states[:-1], controls, quadrotor, substeps) - states[1:])))


def jacobian_sparsity(quadrotor: QuadrotorParams, substeps: int, samples: int = 32) -> NDArray[np.bool_]:
    """Structural nonzeros (12, 16) of the knot Jacobian ``[A B]``.

    The union of the nonzeros at ``samples`` generic points (positions within 10 m, angles
    within 1 rad, velocities and rates within 3, commands in (0.5, 3.5), from a fixed seed): an
    entry that is zero at all of them is zero by the model's structure. The subproblem checks
    every Jacobian it is given against the pattern and refuses one that leaves it.
    """
    generator = np.random.default_rng(20240901)
    scale = np.r_[np.full(3, 10.0), np.ones(3), np.full(6, 3.0)]
    states = generator.uniform(-1.0, 1.0, size=(samples, STATE_DIM)) * scale
    controls = generator.uniform(0.5, 3.5, size=(samples, CONTROL_DIM))
    _, a_matrices, b_matrices = knot_jacobians(states, controls, quadrotor, substeps)
    return np.any(np.concatenate([a_matrices, b_matrices], axis=2) != 0.0, axis=0)


def knot_count(path_length_m: float, scp: ScpParams, quadrotor: QuadrotorParams) -> int:
    """Horizon ``T = clip(ceil(L / cruise_speed / (K dt)) + 1, min_knots, max_knots)`` [knots]."""
    if not math.isfinite(path_length_m) or path_length_m < 0:
        raise InputError(f"path length must be a finite number of metres >= 0, got {path_length_m}")
    interval = scp.knot_substeps * quadrotor.dt
    knots = math.ceil(path_length_m / scp.cruise_speed / interval - 1e-9) + 1
    return int(min(max(knots, scp.min_knots), scp.max_knots))


def resample_path(positions: ArrayLike, count: int) -> Array:
    """``count`` points uniformly spaced by arc length along a polyline (both ends kept).

    Args:
        positions: (N, 3) polyline [m], N >= 1.
        count: number of points, >= 2.

    Returns:
        (count, 3) points [m]; all equal to the first point when the polyline has zero length.
    """
    points = np.asarray(positions, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"path must have shape (N, 3) with N >= 1, got {points.shape}")
    if count < 2:
        raise InputError(f"need at least 2 resampled points, got {count}")
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if arc[-1] <= 0.0:
        return np.repeat(points[:1], count, axis=0)
    targets = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(targets, arc, points[:, axis]) for axis in range(3)], axis=-1)


def initial_guess(
    path: ArrayLike, start_state: ArrayLike, goal_state: ArrayLike, horizon: int, quadrotor: QuadrotorParams
) -> tuple[Array, Array]:
    """The paper's initialisation: the resampled A* path with zero other states, hover controls.

    Args:
        path: (N, 3) A* path [m; core NED], start first.
        start_state: (12,) ``s_init``; becomes row 0.
        goal_state: (12,) ``s_goal``; becomes the last row.
        horizon: ``T`` knots, >= 2.
        quadrotor: model constants (hover command).

    Returns:
        ``(states (T, 12), controls (T-1, 4))``.
    """
    states = np.zeros((horizon, STATE_DIM))
    states[:, :3] = resample_path(path, horizon)
    states[0] = np.asarray(start_state, dtype=np.float64).reshape(STATE_DIM)
    states[-1] = np.asarray(goal_state, dtype=np.float64).reshape(STATE_DIM)
    controls = np.tile(hover_control(quadrotor), (horizon - 1, 1))
    return states, controls
