r"""The convex subproblem of one SCP iteration, compiled once per shape and re-solved with new data.

The convex subproblem of iteration k = 0, 1, ...
------------------------------------------------
Linearised about the previous iterate ``(s^prev, u^prev)``: ``A_t, B_t`` are the knot Jacobians
there (:func:`~underground_ros.core.planning.scp.knots.knot_jacobians`) and ``C_t = F(s^prev_t,
u^prev_t) - A_t s^prev_t - B_t u^prev_t``. With ``p_t`` the position part of ``s_t``, the
corridor's spheres ``(c_v, R_v)`` and ``D_{t,v}(s) = R_v - |p_t - c_v|_2`` (the paper's ``D``:
positive inside sphere v)::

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

``j`` runs over the ``V_local`` sphere slots of knot ``t``; the slots, weights and floors and why
the navigation constraints are convex are in :mod:`~underground_ros.core.planning.scp.navigation`.
The trust regions use the infinity norm per knot (every entry of ``s_t - s^prev_t`` within
``r_s``): linear, so the subproblem is a QP with second-order cones, solved by Clarabel.

Engineering choices (not in the paper)
--------------------------------------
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
* Tilt and speed limits: without them the distance term keeps rewarding an ever faster, steeper
  arrival and SCP creeps along its trust region.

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
cost of a parameter in a product grows with the square of its size);
:class:`~underground_ros.core.planning.scp.solver.ScpClarabel` (an O(nnz) re-ordering of the
cone rows in place of cvxpy's, which needs memory proportional to variables x parameters); the
parameter-dependent linear objective moved into equality constraints on a few epigraph
variables (cvxpy densifies variables x parameters for parameters in a quadratic objective); and
Clarabel's data ``update`` with iterative refinement off. Measured on the 2-core development
machine, T = 251 (50 m corridor): compile 0.2 s, about 0.13 s per iteration (0.11 s of it
Clarabel, ~24 interior-point iterations), 30 iterations.
"""

from __future__ import annotations

import dataclasses
import time

import cvxpy as cp
import numpy as np
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.errors import InputError
from underground_ros.core.params import ScpParams
from underground_ros.core.planning.scp.navigation import NavigationSlots
from underground_ros.core.planning.scp.solver import ScpClarabel
from underground_ros.core.vehicle.dynamics import CONTROL_DIM, STATE_DIM

__all__ = ["SubproblemValues", "ConvexSubproblem"]

Array = NDArray[np.float64]

_EXCESS_WEIGHT = 1e6
"""Exact-penalty weight on exceeding the dynamics slack bound."""
_JACOBIAN_BLOCK = 50
"""Knots per parameter block (cvxpy compile time grows with the square of a parameter's size)."""


