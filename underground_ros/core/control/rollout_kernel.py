"""The sampling controllers' hot path in one compiled pass: rollout, SDF lookups and every cost term.

MPPI, FlowMPPI, the combined controller's predictive check and the control flow's training
all need, for N control sequences U^n (N, H, 4), the total cost

    C^n = sum_{h=1}^{H} c(s^n_h, U^n_h),    s^n_h = F(s^n_{h-1}, U^n_h),    s^n_0 = s_0[n mod S]

of :class:`underground_ros.core.control.costs.TrajectoryCost` (the math is in that module's
docstring) under the Appendix model F (explicit Euler, :func:`underground_ros.core.vehicle.dynamics.derivative_trig_into`),
and none of them needs its gradient. Eager torch spends most of such a step on per-operation
overhead (about 20 small kernels per model step, 50 steps); here each sequence is one
sequential loop over its H steps in registers, the N sequences run in parallel (numba
``prange``), and the K x H states are never stored.

Start states and goals come one per *context*: S rows, and sequence n belongs to context
n mod S (one row for a control step; in training, M samples of B contexts flattened
sample-major, so n = m B + b). With ``goal_term: geodesic`` each goal's detour field
(:mod:`underground_ros.core.planning.geodesic`) is computed on the goal's first use and kept
in a small cache; the braking term reads the SDF's trilinear gradient in the same lookup as
its value. Arithmetic is float64 whatever the inputs' dtype; a rollout
that leaves the finite numbers costs +inf (the torch path's ``nan_to_num(nan=inf)``).

The torch :class:`TrajectoryCost` with :class:`QuadrotorTorch` stays the reference where
gradients are needed; ``test_rollout_kernel.py`` checks that both agree to 1e-5.
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.control.costs import CostParams, barrier_margin_at
from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField, distance_and_gradient_at, distance_at
from underground_ros.core.params import QuadrotorParams
from underground_ros.core.planning.geodesic import GoalDetourCache, detour_at, goal_detour_field
from underground_ros.core.vehicle.dynamics import (
    CONTROL_DIM,
    STATE_DIM,
    derivative_trig_into,
    kernel_constants,
)

__all__ = ["FusedRolloutCost", "cost_weights_vector"]

# TBB (the ``tbb`` wheel in requirements.txt): safe under fork and under threads, and its
# flights were the same to the bit in local worker processes and in Ray workers. numba's
# OpenMP layer made an MPPI step about 1.5 ms faster here, but GNU OpenMP aborts a child
# forked (without exec) from a process that ran the kernel, and a Ray worker's flight under it
# differed from a local worker's in the fourth digit of the mean thrust (not understood yet).
# An explicit NUMBA_THREADING_LAYER in the environment wins.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "safe"


def cost_weights_vector(params: CostParams, quadrotor: QuadrotorParams) -> NDArray[np.float64]:
    """The cost's weights, r and the hover command, then the tilt term's and the look-ahead switch: (21,) in the kernel's order.

    The barrier's margin is not among them: it depends on each context's goal (``margins``).
    """
    return np.array([
        params.goal_weight, params.goal_smoothing, params.stop_radius, params.velocity_weight,
        params.attitude_weight, params.angular_rate_weight, params.yaw_rate_weight, params.yaw_rate_free,
        params.max_speed, params.speed_weight, params.collision_cost, params.barrier_weight,
        params.control_weight, quadrotor.radius, quadrotor.hover_command,
        params.brake_weight, params.reaction_time, 1.0 / (2.0 * params.brake_acceleration),
        params.tilt_weight, math.cos(params.tilt_limit), 1.0 if params.brake_lookahead else 0.0,
    ], dtype=np.float64)


@numba.njit(cache=True, parallel=True, fastmath=False)
def _rollout_costs(starts: NDArray[np.float64], goals: NDArray[np.float64], controls: NDArray, dt: float,
                   model: NDArray[np.float64], weights: NDArray[np.float64], values: NDArray[np.float32],
                   origin: NDArray[np.float64], inverse_resolution: float,
                   detours: NDArray[np.float32], detour_origin: NDArray[np.float64], detour_inverse_resolution: float,
                   detour_rows: NDArray[np.int64], margins: NDArray[np.float64],
                   costs: NDArray[np.float64], clearances: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """Fill ``costs`` (N,) and ``clearances`` (N,) (min over h of phi(p_h) - r [m]) for ``controls`` (N, H, 4).

    ``detours`` (G, gx, gy, gz) are goal detour fields on one node grid; context s uses row
    ``detour_rows[s]``, or none (E_g = 0) where that is negative. ``margins`` (S,) are the
    contexts' barrier margins delta_g [m].
    """
    w_goal, eps, stop_radius, w_vel = weights[0], weights[1], weights[2], weights[3]
    w_att, w_rate, w_yaw, yaw_free = weights[4], weights[5], weights[6], weights[7]
    v_max, w_spd, w_col = weights[8], weights[9], weights[10]
    w_bar, w_u, radius, hover = weights[11], weights[12], weights[13], weights[14]
    w_brake, reaction, half_inverse_decel = weights[15], weights[16], weights[17]
    w_tilt, tilt_limit_cosine, lookahead = weights[18], weights[19], weights[20] > 0.0
    contexts = starts.shape[0]
    horizon = controls.shape[1]
    # Each sequence's state and rate live in its own rows of one buffer allocated here: numba
    # may hoist an allocation in the loop body out of the parallel loop, and then threads
    # would share it.
    work = np.empty((controls.shape[0], 2, STATE_DIM))
    for n in numba.prange(controls.shape[0]):
        context = n % contexts
        state = work[n, 0]
        rate = work[n, 1]
        state[:] = starts[context]
        gx, gy, gz = goals[context, 0], goals[context, 1], goals[context, 2]
        detour_row = detour_rows[context]
        margin = margins[context]
        total = 0.0
        lowest = np.inf
        # The sines and cosines of the state's Euler angles, once per state: the model step from
        # it and the attitude cost at it both use them (the cost's cos(r_y) cos(r_x) is cy * cx).
        sz, cz = math.sin(state[3]), math.cos(state[3])
        sy, cy = math.sin(state[4]), math.cos(state[4])
        sx, cx = math.sin(state[5]), math.cos(state[5])
        for h in range(horizon):
            # Widened first: numba keeps products of float32 commands in float32.
            u1, u2 = np.float64(controls[n, h, 0]), np.float64(controls[n, h, 1])
            u3, u4 = np.float64(controls[n, h, 2]), np.float64(controls[n, h, 3])
            derivative_trig_into(state, sz, cz, sy, cy, sx, cx, u1, u2, u3, u4, model, rate)
            finite = True
            for i in range(STATE_DIM):
                state[i] += dt * rate[i]
                finite = finite and math.isfinite(state[i])
            if not finite:
                total = np.inf
                lowest = -np.inf
                break
            sz, cz = math.sin(state[3]), math.cos(state[3])
            sy, cy = math.sin(state[4]), math.cos(state[4])
            sx, cx = math.sin(state[5]), math.cos(state[5])
            dx, dy, dz = state[0] - gx, state[1] - gy, state[2] - gz
            distance = math.sqrt(dx * dx + dy * dy + dz * dz + eps * eps)
            step_cost = (distance - eps) * w_goal
            if detour_row >= 0:
                step_cost += w_goal * detour_at(detours[detour_row], detour_origin, detour_inverse_resolution,
                                                state[0], state[1], state[2])
            gate = max(1.0 - distance / stop_radius, 0.0)
            speed_sq = state[6] * state[6] + state[7] * state[7] + state[8] * state[8]
            excess = max(math.sqrt(speed_sq + 1e-12) - v_max, 0.0)
            step_cost += excess * excess * w_spd
            tilt_cosine = cy * cx
            stop = speed_sq * w_vel + (1.0 - tilt_cosine) * (2.0 * w_att)
            stop += (state[9] * state[9] + state[10] * state[10] + state[11] * state[11]) * w_rate
            step_cost += gate * stop
            if w_yaw > 0.0:
                excess_yaw = max(abs(state[11]) - yaw_free, 0.0)
                step_cost += excess_yaw * excess_yaw * w_yaw
            if w_tilt > 0.0:
                excess_tilt = max(tilt_limit_cosine - tilt_cosine, 0.0)
                step_cost += excess_tilt * excess_tilt * w_tilt
            rock, normal_x, normal_y, normal_z = distance_and_gradient_at(
                values, origin, inverse_resolution, state[0], state[1], state[2])
            clearance = rock - radius
            lowest = min(lowest, clearance)
            if w_brake > 0.0:
                approach = max(-(state[6] * normal_x + state[7] * normal_y + state[8] * normal_z), 0.0)
                shortfall = max(approach * reaction + approach * approach * half_inverse_decel - clearance, 0.0)
                if lookahead:
                    reach = reaction + math.sqrt(speed_sq + 1e-12) * half_inverse_decel
                    ahead = distance_at(values, origin, inverse_resolution, state[0] + state[6] * reach,
                                        state[1] + state[7] * reach, state[2] + state[8] * reach)
                    shortfall = max(shortfall, radius - ahead)
                step_cost += shortfall * shortfall * w_brake
            if clearance <= 0.0:
                step_cost += w_col
            barrier = max(1.0 - clearance / margin, 0.0)
            step_cost += barrier * barrier * w_bar
            e1, e2, e3, e4 = u1 - hover, u2 - hover, u3 - hover, u4 - hover
            step_cost += (e1 * e1 + e2 * e2 + e3 * e3 + e4 * e4) * w_u
            total += step_cost
        costs[n] = total if math.isfinite(total) else np.inf
        clearances[n] = lowest


class FusedRolloutCost:
    """Total trajectory cost of control sequences under the true model, in one compiled pass.

    Args:
        field: the map (its float32 values are read in place).
        quadrotor: the model's constants, the vehicle radius r and the hover command.
        cost_params: the weights of the cost (the same as :class:`TrajectoryCost`'s).
        detour_capacity: goals whose detour fields are kept (one call may use this many).

    Example:
        >>> fused = FusedRolloutCost(world.sdf, QuadrotorParams(), CostParams())
        >>> costs = fused(state, sequences, goal)         # (12,), (K, H, 4), (3,) -> (K,)
    """

    def __init__(self, field: SignedDistanceField, quadrotor: QuadrotorParams, cost_params: CostParams,
                 detour_capacity: int = 4):
        self.field = field
        self.quadrotor = quadrotor
        self.cost_params = cost_params
        self._values = np.ascontiguousarray(field.values, dtype=np.float32)
        self._origin = np.asarray(field.origin, dtype=np.float64)
        self._inverse_resolution = 1.0 / float(field.resolution)
        self._model = np.array(kernel_constants(quadrotor))
        self._weights = cost_weights_vector(cost_params, quadrotor)
        self.detours: GoalDetourCache | None = None
        """The goals' detour fields (``goal_term: geodesic``), computed on first use of a goal."""
        if cost_params.geodesic:
            self.detours = GoalDetourCache(field, quadrotor.radius, cost_params.geodesic_stride, detour_capacity)
        self._no_detour = np.zeros((1, 2, 2, 2), dtype=np.float32)

    def set_weights(self, cost_params: CostParams) -> None:
        """Fly with other weights from the next call (a running node's ``cost.*`` changed).

        Raises:
            InputError: ``goal_term`` or ``geodesic_stride`` differ (they shape the detour fields,
                which are built once).
        """
        structure = ("goal_term", "geodesic_stride")
        if any(getattr(cost_params, name) != getattr(self.cost_params, name) for name in structure):
            raise InputError("goal_term and geodesic_stride are fixed once the cost is built")
        self.cost_params = cost_params
        self._weights = cost_weights_vector(cost_params, self.quadrotor)

    def costs_and_clearances(
        self, starts: ArrayLike, controls: NDArray, goals: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Costs C^n (N,) and the lowest clearance min_h phi(p^n_h) - r (N,) [m] of each sequence.

        Args:
            starts: start states (12,) or (S, 12) [core NED].
            controls: (N, H, 4) rotor commands [-], float32 or float64 (not clamped); N a
                multiple of S, sequence n starting from row n mod S.
            goals: goal positions (3,) or (S, 3) [m; core NED], one per start.

        Returns:
            float64 costs (+inf for a diverged rollout) and clearances (-inf for one).
        """
        starts = np.ascontiguousarray(np.asarray(starts, dtype=np.float64).reshape(-1, STATE_DIM))
        goals = np.ascontiguousarray(np.asarray(goals, dtype=np.float64).reshape(-1, 3))
        controls = np.asarray(controls)
        if controls.ndim != 3 or controls.shape[2] != CONTROL_DIM:
            raise ValueError(f"controls must have shape (N, H, {CONTROL_DIM}), got {controls.shape}")
        if controls.dtype not in (np.float32, np.float64):
            controls = controls.astype(np.float64)
        controls = np.ascontiguousarray(controls)
        if len(goals) != len(starts) or len(controls) % len(starts):
            raise ValueError(f"{len(starts)} starts, {len(goals)} goals and {len(controls)} sequences do not pair up")
        costs = np.empty(len(controls))
        clearances = np.empty(len(controls))
        if self.detours is not None:
            detours, rows = self.detours.stack, self.detours.indices(goals)
            detour_origin, detour_inverse_resolution = self.detours.origin, 1.0 / self.detours.resolution
        else:
            detours, rows = self._no_detour, np.full(len(goals), -1, dtype=np.int64)
            detour_origin, detour_inverse_resolution = self._origin, 1.0
        margins = np.ascontiguousarray(
            barrier_margin_at(self.cost_params, self.field.query(goals) - self.quadrotor.radius), dtype=np.float64)
        _rollout_costs(starts, goals, controls, float(self.quadrotor.dt), self._model, self._weights,
                       self._values, self._origin, self._inverse_resolution,
                       detours, detour_origin, detour_inverse_resolution, rows, margins, costs, clearances)
        return costs, clearances

    def compile(self) -> None:
        """Compile the kernel now, for the argument types of a control step (float32 commands).

        numba compiles on first use otherwise: with a cold cache (a fresh checkout) that took
        more than 10 s, inside a node's first answer, long enough for the supervisor to drop
        the node for a missing heartbeat. A one-step rollout of one sequence without a detour
        field, and (``goal_term: geodesic``) the detour field of a 4 x 4 x 4 free grid; nothing
        of this object changes.
        """
        if self.detours is not None:
            tiny = SignedDistanceField(values=np.full((4, 4, 4), 4.0, dtype=np.float32), origin=np.zeros(3),
                                       resolution=1.0)
            goal_detour_field(tiny, np.full(3, 1.5), self.quadrotor.radius, stride=1)
        starts, goals = np.zeros((1, STATE_DIM)), np.zeros((1, 3))
        controls = np.zeros((1, 1, CONTROL_DIM), dtype=np.float32)
        _rollout_costs(starts, goals, controls, float(self.quadrotor.dt), self._model, self._weights,
                       self._values, self._origin, self._inverse_resolution, self._no_detour, self._origin,
                       1.0, np.full(1, -1, dtype=np.int64), np.ones(1), np.empty(1), np.empty(1))

    def __call__(self, starts: ArrayLike, controls: NDArray, goals: ArrayLike) -> NDArray[np.float64]:
        """Costs C^n (N,) of (N, H, 4) sequences; see :meth:`costs_and_clearances`."""
        return self.costs_and_clearances(starts, controls, goals)[0]
