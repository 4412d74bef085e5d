r"""Sequential convex programming (SCP) of a collision-free, dynamically feasible trajectory.

The paper's section "Sequential Convex Programming for Trajectory Optimization", with the
Table II hyperparameters (:class:`~underground_ros.core.params.ScpParams`).

Knots and the knot-to-knot model
--------------------------------
The trajectory has ``T`` knots ``s_1..s_T`` spaced ``h = K dt`` apart (``K = knot_substeps``,
default 4 x 0.025 s = 0.1 s), with the control ``u_t`` held constant from knot ``t`` to knot
``t + 1``. The knot map is the exact composition of ``K`` explicit-Euler model steps::

    F(s, u) = step(... step(step(s, u), u) ..., u)               (K times; dynamics.step)
    A = dF/ds = a_K ... a_2 a_1,   B = dF/du = sum_k a_K ... a_{k+1} b_k      (chain rule)

where ``(a_k, b_k)`` are the step Jacobians at the k-th sub-step. So a plan that satisfies
``s_{t+1} = F(s_t, u_t)`` is exact for the true discrete model with piecewise-constant controls
(:func:`to_control_rate` expands it to the model rate). The horizon is
``T = clip(ceil(L / v_cruise / h) + 1, min_knots, max_knots)`` for an A* path of length ``L``.

Initial guess: positions = the A* path resampled uniformly by arc length to ``T`` points, every
other state entry zero, ``s_1 = s_init`` and ``s_T = s_goal``; controls = hover everywhere.

The convex subproblem of iteration ``k``
----------------------------------------
Linearised about the previous iterate ``(s^prev, u^prev)``, with
``A_t, B_t`` the knot Jacobians there and ``C_t = F(s^prev_t, u^prev_t) - A_t s^prev_t - B_t u^prev_t``::

    minimise   J = w_dist sum_{t=1}^{T} |s_t - s_goal|^2 + w_ctrl sum_{t=1}^{T-1} |u_t|^2
                   + w_nav sum_{t,j} xi^nav_{t,j} + w_dyn max_{t,i} |xi^dyn_{t,i}|
    subject to s_1 = s_init,   s_T = s_goal                 (s_goal: hover at the goal position)
               u_min <= u_t <= u_max
               s_{t+1} = A_t s_t + B_t u_t + C_t + xi^dyn_t
               |s_t - s^prev_t|_inf <= r_s gamma_s^k,   |u_t - u^prev_t|_inf <= r_u gamma_c^k
               max |xi^dyn| <= xi_max gamma_dyn^k
               |p_t - c_{t,j}|_2 <= R_{t,j} - xi^nav_{t,j}                    (navigation 1)
               sum_j w_{t,j} (xi^nav_{t,j} - D^prev_{t,j}) + (1/sigma) log sum_j exp(sigma D^prev_{t,j}) >= 0
                                                                              (navigation 2)
               xi^nav_{t,j} >= l_t                                            (floor, see below)

with ``p_t`` the position part of ``s_t``, ``D_{t,v}(s) = R_v - |p_t - c_v|`` the signed distance
of knot ``t`` to sphere ``v`` (positive inside) and ``w_t = softmax(sigma D^prev_t)``. The trust
regions use the infinity norm per knot (every entry of ``s_t - s^prev_t`` within ``r_s``): linear,
so the subproblem is a QP plus second-order cones.

Navigation 1 is the paper's ``xi^nav <= D(s)``: ``D`` is concave in ``s``, so it is the convex
cone above. Navigation 2 is the paper's softmax linearisation of the smooth max
``smax_sigma(x) = (1/sigma) log sum_j exp(sigma x_j)`` about ``x = D^prev_t``:
``smax(D^prev) + w^T (xi - D^prev) >= 0``. Because ``smax`` is convex its linearisation is a lower
bound, so the constraint implies ``smax_sigma(xi^nav_t) >= 0`` and hence
``max_j D_{t,j}(s) >= max_j xi^nav_{t,j} >= -log(V_local) / sigma`` (2.8 mm for V_local = 4,
sigma = 50): every knot is in the union of its spheres, to that tolerance.

Engineering choices (not in the paper)
--------------------------------------
* Local spheres: a corridor can have hundreds of spheres, and ``T x V`` cones would dominate
  the solve. Knot ``t`` uses only the ``V_local`` spheres (default 4) with the largest
  ``D^prev_{t,v}``, re-selected every iteration, so the problem's shape stays fixed
  (``T x V_local``) and its parameters are DPP. This is conservative (the knot must lie in the
  union of *its* spheres). Softmax and log-sum-exp are taken over the selected spheres.
* Negligible weights: slots whose softmax weight is below ``1e-8`` (a sphere more than
  ``ln(1e8)/sigma`` = 0.37 m "less inside" than the best one), and padding slots when ``V <
  V_local``, get weight exactly 0 and are filled with the knot's best sphere, so that their
  cone is always satisfiable. The offset is computed with the exact log-sum-exp, so the
  change to navigation 2 is at most ``1e-8 L`` per slot.
* Slack floor: minimising ``+w_nav sum xi^nav`` (as written) pushes every slot with a tiny or
  zero weight to minus infinity. Each slot is floored at
  ``l_t = min(-L, max_j D^prev_{t,j} - L)`` with ``L = sqrt(3) r_s + ln(1e8)/sigma + 0.5`` (2.6 m
  for Table II). Within the trust region a position moves at most ``sqrt(3) r_s``, so
  ``xi = D(s) >= l_t`` for every slot that is kept: the floor never removes a feasible
  trajectory, it only bounds the objective. Once every knot is inside the corridor ``l_t = -L``
  is constant, so floored slots add a constant to ``J`` and do not disturb the stopping test.
* Stopping: iteration ``k >= 2`` stops with ``converged=True`` when ``J_{k-1} - J_k <
  min_improvement`` (``J_k`` the subproblem's optimal value); otherwise at ``max_iterations``
  with ``converged=False``. A solver failure (e.g. an infeasible subproblem) also stops with
  ``converged=False``. When not converged the returned iterate is the one with the lowest
  merit ``J_k - w_dyn max|xi^dyn| + w_dyn max_t |F(s_t, u_t) - s_{t+1}|_inf`` (the
  objective with the model's true knot defect in place of the slack).

Implementation: one cvxpy problem per ``(T, V_local)``, with ``cp.Parameter`` for ``[A_t B_t]``
(per block of 50 knots, sixteen column parameters, each multiplied elementwise by the broadcast
column of ``[s_t u_t]``, which is DPP), ``C_t``, ``s^prev``, ``u^prev``, ``s_init``,
``s_goal``, the trust radii, the slack bound, the per-knot sphere centres/radii, the softmax
weights, offsets and floors. It is compiled once (``get_problem_data``), cached in the planner
and re-solved with Clarabel at every iteration and for every later plan of the same ``T``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Protocol

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.constraints import SOC, NonNeg, Zero
from cvxpy.reductions.dcp2cone.cone_matrix_stuffing import ParamConeProg
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.dynamics import (
    CONTROL_DIM,
    STATE_DIM,
    hover_control,
    hover_state,
    rollout,
    step,
    step_jacobians_batch,
)
from underground_ros.core.errors import InputError
from underground_ros.core.params import QuadrotorParams, ScpParams

__all__ = [
    "DistanceField",
    "ScpResult",
    "ScpPlanner",
    "ConvexSubproblem",
    "ScpClarabel",
    "knot_step",
    "knot_jacobians",
    "knot_count",
    "resample_path",
    "sphere_signed_distance",
    "initial_guess",
    "to_control_rate",
]

Array = NDArray[np.float64]

_WEIGHT_CUTOFF = 1e-8
"""Softmax weights below this are set to 0 (and their slot given the knot's best sphere)."""
_ACCEPTED = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
_EXCESS_WEIGHT = 1e6
"""Exact-penalty weight on exceeding the slack bound (see the module docstring)."""
_JACOBIAN_BLOCK = 50
"""Knots per Jacobian parameter block (see ConvexSubproblem)."""


class DistanceField(Protocol):
    """Anything with ``query(points (..., 3)) -> (...)`` signed distances [m] (a SignedDistanceField)."""

    def query(self, points: ArrayLike) -> Array: ...


# ----------------------------------------------------------------------------------------------
# Knot model
# ----------------------------------------------------------------------------------------------


def knot_step(states: ArrayLike, controls: ArrayLike, params: QuadrotorParams, substeps: int) -> Array:
    """``F(s, u)``: ``substeps`` explicit-Euler model steps with the control held.

    Args:
        states: (..., 12) states [core frame].
        controls: (..., 4) rotor commands [-], held for all sub-steps. Not clamped.
        params: model constants.
        substeps: ``K`` >= 1.

    Returns:
        (..., 12) states one knot (``K dt`` seconds) later.
    """
    current = np.asarray(states, dtype=np.float64)
    for _ in range(int(substeps)):
        current = step(current, controls, params)
    return current


def knot_jacobians(
    states: ArrayLike, controls: ArrayLike, params: QuadrotorParams, substeps: int
) -> tuple[Array, Array, Array]:
    """``F(s, u)`` and its Jacobians by the chain rule over the sub-steps, vectorised over knots.

    Args:
        states: (T, 12) states [core frame] (any leading dimensions).
        controls: (T, 4) rotor commands [-], ``controls[t]`` held from ``states[t]``.
        params: model constants.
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
        a_step, b_step = step_jacobians_batch(current, control, params)
        state_jacobian = a_step @ state_jacobian
        control_jacobian = a_step @ control_jacobian + b_step
        current = step(current, control, params)
    return current, state_jacobian, control_jacobian


def knot_count(path_length_m: float, scp: ScpParams, model: QuadrotorParams) -> int:
    """Horizon ``T = clip(ceil(L / cruise_speed / (K dt)) + 1, min_knots, max_knots)`` [knots]."""
    if not math.isfinite(path_length_m) or path_length_m < 0:
        raise InputError(f"path length must be a finite number of metres >= 0, got {path_length_m}")
    interval = scp.knot_substeps * model.dt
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


def sphere_signed_distance(points: ArrayLike, centers: ArrayLike, radii: ArrayLike) -> Array:
    """The paper's ``D``: ``radii[v] - |p - centers[v]|`` (..., V) [m] for points (..., 3) [m]."""
    points = np.asarray(points, dtype=np.float64)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    return radii - np.linalg.norm(points[..., None, :] - centers, axis=-1)


def initial_guess(
    path: ArrayLike, start_state: ArrayLike, goal_state: ArrayLike, horizon: int, model: QuadrotorParams
) -> tuple[Array, Array]:
    """The paper's initialisation: the resampled A* path with zero other states, hover controls.

    Args:
        path: (N, 3) A* path [m; core NED], start first.
        start_state: (12,) ``s_init``; becomes row 0 (so the trust region holds at the start).
        goal_state: (12,) ``s_goal``; becomes the last row.
        horizon: ``T`` knots.
        model: model constants (hover command).

    Returns:
        ``(states (T, 12), controls (T-1, 4))``.
    """
    states = np.zeros((horizon, STATE_DIM))
    states[:, :3] = resample_path(path, horizon)
    states[0] = np.asarray(start_state, dtype=np.float64)
    states[-1] = np.asarray(goal_state, dtype=np.float64)
    controls = np.tile(hover_control(model), (horizon - 1, 1))
    return states, controls


# ----------------------------------------------------------------------------------------------
# Result
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class ScpResult:
    """An SCP trajectory and honest figures about it.

    Attributes:
        states: (T, 12) planned knot states [core frame].
        controls: (T-1, 4) rotor commands [-], ``controls[t]`` held from knot t to t + 1.
        knot_dt: time between knots ``K dt`` [s].
        knot_substeps: model steps per knot ``K``.
        converged: the stopping test on J was met (see the module docstring).
        status: ``"converged"``, ``"max_iterations"`` or ``"solver_<cvxpy status>"``.
        iterations: convex subproblems solved successfully.
        returned_iteration: which of them (1-based) the returned trajectory is; 0 means the
            initial guess (no subproblem was solved).
        objective_history: optimal value ``J_k`` of each solved subproblem.
        compile_s: time spent building and compiling the cvxpy problem in this call [s]
            (0 when a cached problem of the same shape was reused).
        reused_compiled: whether a cached compiled problem was reused.
        solve_s: wall time of each ``problem.solve`` (parameter update + Clarabel + unpacking) [s].
        linearize_s: wall time of each linearisation and parameter preparation [s].
        max_dynamics_residual: max over knots and entries of |rolled - planned|, where the
            controls are rolled through the true model (K steps per knot) from ``s_init``.
        max_position_residual: the same over positions only [m].
        max_knot_defect: max |F(s_t, u_t) - s_{t+1}| over knots and entries (one-knot error).
        max_dynamics_slack: max |xi_dyn| of the returned iterate.
        corridor_violation_m: max over knots of ``-max_v D`` clipped at 0 [m] (0: all inside).
        min_clearance_m: min signed distance at the planned knot positions [m] (None: no field).
        min_rollout_clearance_m: min signed distance along the model-rate rollout [m].
    """

    states: Array
    controls: Array
    knot_dt: float
    knot_substeps: int
    converged: bool
    status: str
    iterations: int
    returned_iteration: int
    objective_history: list[float]
    compile_s: float
    reused_compiled: bool
    solve_s: list[float]
    linearize_s: list[float]
    max_dynamics_residual: float
    max_position_residual: float
    max_knot_defect: float
    max_dynamics_slack: float
    corridor_violation_m: float
    min_clearance_m: float | None
    min_rollout_clearance_m: float | None

    @property
    def horizon(self) -> int:
        """Number of knots T."""
        return int(self.states.shape[0])

    @property
    def times(self) -> Array:
        """(T,) knot times from the start [s]."""
        return np.arange(self.horizon) * self.knot_dt

    @property
    def objective(self) -> float:
        """J of the returned iterate's subproblem (nan when no subproblem was solved)."""
        if self.returned_iteration == 0:
            return float("nan")
        return self.objective_history[self.returned_iteration - 1]


def to_control_rate(result: ScpResult, params: QuadrotorParams) -> tuple[Array, Array]:
    """The plan at the model rate ``dt``: controls repeated K times, states rolled out.

    Args:
        result: an SCP result.
        params: model constants (must have the ``dt`` the plan was made with).

    Returns:
        ``(states (N, 12), controls (N-1, 4))`` with ``N - 1 = (T - 1) K``; ``states`` is the
        true model's rollout from ``result.states[0]``, so ``states[::K]`` differs from the
        planned knots by at most ``result.max_dynamics_residual``.
    """
    controls = np.repeat(result.controls, result.knot_substeps, axis=0)
    return rollout(result.states[0], controls, params), controls


# ----------------------------------------------------------------------------------------------
# The convex subproblem
# ----------------------------------------------------------------------------------------------


class ScpClarabel(CLARABEL):
    """cvxpy's Clarabel interface with an O(nnz) ``format_constraints`` (the solve is Clarabel's).

    Why: when it compiles a DPP problem, cvxpy 1.9 re-orders the rows of its parameter tensor for
    every second-order cone by a sparse product with a matrix of ``(n_variables + 1) x
    (n_parameters + 1)`` columns, and scipy's sparse product allocates work arrays of that many
    entries. With per-knot Jacobian parameters both factors grow with ``T``: at ``T = 40`` the
    compile already takes seconds and about 1 GB; at ``T = 250`` it needs tens of GB. For Zero,
    NonNeg and SOC constraints that re-ordering is a signed row permutation, applied here to the
    tensor's COO entries directly; the result is entry for entry the stock one (tested). Problems
    with any other cone fall back to the stock method.
    """

    def name(self) -> str:
        """A name of its own, as cvxpy requires of custom solvers."""
        return "CLARABEL_SCP"

    @classmethod
    def format_constraints(cls, problem, exp_cone_order):  # type: ignore[no-untyped-def]
        """See :meth:`cvxpy.reductions.solvers.conic_solvers.conic_solver.ConicSolver.format_constraints`."""
        constraints = problem.constraints
        if not constraints or any(type(constraint) not in (Zero, NonNeg, SOC) for constraint in constraints):
            return super().format_constraints(problem, exp_cone_order)
        sizes = [sum(arg.size for arg in constraint.args) for constraint in constraints]
        height = int(sum(sizes))
        permutation = np.arange(height, dtype=np.int64)
        sign = np.ones(height)
        offset = 0
        for constraint, size in zip(constraints, sizes, strict=True):
            if type(constraint) is Zero:
                sign[offset : offset + size] = -1.0
            elif type(constraint) is SOC:
                if constraint.axis != 0:
                    return super().format_constraints(problem, exp_cone_order)
                cones = constraint.args[0].size
                x_dim = constraint.args[1].shape[0] if constraint.args[1].shape else 1
                cone = np.arange(cones, dtype=np.int64)
                # t_k first, then X (x_dim x cones, column-major): row k (x_dim + 1) + 1 + i.
                permutation[offset : offset + cones] = offset + cone * (x_dim + 1)
                entries = np.arange(cones * x_dim, dtype=np.int64)
                permutation[offset + cones : offset + size] = (
                    offset + (entries // x_dim) * (x_dim + 1) + 1 + entries % x_dim
                )
            offset += size
        tensor = problem.A.tocoo()
        if tensor.shape[0] != height * (problem.x.size + 1):
            return super().format_constraints(problem, exp_cone_order)
        row = tensor.row.astype(np.int64)
        local = row % height
        restructured_a = type(tensor)(
            (tensor.data * sign[local], (permutation[local] + (row - local), tensor.col.astype(np.int64))),
            shape=tensor.shape,
        )
        return ParamConeProg(
            problem.q,
            problem.x,
            restructured_a,
            problem.variables,
            problem.var_id_to_col,
            problem.constraints,
            problem.parameters,
            problem.param_id_to_col,
            P=problem.P,
            formatted=True,
            lower_bounds=problem.lower_bounds,
            upper_bounds=problem.upper_bounds,
            lb_tensor=problem.lb_tensor,
            ub_tensor=problem.ub_tensor,
            dir_cones=problem.dir_cones,
        )



class ConvexSubproblem:
    """The DPP-parameterised convex subproblem for ``T`` knots and ``V_local`` spheres per knot.

    Parameters (all ``cp.Parameter``, set by :meth:`set_parameters`): ``jacobian_columns[b][j]``
    (knots of block b, 12) with ``jacobian_columns[b][j][t - start_b, i] = [A_t B_t][i, j]`` for
    j < 16 (``blocks`` lists the knot ranges ``[start_b, stop_b)``), ``offsets`` ``C`` (T-1, 12),
    ``previous_states`` (T, 12), ``previous_controls`` (T-1, 4), ``initial_state`` (12,),
    ``goal_state`` (12,), ``state_radius``, ``control_radius``, ``slack_bound`` (scalars),
    ``sphere_centers[j]`` (T, 3) and ``sphere_radii[j]`` (T,) for slot j, ``weights`` (T, V_local),
    ``nav_offsets`` (T,) ``= sum_j w D^prev - lse/sigma`` and ``nav_floor`` (T, V_local).

    Args:
        horizon: ``T`` >= 2 knots.
        local_spheres: ``V_local`` >= 1 sphere slots per knot.
        scp: weights (w_dist, w_ctrl, w_nav, w_dyn).
        model: control bounds.
        solver: default :class:`ScpClarabel`; ``cp.CLARABEL`` gives the stock interface (same
            problem data, but a compile that grows as T^2 in time and memory).
    """

    def __init__(
        self,
        horizon: int,
        local_spheres: int,
        scp: ScpParams,
        model: QuadrotorParams,
        solver: str | CLARABEL | None = None,
    ):
        if horizon < 2:
            raise InputError(f"SCP needs at least 2 knots, got {horizon}")
        if local_spheres < 1:
            raise InputError(f"need at least one sphere slot per knot, got {local_spheres}")
        began = time.perf_counter()
        self.horizon = int(horizon)
        self.local_spheres = int(local_spheres)
        n_state, n_control, knots, slots = STATE_DIM, CONTROL_DIM, self.horizon, self.local_spheres
        n_joint = n_state + n_control
        steps = knots - 1

        self.states = cp.Variable((knots, n_state), name="states")
        self.controls = cp.Variable((steps, n_control), name="controls")
        self.dynamics_slack = cp.Variable((steps, n_state), name="dynamics_slack")
        self.slack_max = cp.Variable(nonneg=True, name="slack_max")
        self.slack_excess = cp.Variable(nonneg=True, name="slack_excess")
        self.nav_slack = cp.Variable((knots, slots), name="nav_slack")

        self.offsets = cp.Parameter((steps, n_state), name="offsets")
        self.previous_states = cp.Parameter((knots, n_state), name="previous_states")
        self.previous_controls = cp.Parameter((steps, n_control), name="previous_controls")
        self.initial_state = cp.Parameter(n_state, name="initial_state")
        self.goal_state = cp.Parameter(n_state, name="goal_state")
        self.state_radius = cp.Parameter(nonneg=True, name="state_radius")
        self.control_radius = cp.Parameter(nonneg=True, name="control_radius")
        self.slack_bound = cp.Parameter(nonneg=True, name="slack_bound")
        self.sphere_centers = [cp.Parameter((knots, 3), name=f"centers_{j}") for j in range(slots)]
        self.sphere_radii = [cp.Parameter(knots, name=f"radii_{j}") for j in range(slots)]
        self.weights = cp.Parameter((knots, slots), nonneg=True, name="weights")
        self.nav_offsets = cp.Parameter(knots, name="nav_offsets")
        self.nav_floor = cp.Parameter((knots, slots), name="nav_floor")

        # predicted[t, i] = sum_j M_t[i, j] z_t[j] with M_t = [A_t B_t] and z_t = [s_t u_t]:
        # one elementwise product per column j of M with the column z[:, j] broadcast (DPP).
        # The knots are split into blocks of at most _JACOBIAN_BLOCK, one parameter per block
        # and column: cvxpy's compile cost of a parameter in a product grows with the square of
        # its size, so blocks keep the compile linear in T.
        self.blocks = [
            (start, min(start + _JACOBIAN_BLOCK, steps)) for start in range(0, steps, _JACOBIAN_BLOCK)
        ]
        self.jacobian_columns = [
            [cp.Parameter((stop - start, n_state), name=f"jacobian_{start}_{j}") for j in range(n_joint)]
            for start, stop in self.blocks
        ]
        dynamics = []
        for (start, stop), parameters in zip(self.blocks, self.jacobian_columns, strict=True):
            joint_columns = [self.states[start:stop, j : j + 1] for j in range(n_state)]
            joint_columns += [self.controls[start:stop, j : j + 1] for j in range(n_control)]
            predicted = self.offsets[start:stop] + self.dynamics_slack[start:stop]
            for column, values in zip(joint_columns, parameters, strict=True):
                predicted = predicted + cp.multiply(values, column)
            dynamics.append(self.states[start + 1 : stop + 1] == predicted)
        positions = self.states[:, :3]

        constraints = [
            self.states[0] == self.initial_state,
            self.states[-1] == self.goal_state,
            self.controls >= model.u_min,
            self.controls <= model.u_max,
            *dynamics,
            self.states - self.previous_states <= self.state_radius,
            self.previous_states - self.states <= self.state_radius,
            self.controls - self.previous_controls <= self.control_radius,
            self.previous_controls - self.controls <= self.control_radius,
            self.dynamics_slack <= self.slack_max,
            -self.dynamics_slack <= self.slack_max,
            self.slack_max <= self.slack_bound + self.slack_excess,
            cp.sum(cp.multiply(self.weights, self.nav_slack), axis=1) >= self.nav_offsets,
            self.nav_slack >= self.nav_floor,
        ]
        for slot in range(slots):
            constraints.append(
                cp.SOC(
                    self.sphere_radii[slot] - self.nav_slack[:, slot],
                    positions - self.sphere_centers[slot],
                    axis=1,
                )
            )
        objective = (
            scp.weight_distance * cp.sum_squares(self.states - self.goal_state)
            + scp.weight_control * cp.sum_squares(self.controls)
            + scp.weight_navigation * cp.sum(self.nav_slack)
            + scp.weight_dynamics * self.slack_max
        )
        self.paper_objective = objective
        """The paper's J (without the elastic term)."""
        objective = objective + _EXCESS_WEIGHT * self.slack_excess
        self.problem = cp.Problem(cp.Minimize(objective), constraints)
        self.solver = ScpClarabel() if solver is None else solver
        """The cvxpy solver the problem is compiled for and solved with (one instance: it is
        part of cvxpy's cache key)."""
        self._placeholder_values(model)
        # Compile once; cvxpy keeps the DPP program and re-applies parameters on every solve.
        self.problem.get_problem_data(self.solver, canon_backend=cp.COO_CANON_BACKEND)
        self.compile_s = time.perf_counter() - began
        """Seconds spent building and compiling [s]."""

    def _placeholder_values(self, model: QuadrotorParams) -> None:
        for parameter in self.problem.parameters():
            parameter.value = np.zeros(parameter.shape)
        self.weights.value = np.full(self.weights.shape, 1.0 / self.local_spheres)
        self.previous_controls.value = np.full(self.previous_controls.shape, model.hover_command)

    def is_dpp(self) -> bool:
        """Whether the problem satisfies the disciplined parametrized programming rules."""
        return bool(self.problem.is_dcp(dpp=True))

    def set_parameters(
        self,
        *,
        state_jacobians: Array,
        control_jacobians: Array,
        offsets: Array,
        previous_states: Array,
        previous_controls: Array,
        initial_state: Array,
        goal_state: Array,
        state_radius: float,
        control_radius: float,
        slack_bound: float,
        centers: Array,
        radii: Array,
        weights: Array,
        nav_offsets: Array,
        nav_floor: Array,
    ) -> None:
        """Write one iteration's data.

        Args:
            state_jacobians: (T-1, 12, 12) ``A_t``.
            control_jacobians: (T-1, 12, 4) ``B_t``.
            offsets: (T-1, 12) ``C_t``.
            previous_states: (T, 12) ``s^prev``.
            previous_controls: (T-1, 4) ``u^prev``.
            initial_state: (12,) ``s_init``.
            goal_state: (12,) ``s_goal``.
            state_radius: ``r_s`` (inf-norm per knot).
            control_radius: ``r_u`` (inf-norm per knot).
            slack_bound: bound on ``max |xi_dyn|``.
            centers: (T, V_local, 3) sphere centre of each slot [m].
            radii: (T, V_local) sphere radius of each slot [m].
            weights: (T, V_local) softmax weights (0 for unused slots).
            nav_offsets: (T,) ``sum_j w D^prev - lse/sigma`` [m].
            nav_floor: (T, V_local) lower bound on ``xi_nav`` [m].
        """
        joint = np.concatenate([state_jacobians, control_jacobians], axis=2)  # (T-1, 12, 16)
        for (start, stop), parameters in zip(self.blocks, self.jacobian_columns, strict=True):
            for column, parameter in enumerate(parameters):
                parameter.value = joint[start:stop, :, column]
        self.offsets.value = offsets
        self.previous_states.value = previous_states
        self.previous_controls.value = previous_controls
        self.initial_state.value = initial_state
        self.goal_state.value = goal_state
        self.state_radius.value = state_radius
        self.control_radius.value = control_radius
        self.slack_bound.value = slack_bound
        for slot in range(self.local_spheres):
            self.sphere_centers[slot].value = centers[:, slot]
            self.sphere_radii[slot].value = radii[:, slot]
        self.weights.value = weights
        self.nav_offsets.value = nav_offsets
        self.nav_floor.value = nav_floor

    def solve(self, **solver_options: object) -> str:
        """Solve with Clarabel; returns the cvxpy status (raises nothing on solver failure)."""
        try:
            self.problem.solve(solver=self.solver, **solver_options)
        except cp.SolverError:
            return "solver_error"
        return str(self.problem.status)


# ----------------------------------------------------------------------------------------------
# The planner
# ----------------------------------------------------------------------------------------------


def _navigation_data(
    positions: Array, centers: Array, radii: Array, local_spheres: int, sigma: float, floor_depth: float
) -> tuple[Array, Array, Array, Array, Array]:
    """Per-knot sphere slots, softmax weights, offsets and floors about ``positions`` (T, 3)."""
    distances = sphere_signed_distance(positions, centers, radii)  # (T, V)
    knots, count = distances.shape
    take = min(local_spheres, count)
    if take < count:
        chosen = np.argpartition(-distances, take - 1, axis=1)[:, :take]
    else:
        chosen = np.tile(np.arange(count), (knots, 1))
    chosen_distance = np.take_along_axis(distances, chosen, axis=1)
    order = np.argsort(-chosen_distance, axis=1)
    chosen = np.take_along_axis(chosen, order, axis=1)
    chosen_distance = np.take_along_axis(chosen_distance, order, axis=1)
    best = chosen_distance[:, :1]
    exponent = np.exp(sigma * (chosen_distance - best))
    total = exponent.sum(axis=1, keepdims=True)
    weights = exponent / total
    log_sum_exp = (sigma * best[:, 0] + np.log(total[:, 0])) / sigma  # (1/sigma) log sum exp(sigma D)
    weights = np.where(weights < _WEIGHT_CUTOFF, 0.0, weights)
    # Slots with zero weight (and padding when V < V_local) take the knot's best sphere.
    slots = np.tile(chosen[:, :1], (1, local_spheres))
    slot_weights = np.zeros((knots, local_spheres))
    slot_distance = np.tile(best, (1, local_spheres))
    slots[:, :take] = np.where(weights > 0, chosen, chosen[:, :1])
    slot_weights[:, :take] = weights
    slot_distance[:, :take] = np.where(weights > 0, chosen_distance, best)
    nav_offsets = (slot_weights * slot_distance).sum(axis=1) - log_sum_exp
    floor = np.minimum(-floor_depth, best[:, 0] - floor_depth)
    return (
        centers[slots],
        radii[slots],
        slot_weights,
        nav_offsets,
        np.tile(floor[:, None], (1, local_spheres)),
    )


@dataclasses.dataclass(eq=False)
class _Iterate:
    states: Array
    controls: Array
    objective: float
    slack: float
    merit: float


class ScpPlanner:
    """The paper's SCP, with compiled subproblems cached per horizon.

    Args:
        scp: SCP hyperparameters (Table II and the knot/horizon settings).
        model: quadrotor constants (dynamics, dt, control bounds).
        local_spheres: ``V_local``, sphere slots per knot (see the module docstring).
        solver_options: extra keyword arguments for ``problem.solve`` (Clarabel settings).

    Example:
        >>> planner = ScpPlanner(scp_params, quad_params)
        >>> result = planner.plan(start_state, goal_position, astar.positions,
        ...                       corridor.centers, corridor.radii, sdf=sdf)
    """

    def __init__(
        self,
        scp: ScpParams,
        model: QuadrotorParams,
        *,
        local_spheres: int = 4,
        solver_options: dict[str, object] | None = None,
    ):
        if scp.knot_substeps < 1:
            raise InputError(f"knot_substeps must be >= 1, got {scp.knot_substeps}")
        if scp.max_iterations < 1:
            raise InputError(f"max_iterations must be >= 1, got {scp.max_iterations}")
        if not 2 <= scp.min_knots <= scp.max_knots:
            raise InputError(f"need 2 <= min_knots <= max_knots, got {scp.min_knots}, {scp.max_knots}")
        if local_spheres < 1:
            raise InputError(f"local_spheres must be >= 1, got {local_spheres}")
        self.scp = scp
        self.model = model
        self.local_spheres = int(local_spheres)
        self.solver_options = dict(solver_options or {})
        self.floor_depth = math.sqrt(3.0) * scp.state_trust_radius + math.log(1.0 / _WEIGHT_CUTOFF) / scp.navigation_sigma + 0.5
        """``L`` of the navigation slack floor [m] (module docstring)."""
        self._cache: dict[tuple[int, int], ConvexSubproblem] = {}

    @property
    def knot_dt(self) -> float:
        """Time between knots ``K dt`` [s]."""
        return self.scp.knot_substeps * self.model.dt

    def horizon(self, path_length_m: float) -> int:
        """Knots ``T`` for an A* path of ``path_length_m`` metres (:func:`knot_count`)."""
        return knot_count(path_length_m, self.scp, self.model)

    def cached_horizons(self) -> list[int]:
        """Horizons with a compiled subproblem in the cache."""
        return sorted(horizon for horizon, _ in self._cache)

    def subproblem(self, horizon: int) -> tuple[ConvexSubproblem, bool]:
        """The compiled subproblem for ``horizon`` knots and whether it came from the cache."""
        key = (int(horizon), self.local_spheres)
        cached = self._cache.get(key)
        if cached is not None:
            return cached, True
        built = ConvexSubproblem(key[0], key[1], self.scp, self.model)
        self._cache[key] = built
        return built, False

    def plan(
        self,
        start_state: ArrayLike,
        goal_position: ArrayLike,
        path: ArrayLike,
        centers: ArrayLike,
        radii: ArrayLike,
        *,
        sdf: DistanceField | None = None,
        horizon: int | None = None,
    ) -> ScpResult:
        """Plan from ``start_state`` to hover at ``goal_position`` through the sphere corridor.

        Args:
            start_state: (12,) ``s_init`` [core frame].
            goal_position: (3,) goal [m; core NED]; ``s_goal`` is hover there (yaw 0).
            path: (N, 3) the A* path [m; core NED] (``AstarResult.positions``).
            centers: (V, 3) corridor sphere centres [m] (``Corridor.centers``).
            radii: (V,) corridor sphere radii [m] (``Corridor.radii``).
            sdf: optional field for the clearance figures of the result.
            horizon: ``T``; default from the path length (:meth:`horizon`).

        Returns:
            The SCP result (its best iterate with ``converged=False`` when not converged).

        Raises:
            InputError: malformed inputs.
        """
        points = np.asarray(path, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise InputError(f"path must have shape (N, 3) with N >= 1, got {points.shape}")
        length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
        knots = self.horizon(length) if horizon is None else int(horizon)
        if knots < 2:
            raise InputError(f"SCP needs at least 2 knots, got {knots}")
        goal_state = hover_state(goal_position)
        states, controls = initial_guess(points, start_state, goal_state, knots, self.model)
        return self.optimize(states, controls, centers, radii, sdf=sdf)

    def optimize(
        self,
        initial_states: ArrayLike,
        initial_controls: ArrayLike,
        centers: ArrayLike,
        radii: ArrayLike,
        *,
        sdf: DistanceField | None = None,
    ) -> ScpResult:
        """Run SCP from a given initial trajectory; ``s_init`` and ``s_goal`` are its first and last rows.

        Args:
            initial_states: (T, 12) initial state trajectory [core frame].
            initial_controls: (T-1, 4) initial controls [-].
            centers: (V, 3) sphere centres [m], V >= 1.
            radii: (V,) sphere radii [m].
            sdf: optional field for the clearance figures.

        Returns:
            The SCP result.
        """
        states = np.array(initial_states, dtype=np.float64)
        controls = np.array(initial_controls, dtype=np.float64)
        centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        radii = np.asarray(radii, dtype=np.float64).reshape(-1)
        if states.ndim != 2 or states.shape[1] != STATE_DIM or len(states) < 2:
            raise InputError(f"initial states must have shape (T, {STATE_DIM}) with T >= 2, got {states.shape}")
        if controls.shape != (len(states) - 1, CONTROL_DIM):
            raise InputError(f"initial controls must have shape ({len(states) - 1}, {CONTROL_DIM}), got {controls.shape}")
        if len(centers) == 0 or len(centers) != len(radii):
            raise InputError(f"need V >= 1 spheres with one radius each, got {len(centers)} centres, {len(radii)} radii")
        for name, array in (("states", states), ("controls", controls), ("centers", centers), ("radii", radii)):
            if not np.all(np.isfinite(array)):
                raise InputError(f"initial {name} must be finite")

        scp, model = self.scp, self.model
        substeps = scp.knot_substeps
        initial_state, goal_state = states[0].copy(), states[-1].copy()
        compile_began = time.perf_counter()
        subproblem, reused = self.subproblem(len(states))
        compile_s = 0.0 if reused else time.perf_counter() - compile_began

        history: list[float] = []
        solve_s: list[float] = []
        linearize_s: list[float] = []
        iterates: list[_Iterate] = []
        status = "max_iterations"
        converged = False
        for iteration in range(scp.max_iterations):
            began = time.perf_counter()
            predicted, a_matrices, b_matrices = knot_jacobians(states[:-1], controls, model, substeps)
            offsets = (
                predicted
                - np.einsum("tij,tj->ti", a_matrices, states[:-1])
                - np.einsum("tij,tj->ti", b_matrices, controls)
            )
            slot_centers, slot_radii, weights, nav_offsets, nav_floor = _navigation_data(
                states[:, :3], centers, radii, self.local_spheres, scp.navigation_sigma, self.floor_depth
            )
            subproblem.set_parameters(
                state_jacobians=a_matrices,
                control_jacobians=b_matrices,
                offsets=offsets,
                previous_states=states,
                previous_controls=controls,
                initial_state=initial_state,
                goal_state=goal_state,
                state_radius=scp.state_trust_radius * scp.state_trust_decay**iteration,
                control_radius=scp.control_trust_radius * scp.control_trust_decay**iteration,
                slack_bound=scp.max_dynamics_slack * scp.max_dynamics_slack_decay**iteration,
                centers=slot_centers,
                radii=slot_radii,
                weights=weights,
                nav_offsets=nav_offsets,
                nav_floor=nav_floor,
            )
            linearize_s.append(time.perf_counter() - began)
            began = time.perf_counter()
            solver_status = subproblem.solve(**self.solver_options)
            solve_s.append(time.perf_counter() - began)
            if solver_status not in _ACCEPTED or subproblem.states.value is None:
                status = f"solver_{solver_status}"
                break
            states = np.array(subproblem.states.value)
            controls = np.array(subproblem.controls.value)
            objective = float(subproblem.paper_objective.value)
            excess = float(subproblem.slack_excess.value)
            slack = float(subproblem.slack_max.value)
            defect = _max_knot_defect(states, controls, model, substeps)
            iterates.append(
                _Iterate(states, controls, objective, slack, objective - scp.weight_dynamics * (slack - defect))
            )
            history.append(objective)
            if len(history) >= 2 and history[-2] - history[-1] < scp.min_improvement:
                converged = True
                status = "converged"
                break

        if converged:
            chosen = iterates[-1]
        elif iterates:
            chosen = min(iterates, key=lambda item: item.merit)
        else:
            chosen = _Iterate(np.array(initial_states, dtype=np.float64), controls, float("nan"), float("nan"), float("nan"))
        return self._result(
            chosen,
            centers,
            radii,
            sdf,
            converged=converged,
            status=status,
            iterations=len(iterates),
            returned_iteration=iterates.index(chosen) + 1 if iterates else 0,
            objective_history=history,
            compile_s=compile_s,
            reused_compiled=reused,
            solve_s=solve_s,
            linearize_s=linearize_s,
        )

    def _result(
        self,
        chosen: _Iterate,
        centers: Array,
        radii: Array,
        sdf: DistanceField | None,
        **figures: object,
    ) -> ScpResult:
        model, substeps = self.model, self.scp.knot_substeps
        states, controls = chosen.states, chosen.controls
        dense_controls = np.repeat(controls, substeps, axis=0)
        dense_states = rollout(states[0], dense_controls, model)
        rolled = dense_states[::substeps]
        error = np.abs(rolled - states)
        inside = sphere_signed_distance(states[:, :3], centers, radii).max(axis=1)
        return ScpResult(
            states=states,
            controls=controls,
            knot_dt=self.knot_dt,
            knot_substeps=substeps,
            max_dynamics_residual=float(error.max()),
            max_position_residual=float(error[:, :3].max()),
            max_knot_defect=_max_knot_defect(states, controls, model, substeps),
            max_dynamics_slack=chosen.slack,
            corridor_violation_m=float(max(0.0, -inside.min())),
            min_clearance_m=None if sdf is None else float(np.min(sdf.query(states[:, :3]))),
            min_rollout_clearance_m=None if sdf is None else float(np.min(sdf.query(dense_states[:, :3]))),
            **figures,  # type: ignore[arg-type]
        )


def _max_knot_defect(states: Array, controls: Array, model: QuadrotorParams, substeps: int) -> float:
    """max |F(s_t, u_t) - s_{t+1}| over knots and entries."""
    return float(np.max(np.abs(knot_step(states[:-1], controls, model, substeps) - states[1:])))
