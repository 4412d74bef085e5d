r"""The SCP outer loop: linearise, solve the convex subproblem, record, test for convergence.

The paper's section "Sequential Convex Programming for Trajectory Optimization" (package
docstring). Iteration ``k = 0, 1, ...`` linearises the knot model
(:func:`~underground_ros.core.planning.scp.knots.knot_jacobians`) and the corridor
(:func:`~underground_ros.core.planning.scp.navigation.navigation_slots`) about the previous
iterate (at ``k = 0`` the initial guess), with the paper's fixed schedule of trust radii
``r_s gamma_s^k``, ``r_c gamma_c^k`` and slack bound ``xi_max gamma_dyn^k``, solves the convex
subproblem (:mod:`~underground_ros.core.planning.scp.subproblem`) and takes its solution as the
next iterate: there is no acceptance test, the schedule alone shrinks the steps.

Stopping
--------
Iteration ``k >= 1`` (the second solve onwards) ends the loop with ``converged=True`` when
``|J_{k-1} - J_k| < min_improvement * max(|J_{k-1}|, 1)`` (relative; ``J`` is the paper's
objective, without the proximal term), the slack bound held, and the model's true knot defect
``max |F(s_t, u_t) - s_{t+1}|`` is at most ``dynamics_tolerance``; otherwise SCP stops at
``max_iterations`` (or at a solver failure) with ``converged=False`` and returns its best
iterate: the one with the lowest merit ``J - w_dyn max|xi^dyn| + 1e4 max |F(s_t, u_t) - s_{t+1}|``
(J with the true defect, heavily weighted, in place of the slack).

Not in the paper: the J test alone can fire by coincidence while the iterate is far from
dynamically feasible (seen at the second iteration, defect 0.3), and an increase of J (the
slack bound forcing the trajectory back) is change, not convergence; hence ``|Delta J|`` and
the ``dynamics_tolerance`` requirement above.
"""

from __future__ import annotations

import dataclasses
import time

import cvxpy as cp
import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.errors import InputError
from underground_ros.core.params import QuadrotorParams, ScpParams
from underground_ros.core.planning.scp.knots import (
    initial_guess,
    jacobian_sparsity,
    knot_count,
    knot_jacobians,
    max_knot_defect,
)
from underground_ros.core.planning.scp.navigation import navigation_slots, slack_floor_depth
from underground_ros.core.planning.scp.result import DistanceField, ScpResult, trajectory_figures
from underground_ros.core.planning.scp.subproblem import ConvexSubproblem, SubproblemValues
from underground_ros.core.vehicle.dynamics import CONTROL_DIM, STATE_DIM, hover_state

__all__ = ["ScpPlanner"]

Array = NDArray[np.float64]

_EXCESS_TOLERANCE = 1e-7
"""An iterate whose slack exceeds its bound by more than this cannot be the converged one."""
_MERIT_DEFECT_WEIGHT = 1e4
"""Weight of the true knot defect in the merit that picks the best unconverged iterate."""
_ACCEPTED = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


@dataclasses.dataclass(eq=False)
class _Iterate:
    """A trajectory the planner may return: a subproblem's solution, or the initial guess.

    Attributes:
        states: (T, 12) knot states [core frame, world positions].
        controls: (T-1, 4) rotor commands [-].
        slack: ``max |xi_dyn|`` (nan for the initial guess).
        merit: ``J - w_dyn max|xi_dyn| + 1e4 defect`` (module docstring; nan for the initial guess).
    """

    states: Array
    controls: Array
    slack: float
    merit: float


@dataclasses.dataclass(frozen=True, eq=False)
class _SolverFrame:
    """The task in the solver's goal-relative frame, which keeps the problem well scaled.

    Attributes:
        origin: (3,) the goal position [m; core NED], subtracted from every position.
        centers: (V, 3) corridor sphere centres relative to ``origin`` [m].
        radii: (V,) corridor sphere radii [m].
        initial_state: (12,) ``s_init`` relative to ``origin``.
        goal_state: (12,) ``s_goal`` relative to ``origin``.
    """

    origin: Array
    centers: Array
    radii: Array
    initial_state: Array
    goal_state: Array


