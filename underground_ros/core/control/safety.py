"""The safety controller: plan with A* + corridor + SCP, track with receding-horizon AL-iLQR.

It plans on ``reset`` and re-plans from wherever the vehicle is when asked
(:meth:`SafetyController.request_replan`, e.g. when it takes over from the learned controller),
when the goal changes, and when the position tracking error grows past a bound. A plan whose
SCP did not converge, or that comes too close to rock, is never flown: the controller then
holds a hover (where the vehicle is, or, moving, where it comes to rest braking straight ahead:
:func:`braking_reference`; where that is within ``hover_margin_m`` beyond the vehicle radius of
rock, moved on up the distance field's gradient until it is not: :func:`backoff_reference`),
says so in :attr:`SafetyController.status`, and plans
again from where it is after ``hover_retry_interval_s``, doubling the wait after each failed
retry up to ``hover_retry_max_interval_s`` (a plan from a fast state that failed usually
converges once the vehicle has slowed into the hover; one that fails from rest fails alike
every time, and the back-off keeps it from costing a solve every few seconds).

A vehicle tilted past ``engage_tilt_rad`` (a handover from a tumble) is first righted on its
rotation matrix (:mod:`~underground_ros.core.control.righting`; the tracker's Euler-angle model
is singular at 90 degrees of pitch), then the tracker re-plans from the righted state.

Tracking (paper, III-D): every control step, AL-iLQR minimises the augmented Lagrangian of the
tracking cost over a receding window of the reference, warm-started from the previous
solution shifted by one step, and applies ``u = u_nom + K (s - s_nom) + d`` clipped to the
bounds. Engineering choice: the control term penalises the deviation from the plan's controls,
``(u - u_plan)^T R (u - u_plan)``, rather than ``u^T R u``: with ``u^T R u`` the optimum sits
below hover thrust and the vehicle sags (measured: a steady 0.14 m).

Plans come from a :class:`PlanSource` given to the constructor: a local
:class:`~underground_ros.core.planning.planner.SafetyPlanner` in-process, or, in the node graph,
a client of the planner node that answers "pending" (``None``) until the node's plan is in. A
pending plan is an explicit state of the controller (:attr:`SafetyController.pending_plan`):
:meth:`SafetyController.command` returns ``None`` for the step, and the same step asked again
once the plan has arrived flies exactly what the in-process controller flies (lock-step).

When the vehicle does not wait for the plan (``fly_while_planning``: the graph in realtime,
where the simulator steps on the wall clock while the planner works), every step gets a
command: while a plan is pending the controller goes on tracking what it tracked (the previous
plan, or a hover where the flight began) while the vehicle is within ``replan_error_m`` of it,
else it hovers where the vehicle is; a plan that arrives is joined at its state nearest the
vehicle, since the vehicle has moved on from the state the plan was asked from.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from underground_ros.core.control.braking import backoff_reference, braking_reference
from underground_ros.core.control.ilqr import AlIlqr, DiscreteDynamics, IlqrResult, shift_sequence
from underground_ros.core.control.righting import AttitudeRighting, RightingParams, tilt_angle
from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams, TrackerParams, check_numbers
from underground_ros.core.planning.planner import SafetyPlan, plan_rejection
from underground_ros.core.vehicle import dynamics

__all__ = ["PlanSource", "SafetyController", "SafetySettings"]

LOG = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class SafetySettings:
    """When to re-plan (not in the paper; ``config/tracker.yaml``, section ``replanning``)."""

    replan_error_m: float = 1.0
    """Re-plan when the position is this far from the reference [m]."""
    min_replan_interval_s: float = 1.0
    """At most one tracking-error re-plan per this interval [s]."""
    hover_retry_interval_s: float = 2.0
    """While holding a hover after a failed plan, plan again from the current state after this long [s]."""
    hover_retry_max_interval_s: float = 16.0
    """The wait doubles after each failed retry up to this [s]."""
    brake_deceleration: float = 4.0
    """A hover taken up at speed is reached by braking straight along the velocity at this
    deceleration [m/s^2] (about 22 degrees of tilt), not by tracking the point where it began;
    where that line comes within the vehicle radius of rock (with the map known), at 1.5, 2 or
    3 times it (the first whose line is clear; the last if none is)."""
    hover_margin_m: float = 0.2
    """The hover held after a refused plan stands at least this far beyond the vehicle radius from
    rock [m] (with the map known): where it would come to rest nearer, it moves on up the distance
    field's gradient (:func:`backoff_reference`). From a hover 0.06 m beyond the radius every plan
    came within the radius of rock (Pillars task 1), so the vehicle hovered there until its time ran out."""
    hover_backoff_max_m: float = 1.0
    """At most this far [m] (0: the hover stays where the vehicle comes to rest)."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("replan_error_m", "hover_retry_interval_s", "hover_retry_max_interval_s",
                                      "brake_deceleration"),
                      non_negative=("min_replan_interval_s", "hover_margin_m", "hover_backoff_max_m"))


