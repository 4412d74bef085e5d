"""Clarabel through cvxpy, with a linear-time cone re-ordering for the compile.

:class:`ScpClarabel` is one of the measures that keep the SCP subproblem's compile fast
(:mod:`~underground_ros.core.planning.scp.subproblem`, "Implementation"): an O(nnz) re-ordering
of the cone rows in place of cvxpy's, which needs memory proportional to variables x parameters.
"""

from __future__ import annotations

import numpy as np
from cvxpy.constraints import SOC, NonNeg, Zero
from cvxpy.reductions.dcp2cone.cone_matrix_stuffing import ParamConeProg
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL

__all__ = ["ScpClarabel"]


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