@dataclasses.dataclass(eq=False)
class _Log:
    """What one :meth:`ScpPlanner.optimize` call records, per iteration, and how it ended."""

    compile_s: float
    reused_compiled: bool
    objective_history: list[float] = dataclasses.field(default_factory=list)
    excess_history: list[float] = dataclasses.field(default_factory=list)
    defect_history: list[float] = dataclasses.field(default_factory=list)
    solver_iterations: list[int] = dataclasses.field(default_factory=list)
    solve_s: list[float] = dataclasses.field(default_factory=list)
    linearize_s: list[float] = dataclasses.field(default_factory=list)
    iterates: list[_Iterate] = dataclasses.field(default_factory=list)
    status: str = "max_iterations"
    converged: bool = False


def _validated_inputs(
    initial_states: ArrayLike, initial_controls: ArrayLike, centers: ArrayLike, radii: ArrayLike
) -> tuple[Array, Array, Array, Array]:
    """Fresh float arrays ``states (T, 12), controls (T-1, 4), centers (V, 3), radii (V,)``.

    Raises:
        InputError: wrong shapes, no spheres, or non-finite values.
    """
    states = np.array(initial_states, dtype=np.float64)
    controls = np.array(initial_controls, dtype=np.float64)
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64).reshape(-1)
    if states.ndim != 2 or states.shape[1] != STATE_DIM or len(states) < 2:
        raise InputError(f"initial states must have shape (T, {STATE_DIM}) with T >= 2, got {states.shape}")
    if controls.shape != (len(states) - 1, CONTROL_DIM):
        raise InputError(
            f"initial controls must have shape ({len(states) - 1}, {CONTROL_DIM}), got {controls.shape}"
        )
    if len(centers) == 0 or len(centers) != len(radii):
        raise InputError(
            f"need V >= 1 spheres with one radius each, got {len(centers)} centres and {len(radii)} radii"
        )
    for name, array in (("states", states), ("controls", controls), ("centers", centers), ("radii", radii)):
        if not np.all(np.isfinite(array)):
            raise InputError(f"{name} must be finite")
    return states, controls, centers, radii


def _to_solver_frame(states: Array, centers: Array, radii: Array) -> tuple[Array, _SolverFrame]:
    """Positions relative to the goal (the model is translation invariant).

    Args:
        states: (T, 12) trajectory [core frame]; its last row is ``s_goal``.
        centers: (V, 3) sphere centres [m; core NED].
        radii: (V,) sphere radii [m].

    Returns:
        ``(states (T, 12) relative to the goal, the frame)``.
    """
    origin = states[-1, :3].copy()
    local = states.copy()
    local[:, :3] -= origin
    frame = _SolverFrame(origin, centers - origin, radii, local[0].copy(), local[-1].copy())
    return local, frame


