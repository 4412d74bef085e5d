r"""Augmented-Lagrangian iLQR (AL-iLQR) for trajectory tracking with box control bounds.

The safety controller's tracker (paper, section "Augmented Lagrangian Iterative Linear
Quadratic Regulator (AL-iLQR)"; Jackson et al., ALTRO). The solver is dynamics-agnostic: it
sees the model only through :class:`DiscreteDynamics` (a one-step map and its batched
Jacobians), so it works for any state size ``n`` and control size ``m``.

Problem (times ``t = 1..T``; code indices are 0-based, ``states[0]`` is ``s_1``)::

    minimise over u_{1:T-1}   L_A = l_T + (lambda_T + 1/2 I_mu,T c_T)^T c_T
                                    + sum_{t=1}^{T-1} [ l_t + (lambda_t + 1/2 I_mu,t c_t)^T c_t ]
    subject to                s_1 = s0,   s_{t+1} = f(s_t, u_t)

    l_t = (s_t - r_t)^T Q (s_t - r_t) + (u_t - v_t)^T R (u_t - v_t)       (no 1/2: as in the paper)
    l_T = 1/2 (s_T - r_T)^T Q_T (s_T - r_T)                              (with 1/2: as in the paper)
    c_t = [u_t - u_max; u_min - u_t] <= 0        (2m inequalities),      c_T = 0 (no terminal constraint)
    I_mu,t = diag(mu * [c_t,i >= 0 or lambda_t,i > 0])                   (ALTRO active-set penalty)

``r_t`` is the tracked reference ``s_ref`` and ``v_t`` an optional control reference
``u_ref``; the paper's cost is ``v_t = 0`` (the default). At the solution of the outer loop
the AL terms vanish (complementarity) and the result solves the constrained problem::

    minimise  sum_t l_t + l_T   subject to the dynamics and u_min <= u_t <= u_max.

Algorithm:

* inner loop (iLQR, Gauss-Newton): linearise ``A_t, B_t`` about the nominal trajectory,
  backward Riccati pass on the second-order expansion of ``L_A`` with control regularisation
  ``Q_uu + rho I`` (``rho`` grows when ``Q_uu`` is not positive definite or the line search
  fails, and shrinks back to 0 on success), then a closed-loop forward rollout
  ``u_t = u_nom_t + K_t (s_t - s_nom_t) + alpha d_t`` with a backtracking line search on
  ``L_A`` (accept when the actual decrease is at least a fraction of the predicted one);
* outer loop (augmented Lagrangian): ``lambda <- max(0, lambda + mu c)``, ``mu <- phi mu``,
  until ``max(c) <= constraint_tolerance`` and the implied multipliers
  ``nu = lambda + I_mu c`` satisfy ``nu >= 0``, ``min(nu, -c) = 0`` to the same tolerance (the
  second test matters when a multiplier sits on a bound the optimum has left, e.g. after a
  shifted warm start).

Control law (the paper's equation): ``u_t = u_nom_t + K_t (s_t - s_nom_t) + d_t``.
:class:`IlqrResult` holds the nominal states and controls, the gains ``K_t`` (m, n) and
the feedforward ``d_t`` (m,) of a final backward pass about that very nominal (so ``d_t``
is the remaining first-order correction: near 0 once converged), and
:meth:`IlqrResult.policy` applies the law and clips to the bounds.

Bounds are never exceeded in what is returned: after the loops the nominal controls are
clipped to ``[u_min, u_max]`` (and the nominal states re-rolled if anything changed). For a
converged solve this removes only the residual violation, which is below
``constraint_tolerance``; a solve stopped early (e.g. one warm-started receding-horizon
iteration) can be clipped by more, and says so with ``converged=False`` and ``max_violation``
(measured before clipping).

Receding horizon: shift the previous controls and multipliers with :func:`shift_sequence`
and pass them back with the previous penalty; ``max_iterations=1, max_outer_iterations=1``
makes one iLQR iteration per call.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.control.riccati import riccati_pass
from underground_ros.core.errors import InputError
from underground_ros.core.params import TrackerParams

__all__ = [
    "StepFunction",
    "JacobiansFunction",
    "ClosedLoopFunction",
    "DiscreteDynamics",
    "IlqrSettings",
    "IlqrResult",
    "AlIlqr",
    "tracking_weights",
    "shift_sequence",
]

Array = NDArray[np.float64]


class StepFunction(Protocol):
    """``s_{t+1} = f(s_t, u_t)``: state (n,), control (m,) -> next state (n,)."""

    def __call__(self, state: Array, control: Array, /) -> Array: ...


class JacobiansFunction(Protocol):
    """Batched Jacobians of ``f``: states (N, n), controls (N, m) -> A (N, n, n), B (N, n, m)."""

    def __call__(self, states: Array, controls: Array, /) -> tuple[Array, Array]: ...


class ClosedLoopFunction(Protocol):
    """``u_t = u_nom_t + alpha d_t + K_t (s_t - s_nom_t)`` flown from s0 (n,): nominal states (T, n),
    nominal controls (T-1, m), K (T-1, m, n), d (T-1, m), alpha -> (states (T, n), controls (T-1, m))."""

    def __call__(self, initial_state: Array, nominal_states: Array, nominal_controls: Array, gains: Array,
                 feedforward: Array, alpha: float, /) -> tuple[Array, Array]: ...


@dataclasses.dataclass(frozen=True)
class DiscreteDynamics:
    """A discrete-time model as the solver sees it."""

    step: StepFunction
    """One step: state (n,), control (m,) -> next state (n,)."""
    jacobians_batch: JacobiansFunction
    """Vectorised Jacobians: states (N, n), controls (N, m) -> (df/ds (N, n, n), df/du (N, n, m))."""
    closed_loop: ClosedLoopFunction | None = None
    """Optional compiled closed-loop rollout, equal to the loop over ``step`` in
    :meth:`closed_loop_rollout` (the rollouts are most of a solve once the backward pass is compiled)."""

    def closed_loop_rollout(self, initial_state: Array, nominal_states: Array, nominal_controls: Array,
                            gains: Array, feedforward: Array, alpha: float) -> tuple[Array, Array]:
        """Fly the control law ``u_t = u_nom_t + alpha d_t + K_t (s_t - s_nom_t)`` from s0 (n,).

        Returns:
            the states (T, n) (``states[0] = s0``) and the controls applied (T-1, m).
        """
        if self.closed_loop is not None:
            return self.closed_loop(initial_state, nominal_states, nominal_controls, gains, feedforward, alpha)
        step = self.step
        states = np.empty((nominal_controls.shape[0] + 1, initial_state.shape[0]))
        controls = np.empty_like(nominal_controls)
        states[0] = initial_state
        for t in range(nominal_controls.shape[0]):
            controls[t] = nominal_controls[t] + alpha * feedforward[t] + gains[t] @ (states[t] - nominal_states[t])
            states[t + 1] = step(states[t], controls[t])
        return states, controls

    def rollout(self, initial_state: ArrayLike, controls: ArrayLike) -> Array:
        """Open-loop rollout: s0 (n,), controls (T-1, m) -> states (T, n), ``states[0] = s0``."""
        state = np.asarray(initial_state, dtype=np.float64)
        controls = np.asarray(controls, dtype=np.float64)
        if self.closed_loop is not None:  # the compiled rollout with no feedback
            steps, n_control = controls.shape
            no_gains = np.zeros((steps, n_control, state.shape[0]))
            return self.closed_loop(state, np.zeros((steps + 1, state.shape[0])), controls, no_gains,
                                    np.zeros_like(controls), 0.0)[0]
        states = np.empty((controls.shape[0] + 1, state.shape[0]))
        states[0] = state
        step = self.step
        for index in range(controls.shape[0]):
            states[index + 1] = step(states[index], controls[index])
        return states

    @classmethod
    def linear(
        cls, state_matrix: ArrayLike, input_matrix: ArrayLike, offset: ArrayLike | None = None
    ) -> DiscreteDynamics:
        """The affine model ``s_{t+1} = A s_t + B u_t + offset`` (a test bed and a stand-in)."""
        a_matrix = np.array(state_matrix, dtype=np.float64)
        b_matrix = np.array(input_matrix, dtype=np.float64)
        n_state, n_control = b_matrix.shape
        if a_matrix.shape != (n_state, n_state):
            raise InputError(f"A must be ({n_state}, {n_state}), got {a_matrix.shape}")
        drift = np.zeros(n_state) if offset is None else np.array(offset, dtype=np.float64).reshape(n_state)

        def step(state: Array, control: Array) -> Array:
            return a_matrix @ state + b_matrix @ control + drift

        def jacobians_batch(states: Array, controls: Array) -> tuple[Array, Array]:
            count = states.shape[0]
            return (
                np.broadcast_to(a_matrix, (count, n_state, n_state)),
                np.broadcast_to(b_matrix, (count, n_state, n_control)),
            )

        return cls(step=step, jacobians_batch=jacobians_batch)


@dataclasses.dataclass(frozen=True)
class IlqrSettings:
    """Iteration settings (the Table II weights live in the cost matrices, not here)."""

    max_iterations: int = 10
    """iLQR iterations (backward + forward pass) per outer AL iteration."""
    max_outer_iterations: int = 5
    """Augmented-Lagrangian outer iterations."""
    penalty_initial: float = 1.0
    """Initial penalty mu."""
    penalty_scaling: float = 10.0
    """phi: mu <- phi mu after each outer iteration that is still infeasible."""
    penalty_max: float = 1e8
    """Cap on mu (keeps Q_uu well conditioned across many receding-horizon solves)."""
    constraint_tolerance: float = 1e-4
    """Stop the outer loop once max(c) is below this [control units]."""
    cost_tolerance: float = 1e-8
    """Inner loop converged when L_A decreases by less than this, relative to max(1, |L_A|)."""
    step_tolerance: float = 1e-7
    """Inner loop converged when max|d_t| / (1 + max|u_t|) is below this."""
    regularization_min: float = 1e-6
    """Smallest non-zero rho (rho starts at 0 and falls back to 0)."""
    regularization_max: float = 1e10
    """Give up the inner loop when rho would exceed this."""
    regularization_factor: float = 10.0
    """rho <- factor rho on failure, rho / factor on success."""
    line_search_steps: int = 10
    """Backtracking trials alpha = 1, 1/2, 1/4, ..."""
    line_search_acceptance: float = 1e-4
    """Accept alpha when (actual decrease) / (predicted decrease) exceeds this."""

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or self.max_outer_iterations < 1:
            raise InputError("max_iterations and max_outer_iterations must be at least 1")
        if self.penalty_initial <= 0 or self.penalty_scaling < 1:
            raise InputError("penalty_initial must be positive and penalty_scaling at least 1")
        if self.constraint_tolerance <= 0:
            raise InputError("constraint_tolerance must be positive")

    @classmethod
    def from_params(cls, params: TrackerParams) -> IlqrSettings:
        """The iteration settings of a :class:`TrackerParams`."""
        return cls(
            max_iterations=params.max_iterations,
            max_outer_iterations=params.max_outer_iterations,
            penalty_initial=params.penalty_initial,
            penalty_scaling=params.penalty_scaling,
            constraint_tolerance=params.constraint_tolerance,
        )


@dataclasses.dataclass(frozen=True, eq=False)
class IlqrResult:
    """A solved (or stopped) AL-iLQR problem and its control law."""

    states: Array
    """Nominal states s_nom (T, n); ``states[0]`` is s0 and ``states`` is the rollout of ``controls``."""
    controls: Array
    """Nominal controls u_nom (T-1, m), inside [u_min, u_max]."""
    feedback_gains: Array
    """K_t (T-1, m, n) of the final backward pass about the nominal."""
    feedforward: Array
    """d_t (T-1, m) of the final backward pass (the remaining correction; ~0 when converged)."""
    multipliers: Array
    """lambda_t (T-1, 2m), ordered as c_t = [u - u_max; u_min - u]: warm start for the next solve."""
    penalty: float
    """mu for the next solve (already scaled when the last outer iteration was infeasible)."""
    cost: float
    """Tracking objective sum_t l_t + l_T of the returned trajectory (no AL terms)."""
    augmented_cost: float
    """L_A of the returned trajectory under the returned multipliers and penalty."""
    max_violation: float
    """max(0, max_t c_t) before the final clipping [control units]."""
    complementarity: float
    """KKT residual of the implied multipliers nu = lambda + I_mu c: max(-nu, min(nu+, -c)); 0 at a KKT point."""
    iterations: int
    """iLQR iterations done (backward + forward passes, all outer iterations together)."""
    outer_iterations: int
    """Augmented-Lagrangian outer iterations done."""
    converged: bool
    """The last inner loop converged, and max_violation and complementarity <= constraint_tolerance."""
    cost_history: tuple[tuple[float, ...], ...]
    """L_A per inner iteration, one tuple per outer iteration, each starting at its initial value."""

    u_min: Array
    """Lower control bounds (m,) that :meth:`policy` clips to."""
    u_max: Array
    """Upper control bounds (m,) that :meth:`policy` clips to."""

    def policy(self, time_index: int, state: ArrayLike) -> Array:
        """``u_t = clip(u_nom_t + K_t (s_t - s_nom_t) + d_t)`` for ``t = time_index`` in [0, T-2]."""
        control = (
            self.controls[time_index]
            + self.feedback_gains[time_index]
            @ (np.asarray(state, dtype=np.float64) - self.states[time_index])
            + self.feedforward[time_index]
        )
        return np.clip(control, self.u_min, self.u_max)


def tracking_weights(
    params: TrackerParams, n_state: int = 12, n_control: int = 4
) -> tuple[Array, Array, Array]:
    """Table II's cost matrices ``(Q, Q_T, R)``.

    ``Q = diag(5, 5, 5, 1, ..., 1)``, ``Q_T = diag(100, 100, 100, 10, ..., 10)`` (the first three
    states are the position) and ``R = I_4`` (scaled by ``params.control_weight``).
    """
    if n_state < 3:
        raise InputError(f"n_state must be at least 3 (position first), got {n_state}")
    stage = np.full(n_state, params.other_state_weight)
    stage[:3] = params.position_weight
    final = np.full(n_state, params.final_other_state_weight)
    final[:3] = params.final_position_weight
    return np.diag(stage), np.diag(final), params.control_weight * np.eye(n_control)


def shift_sequence(sequence: ArrayLike, steps: int = 1) -> Array:
    """Drop the first ``steps`` rows and repeat the last row: the receding-horizon warm start."""
    values = np.asarray(sequence, dtype=np.float64)
    if steps <= 0:
        return values.copy()
    steps = min(steps, values.shape[0])
    tail = np.repeat(values[-1:], steps, axis=0)
    return np.concatenate([values[steps:], tail], axis=0)


@dataclasses.dataclass(frozen=True, eq=False)
class _Subproblem:
    """One inner (iLQR) problem: the solve's data and the current multipliers and penalty."""

    initial_state: Array
    reference: Array
    control_ref: Array
    multipliers: Array
    penalty: float


