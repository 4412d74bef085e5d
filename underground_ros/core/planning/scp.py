r"""Sequential convex programming (SCP) of a collision-free, dynamically feasible trajectory.

The paper's section "Sequential Convex Programming for Trajectory Optimization", with the
Table II hyperparameters (:class:`~underground_ros.core.params.ScpParams`).

Knots and the knot-to-knot model
--------------------------------
The trajectory has ``T`` knots ``s_1..s_T`` spaced ``h = K dt`` apart (``K = knot_substeps``,
default 4 x 0.025 s = 0.1 s), with the control ``u_t`` held constant from knot ``t`` to knot
``t + 1``. The knot map is the exact composition of ``K`` explicit-Euler model steps::

    F(s, u) = step(... step(step(s, u), u) ..., u)                  (K times; dynamics.step)
    A = dF/ds = a_K ... a_2 a_1,    B = dF/du = sum_k a_K ... a_{k+1} b_k        (chain rule)

with ``(a_k, b_k)`` the step Jacobians at the k-th sub-step. A plan with
``s_{t+1} = F(s_t, u_t)`` is therefore exact for the true discrete model with piecewise-constant
controls (:func:`to_control_rate` expands it to the model rate). The horizon for an A* path of
length ``L`` is ``T = clip(ceil(L / cruise_speed / h) + 1, min_knots, max_knots)``.

Initial guess (the paper's): positions = the A* path resampled uniformly by arc length to ``T``
points, every other state entry zero, controls = hover everywhere; the first and last rows are
set to ``s_init`` and ``s_goal`` so that the trust region holds at the fixed ends.

The convex subproblem of iteration k = 0, 1, ...
------------------------------------------------
Linearised about the previous iterate ``(s^prev, u^prev)``: ``A_t, B_t`` are the knot Jacobians
there and ``C_t = F(s^prev_t, u^prev_t) - A_t s^prev_t - B_t u^prev_t``. With ``p_t`` the position
part of ``s_t``, the corridor's spheres ``(c_v, R_v)`` and ``D_{t,v}(s) = R_v - |p_t - c_v|_2``
(the paper's ``D``: positive inside sphere v)::

    minimise    J + rho (sum_t |s_t - s^prev_t|^2 + sum_t |u_t - u^prev_t|^2)
    J        =  w_dist sum_{t=1}^{T} |s_t - s_goal|^2 + w_ctrl sum_{t=1}^{T-1} |u_t|^2
                + w_nav sum_{t,j} xi^nav_{t,j} + w_dyn max_{t,i} |xi^dyn_{t,i}|
    subject to  s_1 = s_init,   s_T = s_goal              (s_goal: hover at the goal position)
                u_min <= u_t <= u_max
                s_{t+1} = A_t s_t + B_t u_t + C_t + xi^dyn_t
                |s_t - s^prev_t|_inf <= r_s gamma_s^k,    |u_t - u^prev_t|_inf <= r_c gamma_c^k
                max |xi^dyn| <= xi_max gamma_dyn^k                          (elastic, see below)
                xi^nav_{t,j} <= D_{t,v(t,j)}(s),  i.e.  |p_t - c_{t,j}|_2 <= R_{t,j} - xi^nav_{t,j}
                sum_j w_{t,j} (xi^nav_{t,j} - D^prev_{t,j}) + (1/sigma) log sum_j exp(sigma D^prev_{t,j}) >= 0
                xi^nav_{t,j} >= l_t                                         (floor, see below)

    w_t = softmax(sigma D^prev_t),   D^prev = D(s^prev),   sigma = navigation_sigma

``j`` runs over the ``V_local`` sphere slots of knot ``t`` (below). The trust regions use the
infinity norm per knot (every entry of ``s_t - s^prev_t`` within ``r_s``): linear, so the
subproblem is a QP with second-order cones, solved by Clarabel.

The first navigation constraint is the paper's ``xi^nav <= D(s)``: ``D`` is concave in ``s``, so it
is the convex cone above. The second is the paper's softmax linearisation of the smooth max
``smax(x) = (1/sigma) log sum_j exp(sigma x_j)`` about ``x = D^prev_t``: ``smax(D^prev_t) + w_t^T
(xi^nav_t - D^prev_t) >= 0``. ``smax`` is convex, so its linearisation is a lower bound and the
constraint implies ``smax(xi^nav_t) >= 0``, hence ``max_j D_{t,j}(s) >= max_j xi^nav_{t,j} >=
-log(V_local)/sigma`` (2.8 cm for V_local = 4, sigma = 50): every knot lies in the union of
its spheres, to that tolerance.

Stopping: iteration ``k >= 1`` (the second solve onwards) ends the loop with ``converged=True``
when ``|J_{k-1} - J_k| < min_improvement * max(|J_{k-1}|, 1)`` (relative; ``J`` is the paper's objective above, without the
proximal term), the slack bound held, and the model's true knot defect ``max |F(s_t, u_t) -
s_{t+1}|`` is at most ``dynamics_tolerance``; otherwise SCP stops at ``max_iterations`` (or at a
solver failure) with ``converged=False`` and returns its best iterate: the one with the lowest
merit ``J - w_dyn max|xi^dyn| + 1e4 max |F(s_t, u_t) - s_{t+1}|`` (J with the true defect, heavily
weighted, in place of the slack).

Engineering choices (not in the paper)
--------------------------------------
* Local spheres: a corridor can have hundreds of spheres and ``T x V`` cones would dominate the
  solve. Knot ``t`` uses the ``V_local`` spheres (default 4) with the largest ``D^prev_{t,v}``,
  re-selected every iteration, so the problem's shape (``T x V_local``) stays fixed and its
  data are DPP parameters. This is conservative: a knot must lie in the union of its own
  spheres. Softmax, log-sum-exp and the ``w_nav`` sum are taken over the selected slots.
* Negligible weights: a slot whose softmax weight is below ``1e-8`` (a sphere more than
  ``ln(1e8)/sigma`` = 0.37 m less deep than the knot's best one), and a padding slot when ``V <
  V_local``, gets weight exactly 0 and the knot's best sphere, so that its cone can always be
  met. The offset keeps the exact log-sum-exp, so navigation 2 changes by at most
  ``1e-8 L`` per slot.
* Slack floor: minimising ``+w_nav sum xi^nav`` as written drives every slot with a tiny or zero
  weight to minus infinity. Each slot is floored at ``l_t = min(-L, max_v D^prev_{t,v} - L)``
  with ``L = sqrt(3) r_s + ln(1e8)/sigma + 0.5`` (2.6 m for Table II). In the trust region a
  position moves at most ``sqrt(3) r_s``, so ``xi = D(s) >= l_t`` for every kept slot: the floor
  never removes a feasible trajectory, it only bounds the objective. Once every knot is inside
  the corridor ``l_t = -L`` is constant, so floored slots add a constant to ``J``.
* Elastic slack bound: with the objective's ``max`` penalty, any slack one knot needs is free
  for all knots, so the first iterations spend it everywhere (e.g. letting the slack carry part
  of the vehicle's weight to save control effort); halving the bound each iteration can then
  make the next subproblem infeasible (it does on a 50 m corridor at the third iteration). The
  bound is therefore imposed as ``max|xi^dyn| <= xi_max gamma^k + e``, ``e >= 0``, with ``1e6 e``
  in the objective: an exact penalty, identical to the hard bound whenever that is feasible, and
  the least violation otherwise (reported in ``slack_excess_history``; an iteration with
  ``e > 1e-7`` cannot be the converged one).
* Proximal term ``rho`` (default 0.1, ``rho = 0`` is the paper's subproblem): with the paper's
  fixed trust-region schedule the undamped iteration falls into a period-2 oscillation whose
  amplitude only shrinks with the trust radius (knot defect ~3e-3 after 25 iterations on a 40
  knot hop, ~2e-2 after 30 on a 50 m corridor). The penalized-trust-region term of Malyuta et
  al. (the paper's SCP reference) damps it: the same hop converges in 17 iterations to a defect
  of 2e-5, and the 50 m corridor ends with 8e-3. It vanishes at a fixed point, so converged
  solutions solve the same problem; it is not part of ``J`` or of the stopping test.
* Stopping: the J test alone can fire by coincidence while the iterate is far from dynamically
  feasible (seen at the second iteration, defect 0.3), and an increase of J (the slack bound
  forcing the trajectory back) is change, not convergence; hence ``|Delta J|`` and the
  ``dynamics_tolerance`` requirement above.

Implementation
--------------
One cvxpy problem per ``(T, V_local)``, compiled once (``get_problem_data``) and cached in the
planner, re-solved with Clarabel at every iteration and for every later plan of the same ``T``.
Its parameters are ``[A_t B_t]`` (per block of 50 knots and per column ``j`` of ``[s u]``, the
structurally nonzero rows of that column, multiplied elementwise by the broadcast column of
the variables and scattered by a constant 0/1 matrix: DPP), ``C_t``, ``s^prev``, the trust
radius, the control bounds ``max(u_min, u^prev - r_c)`` / ``min(u_max, u^prev + r_c)``,
``s_init``, ``s_goal``, the linear part of the quadratic objective (``w_dist s_goal + rho s^prev``,
``rho u^prev``), the slack bound, the per-knot sphere centres and radii, the softmax weights,
offsets and floors. Positions are expressed relative to the goal inside the solver (the model
is translation invariant), which keeps the problem well scaled. Four measures keep cvxpy's
compile and Clarabel's solve fast: blocks of at most 50 knots per parameter (cvxpy's compile
cost of a parameter in a product grows with the square of its size); :class:`ScpClarabel`
(an O(nnz) re-ordering of the cone rows in place of cvxpy's, which needs memory proportional
to variables x parameters); the parameter-dependent linear objective moved into equality
constraints on a few epigraph variables (cvxpy densifies variables x parameters for parameters
in a quadratic objective); and Clarabel's data ``update`` with iterative refinement off.
Measured on the 2-core development machine, T = 251 (50 m corridor): compile 0.2 s, about
0.13 s per iteration (0.11 s of it Clarabel, ~24 interior-point iterations), 30 iterations.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Protocol

import cvxpy as cp
import numpy as np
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
from underground_ros.core.planning.corridor import sphere_signed_distance

__all__ = [
    "DistanceField",
    "ScpResult",
    "ScpPlanner",
    "ConvexSubproblem",
    "ScpClarabel",
    "knot_step",
    "knot_jacobians",
    "jacobian_sparsity",
    "knot_count",
    "resample_path",
    "initial_guess",
    "to_control_rate",
]

Array = NDArray[np.float64]

_WEIGHT_CUTOFF = 1e-8
"""Softmax weights below this become 0 (and their slot gets the knot's best sphere)."""
_EXCESS_WEIGHT = 1e6
"""Exact-penalty weight on exceeding the dynamics slack bound."""
_EXCESS_TOLERANCE = 1e-7
"""An iterate whose slack exceeds its bound by more than this cannot be the converged one."""
_MERIT_DEFECT_WEIGHT = 1e4
"""Weight of the true knot defect in the merit that picks the best unconverged iterate."""
_JACOBIAN_BLOCK = 50
"""Knots per parameter block (cvxpy compile time grows with the square of a parameter's size)."""
_ACCEPTED = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


class DistanceField(Protocol):
    """Anything with ``query(points (..., 3)) -> (...)`` signed distances [m], e.g. a SignedDistanceField."""

    def query(self, points: ArrayLike) -> Array: ...


# ----------------------------------------------------------------------------------------------
# Knot model and helpers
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


def jacobian_sparsity(params: QuadrotorParams, substeps: int, samples: int = 32) -> NDArray[np.bool_]:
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
    _, a_matrices, b_matrices = knot_jacobians(states, controls, params, substeps)
    return np.any(np.concatenate([a_matrices, b_matrices], axis=2) != 0.0, axis=0)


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


def initial_guess(
    path: ArrayLike, start_state: ArrayLike, goal_state: ArrayLike, horizon: int, model: QuadrotorParams
) -> tuple[Array, Array]:
    """The paper's initialisation: the resampled A* path with zero other states, hover controls.

    Args:
        path: (N, 3) A* path [m; core NED], start first.
        start_state: (12,) ``s_init``; becomes row 0.
        goal_state: (12,) ``s_goal``; becomes the last row.
        horizon: ``T`` knots, >= 2.
        model: model constants (hover command).

    Returns:
        ``(states (T, 12), controls (T-1, 4))``.
    """
    states = np.zeros((horizon, STATE_DIM))
    states[:, :3] = resample_path(path, horizon)
    states[0] = np.asarray(start_state, dtype=np.float64).reshape(STATE_DIM)
    states[-1] = np.asarray(goal_state, dtype=np.float64).reshape(STATE_DIM)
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
        converged: the stopping test was met (module docstring).
        status: ``"converged"``, ``"max_iterations"`` or ``"solver_<cvxpy status>"``.
        iterations: convex subproblems solved.
        returned_iteration: which of them (1-based) ``states``/``controls`` come from; 0 means
            the initial guess (no subproblem was solved).
        objective_history: the paper's ``J`` at each subproblem's solution.
        slack_excess_history: how far ``max |xi_dyn|`` exceeded its scheduled bound in each
            subproblem (0 when the paper's hard bound was feasible).
        defect_history: each iterate's true knot defect ``max |F(s_t, u_t) - s_{t+1}|``.
        compile_s: building and compiling the cvxpy problem in this call [s] (0 when reused).
        reused_compiled: whether a cached compiled problem of this shape was reused.
        solve_s: wall time of each ``problem.solve`` (parameters, Clarabel, unpacking) [s].
        linearize_s: wall time of each linearisation and parameter preparation [s].
        solver_iterations: Clarabel's interior-point iterations per solve.
        total_s: wall time of the whole optimisation, figures included [s].
        max_dynamics_residual: max over knots and entries of |rolled - planned|, with the
            controls rolled through the true model (K steps per knot) from ``s_init`` in one
            open-loop run (unstable dynamics amplify the knot defects over a long horizon).
        max_position_residual: the same over positions only [m].
        max_knot_defect: max |F(s_t, u_t) - s_{t+1}| over knots and entries (one-knot error).
        max_dynamics_slack: max |xi_dyn| of the returned iterate.
        corridor_violation_m: max over knots of ``-max_v D`` clipped at 0 [m] (0: all inside).
        min_clearance_m: min signed distance at the planned knot positions [m] (None: no field).
        min_rollout_clearance_m: min signed distance along the model-rate trajectory of
            :func:`to_control_rate` (each knot interval rolled out from its knot) [m].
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
    slack_excess_history: list[float]
    defect_history: list[float]
    compile_s: float
    reused_compiled: bool
    solve_s: list[float]
    linearize_s: list[float]
    solver_iterations: list[int]
    total_s: float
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
        """The paper's J of the returned iterate (nan when no subproblem was solved)."""
        if self.returned_iteration == 0:
            return float("nan")
        return self.objective_history[self.returned_iteration - 1]


def to_control_rate(
    result: ScpResult, params: QuadrotorParams, *, from_knots: bool = True
) -> tuple[Array, Array]:
    """The plan at the model rate ``dt``: controls repeated K times, states rolled out.

    Args:
        result: an SCP result.
        params: model constants (the ``dt`` the plan was made with).
        from_knots: roll each knot interval out from its planned knot state (default), so the
            states stay within one knot defect of the plan; False rolls the whole plan out from
            ``s_init`` in one open-loop run (exact model states for these controls, but an
            unconverged plan's defects grow along an unstable open loop).

    Returns:
        ``(states (N, 12), controls (N-1, 4))`` with ``N - 1 = (T - 1) K``; ``states[::K]`` are
        the planned knots when ``from_knots`` (the rolled end of interval t replaced by knot t+1).
    """
    substeps = result.knot_substeps
    controls = np.repeat(result.controls, substeps, axis=0)
    if not from_knots:
        return rollout(result.states[0], controls, params), controls
    pieces = rollout(result.states[:-1], result.controls[:, None, :].repeat(substeps, axis=1), params)
    states = np.concatenate([pieces[:, :substeps].reshape(-1, STATE_DIM), result.states[-1:]], axis=0)
    return states, controls


# ----------------------------------------------------------------------------------------------
# Clarabel through cvxpy, with a linear-time cone re-ordering
# ----------------------------------------------------------------------------------------------


class ScpClarabel(CLARABEL):
    """cvxpy's Clarabel interface with an O(nnz) ``format_constraints``; the solve is Clarabel's.

    Why: compiling a DPP problem, cvxpy 1.9 re-orders the rows of its parameter tensor for every
    second-order cone by a sparse product with a matrix of ``(n_variables + 1) x (n_parameters
    + 1)`` columns, and scipy's sparse product allocates work arrays that long. Per-knot Jacobian
    parameters make both factors grow with ``T``: at ``T = 40`` that compile takes seconds and
    1 GB, at ``T = 250`` it is killed for memory. For Zero, NonNeg and SOC constraints the
    re-ordering is a signed row permutation, applied here to the tensor's COO entries; the
    problem data are entry for entry the stock ones (tested). Any other cone falls back to the
    stock method.
    """

    def name(self) -> str:
        """A name of its own, as cvxpy requires of custom solvers."""
        return "CLARABEL_SCP"

    @classmethod
    def format_constraints(cls, problem, exp_cone_order):  # type: ignore[no-untyped-def]
        """See ``cvxpy.reductions.solvers.conic_solvers.conic_solver.ConicSolver.format_constraints``."""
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
                # Rows: t_0..t_{n-1}, then X column-major; cone k becomes t_k, X[:, k].
                permutation[offset : offset + cones] = offset + np.arange(cones, dtype=np.int64) * (x_dim + 1)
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
        restructured = type(tensor)(
            (tensor.data * sign[local], (permutation[local] + (row - local), tensor.col.astype(np.int64))),
            shape=tensor.shape,
        )
        return ParamConeProg(
            problem.q,
            problem.x,
            restructured,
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


# ----------------------------------------------------------------------------------------------
# The convex subproblem
# ----------------------------------------------------------------------------------------------


class ConvexSubproblem:
    """The DPP-parameterised convex subproblem for ``T`` knots and ``V_local`` sphere slots.

    Variables: ``states`` (T, 12), ``controls`` (T-1, 4), ``dynamics_slack`` ``xi_dyn``
    (T-1, 12), ``nav_slack`` ``xi_nav`` (T, V_local), ``slack_max`` (epigraph of ``max|xi_dyn|``)
    and ``slack_excess`` (the elastic part of the slack bound); ``linear_terms`` carries the
    parameter-dependent linear part of the objective, one entry per block.

    Parameters (``cp.Parameter``, written by :meth:`set_parameters`): per knot block ``b``
    (``blocks`` lists the ranges ``[start_b, stop_b)`` of at most 50 knots) and used column
    ``j`` of ``[s u]``: ``jacobian_columns[b][i]`` (block length, rows of column j in the
    pattern); ``offsets`` ``C`` (T-1, 12); ``previous_states`` (T, 12); ``state_radius``;
    ``control_lower`` / ``control_upper`` (T-1, 4); ``initial_state``, ``goal_state`` (12,);
    ``state_linear[b]`` / ``control_linear[b]`` (the linear part ``w_dist s_goal + rho s^prev``,
    ``rho u^prev`` of the quadratic objective); ``slack_bound``; ``sphere_centers[j]`` (T, 3),
    ``sphere_radii[j]`` (T,); ``weights`` (T, V_local); ``nav_offsets`` (T,); ``nav_floor``
    (T, V_local).

    The quadratic terms are written ``(w + rho) |x|^2 - 2 <x, linear>`` so that cvxpy needs no
    auxiliary variables; the dropped constants do not change the minimiser (the planner
    evaluates ``J`` itself).

    Args:
        horizon: ``T`` >= 2 knots.
        local_spheres: ``V_local`` >= 1 sphere slots per knot.
        scp: weights (w_dist, w_ctrl, w_nav, w_dyn).
        proximal_weight: ``rho`` >= 0.
        jacobian_pattern: (12, 16) bool structural nonzeros of ``[A B]`` (default: dense).
        solver: default a new :class:`ScpClarabel`; ``cp.CLARABEL`` gives the stock interface
            (same data; compile time and memory grow as T^2).
    """

    def __init__(
        self,
        horizon: int,
        local_spheres: int,
        scp: ScpParams,
        *,
        proximal_weight: float = 0.0,
        jacobian_pattern: ArrayLike | None = None,
        solver: str | CLARABEL | None = None,
    ):
        if horizon < 2:
            raise InputError(f"SCP needs at least 2 knots, got {horizon}")
        if local_spheres < 1:
            raise InputError(f"need at least one sphere slot per knot, got {local_spheres}")
        if not proximal_weight >= 0:
            raise InputError(f"proximal weight must be >= 0, got {proximal_weight}")
        began = time.perf_counter()
        self.horizon = int(horizon)
        self.local_spheres = int(local_spheres)
        self.weight_distance = float(scp.weight_distance)
        self.proximal_weight = float(proximal_weight)
        n_state, n_control, knots, slots = STATE_DIM, CONTROL_DIM, self.horizon, self.local_spheres
        n_joint = n_state + n_control
        steps = knots - 1
        pattern = (
            np.ones((n_state, n_joint), dtype=bool)
            if jacobian_pattern is None
            else np.asarray(jacobian_pattern, dtype=bool)
        )
        if pattern.shape != (n_state, n_joint):
            raise InputError(f"jacobian_pattern must have shape ({n_state}, {n_joint}), got {pattern.shape}")
        self.jacobian_pattern = pattern
        """(12, 16) bool: entries of ``[A_t B_t]`` that may be nonzero (the others must be 0)."""
        self.blocks = [
            (start, min(start + _JACOBIAN_BLOCK, steps)) for start in range(0, steps, _JACOBIAN_BLOCK)
        ]
        self.state_blocks = [
            (start, min(start + _JACOBIAN_BLOCK, knots)) for start in range(0, knots, _JACOBIAN_BLOCK)
        ]
        self._rows = [np.flatnonzero(pattern[:, j]) for j in range(n_joint)]
        self._columns = [j for j in range(n_joint) if len(self._rows[j])]

        self.states = cp.Variable((knots, n_state), name="states")
        self.controls = cp.Variable((steps, n_control), name="controls")
        self.dynamics_slack = cp.Variable((steps, n_state), name="dynamics_slack")
        self.nav_slack = cp.Variable((knots, slots), name="nav_slack")
        self.slack_max = cp.Variable(nonneg=True, name="slack_max")
        self.slack_excess = cp.Variable(nonneg=True, name="slack_excess")

        self.jacobian_columns = [
            [
                cp.Parameter((stop - start, len(self._rows[j])), name=f"jacobian_{start}_{j}")
                for j in self._columns
            ]
            for start, stop in self.blocks
        ]
        self.offsets = cp.Parameter((steps, n_state), name="offsets")
        self.previous_states = cp.Parameter((knots, n_state), name="previous_states")
        self.state_radius = cp.Parameter(nonneg=True, name="state_radius")
        self.control_lower = cp.Parameter((steps, n_control), name="control_lower")
        self.control_upper = cp.Parameter((steps, n_control), name="control_upper")
        self.initial_state = cp.Parameter(n_state, name="initial_state")
        self.goal_state = cp.Parameter(n_state, name="goal_state")
        self.state_linear = [
            cp.Parameter((stop - start, n_state), name=f"state_linear_{start}")
            for start, stop in self.state_blocks
        ]
        self.control_linear = [
            cp.Parameter((stop - start, n_control), name=f"control_linear_{start}")
            for start, stop in self.blocks
        ]
        self.slack_bound = cp.Parameter(nonneg=True, name="slack_bound")
        self.sphere_centers = [cp.Parameter((knots, 3), name=f"centers_{j}") for j in range(slots)]
        self.sphere_radii = [cp.Parameter(knots, name=f"radii_{j}") for j in range(slots)]
        self.weights = cp.Parameter((knots, slots), nonneg=True, name="weights")
        self.nav_offsets = cp.Parameter(knots, name="nav_offsets")
        self.nav_floor = cp.Parameter((knots, slots), name="nav_floor")
        self.state_limit = cp.Parameter((knots, 5), nonneg=True, name="state_limit")
        """Bounds on |r_y|, |r_x| [rad] and |vx|, |vy|, |vz| [m/s] per knot (see :meth:`set_parameters`)."""
        self._base_limit = np.array([scp.max_tilt_rad] * 2 + [scp.max_speed] * 3)
        self._limit_relax_knots = max(int(scp.limit_relax_knots), 1)

        constraints = [
            self.states[0] == self.initial_state,
            self.states[-1] == self.goal_state,
            self.controls >= self.control_lower,
            self.controls <= self.control_upper,
            self.states - self.previous_states <= self.state_radius,
            self.previous_states - self.states <= self.state_radius,
            self.dynamics_slack <= self.slack_max,
            -self.dynamics_slack <= self.slack_max,
            self.slack_max <= self.slack_bound + self.slack_excess,
            cp.sum(cp.multiply(self.weights, self.nav_slack), axis=1) >= self.nav_offsets,
            self.nav_slack >= self.nav_floor,
            # Tilt and speed limits (not in the paper): without them the distance term keeps
            # rewarding an ever faster, steeper arrival and SCP creeps along its trust region.
            self.states[:, 4:9] <= self.state_limit,
            -self.states[:, 4:9] <= self.state_limit,
        ]
        # s_{t+1} = C_t + sum_j M_t[:, j] z_t[j] + xi_t with M_t = [A_t B_t], z_t = [s_t u_t]:
        # for each column j, the parameter block of its pattern rows times the broadcast
        # variable column, scattered to the state rows by a constant 0/1 matrix.
        scatter = {}
        for j in self._columns:
            matrix = np.zeros((len(self._rows[j]), n_state))
            matrix[np.arange(len(self._rows[j])), self._rows[j]] = 1.0
            scatter[j] = matrix
        for (start, stop), parameters in zip(self.blocks, self.jacobian_columns, strict=True):
            predicted = self.offsets[start:stop] + self.dynamics_slack[start:stop]
            for j, values in zip(self._columns, parameters, strict=True):
                if j < n_state:
                    column = self.states[start:stop, j : j + 1]
                else:
                    column = self.controls[start:stop, j - n_state : j - n_state + 1]
                product = cp.multiply(values, column)
                if len(self._rows[j]) < n_state:
                    product = product @ scatter[j]
                predicted = predicted + product
            constraints.append(self.states[start + 1 : stop + 1] == predicted)
        positions = self.states[:, :3]
        for slot in range(slots):
            constraints.append(
                cp.SOC(
                    self.sphere_radii[slot] - self.nav_slack[:, slot],
                    positions - self.sphere_centers[slot],
                    axis=1,
                )
            )

        # The parameter-dependent linear part of the objective goes through one epigraph
        # variable per block: cvxpy densifies (variables x parameters) for parameters that
        # appear in a quadratic objective, but keeps them sparse in constraints.
        terms = [
            cp.sum(cp.multiply(parameter, self.states[start:stop]))
            for (start, stop), parameter in zip(self.state_blocks, self.state_linear, strict=True)
        ]
        terms += [
            cp.sum(cp.multiply(parameter, self.controls[start:stop]))
            for (start, stop), parameter in zip(self.blocks, self.control_linear, strict=True)
        ]
        self.linear_terms = cp.Variable(len(terms), name="linear_terms")
        constraints += [self.linear_terms[index] == term for index, term in enumerate(terms)]
        objective = (
            (scp.weight_distance + self.proximal_weight) * cp.sum_squares(self.states)
            + (scp.weight_control + self.proximal_weight) * cp.sum_squares(self.controls)
            - 2.0 * cp.sum(self.linear_terms)
            + scp.weight_navigation * cp.sum(self.nav_slack)
            + scp.weight_dynamics * self.slack_max
            + _EXCESS_WEIGHT * self.slack_excess
        )
        self.problem = cp.Problem(cp.Minimize(objective), constraints)
        self.solver = ScpClarabel() if solver is None else solver
        """The solver the problem is compiled for and solved with (one instance: cvxpy keys its
        compiled program on it)."""
        for parameter in self.problem.parameters():
            parameter.value = np.zeros(parameter.shape)
        # Compile once; cvxpy keeps the DPP program and only re-applies parameters later.
        self.problem.get_problem_data(self.solver, canon_backend=cp.COO_CANON_BACKEND)
        self.compile_s = time.perf_counter() - began
        """Building and compiling took this long [s]."""

    def is_dpp(self) -> bool:
        """Whether the problem follows the disciplined parametrized programming rules."""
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
        control_lower: Array,
        control_upper: Array,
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
            previous_controls: (T-1, 4) ``u^prev`` (for the proximal term).
            initial_state: (12,) ``s_init``.
            goal_state: (12,) ``s_goal``.
            state_radius: ``r_s`` (inf-norm per knot).
            control_lower: (T-1, 4) ``max(u_min, u^prev - r_c)``.
            control_upper: (T-1, 4) ``min(u_max, u^prev + r_c)``.
            slack_bound: scheduled bound on ``max |xi_dyn|``.
            centers: (T, V_local, 3) sphere centre of each slot [m].
            radii: (T, V_local) sphere radius of each slot [m].
            weights: (T, V_local) softmax weights (0 for unused slots).
            nav_offsets: (T,) ``sum_j w D^prev - lse/sigma`` [m].
            nav_floor: (T, V_local) lower bound on ``xi_nav`` [m].

        Raises:
            RuntimeError: a Jacobian has a nonzero outside ``jacobian_pattern``.
        """
        joint = np.concatenate([state_jacobians, control_jacobians], axis=2)  # (T-1, 12, 16)
        if np.any(joint[:, ~self.jacobian_pattern] != 0.0):
            raise RuntimeError(
                "a knot Jacobian has a nonzero outside the sparsity pattern the problem was built for"
            )
        for (start, stop), parameters in zip(self.blocks, self.jacobian_columns, strict=True):
            for j, parameter in zip(self._columns, parameters, strict=True):
                parameter.value = joint[start:stop, self._rows[j], j]
        self.offsets.value = offsets
        self.previous_states.value = previous_states
        self.state_radius.value = state_radius
        self.control_lower.value = control_lower
        self.control_upper.value = control_upper
        self.initial_state.value = initial_state
        self.goal_state.value = goal_state
        # A start beyond the limits (a re-plan from a fast state) relaxes them linearly to the
        # base limits over limit_relax_knots knots, so the problem stays feasible.
        fade = np.clip(1.0 - np.arange(self.horizon) / self._limit_relax_knots, 0.0, 1.0)[:, None]
        self.state_limit.value = np.maximum(self._base_limit[None, :], np.abs(initial_state[4:9])[None, :] * fade + 1e-6)
        state_linear = self.weight_distance * goal_state[None, :] + self.proximal_weight * previous_states
        control_linear = self.proximal_weight * previous_controls
        for (start, stop), parameter in zip(self.state_blocks, self.state_linear, strict=True):
            parameter.value = state_linear[start:stop]
        for (start, stop), parameter in zip(self.blocks, self.control_linear, strict=True):
            parameter.value = control_linear[start:stop]
        self.slack_bound.value = slack_bound
        for slot in range(self.local_spheres):
            self.sphere_centers[slot].value = centers[:, slot]
            self.sphere_radii[slot].value = radii[:, slot]
        self.weights.value = weights
        self.nav_offsets.value = nav_offsets
        self.nav_floor.value = nav_floor

    def solve(self, **solver_options: object) -> str:
        """Solve with Clarabel; returns the cvxpy status (raises nothing on solver failure).

        Defaults (overridable): ``warm_start=True`` and ``presolve_enable=False`` let cvxpy hand
        new data to the previous Clarabel solver (``update``: no new KKT ordering and symbolic
        factorisation), and ``iterative_refinement_enable=False`` halves Clarabel's time per
        iteration on this problem at the same solution (objective equal to 1e-8 relative).
        """
        options: dict[str, object] = {
            "warm_start": True,
            "presolve_enable": False,
            "iterative_refinement_enable": False,
        }
        options.update(solver_options)
        try:
            self.problem.solve(solver=self.solver, canon_backend=cp.COO_CANON_BACKEND, **options)
        except cp.SolverError:
            return "solver_error"
        return str(self.problem.status)


# ----------------------------------------------------------------------------------------------
# The planner
# ----------------------------------------------------------------------------------------------


def _navigation_data(
    positions: Array, centers: Array, radii: Array, local_spheres: int, sigma: float, floor_depth: float
) -> tuple[Array, Array, Array, Array, Array]:
    """Per-knot slot centres (T, V_l, 3), radii, weights, offsets (T,) and floors about ``positions``."""
    distances = sphere_signed_distance(positions, centers, radii)  # (T, V)
    knots, count = distances.shape
    take = min(local_spheres, count)
    if take < count:
        chosen = np.argpartition(-distances, take - 1, axis=1)[:, :take]
    else:
        chosen = np.tile(np.arange(count), (knots, 1))
    chosen_distance = np.take_along_axis(distances, chosen, axis=1)
    order = np.argsort(-chosen_distance, axis=1, kind="stable")
    chosen = np.take_along_axis(chosen, order, axis=1)
    chosen_distance = np.take_along_axis(chosen_distance, order, axis=1)
    best = chosen_distance[:, :1]
    exponent = np.exp(sigma * (chosen_distance - best))
    total = exponent.sum(axis=1, keepdims=True)
    weights = exponent / total
    log_sum_exp = best[:, 0] + np.log(total[:, 0]) / sigma  # (1/sigma) log sum exp(sigma D)
    weights = np.where(weights < _WEIGHT_CUTOFF, 0.0, weights)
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


def _max_knot_defect(states: Array, controls: Array, model: QuadrotorParams, substeps: int) -> float:
    """max |F(s_t, u_t) - s_{t+1}| over knots and entries."""
    return float(np.max(np.abs(knot_step(states[:-1], controls, model, substeps) - states[1:])))


@dataclasses.dataclass(eq=False)
class _Iterate:
    states: Array  # world frame
    controls: Array
    slack: float
    merit: float


class ScpPlanner:
    """The paper's SCP, with the compiled convex subproblem cached per horizon.

    Args:
        scp: SCP hyperparameters (Table II, iteration cap, knot and horizon settings).
        model: quadrotor constants (dynamics, dt, control bounds).
        local_spheres: ``V_local``, sphere slots per knot.
        proximal_weight: ``rho`` of the proximal term (0: the paper's subproblem).
        dynamics_tolerance: largest true knot defect a converged plan may have (state units).
        solver_options: extra keyword arguments for ``problem.solve`` (Clarabel settings).

    Example:
        >>> planner = ScpPlanner(scp_params, quad_params)
        >>> result = planner.plan(start_state, goal_position, astar.positions,
        ...                       corridor.centers, corridor.radii, sdf=sdf)
        >>> states, controls = to_control_rate(result, quad_params)
    """

    def __init__(
        self,
        scp: ScpParams,
        model: QuadrotorParams,
        *,
        local_spheres: int = 4,
        proximal_weight: float = 0.1,
        dynamics_tolerance: float = 1e-3,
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
        if not proximal_weight >= 0:
            raise InputError(f"proximal_weight must be >= 0, got {proximal_weight}")
        if not dynamics_tolerance > 0:
            raise InputError(f"dynamics_tolerance must be > 0, got {dynamics_tolerance}")
        self.scp = scp
        self.model = model
        self.local_spheres = int(local_spheres)
        self.proximal_weight = float(proximal_weight)
        self.dynamics_tolerance = float(dynamics_tolerance)
        self.solver_options = dict(solver_options or {})
        self.jacobian_pattern = jacobian_sparsity(model, scp.knot_substeps)
        """(12, 16) structural nonzeros of the knot Jacobians (:func:`jacobian_sparsity`)."""
        self.floor_depth = (
            math.sqrt(3.0) * scp.state_trust_radius
            + math.log(1.0 / _WEIGHT_CUTOFF) / scp.navigation_sigma
            + 0.5
        )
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
        """The compiled subproblem for ``horizon`` knots, and whether it came from the cache."""
        key = (int(horizon), self.local_spheres)
        cached = self._cache.get(key)
        if cached is not None:
            return cached, True
        built = ConvexSubproblem(
            key[0],
            key[1],
            self.scp,
            proximal_weight=self.proximal_weight,
            jacobian_pattern=self.jacobian_pattern,
        )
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
        """Plan from ``start_state`` to hover at ``goal_position`` through a sphere corridor.

        Args:
            start_state: (12,) ``s_init`` [core frame].
            goal_position: (3,) goal [m; core NED]; ``s_goal`` is hover there (yaw 0).
            path: (N, 3) the A* path [m; core NED] (``AstarResult.positions``), start first.
            centers: (V, 3) corridor sphere centres [m] (``Corridor.centers``).
            radii: (V,) corridor sphere radii [m] (``Corridor.radii``).
            sdf: optional field for the clearance figures of the result.
            horizon: ``T``; default from the path length (:meth:`horizon`).

        Returns:
            The SCP result (its best iterate, ``converged=False``, when not converged).

        Raises:
            InputError: malformed inputs.
        """
        points = np.asarray(path, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise InputError(f"path must have shape (N, 3) with N >= 1, got {points.shape}")
        start = np.asarray(start_state, dtype=np.float64)
        if start.shape != (STATE_DIM,):
            raise InputError(f"start state must have shape ({STATE_DIM},), got {start.shape}")
        goal = np.asarray(goal_position, dtype=np.float64)
        if goal.shape != (3,):
            raise InputError(f"goal position must have shape (3,), got {goal.shape}")
        length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
        knots = self.horizon(length) if horizon is None else int(horizon)
        if knots < 2:
            raise InputError(f"SCP needs at least 2 knots, got {knots}")
        states, controls = initial_guess(points, start, hover_state(goal), knots, self.model)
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
        """Run SCP from an initial trajectory whose first and last rows are ``s_init``, ``s_goal``.

        Args:
            initial_states: (T, 12) initial state trajectory [core frame], T >= 2.
            initial_controls: (T-1, 4) initial controls [-].
            centers: (V, 3) sphere centres [m], V >= 1.
            radii: (V,) sphere radii [m].
            sdf: optional field for the clearance figures.

        Returns:
            The SCP result.

        Raises:
            InputError: malformed inputs.
        """
        began_total = time.perf_counter()
        states = np.array(initial_states, dtype=np.float64)
        controls = np.array(initial_controls, dtype=np.float64)
        centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
        radii = np.asarray(radii, dtype=np.float64).reshape(-1)
        if states.ndim != 2 or states.shape[1] != STATE_DIM or len(states) < 2:
            raise InputError(
                f"initial states must have shape (T, {STATE_DIM}) with T >= 2, got {states.shape}"
            )
        if controls.shape != (len(states) - 1, CONTROL_DIM):
            raise InputError(
                f"initial controls must have shape ({len(states) - 1}, {CONTROL_DIM}), got {controls.shape}"
            )
        if len(centers) == 0 or len(centers) != len(radii):
            raise InputError(
                f"need V >= 1 spheres with one radius each, got {len(centers)} centres and {len(radii)} radii"
            )
        for name, array in (
            ("states", states),
            ("controls", controls),
            ("centers", centers),
            ("radii", radii),
        ):
            if not np.all(np.isfinite(array)):
                raise InputError(f"{name} must be finite")

        scp, model = self.scp, self.model
        substeps = scp.knot_substeps
        # Positions relative to the goal inside the solver (the model is translation invariant).
        origin = states[-1, :3].copy()
        states[:, :3] -= origin
        local_centers = centers - origin
        initial_state, goal_state = states[0].copy(), states[-1].copy()
        compile_began = time.perf_counter()
        subproblem, reused = self.subproblem(len(states))
        compile_s = 0.0 if reused else time.perf_counter() - compile_began

        history: list[float] = []
        excess_history: list[float] = []
        defect_history: list[float] = []
        solver_iterations: list[int] = []
        solve_s: list[float] = []
        linearize_s: list[float] = []
        iterates: list[_Iterate] = []
        status, converged = "max_iterations", False
        for iteration in range(scp.max_iterations):
            began = time.perf_counter()
            controls = np.clip(controls, model.u_min, model.u_max)
            predicted, a_matrices, b_matrices = knot_jacobians(states[:-1], controls, model, substeps)
            offsets = (
                predicted
                - np.einsum("tij,tj->ti", a_matrices, states[:-1])
                - np.einsum("tij,tj->ti", b_matrices, controls)
            )
            slot_centers, slot_radii, weights, nav_offsets, nav_floor = _navigation_data(
                states[:, :3],
                local_centers,
                radii,
                self.local_spheres,
                scp.navigation_sigma,
                self.floor_depth,
            )
            control_radius = scp.control_trust_radius * scp.control_trust_decay**iteration
            subproblem.set_parameters(
                state_jacobians=a_matrices,
                control_jacobians=b_matrices,
                offsets=offsets,
                previous_states=states,
                previous_controls=controls,
                initial_state=initial_state,
                goal_state=goal_state,
                state_radius=scp.state_trust_radius * scp.state_trust_decay**iteration,
                control_lower=np.maximum(controls - control_radius, model.u_min),
                control_upper=np.minimum(controls + control_radius, model.u_max),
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
            stats = subproblem.problem.solver_stats
            solver_iterations.append(
                int(stats.num_iters) if stats is not None and stats.num_iters is not None else -1
            )
            if solver_status not in _ACCEPTED or subproblem.states.value is None:
                status = f"solver_{solver_status}"
                break
            states = np.array(subproblem.states.value)
            # The solver's round-off (within its tolerance) can leave a bound by ~1e-9.
            controls = np.clip(np.array(subproblem.controls.value), model.u_min, model.u_max)
            slack = float(np.max(np.abs(subproblem.dynamics_slack.value)))
            objective = float(
                scp.weight_distance * np.sum((states - goal_state) ** 2)
                + scp.weight_control * np.sum(controls**2)
                + scp.weight_navigation * np.sum(subproblem.nav_slack.value)
                + scp.weight_dynamics * slack
            )
            excess = max(float(subproblem.slack_excess.value), 0.0)
            defect = _max_knot_defect(states, controls, model, substeps)
            world_states = states.copy()
            world_states[:, :3] += origin
            merit = objective - scp.weight_dynamics * slack + _MERIT_DEFECT_WEIGHT * defect
            iterates.append(_Iterate(world_states, controls, slack, merit))
            history.append(objective)
            excess_history.append(excess)
            defect_history.append(defect)
            if (
                len(history) >= 2
                and abs(history[-2] - history[-1]) < scp.min_improvement * max(abs(history[-2]), 1.0)
                and excess <= _EXCESS_TOLERANCE
                and defect <= self.dynamics_tolerance
            ):
                status, converged = "converged", True
                break

        if converged:
            chosen = iterates[-1]
        elif iterates:
            chosen = min(iterates, key=lambda item: item.merit)
        else:
            initial = np.array(initial_states, dtype=np.float64)
            chosen = _Iterate(
                initial, np.clip(initial_controls, model.u_min, model.u_max), float("nan"), float("nan")
            )
        figures = self._figures(chosen, centers, radii, sdf)
        return ScpResult(
            states=chosen.states,
            controls=chosen.controls,
            knot_dt=self.knot_dt,
            knot_substeps=substeps,
            converged=converged,
            status=status,
            iterations=len(iterates),
            returned_iteration=iterates.index(chosen) + 1 if iterates else 0,
            objective_history=history,
            slack_excess_history=excess_history,
            defect_history=defect_history,
            compile_s=compile_s,
            reused_compiled=reused,
            solve_s=solve_s,
            linearize_s=linearize_s,
            solver_iterations=solver_iterations,
            total_s=time.perf_counter() - began_total,
            max_dynamics_slack=chosen.slack,
            **figures,
        )

    def _figures(self, chosen: _Iterate, centers: Array, radii: Array, sdf: DistanceField | None) -> dict:
        """Residuals, defect and clearances of an iterate (ScpResult fields)."""
        model, substeps = self.model, self.scp.knot_substeps
        states, controls = chosen.states, chosen.controls
        open_loop = rollout(states[0], np.repeat(controls, substeps, axis=0), model)[::substeps]
        error = np.abs(open_loop - states)
        inside = sphere_signed_distance(states[:, :3], centers, radii).max(axis=1)
        figures: dict[str, object] = {
            "max_dynamics_residual": float(error.max()),
            "max_position_residual": float(error[:, :3].max()),
            "max_knot_defect": _max_knot_defect(states, controls, model, substeps),
            "corridor_violation_m": float(max(0.0, -inside.min())),
            "min_clearance_m": None,
            "min_rollout_clearance_m": None,
        }
        if sdf is not None:
            pieces = rollout(states[:-1], controls[:, None, :].repeat(substeps, axis=1), model)
            figures["min_clearance_m"] = float(np.min(sdf.query(states[:, :3])))
            figures["min_rollout_clearance_m"] = float(np.min(sdf.query(pieces[..., :3])))
        return figures
