"""What SCP returns: the trajectory at its knots, honest figures about it, and the model-rate plan."""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.params import QuadrotorParams
from underground_ros.core.planning.corridor import sphere_signed_distance
from underground_ros.core.planning.scp.knots import max_knot_defect
from underground_ros.core.vehicle.dynamics import STATE_DIM, rollout

__all__ = ["DistanceField", "ScpResult", "to_control_rate", "trajectory_figures"]

Array = NDArray[np.float64]


class DistanceField(Protocol):
    """Anything with ``query(points (..., 3)) -> (...)`` signed distances [m], e.g. a SignedDistanceField."""

    def query(self, points: ArrayLike) -> Array: ...


@dataclasses.dataclass(frozen=True, eq=False)
class ScpResult:
    """An SCP trajectory and honest figures about it.

    Attributes:
        states: (T, 12) planned knot states [core frame].
        controls: (T-1, 4) rotor commands [-], ``controls[t]`` held from knot t to t + 1.
        knot_dt: time between knots ``K dt`` [s].
        knot_substeps: model steps per knot ``K``.
        converged: the stopping test was met (:mod:`~underground_ros.core.planning.scp.planner`).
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
    result: ScpResult, quadrotor: QuadrotorParams, *, from_knots: bool = True
) -> tuple[Array, Array]:
    """The plan at the model rate ``dt``: controls repeated K times, states rolled out.

    Args:
        result: an SCP result.
        quadrotor: model constants (the ``dt`` the plan was made with).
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
        return rollout(result.states[0], controls, quadrotor), controls
    pieces = rollout(result.states[:-1], result.controls[:, None, :].repeat(substeps, axis=1), quadrotor)
    states = np.concatenate([pieces[:, :substeps].reshape(-1, STATE_DIM), result.states[-1:]], axis=0)
    return states, controls


def trajectory_figures(
    states: Array,
    controls: Array,
    centers: Array,
    radii: Array,
    sdf: DistanceField | None,
    quadrotor: QuadrotorParams,
    substeps: int,
) -> dict[str, object]:
    """Residuals, knot defect, corridor violation and clearances of a knot trajectory.

    Args:
        states: (T, 12) knot states [core frame].
        controls: (T-1, 4) rotor commands [-], each held for ``substeps`` model steps.
        centers: (V, 3) corridor sphere centres [m; core NED].
        radii: (V,) corridor sphere radii [m].
        sdf: field for the clearances (None: those figures are None).
        quadrotor: model constants.
        substeps: ``K`` model steps per knot.

    Returns:
        The :class:`ScpResult` fields ``max_dynamics_residual``, ``max_position_residual``,
        ``max_knot_defect``, ``corridor_violation_m``, ``min_clearance_m`` and
        ``min_rollout_clearance_m``.
    """
    open_loop = rollout(states[0], np.repeat(controls, substeps, axis=0), quadrotor)[::substeps]
    error = np.abs(open_loop - states)
    inside = sphere_signed_distance(states[:, :3], centers, radii).max(axis=1)
    figures: dict[str, object] = {
        "max_dynamics_residual": float(error.max()),
        "max_position_residual": float(error[:, :3].max()),
        "max_knot_defect": max_knot_defect(states, controls, quadrotor, substeps),
        "corridor_violation_m": float(max(0.0, -inside.min())),
        "min_clearance_m": None,
        "min_rollout_clearance_m": None,
    }
    if sdf is not None:
        pieces = rollout(states[:-1], controls[:, None, :].repeat(substeps, axis=1), quadrotor)
        figures["min_clearance_m"] = float(np.min(sdf.query(states[:, :3])))
        figures["min_rollout_clearance_m"] = float(np.min(sdf.query(pieces[..., :3])))
    return figures