class PlanSource(Protocol):
    """Where the safety controller's plans come from."""

    def plan(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> SafetyPlan | None:
        """The plan from ``state`` (12,) to hover at ``goal`` (3,) [m; core NED], or ``None``
        while it is being made elsewhere (ask again once it is in).

        Raises:
            InputError: no plan can be made (start or goal invalid, no path).
        """


BRAKE_FACTORS = (1.0, 1.5, 2.0, 3.0)
"""Multiples of ``brake_deceleration`` tried, in order, for a braking line clear of rock."""


class SafetyController:
    """Plans and tracks; implements the episode runner's controller interface.

    Args:
        quadrotor: vehicle parameters.
        tracker: AL-iLQR hyperparameters (``config/tracker.yaml``, section ``tracker``).
        settings: re-planning rules (section ``replanning``).
        planner: where plans come from.
        fly_while_planning: command every step while a plan is pending (see the module
            docstring); ``False``: a step whose plan is pending gets ``None``.
        field: the map, for a braking line clear of rock (``brake_deceleration``); None: the
            configured deceleration always.
        righting: when and how a tumbling vehicle is righted before the tracker takes it on
            (:mod:`~underground_ros.core.control.righting`; section ``righting``); None: the defaults.
    """

    mode = "safety"

    def __init__(self, quadrotor: QuadrotorParams, tracker: TrackerParams, settings: SafetySettings,
                 planner: PlanSource, fly_while_planning: bool = False, field: SignedDistanceField | None = None,
                 righting: RightingParams | None = None):
        self.fly_while_planning = fly_while_planning
        self._righting = AttitudeRighting(quadrotor, righting if righting is not None else RightingParams())
        self.righting = False
        """Whether the righting law flies the vehicle now (tilted past ``engage_tilt_rad``, not yet
        handed back)."""
        self.field = field
        self.quadrotor = quadrotor
        self.tracker_params = tracker
        self.settings = settings
        self.planner = planner
        model_dynamics = DiscreteDynamics(
            step=lambda s, u: dynamics.step(s, u, quadrotor),
            jacobians_batch=lambda s, u: dynamics.step_jacobians_batch(s, u, quadrotor),
            closed_loop=lambda s0, states, controls, gains, feedforward, alpha: dynamics.closed_loop_rollout(
                s0, states, controls, gains, feedforward, alpha, quadrotor),
        )
        self._ilqr = AlIlqr.from_params(model_dynamics, tracker, np.full(4, quadrotor.u_min),
                                        np.full(4, quadrotor.u_max))
        self._hover = dynamics.hover_control(quadrotor)
        self._replan_interval_steps = int(round(settings.min_replan_interval_s / quadrotor.dt))
        self._first_retry_steps = max(1, int(round(settings.hover_retry_interval_s / quadrotor.dt)))
        self._max_retry_steps = max(self._first_retry_steps,
                                    int(round(settings.hover_retry_max_interval_s / quadrotor.dt)))
        self._failed_plans = 0  # in a row; sets the back-off of the next retry
        self.goal = np.zeros(3)
        self.plan: SafetyPlan | None = None
        self.plans: list[SafetyPlan] = []
        self.status = "idle"
        self._reference_states = np.zeros((1, 12))
        self._reference_controls = np.zeros((0, 4))
        self._plan_step = 0
        self._step = 0
        self._last_replan_step = -10**9
        self._replan_requested = False
        self._previous: IlqrResult | None = None
        self.pending_plan: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
        """(state (12,), goal (3,)) of the plan asked of the planner and not yet in; ``None`` when
        no plan is pending. While one is, :meth:`command` returns ``None`` (unless
        ``fly_while_planning``)."""
        self._asked_step = 0
        """Control step at which the pending plan was asked for."""

    def compile(self) -> None:
        """Load the tracker's compiled kernels now (one solve about a hover; nothing of this object changes).

        numba loads or compiles each kernel on first use: without this, the first step of the
        first flight took over 0.1 s, long enough for the supervisor to call the answer stale in
        realtime.
        """
        hover_state = dynamics.hover_state(np.zeros(3))
        horizon = self.tracker_params.horizon_steps
        self._ilqr.solve(hover_state, np.tile(hover_state, (horizon + 1, 1)), np.tile(self._hover, (horizon, 1)),
                         u_ref=np.tile(self._hover, (horizon, 1)))

    # -- planning ---------------------------------------------------------------------------

    def reset(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> None:
        """Plan a new flight from ``state`` (12,) to ``goal`` (3,) [m; core NED] (or ask for the plan).

        Raises:
            InputError: start or goal invalid, or no path (nothing is flown).
        """
        self.goal = np.asarray(goal, dtype=np.float64).copy()
        self.pending_plan = None
        self.plans = []
        self._step = 0
        self.status = "idle"
        self.righting = False
        self._failed_plans = 0
        self._replan(dynamics.canonical_attitude(state), raise_errors=True)

    def request_replan(self) -> None:
        """Re-plan from the current state at the next control step (e.g. on takeover)."""
        self._replan_requested = True

    def set_goal(self, goal: NDArray[np.float64], state: NDArray[np.float64]) -> None:
        """Change the goal mid-flight and re-plan from ``state``."""
        self.goal = np.asarray(goal, dtype=np.float64).copy()
        self._failed_plans = 0  # a new goal starts the back-off afresh
        self._replan(np.asarray(state, dtype=np.float64), raise_errors=False)

    def _track_hover_at(self, state: NDArray[np.float64], clear_of_rock: bool = False) -> None:
        """Make a hover at ``state``'s heading the reference: where the vehicle is, or, moving,
        where it stops braking straight ahead (:func:`braking_reference`); ``clear_of_rock`` (the
        hover after a refused plan): then on to ``hover_margin_m`` beyond the radius from rock."""
        states = self._braking_line(state)
        if clear_of_rock and self.field is not None and self.settings.hover_backoff_max_m > 0:
            backoff = backoff_reference(states[-1], self.field, self.quadrotor.radius + self.settings.hover_margin_m,
                                        self.settings.hover_backoff_max_m, self.quadrotor.dt)
            states = np.concatenate([states, backoff[1:]])
        self._reference_states = states
        self._reference_controls = np.zeros((0, 4))  # hover commands throughout (the window pads with them)
        self._plan_step = self._step
        self._previous = None

    def _braking_line(self, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """:func:`braking_reference` at the gentlest of :data:`BRAKE_FACTORS` whose line stays clear of rock."""
        for factor in BRAKE_FACTORS:
            states = braking_reference(state, factor * self.settings.brake_deceleration, self.quadrotor.dt)
            if self.field is None or len(states) == 1 or float(self.field.query(states[:, :3]).min()) > self.quadrotor.radius:
                break
        return states

    def _hold_here(self, state: NDArray[np.float64], reason: str) -> None:
        self._track_hover_at(state, clear_of_rock=True)
        self._failed_plans += 1
        # One warning per reason: a retry that fails the same way again is not news.
        level = logging.DEBUG if self.status == f"hover: {reason}" else logging.WARNING
        self.status = f"hover: {reason}"
        LOG.log(level, "safety controller hovers: %s", reason)

    def _replan(self, state: NDArray[np.float64], raise_errors: bool) -> None:
        """Plan from ``state`` and fly the plan if it is usable, else hold a hover here."""
        self._replan_requested = False
        self._last_replan_step = self._step
        try:
            plan = self.planner.plan(state, self.goal)
        except InputError as error:
            self.pending_plan = None
            if raise_errors:
                raise
            self._hold_here(state, str(error))
            return
        if plan is None:
            if self.pending_plan is None:
                self._asked_step = self._step
                if self.fly_while_planning and self.status == "idle":  # a new flight: hover where it starts
                    self._track_hover_at(state)
            self.pending_plan = (state.copy(), self.goal.copy())
            self.status = "plan pending"
            return
        self.pending_plan = None
        self.plan = plan
        self.plans.append(plan)
        rejection = plan_rejection(plan, self.quadrotor.radius)
        if rejection:
            self._hold_here(state, rejection)
            return
        self._reference_states = plan.states
        self._reference_controls = plan.controls
        self._plan_step = self._step
        self._previous = None
        self.status = "tracking"
        self._failed_plans = 0

    def _retry_interval_steps(self) -> int:
        """Steps to wait in the hover before the next plan: doubles with each failure in a row."""
        doublings = min(max(self._failed_plans - 1, 0), 16)
        return min(self._first_retry_steps << doublings, self._max_retry_steps)

    # -- tracking ---------------------------------------------------------------------------

    def _window(self, offset: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Reference states (H+1, 12) and controls (H, 4) from plan step ``offset`` on."""
        horizon = self.tracker_params.horizon_steps
        last = len(self._reference_states) - 1
        state_index = np.minimum(np.arange(offset, offset + horizon + 1), last)
        states = self._reference_states[state_index]
        control_index = np.arange(offset, offset + horizon)
        controls = np.tile(self._hover, (horizon, 1))
        inside = control_index < len(self._reference_controls)
        controls[inside] = self._reference_controls[control_index[inside]]
        return states, controls

    def _fly_on_while_pending(self, state: NDArray[np.float64]) -> None:
        """While a plan is pending (``fly_while_planning``): keep the current reference while the
        vehicle is within ``replan_error_m`` of it, else hover where the vehicle is (a handover from
        the learned controller finds the old plan's reference wherever it was left)."""
        if self._tracking_error(state) > self.settings.replan_error_m:
            self._track_hover_at(state)

    def _tracking_error(self, state: NDArray[np.float64]) -> float:
        """Distance [m] from ``state``'s position to this step's reference state (the last one past the end)."""
        index = min(self._step - self._plan_step, len(self._reference_states) - 1)
        return float(np.linalg.norm(state[:3] - self._reference_states[index, :3]))

    def _nearest_plan_index(self, state: NDArray[np.float64], elapsed_steps: int) -> int:
        """Index of the reference state nearest ``state``'s position, among those the vehicle can
        have reached ``elapsed_steps`` after the plan's start (so a plan that passes the same
        place twice is joined at its first pass)."""
        last = min(len(self._reference_states), elapsed_steps + self.tracker_params.horizon_steps + 1)
        distances = np.linalg.norm(self._reference_states[:last, :3] - state[:3], axis=1)
        return int(np.argmin(distances))

    def _rights_now(self, state: NDArray[np.float64]) -> bool:
        """Whether the righting law flies this step: it engages above ``engage_tilt_rad`` of tilt
        and hands back within ``release_tilt_rad`` of its thrust axis, the roll and pitch rates
        under ``release_rate``; the tracker then re-plans from the righted state. No plan is asked
        for while it flies, so the graph's tracker and the in-process controller fly it alike."""
        params = self._righting.params
        tilt = tilt_angle(state)
        if not self.righting:
            if params.engage_tilt_rad <= 0.0 or tilt <= params.engage_tilt_rad:
                return False
            self.righting = True
            LOG.warning("safety controller rights the vehicle from %.0f degrees of tilt", np.degrees(tilt))
            return True
        if (self._righting.axis_error(state) < params.release_tilt_rad
                and float(np.abs(state[9:11]).max()) < params.release_rate):
            self.righting = False
            self._replan_requested = True
            self._previous = None
            LOG.info("safety controller righted the vehicle; re-planning")
            return False
        return True

    def command(self, time_s: float, state: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """Rotor commands (4,) in [u_min, u_max] for the step starting in ``state``; ``None``
        while the plan this step needs is pending (ask again for the same step when it is in)."""
        # A looped vehicle's angles (roll and pitch near -pi when upright) would be errors of pi
        # to the plan and the tracker.
        state = dynamics.canonical_attitude(state)
        if self._rights_now(state):
            self._step += 1
            return self._righting.command(state)
        settled = False  # this step's plan question is answered: no re-plan trigger applies
        if self.pending_plan is not None:  # the plan this step asked for: in by now?
            asked_from, requested = self.pending_plan[0], self._replan_requested
            elapsed_steps = self._step - self._asked_step
            self._replan(asked_from, raise_errors=False)
            if self.pending_plan is not None:
                if not self.fly_while_planning:
                    return None
                # Fly on while it is made; a re-plan asked for meanwhile is the pending one.
                self._fly_on_while_pending(state)
                self._replan_requested = False
                settled = True
            elif self.fly_while_planning:
                # The vehicle moved on while the plan was made: join the plan where it is nearest.
                self._plan_step -= self._nearest_plan_index(state, elapsed_steps)
                self._replan_requested = False
                settled = True
            else:
                # A re-plan asked for while waiting, or a later step than the one that asked (the
                # supervisor moved on meanwhile), plans again from here rather than fly a stale start.
                self._replan_requested = requested or not np.array_equal(asked_from, state)
        offset = self._step - self._plan_step
        error = self._tracking_error(state)
        since_replan = self._step - self._last_replan_step
        tracking = self.status == "tracking"
        if not settled and (
            self._replan_requested
            or (tracking and error > self.settings.replan_error_m and since_replan >= self._replan_interval_steps)
            or (not tracking and since_replan >= self._retry_interval_steps())
        ):
            self._replan(state, raise_errors=False)
            if self.pending_plan is None:
                offset = 0
            elif not self.fly_while_planning:
                return None
            else:
                self._fly_on_while_pending(state)
                offset = self._step - self._plan_step
        s_ref, u_ref = self._window(offset)
        turns = dynamics.yaw_turns(state[3], s_ref[0, 3])
        if turns:  # the reference's heading, whole turns away (a yaw read from odometry is wrapped)
            state = state.copy()
            state[3] -= turns
        if self._previous is not None:
            u_init = shift_sequence(self._previous.controls, 1)
        else:
            u_init = u_ref
        result = self._ilqr.solve(state, s_ref, u_init, u_ref=u_ref)
        self._previous = result
        self._step += 1
        return np.clip(result.policy(0, state), self.quadrotor.u_min, self.quadrotor.u_max)