@dataclasses.dataclass(frozen=True, eq=False)
class _InnerOutcome:
    """What one inner (iLQR) loop leaves: the nominal it accepted last and its statistics."""

    states: Array
    """Nominal states (T, n)."""
    controls: Array
    """Nominal controls (T-1, m)."""
    costs: tuple[float, ...]
    """L_A at the start and after each accepted step."""
    iterations: int
    """Backward passes that succeeded."""
    converged: bool
    """The step or the decrease fell below its tolerance (not: regularisation or iterations ran out)."""
    latest: tuple[Array, Array] | None
    """(K (T-1, m, n), d (T-1, m)) of an unregularised backward pass about this nominal, if any."""


class AlIlqr:
    """AL-iLQR tracking solver for ``s_{t+1} = f(s_t, u_t)`` with ``u_min <= u_t <= u_max``.

    Args:
        dynamics: the model (any n, m).
        state_weight: Q (n, n), symmetric positive semidefinite.
        final_state_weight: Q_T (n, n), symmetric positive semidefinite.
        control_weight: R (m, m), symmetric positive definite.
        u_min: lower bounds (m,) or a scalar.
        u_max: upper bounds (m,) or a scalar.
        settings: iteration settings.
    """

    def __init__(
        self,
        dynamics: DiscreteDynamics,
        state_weight: ArrayLike,
        final_state_weight: ArrayLike,
        control_weight: ArrayLike,
        u_min: ArrayLike,
        u_max: ArrayLike,
        settings: IlqrSettings | None = None,
    ) -> None:
        self.dynamics = dynamics
        q_matrix = np.array(state_weight, dtype=np.float64)
        q_final = np.array(final_state_weight, dtype=np.float64)
        r_matrix = np.array(control_weight, dtype=np.float64)
        n_state, n_control = q_matrix.shape[0], r_matrix.shape[0]
        if q_matrix.shape != (n_state, n_state) or q_final.shape != (n_state, n_state):
            raise InputError(f"Q and Q_T must both be ({n_state}, {n_state})")
        if r_matrix.shape != (n_control, n_control):
            raise InputError(f"R must be square, got {r_matrix.shape}")
        self.state_weight = 0.5 * (q_matrix + q_matrix.T)
        self.final_state_weight = 0.5 * (q_final + q_final.T)
        self.control_weight = 0.5 * (r_matrix + r_matrix.T)
        if np.linalg.eigvalsh(self.control_weight).min() <= 0:
            raise InputError("R must be positive definite")
        self.u_min = np.broadcast_to(np.asarray(u_min, dtype=np.float64), (n_control,)).copy()
        self.u_max = np.broadcast_to(np.asarray(u_max, dtype=np.float64), (n_control,)).copy()
        if not np.all(self.u_min < self.u_max):
            raise InputError("u_min must be below u_max in every component")
        self.settings = settings if settings is not None else IlqrSettings()
        self.n_state = n_state
        self.n_control = n_control

    @classmethod
    def from_params(
        cls,
        dynamics: DiscreteDynamics,
        params: TrackerParams,
        u_min: ArrayLike,
        u_max: ArrayLike,
        n_state: int = 12,
        n_control: int = 4,
    ) -> AlIlqr:
        """The paper's tracker: Table II weights and the iteration settings of ``params``."""
        q_matrix, q_final, r_matrix = tracking_weights(params, n_state=n_state, n_control=n_control)
        return cls(dynamics, q_matrix, q_final, r_matrix, u_min, u_max, IlqrSettings.from_params(params))

    # ------------------------------------------------------------------ cost and constraints

    def constraints(self, controls: Array) -> Array:
        """c_t = [u_t - u_max; u_min - u_t] (T-1, 2m); feasible where <= 0."""
        return np.concatenate([controls - self.u_max, self.u_min - controls], axis=1)

    def tracking_cost(self, states: Array, controls: Array, s_ref: Array, u_ref: Array) -> float:
        """sum_{t<T} [(s-r)^T Q (s-r) + (u-v)^T R (u-v)] + 1/2 (s_T-r_T)^T Q_T (s_T-r_T)."""
        error = states - s_ref
        stage = error[:-1]
        control_error = controls - u_ref
        # The paper's convention: no 1/2 on l_t, a 1/2 on l_T.
        return float(
            np.sum((stage @ self.state_weight) * stage)
            + np.sum((control_error @ self.control_weight) * control_error)
            + 0.5 * error[-1] @ self.final_state_weight @ error[-1]
        )

    def augmented_cost(
        self, states: Array, controls: Array, s_ref: Array, u_ref: Array, multipliers: Array, penalty: float
    ) -> float:
        """L_A: the tracking cost plus sum_t (lambda_t + 1/2 I_mu,t c_t)^T c_t."""
        values = self.constraints(controls)
        active = (values >= 0.0) | (multipliers > 0.0)
        return self.tracking_cost(states, controls, s_ref, u_ref) + float(
            np.sum(multipliers * values) + 0.5 * penalty * np.sum(values * values * active)
        )

    # ------------------------------------------------------------------ solve

    def solve(
        self,
        initial_state: ArrayLike,
        s_ref: ArrayLike,
        u_init: ArrayLike,
        *,
        u_ref: ArrayLike | None = None,
        multipliers: ArrayLike | None = None,
        penalty: float | None = None,
        max_iterations: int | None = None,
        max_outer_iterations: int | None = None,
    ) -> IlqrResult:
        """Track ``s_ref`` from ``initial_state``.

        Args:
            initial_state: s0 = s_1 (n,).
            s_ref: reference states r_1..r_T (T, n); ``r_1`` only adds a constant.
            u_init: initial controls (T-1, m), e.g. the previous solution shifted; clipped to the
                bounds before use.
            u_ref: control reference v_t (T-1, m) or (m,); default 0, the paper's cost.
            multipliers: initial lambda (T-1, 2m) (e.g. the previous result's, shifted); default 0.
            penalty: initial mu; default ``settings.penalty_initial``.
            max_iterations: override of ``settings.max_iterations`` (iLQR iterations per outer one).
            max_outer_iterations: override of ``settings.max_outer_iterations``.

        Returns:
            the nominal trajectory, the control law and the solver statistics.
        """
        problem, controls, inner_limit, outer_limit = self._checked_problem(
            initial_state, s_ref, u_init, u_ref, multipliers, penalty, max_iterations, max_outer_iterations
        )
        states = self._initial_rollout(problem.initial_state, controls)
        iterations = outer_done = 0
        history: list[tuple[float, ...]] = []
        inner_converged = False
        violation = complementarity = np.inf
        # The last backward pass, while it still describes the nominal and multipliers (reused as
        # the final one when it was unregularised).
        latest: tuple[Array, Array] | None = None
        for _ in range(outer_limit):
            outer_done += 1
            inner = self._inner_solve(states, controls, problem, inner_limit)
            states, controls, latest, inner_converged = inner.states, inner.controls, inner.latest, inner.converged
            iterations += inner.iterations
            history.append(inner.costs)
            values, violation, complementarity = self._constraint_residuals(controls, problem)
            if self._satisfies_kkt(violation, complementarity):
                break
            # Also after the last outer iteration, so that the returned multipliers and penalty
            # warm-start the next solve.
            problem = self._dual_update(values, problem)
            latest = None

        states, controls, gains, feedforward = self._final_policy(states, controls, problem, latest)
        return IlqrResult(
            states=states,
            controls=controls,
            feedback_gains=gains,
            feedforward=feedforward,
            multipliers=problem.multipliers,
            penalty=problem.penalty,
            cost=self.tracking_cost(states, controls, problem.reference, problem.control_ref),
            augmented_cost=self._subproblem_cost(states, controls, problem),
            max_violation=violation,
            complementarity=complementarity,
            iterations=iterations,
            outer_iterations=outer_done,
            converged=bool(inner_converged and self._satisfies_kkt(violation, complementarity)),
            cost_history=tuple(history),
            u_min=self.u_min.copy(),
            u_max=self.u_max.copy(),
        )

    # ------------------------------------------------------------------ solve steps

    def _checked_problem(
        self,
        initial_state: ArrayLike,
        s_ref: ArrayLike,
        u_init: ArrayLike,
        u_ref: ArrayLike | None,
        multipliers: ArrayLike | None,
        penalty: float | None,
        max_iterations: int | None,
        max_outer_iterations: int | None,
    ) -> tuple[_Subproblem, Array, int, int]:
        """Validate :meth:`solve`'s arguments and fill in their defaults.

        Args:
            initial_state, s_ref, u_init, u_ref, multipliers, penalty, max_iterations,
                max_outer_iterations: as for :meth:`solve`.

        Returns:
            The first subproblem (s0 (n,), r (T, n), v (T-1, m), lambda (T-1, 2m) clipped to
            >= 0, mu), a fresh copy of u_init (T-1, m) (not yet clipped), and the inner and outer
            iteration limits.

        Raises:
            InputError: a wrong shape, a non-finite value, or an iteration limit below 1.
        """
        settings = self.settings
        n_state, n_control = self.n_state, self.n_control
        state0 = np.asarray(initial_state, dtype=np.float64).reshape(-1)
        reference = np.asarray(s_ref, dtype=np.float64)
        controls = np.array(u_init, dtype=np.float64)
        if state0.shape != (n_state,):
            raise InputError(f"initial state must have {n_state} entries, got {state0.shape}")
        if reference.ndim != 2 or reference.shape[1] != n_state or reference.shape[0] < 2:
            raise InputError(f"s_ref must be (T, {n_state}) with T >= 2, got {reference.shape}")
        horizon = reference.shape[0]
        if controls.shape != (horizon - 1, n_control):
            raise InputError(f"u_init must be ({horizon - 1}, {n_control}), got {controls.shape}")
        if not (np.all(np.isfinite(state0)) and np.all(np.isfinite(reference)) and np.all(np.isfinite(controls))):
            raise InputError("initial state, s_ref and u_init must be finite")
        if u_ref is None:
            control_ref = np.zeros((horizon - 1, n_control))
        else:
            u_ref_array = np.asarray(u_ref, dtype=np.float64)
            try:
                control_ref = np.broadcast_to(u_ref_array, (horizon - 1, n_control))
            except ValueError:
                raise InputError(f"u_ref must broadcast to ({horizon - 1}, {n_control}), got {u_ref_array.shape}") from None
        if multipliers is None:
            lam = np.zeros((horizon - 1, 2 * n_control))
        else:
            lam = np.maximum(np.asarray(multipliers, dtype=np.float64), 0.0)
            if lam.shape != (horizon - 1, 2 * n_control):
                raise InputError(f"multipliers must be ({horizon - 1}, {2 * n_control}), got {lam.shape}")
        mu = float(settings.penalty_initial if penalty is None else penalty)
        inner_limit = settings.max_iterations if max_iterations is None else int(max_iterations)
        outer_limit = (
            settings.max_outer_iterations if max_outer_iterations is None else int(max_outer_iterations)
        )
        if inner_limit < 1 or outer_limit < 1:
            raise InputError("max_iterations and max_outer_iterations must be at least 1")
        return _Subproblem(state0, reference, control_ref, lam, mu), controls, inner_limit, outer_limit

    def _initial_rollout(self, state0: Array, controls: Array) -> Array:
        """Clip ``controls`` (T-1, m) to the bounds in place and roll them out from s0 (n,).

        Returns:
            The states (T, n) of ``s_{t+1} = f(s_t, u_t)``, ``s_1 = s0``.

        Raises:
            InputError: the rollout is not finite.
        """
        np.clip(controls, self.u_min, self.u_max, out=controls)
        states = self.dynamics.rollout(state0, controls)
        if not np.all(np.isfinite(states)):
            raise InputError("the rollout of u_init is not finite")
        return states

    def _inner_solve(self, states: Array, controls: Array, problem: _Subproblem, limit: int) -> _InnerOutcome:
        """One inner loop: up to ``limit`` iLQR iterations on L_A at fixed lambda and mu.

        Each iteration is a backward pass (:meth:`_backward`) about the nominal, the
        convergence test (:meth:`_step_is_negligible`), and a line search
        (:meth:`_line_search`). The regularisation rho starts at 0, grows by
        ``regularization_factor`` (from at least ``regularization_min``) when the line search
        fails, shrinks by it after a success (to 0 below ``regularization_min``), and the loop
        gives up when rho would pass ``regularization_max``. It also stops, converged, when
        an accepted step decreases L_A by at most ``cost_tolerance * max(1, |L_A|)``.

        Args:
            states: nominal states (T, n), the rollout of ``controls`` from s0.
            controls: nominal controls (T-1, m).
            problem: the subproblem (reference, multipliers, penalty).
            limit: most iterations (backward passes that succeed).

        Returns:
            The last accepted nominal, the L_A history and the statistics.
        """
        settings = self.settings
        cost = self._subproblem_cost(states, controls, problem)
        costs = [cost]
        converged = False
        iterations = 0
        rho = 0.0
        latest: tuple[Array, Array] | None = None
        for _ in range(limit):
            gains, feedforward, expected, rho = self._backward(states, controls, problem, rho)
            if gains is None:
                break  # regularisation exhausted
            latest = (gains, feedforward) if rho == 0.0 else None
            iterations += 1
            if self._step_is_negligible(feedforward, controls, expected, cost):
                converged = True
                break
            accepted = self._line_search(states, controls, gains, feedforward, expected, cost, problem)
            if accepted is None:
                rho = max(settings.regularization_min, rho * settings.regularization_factor)
                if rho > settings.regularization_max:
                    break
                continue
            new_states, new_controls, new_cost = accepted
            decrease = cost - new_cost
            states, controls, cost = new_states, new_controls, new_cost
            latest = None  # it described the old nominal
            costs.append(cost)
            rho = rho / settings.regularization_factor
            if rho < settings.regularization_min:
                rho = 0.0
            if decrease <= settings.cost_tolerance * max(1.0, abs(cost)):
                converged = True
                break
        return _InnerOutcome(states, controls, tuple(costs), iterations, converged, latest)

    def _step_is_negligible(
        self, feedforward: Array, controls: Array, expected: tuple[float, float], cost: float
    ) -> bool:
        """The inner convergence test before a line search.

        True when ``max|d_t| / (1 + max|u_t|) < step_tolerance`` or the predicted decrease of a
        full step, ``-dV1``, is at most ``cost_tolerance * max(1, |L_A|)``.

        Args:
            feedforward: d_t (T-1, m) of the backward pass.
            controls: nominal u_t (T-1, m).
            expected: (dV1, dV2) of the backward pass.
            cost: L_A of the nominal.
        """
        settings = self.settings
        step_size = np.max(np.abs(feedforward)) / (1.0 + np.max(np.abs(controls)))
        predicted = -expected[0]
        return bool(
            step_size < settings.step_tolerance or predicted <= settings.cost_tolerance * max(1.0, abs(cost))
        )

    def _constraint_residuals(self, controls: Array, problem: _Subproblem) -> tuple[Array, float, float]:
        """Constraint values and KKT residuals of an inner solution.

        Args:
            controls: u_t (T-1, m).
            problem: the subproblem whose lambda and mu give the implied multipliers.

        Returns:
            c_t (T-1, 2m), the violation ``max(0, max c)`` and the multiplier residual of
            :meth:`_multiplier_residual` [control units].
        """
        values = self.constraints(controls)
        violation = max(0.0, float(values.max()))
        return values, violation, self._multiplier_residual(values, problem.multipliers, problem.penalty)

    def _satisfies_kkt(self, violation: float, complementarity: float) -> bool:
        """The outer convergence test: both residuals at most ``constraint_tolerance``."""
        tolerance = self.settings.constraint_tolerance
        return violation <= tolerance and complementarity <= tolerance

    def _dual_update(self, values: Array, problem: _Subproblem) -> _Subproblem:
        """ALTRO's dual ascent and penalty growth: ``lambda <- max(0, lambda + mu c)``, ``mu <- phi mu``.

        Args:
            values: c_t (T-1, 2m) of the inner solution.
            problem: the subproblem with the current lambda (T-1, 2m) and mu.

        Returns:
            The subproblem with the new lambda and mu (mu capped at ``penalty_max``).
        """
        lam, mu = problem.multipliers, problem.penalty
        updated = np.maximum(0.0, lam + mu * values)
        mu = min(mu * self.settings.penalty_scaling, self.settings.penalty_max)
        return dataclasses.replace(problem, multipliers=updated, penalty=mu)

    def _final_policy(
        self, states: Array, controls: Array, problem: _Subproblem, latest: tuple[Array, Array] | None
    ) -> tuple[Array, Array, Array, Array]:
        """The returned nominal, clipped to the bounds, and the control law about it.

        Clipping removes only the residual violation of a converged solve (below
        ``constraint_tolerance``); when it changes anything the states are rolled out again.
        The gains come from ``latest`` (an unregularised backward pass about this very nominal
        and multipliers) when there is one, else from a fresh backward pass with rho = 0.

        Args:
            states: nominal states (T, n).
            controls: nominal controls (T-1, m).
            problem: the final subproblem.
            latest: (K (T-1, m, n), d (T-1, m)) still valid for the nominal, or None.

        Returns:
            states (T, n), controls (T-1, m), K_t (T-1, m, n), d_t (T-1, m).
        """
        clipped = np.clip(controls, self.u_min, self.u_max)
        if not np.array_equal(clipped, controls):
            controls = clipped
            states = self.dynamics.rollout(problem.initial_state, controls)
            latest = None
        if latest is not None:
            gains, feedforward = latest
        else:
            gains, feedforward, _, _ = self._backward(states, controls, problem, 0.0)
        if gains is None:  # pragma: no cover - only for indefinite user weights
            gains = np.zeros((controls.shape[0], self.n_control, self.n_state))
            feedforward = np.zeros((controls.shape[0], self.n_control))
        return states, controls, gains, feedforward

    @staticmethod
    def _multiplier_residual(values: Array, lam: Array, mu: float) -> float:
        """Dual feasibility and complementarity of the inner solution's implied multipliers.

        The inner solution is stationary for L_A, whose gradient in c is the implied multiplier
        ``nu = lambda + I_mu c``. At a KKT point of the constrained problem ``nu >= 0`` and
        ``min(nu, -c) = 0``. ALTRO's active set keeps the penalty on wherever ``lambda > 0``, so
        a multiplier left on a bound the optimum has left (a shifted warm start, or an early
        overshoot) pins the control at ``c = -lambda/mu``, feasible but not optimal: there
        ``nu < 0``, and this residual says so.
        """
        active = (values >= 0.0) | (lam > 0.0)
        implied = lam + mu * active * values
        dual_infeasibility = float(np.max(-implied))
        complementarity = float(np.max(np.minimum(np.maximum(implied, 0.0), -values)))
        return max(0.0, dual_infeasibility, complementarity)

    # ------------------------------------------------------------------ passes

    def _subproblem_cost(self, states: Array, controls: Array, problem: _Subproblem) -> float:
        return self.augmented_cost(
            states, controls, problem.reference, problem.control_ref, problem.multipliers, problem.penalty
        )

    def _backward(
        self,
        states: Array,
        controls: Array,
        problem: _Subproblem,
        rho: float,
    ) -> tuple[Array | None, Array, tuple[float, float], float]:
        """Riccati pass on the expansion of L_A; returns K, d, (dV1, dV2) and the rho used.

        ``dV1 = sum d^T Q_u`` and ``dV2 = 1/2 sum d^T Q_uu d``: the predicted change of L_A for a
        step alpha is ``alpha dV1 + alpha^2 dV2``. Increases rho until every Q_uu + rho I is
        positive definite; K is None when rho exceeds ``regularization_max``.
        """
        settings = self.settings
        n_state, n_control = self.n_state, self.n_control
        n_ext = n_state + 1
        steps = controls.shape[0]
        a_batch, b_batch = self.dynamics.jacobians_batch(states[:-1], controls)
        a_batch = np.ascontiguousarray(a_batch, dtype=np.float64)  # the linear test bed broadcasts one A
        b_batch = np.ascontiguousarray(b_batch, dtype=np.float64)
        # Cost derivatives, vectorised over time (l_t has no 1/2, hence the factors 2).
        lam, mu, control_ref = problem.multipliers, problem.penalty, problem.control_ref
        error = states - problem.reference
        values = self.constraints(controls)
        active = ((values >= 0.0) | (lam > 0.0)).astype(np.float64) * mu
        dual = lam + active * values  # dL_A/dc; c_u = [I; -I]
        # First-order and mixed cost terms per step: rows :n = [l_xx | l_x], rows n: = [l_ux = 0 | l_u].
        cost_terms = np.zeros((steps, n_state + n_control, n_ext))
        cost_terms[:, :n_state, :n_state] = 2.0 * self.state_weight
        cost_terms[:, :n_state, n_state] = 2.0 * error[:-1] @ self.state_weight
        cost_terms[:, n_state:, n_state] = (
            2.0 * (controls - control_ref) @ self.control_weight + dual[:, :n_control] - dual[:, n_control:]
        )
        cost_uu = np.broadcast_to(2.0 * self.control_weight, (steps, n_control, n_control)).copy()
        diagonal = np.arange(n_control)
        cost_uu[:, diagonal, diagonal] += active[:, :n_control] + active[:, n_control:]
        value_final = np.empty((n_state, n_ext))  # l_T = 1/2 e' Q_T e: V_xx = Q_T, V_x = Q_T e
        value_final[:, :n_state] = self.final_state_weight
        value_final[:, n_state] = self.final_state_weight @ error[-1]

        solutions = np.empty((steps, n_control, n_ext))  # Q_uu^-1 [Q_ux | Q_u] per step
        while True:
            ok, dv1, dv2 = riccati_pass(a_batch, b_batch, cost_terms, cost_uu, value_final, rho, solutions)
            if ok:
                return -solutions[:, :, :n_state], -solutions[:, :, n_state], (dv1, dv2), rho
            rho = max(settings.regularization_min, rho * settings.regularization_factor)
            if rho > settings.regularization_max:
                return None, np.zeros((steps, n_control)), (0.0, 0.0), rho

    def _line_search(
        self,
        states: Array,
        controls: Array,
        gains: Array,
        feedforward: Array,
        expected: tuple[float, float],
        cost: float,
        problem: _Subproblem,
    ) -> tuple[Array, Array, float] | None:
        """Closed-loop rollouts with alpha = 1, 1/2, ...; the first that decreases L_A enough."""
        alpha = 1.0
        for _ in range(self.settings.line_search_steps):
            new_states, new_controls = self.dynamics.closed_loop_rollout(
                problem.initial_state, states, controls, gains, feedforward, alpha)
            if np.all(np.isfinite(new_states)):
                new_cost = self._subproblem_cost(new_states, new_controls, problem)
                predicted = -(alpha * expected[0] + alpha * alpha * expected[1])
                if new_cost < cost and (cost - new_cost) >= self.settings.line_search_acceptance * predicted:
                    return new_states, new_controls, new_cost
            alpha *= 0.5
        return None
