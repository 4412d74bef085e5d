"""One way to build each controller by name, with its parameters from ``config/``.

Used by ``fly.py``, the benchmark and the nodes' tests, so that every entry point flies the
same controller for the same name and seed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from underground_ros.core.control.plugins import CONTROLLERS
from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.params import QuadrotorParams, ScpParams, TrackerParams, load_params
from underground_ros.core.paths import CONFIG_DIR

__all__ = ["CONTROLLERS", "controller_names", "build_controller", "build_safety_controller", "set_proposal_fraction",
           "set_samples", "set_sampling_dtype"]



def controller_names() -> tuple[str, ...]:
    """Every controller name: the built-in :data:`CONTROLLERS`, then the installed plugins'
    (:mod:`underground_ros.core.control.plugins`)."""
    from underground_ros.core.control.plugins import controller_plugins

    return (*CONTROLLERS, *controller_plugins())


def build_safety_controller(sdf: SignedDistanceField, quadrotor: QuadrotorParams):
    """The safety controller (A*, corridor, SCP, AL-iLQR) with ``config/planner.yaml`` and ``tracker.yaml``,
    planning in-process."""
    from underground_ros.core.control.righting import RightingParams
    from underground_ros.core.control.safety import SafetyController, SafetySettings
    from underground_ros.core.planning.planner import SafetyPlanner

    scp = load_params(ScpParams, "scp", CONFIG_DIR / "planner.yaml")
    tracker = load_params(TrackerParams, "tracker")
    replanning = load_params(SafetySettings, "replanning", CONFIG_DIR / "tracker.yaml")
    righting = load_params(RightingParams, "righting", CONFIG_DIR / "tracker.yaml")
    return SafetyController(quadrotor, tracker, replanning, SafetyPlanner(sdf, quadrotor, scp), field=sdf,
                            righting=righting)


def build_controller(
    name: str,
    sdf: SignedDistanceField,
    quadrotor: QuadrotorParams,
    *,
    world_name: str | None = None,
    model_dir: Path | None = None,
    seed: int = 0,
):
    """The controller called ``name`` for the map ``sdf`` with default parameters from config/.

    Args:
        name: one of :func:`controller_names` (a plugin's is built by its ``build``).
        sdf: the world's distance field.
        quadrotor: the vehicle's parameters.
        world_name: the world's name; picks the default shipped model for the learned
            controllers (block for block and pillars, tunnels for tunnels and chamber).
        model_dir: a trained model directory; overrides the default.
        seed: seed of the controller's sampling generator (MPPI, FlowMPPI, combined).

    Raises:
        InputError: unknown name, or the learned model is missing, corrupt or mismatched.
    """
    if name == "safety":
        return build_safety_controller(sdf, quadrotor)
    if name == "mppi":
        from underground_ros.core.control.costs import CostParams
        from underground_ros.core.control.mppi import MppiController, MppiParams

        mppi = load_params(MppiParams, "mppi", CONFIG_DIR / "mppi.yaml")
        cost = load_params(CostParams, "cost", CONFIG_DIR / "mppi.yaml")
        return MppiController(sdf, quadrotor, mppi, cost, torch.Generator().manual_seed(seed))
    if name in CONTROLLERS[2:]:
        from underground_ros.core.control.learned import build_learned_controller

        return build_learned_controller(name, sdf, quadrotor, world_name=world_name, model_dir=model_dir, seed=seed)
    from underground_ros.core.control.plugins import controller_plugins

    plugin = controller_plugins().get(name)
    if plugin is None:
        raise InputError(f"unknown controller '{name}': use one of {', '.join(controller_names())}")
    return plugin.build(sdf, quadrotor, seed)


def _replace_sampler_param(controller, name: str, value, applies_to: str) -> None:
    """Set field ``name`` of the sampling controller's parameters (a combined controller's
    FlowMPPI for a combined one) to ``value``.

    Raises:
        InputError: a controller whose parameters have no such field (``applies_to`` says which do).
    """
    sampler = getattr(controller, "learned", controller)  # the combined controller's FlowMPPI
    if not hasattr(sampler, "params") or not hasattr(sampler.params, name):
        raise InputError(f"{applies_to}, not {type(controller).__name__}")
    sampler.params = dataclasses.replace(sampler.params, **{name: value})


def set_samples(controller, samples: int) -> None:
    """Give a sampling controller (MPPI, FlowMPPI, or a combined controller's FlowMPPI) ``samples``
    sequences per step (K) in place of its configured number.

    Raises:
        InputError: ``samples`` below 1, or a controller that does not sample.
    """
    if samples < 1:
        raise InputError(f"K must be at least 1, got {samples}")
    _replace_sampler_param(controller, "samples", samples,
                           "a sample count applies to mppi, flowmppi and the combined controllers")


def set_proposal_fraction(controller, fraction: float) -> None:
    """Give FlowMPPI (or a combined controller's FlowMPPI) ``fraction`` of its samples from the flow
    in place of its configured share (0: every sample about the warm start).

    Raises:
        InputError: ``fraction`` outside [0, 1], or a controller without a flow proposal.
    """
    if not 0.0 <= fraction <= 1.0:
        raise InputError(f"the flow's share of the samples must be in [0, 1], got {fraction}")
    _replace_sampler_param(controller, "proposal_fraction", fraction,
                           "a flow share applies to flowmppi and the combined controllers")


def set_sampling_dtype(controller, name: str) -> None:
    """Give FlowMPPI (or a combined controller's FlowMPPI) the flow precision ``name`` (``auto``,
    ``float32`` or ``bfloat16``: ``FlowMppiParams.sampling_dtype``) in place of its configured one.

    Raises:
        InputError: an unknown precision, or a controller without a flow proposal.
    """
    sampler = getattr(controller, "learned", controller)
    if not hasattr(sampler, "use_sampling_dtype"):
        raise InputError(f"a flow precision applies to flowmppi and the combined controllers, not {type(controller).__name__}")
    sampler.use_sampling_dtype(name)
