r"""Sequential convex programming (SCP) of a collision-free, dynamically feasible trajectory.

The paper's section "Sequential Convex Programming for Trajectory Optimization", with the
Table II hyperparameters (:class:`~underground_ros.core.params.ScpParams`). One module per
concern, each with the part of the mathematics it implements:

* :mod:`~underground_ros.core.planning.scp.knots`: the knot-to-knot model ``F`` and its
  Jacobians, the horizon ``T`` and the paper's initial guess.
* :mod:`~underground_ros.core.planning.scp.navigation`: the corridor constraints' data (each
  knot's sphere slots, softmax weights, offsets and slack floors).
* :mod:`~underground_ros.core.planning.scp.subproblem`: the convex subproblem of one iteration,
  compiled once per shape (:class:`ConvexSubproblem`).
* :mod:`~underground_ros.core.planning.scp.solver`: Clarabel through cvxpy with a linear-time
  cone re-ordering (:class:`ScpClarabel`).
* :mod:`~underground_ros.core.planning.scp.planner`: the outer loop and its stopping test
  (:class:`ScpPlanner`).
* :mod:`~underground_ros.core.planning.scp.result`: :class:`ScpResult`, its figures and
  :func:`to_control_rate`.
"""

from __future__ import annotations

from underground_ros.core.planning.scp.knots import (
    initial_guess,
    jacobian_sparsity,
    knot_count,
    knot_jacobians,
    knot_step,
    resample_path,
)
from underground_ros.core.planning.scp.planner import ScpPlanner
from underground_ros.core.planning.scp.result import DistanceField, ScpResult, to_control_rate
from underground_ros.core.planning.scp.solver import ScpClarabel
from underground_ros.core.planning.scp.subproblem import ConvexSubproblem, SubproblemValues

__all__ = [
    "DistanceField",
    "ScpResult",
    "ScpPlanner",
    "ConvexSubproblem",
    "SubproblemValues",
    "ScpClarabel",
    "knot_step",
    "knot_jacobians",
    "jacobian_sparsity",
    "knot_count",
    "resample_path",
    "initial_guess",
    "to_control_rate",
]