class ScpPlanner:
    """The paper's SCP, with the compiled convex subproblem cached per horizon.

    :meth:`plan` builds the initial guess from an A* path; :meth:`optimize` runs the loop of the
    module docstring from any initial trajectory.

    Args:
        scp: SCP hyperparameters (Table II, iteration cap, knot and horizon settings).
        quadrotor: quadrotor constants (dynamics, dt, control bounds).
        local_spheres: ``V_local``, sphere slots per knot.
        proximal_weight: ``rho`` of the proximal term (0: the paper's subproblem).
        dynamics_tolerance: largest true knot defect a converged plan may have (state units).
        solver_options: extra keyword arguments for ``problem.solve`` (Clarabel settings).

    Example:
        >>> planner = ScpPlanner(scp_params, quadrotor)
        >>> result = planner.plan(start_state, goal_position, astar.positions,
        ...                       corridor.centers, corridor.radii, sdf=sdf)
        >>> states, controls = to_control_rate(result, quadrotor)
    """

    def __init__(
        self,
        scp: ScpParams,
        quadrotor: QuadrotorParams,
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
        self.quadrotor = quadrotor
        self.local_spheres = int(local_spheres)
        self.proximal_weight = float(proximal_weight)
        self.dynamics_tolerance = float(dynamics_tolerance)
        self.solver_options = dict(solver_options or {})
        self.jacobian_pattern = jacobian_sparsity(quadrotor, scp.knot_substeps)
        """(12, 16) structural nonzeros of the knot Jacobians (:func:`jacobian_sparsity`)."""
        self.floor_depth = slack_floor_depth(scp)
        """``L`` of the navigation slack floor [m] (:mod:`~underground_ros.core.planning.scp.navigation`)."""
        self._cache: dict[tuple[int, int], ConvexSubproblem] = {}

    @property
    def knot_dt(self) -> float:
        """Time between knots ``K dt`` [s]."""
        return self.scp.knot_substeps * self.quadrotor.dt

    def horizon(self, path_length_m: float) -> int:
        """Knots ``T`` for an A* path of ``path_length_m`` metres (:func:`knot_count`)."""
        return knot_count(path_length_m, self.scp, self.quadrotor)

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
        states, controls = initial_guess(points, start, hover_state(goal), knots, self.quadrotor)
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
        began = time.perf_counter()
        states, controls, centers, radii = _validated_inputs(initial_states, initial_controls, centers, radii)
        states, frame = _to_solver_frame(states, centers, radii)
        compile_began = time.perf_counter()
        subproblem, reused = self.subproblem(len(states))
        log = _Log(compile_s=0.0 if reused else time.perf_counter() - compile_began, reused_compiled=reused)
        for iteration in range(self.scp.max_iterations):
            solution = self._convex_step(subproblem, states, controls, iteration, frame, log)
            if solution is None:
                break
            states, controls = solution
            if self._has_converged(log):
                log.status, log.converged = "converged", True
                break
        chosen = self._chosen_iterate(log, initial_states, initial_controls)
        return self._result(chosen, log, centers, radii, sdf, began)

    def _convex_step(
        self,
        subproblem: ConvexSubproblem,
        states: Array,
        controls: Array,
        iteration: int,
        frame: _SolverFrame,
        log: _Log,
    ) -> tuple[Array, Array] | None:
        """One SCP iteration: linearise about the previous iterate, solve, record the solution.

        Args:
            subproblem: the compiled subproblem for this horizon.
            states: (T, 12) previous iterate [solver frame].
            controls: (T-1, 4) previous controls [-] (clipped to the bounds here).
            iteration: ``k``, 0-based (trust-region schedule).
            frame: the task in the solver frame.
            log: appended to.

        Returns:
            The new iterate ``(states, controls)`` [solver frame], or None when the solver failed
            (``log.status`` says how).
        """
        began = time.perf_counter()
        controls = np.clip(controls, self.quadrotor.u_min, self.quadrotor.u_max)
        subproblem.set_parameters(self._subproblem_values(states, controls, iteration, frame))
        log.linearize_s.append(time.perf_counter() - began)
        solver_status = self._solve(subproblem, log)
        if solver_status not in _ACCEPTED or subproblem.states.value is None:
            log.status = f"solver_{solver_status}"
            return None
        return self._record_solution(subproblem, frame, log)

    def _subproblem_values(
        self, states: Array, controls: Array, iteration: int, frame: _SolverFrame
    ) -> SubproblemValues:
        """The subproblem's data about ``(states, controls)`` [solver frame] at iteration ``k``."""
        quadrotor = self.quadrotor
        a_matrices, b_matrices, offsets = self._linearize(states, controls)
        navigation = navigation_slots(
            states[:, :3],
            frame.centers,
            frame.radii,
            self.local_spheres,
            self.scp.navigation_sigma,
            self.floor_depth,
        )
        state_radius, control_radius, slack_bound = self._trust_region(iteration)
        return SubproblemValues(
            state_jacobians=a_matrices,
            control_jacobians=b_matrices,
            offsets=offsets,
            previous_states=states,
            previous_controls=controls,
            initial_state=frame.initial_state,
            goal_state=frame.goal_state,
            state_radius=state_radius,
            control_lower=np.maximum(controls - control_radius, quadrotor.u_min),
            control_upper=np.minimum(controls + control_radius, quadrotor.u_max),
            slack_bound=slack_bound,
            navigation=navigation,
        )

    def _linearize(self, states: Array, controls: Array) -> tuple[Array, Array, Array]:
        """The affine knot model ``F ~ A_t s_t + B_t u_t + C_t`` about ``(states, controls)``.

        Returns:
            ``(A (T-1, 12, 12), B (T-1, 12, 4), C (T-1, 12))``.
        """
        predicted, a_matrices, b_matrices = knot_jacobians(
            states[:-1], controls, self.quadrotor, self.scp.knot_substeps
        )
        offsets = (
            predicted
            - np.einsum("tij,tj->ti", a_matrices, states[:-1])
            - np.einsum("tij,tj->ti", b_matrices, controls)
        )
        return a_matrices, b_matrices, offsets

    def _trust_region(self, iteration: int) -> tuple[float, float, float]:
        """The paper's fixed trust-region schedule at iteration ``k``.

        Returns:
            ``(r_s gamma_s^k, r_c gamma_c^k, xi_max gamma_dyn^k)``: the state and control trust
            radii (inf-norm per knot) and the bound on ``max |xi_dyn|``.
        """
        scp = self.scp
        return (
            scp.state_trust_radius * scp.state_trust_decay**iteration,
            scp.control_trust_radius * scp.control_trust_decay**iteration,
            scp.max_dynamics_slack * scp.max_dynamics_slack_decay**iteration,
        )

    def _solve(self, subproblem: ConvexSubproblem, log: _Log) -> str:
        """Solve the subproblem, logging its wall time and Clarabel's iterations; the cvxpy status."""
        began = time.perf_counter()
        solver_status = subproblem.solve(**self.solver_options)
        log.solve_s.append(time.perf_counter() - began)
        stats = subproblem.problem.solver_stats
        log.solver_iterations.append(
            int(stats.num_iters) if stats is not None and stats.num_iters is not None else -1
        )
        return solver_status

    def _record_solution(
        self, subproblem: ConvexSubproblem, frame: _SolverFrame, log: _Log
    ) -> tuple[Array, Array]:
        """Score the subproblem's solution (J, slack excess, defect, merit) and log it as an iterate.

        Returns:
            The solution ``(states (T, 12) [solver frame], controls (T-1, 4))``.
        """
        scp, quadrotor = self.scp, self.quadrotor
        states = np.array(subproblem.states.value)
        # The solver's round-off (within its tolerance) can leave a bound by ~1e-9.
        controls = np.clip(np.array(subproblem.controls.value), quadrotor.u_min, quadrotor.u_max)
        slack = float(np.max(np.abs(subproblem.dynamics_slack.value)))
        objective = float(
            scp.weight_distance * np.sum((states - frame.goal_state) ** 2)
            + scp.weight_control * np.sum(controls**2)
            + scp.weight_navigation * np.sum(subproblem.nav_slack.value)
            + scp.weight_dynamics * slack
        )
        excess = max(float(subproblem.slack_excess.value), 0.0)
        defect = max_knot_defect(states, controls, quadrotor, scp.knot_substeps)
        world_states = states.copy()
        world_states[:, :3] += frame.origin
        merit = objective - scp.weight_dynamics * slack + _MERIT_DEFECT_WEIGHT * defect
        log.iterates.append(_Iterate(world_states, controls, slack, merit))
        log.objective_history.append(objective)
        log.excess_history.append(excess)
        log.defect_history.append(defect)
        return states, controls

    def _has_converged(self, log: _Log) -> bool:
        """The stopping test of the module docstring on the latest iterate."""
        history = log.objective_history
        return (
            len(history) >= 2
            and abs(history[-2] - history[-1]) < self.scp.min_improvement * max(abs(history[-2]), 1.0)
            and log.excess_history[-1] <= _EXCESS_TOLERANCE
            and log.defect_history[-1] <= self.dynamics_tolerance
        )

    def _chosen_iterate(self, log: _Log, initial_states: ArrayLike, initial_controls: ArrayLike) -> _Iterate:
        """The converged iterate, else the one of lowest merit, else (nothing solved) the initial guess."""
        if log.converged:
            return log.iterates[-1]
        if log.iterates:
            return min(log.iterates, key=lambda item: item.merit)
        quadrotor = self.quadrotor
        initial = np.array(initial_states, dtype=np.float64)
        return _Iterate(
            initial, np.clip(initial_controls, quadrotor.u_min, quadrotor.u_max), float("nan"), float("nan")
        )

    def _result(
        self,
        chosen: _Iterate,
        log: _Log,
        centers: Array,
        radii: Array,
        sdf: DistanceField | None,
        began: float,
    ) -> ScpResult:
        """The result for ``chosen``, with its figures; ``began`` is the call's start [perf_counter s]."""
        substeps = self.scp.knot_substeps
        figures = trajectory_figures(
            chosen.states, chosen.controls, centers, radii, sdf, self.quadrotor, substeps
        )
        return ScpResult(
            states=chosen.states,
            controls=chosen.controls,
            knot_dt=self.knot_dt,
            knot_substeps=substeps,
            converged=log.converged,
            status=log.status,
            iterations=len(log.iterates),
            returned_iteration=log.iterates.index(chosen) + 1 if log.iterates else 0,
            objective_history=log.objective_history,
            slack_excess_history=log.excess_history,
            defect_history=log.defect_history,
            compile_s=log.compile_s,
            reused_compiled=log.reused_compiled,
            solve_s=log.solve_s,
            linearize_s=log.linearize_s,
            solver_iterations=log.solver_iterations,
            total_s=time.perf_counter() - began,
            max_dynamics_slack=chosen.slack,
            **figures,  # type: ignore[arg-type]
        )
