"""The learned controllers as the runner and the benchmark fly them: FlowMPPI, and the combined controller.

The combined controller (paper, Intro and V-C) flies FlowMPPI while the OOD monitor's score of
the local map, the vehicle's state and the goal stays in distribution and hands over to the safety controller when the score
passes the threshold, with the hysteresis and dwell of :class:`Supervisor`. At a handover the
safety controller plans from where the vehicle is (it never plans before it is first needed,
so an in-distribution flight costs no planning time). The node graph makes the same decision
in the supervisor node with the same :class:`Supervisor`.

Two variants go beyond the paper (measured as extra rows of the benchmark table):

* ``combined-calibrated``: the threshold is the score that held-out in-distribution contexts
  exceed at a stated false-alarm rate (``CombinedSettings.false_alarm_rate``; with the
  monitor's quantile normalisation that is Phi^-1(1 - rate), 2.33 for 1%) instead of the
  fixed 3.12 (a rate of 0.09%).
* ``combined-checked``: additionally, before a learned command is applied, FlowMPPI's optimal
  sequence is rolled out for ``check_steps`` steps with the true model; if that rollout comes
  within ``check_margin_m`` of the vehicle radius of rock, the safety controller takes over for
  this step (and the supervisor's dwell keeps it there a while).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from underground_ros.core.control.costs import CostParams
from underground_ros.core.control.flow_mppi import FlowMppiController, FlowMppiParams
from underground_ros.core.control.supervisor import Mode, Supervisor, SupervisorParams
from underground_ros.core.errors import InputError
from underground_ros.core.learning.models import ModelError, OodNormalization, default_model_dir, load_models
from underground_ros.core.learning.ood import OodMonitor
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams, check_numbers, load_params
from underground_ros.core.paths import CONFIG_DIR

__all__ = ["CombinedSettings", "CombinedController", "build_learned_controller", "LEARNED_CONTROLLERS"]

LEARNED_CONTROLLERS = ("flowmppi", "combined", "combined-calibrated", "combined-checked")



@dataclasses.dataclass(frozen=True)
class CombinedSettings:
    """The variants' extra settings (not in the paper; ``config/supervisor.yaml``, section ``combined``).

    The file holds the plain combined controller's; the variants set ``false_alarm_rate`` and
    ``predictive_check`` by name (:func:`build_learned_controller`).
    """

    false_alarm_rate: float = 0.0
    """Calibrate the threshold to this held-out in-distribution false-alarm rate (0: the fixed threshold)."""
    predictive_check: bool = False
    """Reject learned commands whose short rollout enters the obstacle margin."""
    check_steps: int = 20
    """Steps of the predictive check's rollout (0.5 s)."""
    check_margin_m: float = 0.1
    """Clearance beyond the vehicle radius the rollout must keep [m]."""
    variant_false_alarm_rate: float = 0.01
    """The held-out false-alarm rate the two variants calibrate their threshold to."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("check_steps",), non_negative=("check_margin_m",))
        for name in ("false_alarm_rate", "variant_false_alarm_rate"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise InputError(f"CombinedSettings.{name} must lie in [0, 1), got {getattr(self, name)}")


class CombinedController:
    """FlowMPPI in distribution, the safety controller out of it.

    Args:
        learned: the FlowMPPI controller.
        safety: the safety controller (planned lazily at the first handover).
        monitor: the OOD monitor of the same model.
        supervisor: the switching rule (its policy must be ``combined``).
        settings: the variants' extras.
    """

    def __init__(self, learned: FlowMppiController, safety, monitor: OodMonitor, supervisor: Supervisor,
                 settings: CombinedSettings = CombinedSettings()):
        self.learned = learned
        self.safety = safety
        self.monitor = monitor
        self.supervisor = supervisor
        self.settings = settings
        self.quadrotor = learned.quadrotor
        self._shared_encoder = monitor.models.vae is learned.models.vae and monitor.sdf.field is learned.sdf.field
        self._goal = np.zeros(3)
        self._safety_ready = False
        self._safety_failed = False
        self._last_mode = Mode.LEARNED
        self.last_score = float("nan")
        """OOD score of the last step."""
        self.scores: list[float] = []
        """OOD score of every step of the flight."""

    @property
    def mode(self) -> str:
        """``learned``, ``safety`` or ``hover``: who flew the last step."""
        return self._last_mode

    @property
    def switches(self) -> int:
        return self.supervisor.switches

    def reset(self, state: NDArray[np.float64], goal: NDArray[np.float64]) -> None:
        """New flight to ``goal`` (3,) [m; core NED]."""
        self._goal = np.asarray(goal, dtype=np.float64).copy()
        self.learned.reset(state, goal)
        self.supervisor.reset()
        self._safety_ready = False
        self._safety_failed = False
        self._last_mode = Mode.LEARNED
        self.scores = []

    def _prepare_safety(self, state: NDArray[np.float64], handover: bool) -> bool:
        """Plan from ``state`` on the first takeover, re-plan on later handovers; False if planning failed."""
        if self._safety_failed:
            return False
        try:
            if not self._safety_ready:
                self.safety.reset(state, self._goal)
                self._safety_ready = True
            elif handover:
                self.safety.request_replan()
        except InputError:
            self._safety_failed = True  # e.g. no path from here: the learned controller keeps flying
            return False
        return True

    def _rollout_is_clear(self, state: NDArray[np.float64]) -> bool:
        steps = min(self.settings.check_steps, len(self.learned.last_sequence))
        sequence = self.learned.last_sequence[None, :steps]
        _, clearance = self.learned.rollout_cost.costs_and_clearances(state, sequence, self._goal)
        return bool(clearance[0] > self.settings.check_margin_m)

    def command(self, time_s: float, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """Rotor commands (4,) for the step starting at ``time_s`` [s] in ``state`` (12,)."""
        previous = self._last_mode
        # One VAE encoding per step serves the monitor and FlowMPPI (the same patch, the same VAE).
        latent = self.learned.encode(state[0:3]) if self._shared_encoder else None
        self.last_score = (self.monitor.score(state, self._goal) if latent is None
                           else self.monitor.score_of_latent(latent, state, self._goal))
        self.scores.append(self.last_score)
        decision = self.supervisor.update(time_s, self.last_score, learned_ok=True, safety_ok=not self._safety_failed)
        if decision.mode == Mode.LEARNED:
            if previous != Mode.LEARNED:
                self.learned.reset(state, self._goal)  # its warm start went stale while safety flew
            command = self.learned.command(time_s, state, latent=latent)
            if not self.settings.predictive_check or self._rollout_is_clear(state):
                self._last_mode = Mode.LEARNED
                return command
            decision = self.supervisor.update(time_s, float("inf"), learned_ok=False, safety_ok=not self._safety_failed)
        if decision.mode == Mode.SAFETY and self._prepare_safety(state, decision.handover):
            self._last_mode = Mode.SAFETY
            return self.safety.command(time_s, state)
        # No safety controller to hand over to (planning failed): the learned one keeps flying.
        if previous != Mode.LEARNED and self._last_mode != Mode.LEARNED:
            self.learned.reset(state, self._goal)
        self._last_mode = Mode.LEARNED
        return self.learned.command(time_s, state)


def _flow_controller(sdf: SignedDistanceField, quadrotor: QuadrotorParams, models, seed: int) -> FlowMppiController:
    params = load_params(FlowMppiParams, "flow_mppi", CONFIG_DIR / "flow_mppi.yaml")
    cost = load_params(CostParams, "cost", CONFIG_DIR / "mppi.yaml")
    return FlowMppiController(sdf, quadrotor, params, cost, models, torch.Generator().manual_seed(seed))


def build_learned_controller(
    name: str,
    sdf: SignedDistanceField,
    quadrotor: QuadrotorParams,
    *,
    world_name: str | None = None,
    model_dir: Path | None = None,
    seed: int = 0,
):
    """FlowMPPI or a combined controller (one of :data:`LEARNED_CONTROLLERS`) with config/ defaults.

    Raises:
        InputError: unknown name; :class:`ModelError`: no usable model.
    """
    if name not in LEARNED_CONTROLLERS:
        raise InputError(f"unknown learned controller '{name}'")
    if model_dir is None:
        if world_name is None:
            raise ModelError("no model directory given and no world name to choose the shipped one")
        model_dir = default_model_dir(world_name)
    models = load_models(model_dir, quadrotor)
    learned = _flow_controller(sdf, quadrotor, models, seed)
    if name == "flowmppi":
        return learned
    from underground_ros.core.control.factory import build_safety_controller

    settings = load_params(CombinedSettings, "combined", CONFIG_DIR / "supervisor.yaml")
    if name != "combined":  # the variants: a calibrated threshold, then also the predictive check
        settings = dataclasses.replace(settings, false_alarm_rate=settings.variant_false_alarm_rate,
                                       predictive_check=name == "combined-checked")
    supervisor_params = load_params(SupervisorParams, "supervisor", CONFIG_DIR / "supervisor.yaml")
    threshold = None
    if settings.false_alarm_rate > 0:
        threshold = OodNormalization.threshold_for(settings.false_alarm_rate)
        supervisor_params = dataclasses.replace(supervisor_params, threshold=threshold)
    monitor = OodMonitor(models, learned.sdf, threshold=supervisor_params.threshold)
    safety = build_safety_controller(sdf, quadrotor)
    return CombinedController(learned, safety, monitor, Supervisor(supervisor_params, "combined"), settings)


