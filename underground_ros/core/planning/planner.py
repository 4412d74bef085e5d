"""The safety planner: A* on the dilated map, the sphere corridor, then SCP (paper, III-C).

One object per map: the dilated maps and the compiled SCP subproblems are built once and
re-used by every plan. A plan reports honestly how good it is: convergence, iterations, the
dynamics residual of its controls rolled through the true model, and its minimum clearance.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams, ScpParams
from underground_ros.core.planning.astar import AstarPlanner, AstarResult, NoPathError
from underground_ros.core.planning.corridor import Corridor, CorridorError, sphere_corridor
from underground_ros.core.planning.scp import ScpPlanner, ScpResult, to_control_rate
from underground_ros.core.vehicle import dynamics

__all__ = ["SafetyPlan", "SafetyPlanner", "plan_rejection"]


@dataclasses.dataclass(frozen=True, eq=False)
class SafetyPlan:
    """A planned trajectory with the pieces that made it.

    Attributes:
        astar: the voxel path.
        corridor: the sphere corridor around it.
        scp: the SCP result at its knots (yaw within half a turn of zero at the start).
        states: (N, 12) the plan at the model rate, rolled through the true model [core frame].
        controls: (N-1, 4) rotor commands at the model rate.
        dt: model step [s].
        astar_s, corridor_s, scp_s: wall time of each stage [s].
        astar_margin_m: the extra clearance A* kept beyond the vehicle radius [m].
        min_clearance_m: the plan's least distance to rock [m].
        attempts: SCP solves it took (more than one: the first plans were refused and the
            corridor was narrowed, :attr:`ScpParams.refused_plan_retries`); ``scp`` and
            ``corridor`` are the last solve's, ``corridor_s`` and ``scp_s`` the sums.
        corridor_buffer_m: how far the corridor's spheres stop short of the dilated rock [m].
    """

    astar: AstarResult
    corridor: Corridor
    scp: ScpResult
    states: NDArray[np.float64]
    controls: NDArray[np.float64]
    dt: float
    astar_s: float
    corridor_s: float
    scp_s: float
    astar_margin_m: float
    min_clearance_m: float
    attempts: int = 1
    corridor_buffer_m: float = 0.0

    @property
    def converged(self) -> bool:
        """SCP met its stopping test."""
        return self.scp.converged

    @property
    def plan_s(self) -> float:
        """Total planning wall time [s]."""
        return self.astar_s + self.corridor_s + self.scp_s

    def figures(self) -> dict[str, object]:
        """The numbers plan.py prints (docs/DESIGN.md, "Command-line contract")."""
        solve = self.scp.solve_s
        return {
            "converged": self.converged,
            "scp_status": self.scp.status,
            "scp_iterations": self.scp.iterations,
            "plan_s": round(self.plan_s, 3),
            "astar_s": round(self.astar_s, 4),
            "corridor_s": round(self.corridor_s, 4),
            "scp_s": round(self.scp_s, 3),
            "scp_compile_s": round(self.scp.compile_s, 3),
            "scp_solve_s_per_iteration": round(float(np.median(solve)), 4) if solve else None,
            "astar_length_m": round(self.astar.length_m, 3),
            "astar_margin_m": self.astar_margin_m,
            "attempts": self.attempts,
            "corridor_buffer_m": round(self.corridor_buffer_m, 4),
            "n_spheres": len(self.corridor),
            "horizon_knots": self.scp.horizon,
            "duration_s": round((len(self.states) - 1) * self.dt, 3),
            "min_clearance_m": round(self.min_clearance_m, 4),
            "max_dynamics_residual": float(f"{self.scp.max_knot_defect:.3g}"),
            "open_loop_position_residual_m": float(f"{self.scp.max_position_residual:.3g}"),
            "corridor_violation_m": float(f"{self.scp.corridor_violation_m:.3g}"),
        }


class SafetyPlanner:
    """Plans collision-free, dynamically feasible trajectories on one map.

    Args:
        sdf: the map's signed distance field.
        quadrotor: vehicle parameters (radius, dynamics, bounds).
        scp: SCP hyperparameters.
    """

    def __init__(self, sdf: SignedDistanceField, quadrotor: QuadrotorParams, scp: ScpParams):
        self.sdf = sdf
        self.quadrotor = quadrotor
        self.scp_params = scp
        self._astar = AstarPlanner(sdf, quadrotor.radius)
        self._astar_with_margin = AstarPlanner(sdf, quadrotor.radius + scp.astar_margin) if scp.astar_margin > 0 else None
        self._scp = ScpPlanner(scp, quadrotor, dynamics_tolerance=scp.dynamics_tolerance)

    def _search(self, start: NDArray[np.float64], goal: NDArray[np.float64]) -> tuple[AstarResult, float]:
        """A* with the extra margin where the map allows it, else on the plain dilated map."""
        if self._astar_with_margin is not None:
            try:
                return self._astar_with_margin.plan(start, goal), self.scp_params.astar_margin
            except (NoPathError, ValueError):
                pass  # a narrow spot, or start/goal inside the margin: fall back to the paper's map
        return self._astar.plan(start, goal), 0.0

    def plan(self, state: ArrayLike, goal: ArrayLike) -> SafetyPlan:
        """Plan from ``state`` (12,) to hover at ``goal`` (3,) [m; core NED].

        A plan that :func:`plan_rejection` refuses (SCP did not converge, or the plan comes within
        r of rock) is solved again in a narrower corridor, its spheres
        ``refused_plan_buffer_step`` further from the rock each time, up to
        ``refused_plan_retries`` times; the first plan that passes is returned, else the last.
        The corridor's margin is what a refused plan lacks: SCP's smooth-max constraint
        (tolerance log(V_local)/sigma) lets it cut into a corridor that hugs the rock, and a narrower
        one converges in fewer iterations. A hovering vehicle asks for the same plan again and
        again, so without the retries a plan refused from rest is refused for the rest of the flight.

        Raises:
            InputError: start or goal outside the map, in rock, or within r of rock.
            NoPathError: no collision-free path.
        """
        state = np.asarray(state, dtype=np.float64)
        goal = np.asarray(goal, dtype=np.float64)
        started = time.perf_counter()
        path, margin = self._search(state[:3], goal)
        astar_s = time.perf_counter() - started
        params = self.scp_params
        corridor_s = scp_s = 0.0
        plan, attempts = None, 0
        for attempt in range(1, params.refused_plan_retries + 2):
            buffer = params.corridor_buffer + (attempt - 1) * params.refused_plan_buffer_step
            try:
                solved = self._solve(state, goal, path, buffer)
            except CorridorError:
                if plan is None:
                    raise
                break  # a narrower corridor needs more spheres than allowed: keep the refused plan
            plan, attempts = solved, attempt
            corridor_s += plan.corridor_s
            scp_s += plan.scp_s
            if not plan_rejection(plan, self.quadrotor.radius):
                break
        return dataclasses.replace(plan, astar_s=astar_s, corridor_s=corridor_s, scp_s=scp_s, astar_margin_m=margin,
                                   attempts=attempts)

    def _solve(self, state: NDArray[np.float64], goal: NDArray[np.float64], path: AstarResult,
               buffer: float) -> SafetyPlan:
        """One SCP solve along ``path`` in a corridor ``buffer`` [m] short of the dilated rock
        (timings of the corridor and SCP; the caller fills in A*'s)."""
        started = time.perf_counter()
        corridor = sphere_corridor(self.sdf, path.positions, self.quadrotor.radius + buffer)
        corridor_s = time.perf_counter() - started
        started = time.perf_counter()
        knots = self._scp.horizon(path.length_m)
        quantum = max(self.scp_params.horizon_quantum, 1)
        knots = min(int(math.ceil(knots / quantum) * quantum), max(self.scp_params.max_knots, knots))
        # The simulated yaw is not wrapped: a vehicle that spun has turned many times. SCP plans
        # from the same heading within one turn (the model only sees sin and cos of yaw), and the
        # plan is shifted back by the whole turns so the tracker meets it without unwinding them.
        turns = dynamics.yaw_turns(state[3])
        local = state.copy()
        local[3] -= turns
        result = self._scp.plan(local, goal, path.positions, corridor.centers, corridor.radii, sdf=self.sdf, horizon=knots)
        states, controls = to_control_rate(result, self.quadrotor)  # each interval from its own knot
        states[:, 3] += turns
        scp_s = time.perf_counter() - started
        clearance = float(self.sdf.query(states[:, :3]).min())
        return SafetyPlan(path, corridor, result, states, controls, self.quadrotor.dt, 0.0, corridor_s, scp_s, 0.0,
                          clearance, corridor_buffer_m=buffer)


def plan_rejection(plan: SafetyPlan, radius: float) -> str:
    """Why ``plan`` must not be flown, or ``''`` when it may: it must have converged and keep
    the vehicle radius ``radius`` [m] from rock. The one rule of the safety controller and the
    planner node (which sends only plans that pass it)."""
    if not plan.converged:
        return f"SCP did not converge ({plan.scp.status})"
    if plan.min_clearance_m < radius:
        return f"plan clearance {plan.min_clearance_m:.3f} m is below the vehicle radius"
    return ""
