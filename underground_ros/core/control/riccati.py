"""The compiled backward (Riccati) pass of the AL-iLQR tracker (:mod:`underground_ros.core.control.ilqr`).

One numba function runs the whole pass over the horizon: per step a few small dense products
(n = 12 states, m = 4 controls for the quadrotor), a Cholesky factorisation of ``Q_uu`` (m, m)
and two triangular solves. Written out in loops because at these sizes the per-call overhead of
numpy and LAPACK, not the arithmetic, was the cost: the pass was two thirds of a tracker step.

The algebra is the solver's (:meth:`AlIlqr._backward` prepares the per-step cost terms): the
value function is kept as one (n, n+1) block ``V = [V_xx | V_x]``, and per step
``[Q_xx | Q_x] = [l_xx | l_x] + A' [V_xx A | V_x]``, ``[Q_ux | Q_u] = [0 | l_u] + B' [V_xx A | V_x]``
and ``Q_uu = l_uu + B' V_xx B``.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["riccati_pass"]

SYMMETRISE_EVERY = 8
"""Re-symmetrise V_xx every this many steps (it drifts by rounding on long horizons)."""


@numba.njit(cache=True)
def _cholesky_lower(matrix: NDArray[np.float64], out: NDArray[np.float64]) -> bool:  # pragma: no cover - compiled
    """Lower Cholesky factor of ``matrix`` (m, m), reading its lower triangle, into ``out``.

    Returns False (``out`` partly written) when the matrix is not positive definite.
    """
    size = matrix.shape[0]
    for j in range(size):
        diagonal = matrix[j, j]
        for k in range(j):
            diagonal -= out[j, k] * out[j, k]
        if not diagonal > 0.0:  # also catches NaN
            return False
        root = np.sqrt(diagonal)
        out[j, j] = root
        for i in range(j + 1, size):
            value = matrix[i, j]
            for k in range(j):
                value -= out[i, k] * out[j, k]
            out[i, j] = value / root
        for i in range(j):
            out[i, j] = 0.0
    return True


@numba.njit(cache=True)
def _cholesky_solve(factor: NDArray[np.float64], rhs: NDArray[np.float64], out: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """Solve ``L L^T X = rhs`` (m, c) for X into ``out`` (m, c), ``L = factor`` lower triangular."""
    size, columns = rhs.shape
    for c in range(columns):
        for i in range(size):  # forward: L y = b
            value = rhs[i, c]
            for k in range(i):
                value -= factor[i, k] * out[k, c]
            out[i, c] = value / factor[i, i]
        for i in range(size - 1, -1, -1):  # backward: L^T x = y
            value = out[i, c]
            for k in range(i + 1, size):
                value -= factor[k, i] * out[k, c]
            out[i, c] = value / factor[i, i]


@numba.njit(cache=True)
def riccati_pass(a_batch: NDArray[np.float64], b_batch: NDArray[np.float64], cost_terms: NDArray[np.float64],
                 cost_uu: NDArray[np.float64], value_final: NDArray[np.float64], rho: float,
                 solutions: NDArray[np.float64]) -> tuple[bool, float, float]:  # pragma: no cover - compiled
    """One backward pass with control regularisation ``rho``.

    Args:
        a_batch: A_t = df/ds (T-1, n, n) of the discrete model about the nominal.
        b_batch: B_t = df/du (T-1, n, m).
        cost_terms: (T-1, n+m, n+1): rows :n = [l_xx | l_x], rows n: = [l_ux | l_u].
        cost_uu: l_uu (T-1, m, m).
        value_final: [V_xx | V_x] at the last time (n, n+1).
        rho: regularisation added to Q_uu's diagonal for the factorisation (the value update
            uses the unregularised Q_uu, as Tassa et al.).
        solutions: (T-1, m, n+1) output: Q_uu^-1 [Q_ux | Q_u] per step (so K = -[:, :, :n] and
            d = -[:, :, n]).

    Returns:
        (ok, dV1, dV2): ``ok`` False when some ``Q_uu + rho I`` is not positive definite (then
        ``solutions`` is incomplete); ``dV1 = sum d^T Q_u``, ``dV2 = 1/2 sum d^T Q_uu d``.
    """
    steps, n_state, n_control = b_batch.shape
    n_ext = n_state + 1
    value = value_final.copy()  # [V_xx | V_x]
    q_state = np.empty((n_state, n_ext))  # [Q_xx | Q_x]
    q_control = np.empty((n_control, n_ext))  # [Q_ux | Q_u]
    value_a = np.empty((n_state, n_state))  # V_xx A
    value_b = np.empty((n_state, n_control))  # V_xx B
    q_uu = np.empty((n_control, n_control))
    regularised = np.empty((n_control, n_control))
    factor = np.zeros((n_control, n_control))
    solution = np.empty((n_control, n_ext))
    inner = np.empty((n_control, n_ext))
    dv1 = 0.0
    dv2 = 0.0
    for t in range(steps - 1, -1, -1):
        a_t = a_batch[t]
        b_t = b_batch[t]
        # The loops run the innermost index over contiguous rows.
        value_a[:] = 0.0
        value_b[:] = 0.0
        for i in range(n_state):
            for k in range(n_state):
                v_ik = value[i, k]
                for j in range(n_state):
                    value_a[i, j] += v_ik * a_t[k, j]
                for j in range(n_control):
                    value_b[i, j] += v_ik * b_t[k, j]
        q_state[:] = cost_terms[t, :n_state]
        for c in range(n_control):
            for j in range(n_ext):
                q_control[c, j] = cost_terms[t, n_state + c, j]
            for j in range(n_control):
                q_uu[c, j] = cost_uu[t, c, j]
        for k in range(n_state):
            v_k = value[k, n_state]
            for i in range(n_state):  # A' [V_xx A | V_x]
                a_ki = a_t[k, i]
                for j in range(n_state):
                    q_state[i, j] += a_ki * value_a[k, j]
                q_state[i, n_state] += a_ki * v_k
            for c in range(n_control):  # B' [V_xx A | V_x] and B' V_xx B
                b_kc = b_t[k, c]
                for j in range(n_state):
                    q_control[c, j] += b_kc * value_a[k, j]
                q_control[c, n_state] += b_kc * v_k
                for j in range(n_control):
                    q_uu[c, j] += b_kc * value_b[k, j]
        for i in range(n_control):
            for j in range(n_control):
                regularised[i, j] = q_uu[i, j] + (rho if i == j else 0.0)
        if not _cholesky_lower(regularised, factor):
            return False, 0.0, 0.0
        _cholesky_solve(factor, q_control, solution)
        solutions[t] = solution
        if rho == 0.0:
            # Q_uu K = -Q_ux and Q_uu d = -Q_u: V = [Q_xx | Q_x] - Q_ux' Q_uu^-1 [Q_ux | Q_u].
            for k in range(n_control):
                for i in range(n_state):
                    q_ki = q_control[k, i]
                    for j in range(n_ext):
                        q_state[i, j] -= q_ki * solution[k, j]
            reduction = 0.0
            for k in range(n_control):
                reduction += solution[k, n_state] * q_control[k, n_state]
            dv1 -= reduction
            dv2 += 0.5 * reduction
        else:
            # Regularised gains [K | d] = -solution: V = [Q_xx | Q_x] + K' (Q_uu [K | d] + [Q_ux | Q_u]) + Q_ux' [K | d].
            for i in range(n_control):
                for j in range(n_ext):
                    acc = q_control[i, j]
                    for k in range(n_control):
                        acc -= q_uu[i, k] * solution[k, j]
                    inner[i, j] = acc
            for k in range(n_control):
                for i in range(n_state):
                    s_ki = solution[k, i]
                    q_ki = q_control[k, i]
                    for j in range(n_ext):
                        q_state[i, j] -= s_ki * inner[k, j] + q_ki * solution[k, j]
            first = 0.0
            second = 0.0
            for i in range(n_control):
                first += solution[i, n_state] * q_control[i, n_state]
                row = 0.0
                for k in range(n_control):
                    row += q_uu[i, k] * solution[k, n_state]
                second += solution[i, n_state] * row
            dv1 -= first
            dv2 += 0.5 * second
        if t % SYMMETRISE_EVERY == 0:
            for i in range(n_state):
                for j in range(i + 1, n_state):
                    mean = 0.5 * (q_state[i, j] + q_state[j, i])
                    q_state[i, j] = mean
                    q_state[j, i] = mean
        value[:] = q_state
    return True, dv1, dv2