@dataclasses.dataclass(frozen=True, eq=False)
class SubproblemValues:
    """One iteration's data for :meth:`ConvexSubproblem.set_parameters` (solver frame: goal-relative).

    Attributes:
        state_jacobians: (T-1, 12, 12) ``A_t``.
        control_jacobians: (T-1, 12, 4) ``B_t``.
        offsets: (T-1, 12) ``C_t``.
        previous_states: (T, 12) ``s^prev``.
        previous_controls: (T-1, 4) ``u^prev`` (for the proximal term).
        initial_state: (12,) ``s_init``.
        goal_state: (12,) ``s_goal``.
        state_radius: ``r_s gamma_s^k`` (inf-norm per knot).
        control_lower: (T-1, 4) ``max(u_min, u^prev - r_c gamma_c^k)``.
        control_upper: (T-1, 4) ``min(u_max, u^prev + r_c gamma_c^k)``.
        slack_bound: scheduled bound ``xi_max gamma_dyn^k`` on ``max |xi_dyn|``.
        navigation: the sphere slots, weights, offsets and floors about ``s^prev``.
    """

    state_jacobians: Array
    control_jacobians: Array
    offsets: Array
    previous_states: Array
    previous_controls: Array
    initial_state: Array
    goal_state: Array
    state_radius: float
    control_lower: Array
    control_upper: Array
    slack_bound: float
    navigation: NavigationSlots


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
    (T, V_local); ``state_limit`` (T, 5).

    The quadratic terms are written ``(w + rho) |x|^2 - 2 <x, linear>`` so that cvxpy needs no
    auxiliary variables; the dropped constants do not change the minimiser (the planner
    evaluates ``J`` itself).

    Args:
        horizon: ``T`` >= 2 knots.
        local_spheres: ``V_local`` >= 1 sphere slots per knot.
        scp: weights (w_dist, w_ctrl, w_nav, w_dyn) and the tilt and speed limits.
        proximal_weight: ``rho`` >= 0.
        jacobian_pattern: (12, 16) bool structural nonzeros of ``[A B]`` (default: dense).
        solver: default a new :class:`~underground_ros.core.planning.scp.solver.ScpClarabel`;
            ``cp.CLARABEL`` gives the stock interface (same data; compile time and memory grow
            as T^2).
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
        self._set_layout(jacobian_pattern)
        # Creation order of variables, parameters and constraints fixes cvxpy's problem data:
        # keep it, or the solves stop being bit-identical to earlier ones.
        self._declare_variables()
        self._declare_parameters(scp)
        constraints = self._bound_constraints() + self._dynamics_constraints() + self._corridor_cones()
        linear_objective, linear_constraints = self._linear_objective()
        objective = (
            (scp.weight_distance + self.proximal_weight) * cp.sum_squares(self.states)
            + (scp.weight_control + self.proximal_weight) * cp.sum_squares(self.controls)
            - 2.0 * linear_objective
            + scp.weight_navigation * cp.sum(self.nav_slack)
            + scp.weight_dynamics * self.slack_max
            + _EXCESS_WEIGHT * self.slack_excess
        )
        self.problem = cp.Problem(cp.Minimize(objective), constraints + linear_constraints)
        self.solver = ScpClarabel() if solver is None else solver
        """The solver the problem is compiled for and solved with (one instance: cvxpy keys its
        compiled program on it)."""
        for parameter in self.problem.parameters():
            parameter.value = np.zeros(parameter.shape)
        # Compile once; cvxpy keeps the DPP program and only re-applies parameters later.
        self.problem.get_problem_data(self.solver, canon_backend=cp.COO_CANON_BACKEND)
        self.compile_s = time.perf_counter() - began
        """Building and compiling took this long [s]."""

    def _set_layout(self, jacobian_pattern: ArrayLike | None) -> None:
        """Check the Jacobian pattern and split the knots into parameter blocks."""
        n_joint = STATE_DIM + CONTROL_DIM
        steps = self.horizon - 1
        pattern = (
            np.ones((STATE_DIM, n_joint), dtype=bool)
            if jacobian_pattern is None
            else np.asarray(jacobian_pattern, dtype=bool)
        )
        if pattern.shape != (STATE_DIM, n_joint):
            raise InputError(
                f"jacobian_pattern must have shape ({STATE_DIM}, {n_joint}), got {pattern.shape}"
            )
        self.jacobian_pattern = pattern
        """(12, 16) bool: entries of ``[A_t B_t]`` that may be nonzero (the others must be 0)."""
        self.blocks = [
            (start, min(start + _JACOBIAN_BLOCK, steps)) for start in range(0, steps, _JACOBIAN_BLOCK)
        ]
        """Knot-step ranges ``[start, stop)`` of the Jacobian and control parameters."""
        self.state_blocks = [
            (start, min(start + _JACOBIAN_BLOCK, self.horizon))
            for start in range(0, self.horizon, _JACOBIAN_BLOCK)
        ]
        """Knot ranges ``[start, stop)`` of the state parameters."""
        self._rows = [np.flatnonzero(pattern[:, j]) for j in range(n_joint)]
        self._columns = [j for j in range(n_joint) if len(self._rows[j])]

    def _declare_variables(self) -> None:
        """The decision variables (class docstring)."""
        knots, steps = self.horizon, self.horizon - 1
        self.states = cp.Variable((knots, STATE_DIM), name="states")
        self.controls = cp.Variable((steps, CONTROL_DIM), name="controls")
        self.dynamics_slack = cp.Variable((steps, STATE_DIM), name="dynamics_slack")
        self.nav_slack = cp.Variable((knots, self.local_spheres), name="nav_slack")
        self.slack_max = cp.Variable(nonneg=True, name="slack_max")
        self.slack_excess = cp.Variable(nonneg=True, name="slack_excess")

    def _declare_parameters(self, scp: ScpParams) -> None:
        """The per-iteration parameters (class docstring) and the constant state limits."""
        knots, steps, slots = self.horizon, self.horizon - 1, self.local_spheres
        self.jacobian_columns = [
            [
                cp.Parameter((stop - start, len(self._rows[j])), name=f"jacobian_{start}_{j}")
                for j in self._columns
            ]
            for start, stop in self.blocks
        ]
        self.offsets = cp.Parameter((steps, STATE_DIM), name="offsets")
        self.previous_states = cp.Parameter((knots, STATE_DIM), name="previous_states")
        self.state_radius = cp.Parameter(nonneg=True, name="state_radius")
        self.control_lower = cp.Parameter((steps, CONTROL_DIM), name="control_lower")
        self.control_upper = cp.Parameter((steps, CONTROL_DIM), name="control_upper")
        self.initial_state = cp.Parameter(STATE_DIM, name="initial_state")
        self.goal_state = cp.Parameter(STATE_DIM, name="goal_state")
        self.state_linear = [
            cp.Parameter((stop - start, STATE_DIM), name=f"state_linear_{start}")
            for start, stop in self.state_blocks
        ]
        self.control_linear = [
            cp.Parameter((stop - start, CONTROL_DIM), name=f"control_linear_{start}")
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

    def _bound_constraints(self) -> list[cp.Constraint]:
        """Fixed ends, control bounds, trust region, elastic slack bound, navigation, state limits."""
        return [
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
            self.states[:, 4:9] <= self.state_limit,
            -self.states[:, 4:9] <= self.state_limit,
        ]

    def _dynamics_constraints(self) -> list[cp.Constraint]:
        """The linearised knot model ``s_{t+1} = A_t s_t + B_t u_t + C_t + xi_t``, one per block.

        ``sum_j M_t[:, j] z_t[j]`` with ``M_t = [A_t B_t]``, ``z_t = [s_t u_t]``: for each column
        j, the parameter block of its pattern rows times the broadcast variable column,
        scattered to the state rows by a constant 0/1 matrix (DPP, and sparse).
        """
        scatter = {}
        for j in self._columns:
            matrix = np.zeros((len(self._rows[j]), STATE_DIM))
            matrix[np.arange(len(self._rows[j])), self._rows[j]] = 1.0
            scatter[j] = matrix
        constraints = []
        for (start, stop), parameters in zip(self.blocks, self.jacobian_columns, strict=True):
            predicted = self.offsets[start:stop] + self.dynamics_slack[start:stop]
            for j, values in zip(self._columns, parameters, strict=True):
                if j < STATE_DIM:
                    column = self.states[start:stop, j : j + 1]
                else:
                    column = self.controls[start:stop, j - STATE_DIM : j - STATE_DIM + 1]
                product = cp.multiply(values, column)
                if len(self._rows[j]) < STATE_DIM:
                    product = product @ scatter[j]
                predicted = predicted + product
            constraints.append(self.states[start + 1 : stop + 1] == predicted)
        return constraints

    def _corridor_cones(self) -> list[cp.Constraint]:
        """``|p_t - c_{t,j}|_2 <= R_{t,j} - xi^nav_{t,j}``, one cone constraint per slot j."""
        positions = self.states[:, :3]
        return [
            cp.SOC(
                self.sphere_radii[slot] - self.nav_slack[:, slot],
                positions - self.sphere_centers[slot],
                axis=1,
            )
            for slot in range(self.local_spheres)
        ]

    def _linear_objective(self) -> tuple[cp.Expression, list[cp.Constraint]]:
        """The parameter-dependent linear objective ``sum <linear, x>`` through epigraph variables.

        cvxpy densifies (variables x parameters) for parameters that appear in a quadratic
        objective but keeps them sparse in constraints, hence one variable per block, fixed by
        an equality constraint.

        Returns:
            ``(sum(linear_terms), the equality constraints defining linear_terms)``.
        """
        terms = [
            cp.sum(cp.multiply(parameter, self.states[start:stop]))
            for (start, stop), parameter in zip(self.state_blocks, self.state_linear, strict=True)
        ]
        terms += [
            cp.sum(cp.multiply(parameter, self.controls[start:stop]))
            for (start, stop), parameter in zip(self.blocks, self.control_linear, strict=True)
        ]
        self.linear_terms = cp.Variable(len(terms), name="linear_terms")
        constraints = [self.linear_terms[index] == term for index, term in enumerate(terms)]
        return cp.sum(self.linear_terms), constraints

    def is_dpp(self) -> bool:
        """Whether the problem follows the disciplined parametrized programming rules."""
        return bool(self.problem.is_dcp(dpp=True))

    def set_parameters(self, values: SubproblemValues) -> None:
        """Write one iteration's data.

        Args:
            values: the linearisation, trust region, slack bound and corridor slots.

        Raises:
            RuntimeError: a Jacobian has a nonzero outside ``jacobian_pattern``.
        """
        joint = np.concatenate([values.state_jacobians, values.control_jacobians], axis=2)  # (T-1, 12, 16)
        if np.any(joint[:, ~self.jacobian_pattern] != 0.0):
            raise RuntimeError(
                "a knot Jacobian has a nonzero outside the sparsity pattern the problem was built for"
            )
        for (start, stop), parameters in zip(self.blocks, self.jacobian_columns, strict=True):
            for j, parameter in zip(self._columns, parameters, strict=True):
                parameter.value = joint[start:stop, self._rows[j], j]
        self.offsets.value = values.offsets
        self.previous_states.value = values.previous_states
        self.state_radius.value = values.state_radius
        self.control_lower.value = values.control_lower
        self.control_upper.value = values.control_upper
        self.initial_state.value = values.initial_state
        self.goal_state.value = values.goal_state
        # A start beyond the limits (a re-plan from a fast state) relaxes them linearly to the
        # base limits over limit_relax_knots knots, so the problem stays feasible.
        fade = np.clip(1.0 - np.arange(self.horizon) / self._limit_relax_knots, 0.0, 1.0)[:, None]
        self.state_limit.value = np.maximum(
            self._base_limit[None, :], np.abs(values.initial_state[4:9])[None, :] * fade + 1e-6
        )
        state_linear = (
            self.weight_distance * values.goal_state[None, :] + self.proximal_weight * values.previous_states
        )
        control_linear = self.proximal_weight * values.previous_controls
        for (start, stop), parameter in zip(self.state_blocks, self.state_linear, strict=True):
            parameter.value = state_linear[start:stop]
        for (start, stop), parameter in zip(self.blocks, self.control_linear, strict=True):
            parameter.value = control_linear[start:stop]
        self.slack_bound.value = values.slack_bound
        navigation = values.navigation
        for slot in range(self.local_spheres):
            self.sphere_centers[slot].value = navigation.centers[:, slot]
            self.sphere_radii[slot].value = navigation.radii[:, slot]
        self.weights.value = navigation.weights
        self.nav_offsets.value = navigation.offsets
        self.nav_floor.value = navigation.floor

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
