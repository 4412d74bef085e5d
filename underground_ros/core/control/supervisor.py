"""Which controller flies: the switching decision as a pure state machine (no ROS, no clocks).

The paper (Intro, V-C) flies the learned controller while the vehicle is in distribution and
the safety controller once the OOD score passes a threshold (Table II: 3.12, normalised, log
space). Choices the paper does not make, made here:

* Hysteresis: after a switch to safety the learned controller resumes only once the score is
  below ``threshold - hysteresis``, so a score hovering around the threshold does not chatter.
* Dwell: the safety controller keeps the vehicle at least ``min_safety_s`` after it takes over,
  whatever the reason (score or a dropped learned controller).
* A score that is missing (``None``) or not finite counts as out of distribution.
* Availability: a controller whose commands are stale or not finite (the caller says so with
  ``learned_ok`` / ``safety_ok``) is never chosen; the other one flies instead, and with
  neither the vehicle hovers (:attr:`Mode.HOVER`).
* Handover: :attr:`Decision.handover` is True on the step the safety controller takes over
  from a vehicle the learned controller flew last (directly, or through a hover), because the
  safety plan no longer starts where the vehicle is: the caller asks for a re-plan.

Policies: ``combined`` applies the score rule; ``flowmppi`` and ``mppi`` fly the learned
controller whenever it is available; ``safety`` flies only the safety controller.
"""

from __future__ import annotations

import dataclasses
import math

from underground_ros.core.errors import InputError

__all__ = ["SupervisorParams", "Mode", "POLICIES", "Decision", "Supervisor", "learned_mode_name"]

POLICIES = ("combined", "flowmppi", "mppi", "safety")
"""Supervisor policies; ``flowmppi`` and ``mppi`` differ only in which controller is 'learned'."""


@dataclasses.dataclass(frozen=True)
class SupervisorParams:
    """Switching rule (threshold from Table II; the rest is not in the paper)."""

    threshold: float = 3.12
    """OOD score above which the safety controller takes over (normalised, log space)."""
    hysteresis: float = 0.5
    """The learned controller resumes only below threshold - hysteresis."""
    min_safety_s: float = 1.0
    """Stay in safety at least this long after a handover [s]."""
    stale_after_s: float = 0.1
    """A command older than this is stale [s] (used by the node)."""

    def __post_init__(self) -> None:
        if not math.isfinite(self.threshold):
            raise InputError(f"supervisor threshold must be finite, got {self.threshold}")
        for name in ("hysteresis", "min_safety_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise InputError(f"supervisor parameter {name} must be finite and non-negative, got {value}")
        if not (math.isfinite(self.stale_after_s) and self.stale_after_s > 0.0):
            raise InputError(f"supervisor parameter stale_after_s must be positive, got {self.stale_after_s}")


class Mode:
    """Supervisor modes (the values of /supervisor/mode)."""

    LEARNED = "learned"
    SAFETY = "safety"
    HOVER = "hover"


@dataclasses.dataclass(frozen=True)
class Decision:
    """One step's decision.

    Attributes:
        mode: a :class:`Mode` value: whose command to forward.
        handover: True on the step the safety controller takes over from the learned one.
    """

    mode: str
    handover: bool


class Supervisor:
    """The switching state machine.

    Args:
        params: threshold, hysteresis and dwell.
        policy: one of :data:`POLICIES`.

    Raises:
        InputError: unknown policy.
    """

    def __init__(self, params: SupervisorParams, policy: str = "combined"):
        from underground_ros.core.control.plugins import controller_plugins

        if policy not in POLICIES and policy not in controller_plugins():
            choices = (*POLICIES, *controller_plugins())
            raise InputError(f"unknown supervisor policy '{policy}': use one of {', '.join(choices)}")
        self.params = params
        self.policy = policy
        self.reset()

    def reset(self) -> None:
        """Forget the history (a new flight)."""
        self.switches = 0
        """Number of mode changes since :meth:`reset` (the first decision is not a change)."""
        self._mode = Mode.HOVER
        self._started = False
        self._score_says_learned = True
        self._ood_since = -math.inf
        self._safety_since = -math.inf
        self._last_flown = Mode.HOVER  # last non-hover mode

    @property
    def mode(self) -> str:
        """The current :class:`Mode` (hover before the first update)."""
        return self._mode

    def _score_rule(self, time_s: float, score: float | None) -> bool:
        """The combined policy's verdict with hysteresis: may the learned controller fly?"""
        out = score is None or not math.isfinite(score) or score > self.params.threshold
        if self._score_says_learned or not self._started:
            self._score_says_learned = not out
            if out:
                self._ood_since = time_s
        else:
            calm = not out and score < self.params.threshold - self.params.hysteresis
            if calm and time_s - self._ood_since >= self.params.min_safety_s:
                self._score_says_learned = True
        return self._score_says_learned

    def _choose(self, time_s: float, score: float | None, learned_ok: bool, safety_ok: bool) -> str:
        if self.policy == "safety":
            return Mode.SAFETY if safety_ok else Mode.HOVER
        if self.policy != "combined":  # flowmppi, mppi or a plugin: it flies, safety only catches it
            if learned_ok:
                return Mode.LEARNED
            return Mode.SAFETY if safety_ok else Mode.HOVER
        prefer_learned = self._score_rule(time_s, score)
        if self._mode == Mode.SAFETY and safety_ok and time_s - self._safety_since < self.params.min_safety_s:
            prefer_learned = False  # dwell: safety keeps the vehicle a while after it takes over
        if prefer_learned and learned_ok:
            return Mode.LEARNED
        if safety_ok:
            return Mode.SAFETY
        return Mode.LEARNED if learned_ok else Mode.HOVER

    def update(self, time_s: float, score: float | None, learned_ok: bool, safety_ok: bool) -> Decision:
        """Decide the step that starts at ``time_s`` [s].

        Args:
            time_s: time of the step [s] (sim time; only differences matter).
            score: OOD score of the current local map (None or non-finite: out of distribution).
            learned_ok: the learned controller's command is fresh and finite.
            safety_ok: the safety controller's command is fresh and finite.
        """
        new_mode = self._choose(time_s, score, bool(learned_ok), bool(safety_ok))
        handover = False
        if self._started and new_mode != self._mode:
            self.switches += 1
            if new_mode == Mode.SAFETY:
                self._safety_since = time_s
                handover = self._last_flown == Mode.LEARNED
        elif not self._started and new_mode == Mode.SAFETY:
            self._safety_since = -math.inf  # safety from the start is no handover: no dwell
        self._started = True
        self._mode = new_mode
        if new_mode != Mode.HOVER:
            self._last_flown = new_mode
        return Decision(mode=new_mode, handover=handover)


def learned_mode_name(policy: str) -> str:
    """What the ``learned`` mode of ``policy`` is called in a flight's mode fractions: the
    controller's own name (``mppi``, ``flowmppi``, a plugin's), or ``learned`` for the combined
    controller, as the in-process controllers report it."""
    return "learned" if policy in ("", "combined", "safety") else policy
