"""Typed, frozen parameter sets for every component, loaded from ``config/*.yaml``.

The YAML files are ROS 2 params files (``/**: ros__parameters: {section: {...}}``) so the
nodes can load the very same files with ``--params-file``; the core reads one section of
them into a frozen dataclass. Unknown keys are an error (a typo must not pass silently).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, TypeVar

import yaml

from underground_ros.core.errors import InputError
from underground_ros.core.paths import CONFIG_DIR

__all__ = [
    "DEFAULT_RESOLUTION_M",
    "FLOW_PRECISIONS",
    "QuadrotorParams",
    "TaskSetParams",
    "ScpParams",
    "TrackerParams",
    "check_numbers",
    "load_section",
    "from_mapping",
    "load_params",
]

T = TypeVar("T")

DEFAULT_RESOLUTION_M = 0.2
"""The voxel edge worlds are built at unless asked otherwise [m]: the stored task sets were drawn
and checked on it (``TaskSetParams.resolution``)."""

FLOW_PRECISIONS = ("auto", "float32", "bfloat16")
"""The settings of the flow's matrix-product precision (``FlowMppiParams.sampling_dtype``,
``benchmark.py --flow-precision``); here, without torch, so that the benchmark's settings check
them without loading it."""


def check_numbers(settings: Any, positive: tuple[str, ...] = (), non_negative: tuple[str, ...] = (),
                  unit_interval: tuple[str, ...] = ()) -> None:
    """Refuse non-finite numeric fields of dataclass ``settings`` and the named out-of-range ones.

    Raises:
        InputError: one line naming the class, the field and the value.
    """
    label = type(settings).__name__
    for field in dataclasses.fields(settings):
        value = getattr(settings, field.name)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and not math.isfinite(value):
            raise InputError(f"{label}.{field.name} must be finite, got {value}")
    for name in positive:
        if not getattr(settings, name) > 0:
            raise InputError(f"{label}.{name} must be positive, got {getattr(settings, name)}")
    for name in non_negative:
        if not getattr(settings, name) >= 0:
            raise InputError(f"{label}.{name} must be non-negative, got {getattr(settings, name)}")
    for name in unit_interval:
        if not 0.0 <= getattr(settings, name) <= 1.0:
            raise InputError(f"{label}.{name} must lie in [0, 1], got {getattr(settings, name)}")


@dataclasses.dataclass(frozen=True)
class QuadrotorParams:
    """The Appendix model's constants (SI units; commands are the paper's dimensionless u)."""

    mass: float = 1.0
    """Vehicle mass m [kg]."""
    thrust_coefficient: float = 1.0
    """k: thrust per unit rotor command [N]."""
    radius: float = 0.25
    """Vehicle radius r [m]: collision radius and torque arm length."""
    inertia_x: float = 0.05
    """I_x [kg m^2]."""
    inertia_y: float = 0.05
    """I_y [kg m^2]."""
    inertia_z: float = 0.1
    """I_z [kg m^2]."""
    yaw_drag: float = 0.05
    """b: yaw torque per squared rotor command [N m]."""
    gravity: float = 9.81
    """g [m/s^2], along +z of the NED world frame."""
    dt: float = 0.025
    """Integration step and control period [s]."""
    u_min: float = 0.0
    """Lower rotor command bound [-]."""
    u_max: float = 4.0
    """Upper rotor command bound [-]."""

    @property
    def hover_command(self) -> float:
        """Per-rotor command that balances gravity: m g / (4 k) [-]."""
        return self.mass * self.gravity / (4.0 * self.thrust_coefficient)

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not math.isfinite(value):
                raise InputError(f"quadrotor parameter {field.name} must be finite, got {value}")
        positive = ("mass", "thrust_coefficient", "radius", "inertia_x", "inertia_y", "inertia_z", "dt")
        for name in positive:
            if getattr(self, name) <= 0:
                raise InputError(f"quadrotor parameter {name} must be positive, got {getattr(self, name)}")
        if not self.u_min < self.u_max:
            raise InputError(f"u_min ({self.u_min}) must be below u_max ({self.u_max})")
        if not self.u_min <= self.hover_command <= self.u_max:
            raise InputError(f"hover command {self.hover_command:.3f} is outside [u_min, u_max]")


@dataclasses.dataclass(frozen=True)
class TaskSetParams:
    """How start/goal tasks are drawn (docs/DESIGN.md: Task and metrics)."""

    count: int = 100
    """Tasks per world."""
    seed: int = 0
    """Base seed; each world mixes in its own name so sets differ between worlds."""
    min_separation_m: float = 25.0
    """Start and goal are strictly farther apart than this [m]."""
    clearance_radii: float = 2.0
    """Required clearance of start and goal, in vehicle radii (2r)."""
    resolution: float = DEFAULT_RESOLUTION_M
    """Map resolution the tasks are drawn and checked on [m]."""

    def __post_init__(self) -> None:
        check_numbers(self, positive=("count", "min_separation_m", "clearance_radii", "resolution"))


@dataclasses.dataclass(frozen=True)
class ScpParams:
    """Sequential convex programming (Table II, "Sequential Convex Programming Hyperparameters")."""

    state_trust_radius: float = 1.0
    """Initial state trust region radius r_s."""
    state_trust_decay: float = 0.95
    """Geometric decay of r_s per iteration, gamma_s."""
    control_trust_radius: float = 1.0
    """Initial control trust region radius r_c."""
    control_trust_decay: float = 0.95
    """Geometric decay of r_c per iteration, gamma_c."""
    max_dynamics_slack: float = 1.0
    """Initial bound on max |xi_dyn|."""
    max_dynamics_slack_decay: float = 0.5
    """Geometric decay of the dynamics slack bound per iteration, gamma_dyn."""
    navigation_sigma: float = 50.0
    """Softmax temperature sigma of the navigation constraint."""
    min_improvement: float = 0.01
    """Stop when J improves by less than this fraction of J (the paper's 0.01, read as relative:
    J sums squared state errors over hundreds of knots and is in the thousands)."""
    weight_distance: float = 0.1
    """w_dist: goal-directedness weight."""
    weight_control: float = 0.1
    """w_ctrl: control effort weight."""
    weight_navigation: float = 0.01
    """w_nav: navigation slack weight."""
    weight_dynamics: float = 100.0
    """w_dyn: dynamics slack weight."""
    max_iterations: int = 30
    """Safety cap on SCP iterations (not in the paper)."""
    cruise_speed: float = 2.0
    """Speed used to choose the horizon T from the A* path length [m/s] (not in the paper)."""
    knot_substeps: int = 4
    """Model steps (dt each) between SCP knots, controls held between knots (not in the paper)."""
    min_knots: int = 40
    """Smallest horizon T (not in the paper)."""
    max_knots: int = 600
    """Largest horizon T (not in the paper)."""
    horizon_quantum: int = 25
    """T is rounded up to a multiple of this so compiled subproblems are re-used (not in the paper)."""
    astar_margin: float = 0.2
    """Extra clearance beyond the vehicle radius that A* keeps where the map allows [m] (not in the paper)."""
    corridor_buffer: float = 0.05
    """Corridor spheres stop this far short of the radius-dilated rock [m], covering the smooth-max
    tolerance log(V_local)/sigma of the navigation constraint (not in the paper)."""
    refused_plan_retries: int = 2
    """A refused plan (not converged, or within r of rock) is solved again this many times, each in
    a narrower corridor (not in the paper)."""
    refused_plan_buffer_step: float = 0.05
    """Each retry's corridor stops this much further short of the dilated rock [m] (not in the paper)."""
    max_speed: float = 3.0
    """Bound on each velocity component of the plan [m/s] (not in the paper)."""
    max_tilt_rad: float = 0.5
    """Bound on roll and pitch of the plan [rad] (about 29 degrees; not in the paper)."""
    limit_relax_knots: int = 20
    """A start beyond those bounds relaxes them to the bounds over this many knots (not in the paper)."""
    dynamics_tolerance: float = 0.05
    """Largest true knot defect max|F(s_t, u_t) - s_{t+1}| of a converged plan (not in the paper)."""

    def __post_init__(self) -> None:
        check_numbers(
            self,
            positive=("state_trust_radius", "control_trust_radius", "max_dynamics_slack", "navigation_sigma",
                      "max_iterations", "cruise_speed", "knot_substeps", "min_knots", "max_knots",
                      "horizon_quantum", "max_speed", "max_tilt_rad", "dynamics_tolerance"),
            non_negative=("min_improvement", "weight_distance", "weight_control", "weight_navigation",
                          "weight_dynamics", "astar_margin", "corridor_buffer", "limit_relax_knots",
                          "refused_plan_retries", "refused_plan_buffer_step"),
            unit_interval=("state_trust_decay", "control_trust_decay", "max_dynamics_slack_decay"),
        )
        if self.min_knots > self.max_knots:
            raise InputError(f"ScpParams.min_knots ({self.min_knots}) exceeds max_knots ({self.max_knots})")


@dataclasses.dataclass(frozen=True)
class TrackerParams:
    """AL-iLQR tracking (Table II, "AL-iLQR hyperparameters")."""

    position_weight: float = 5.0
    """Q diagonal for the three position states."""
    other_state_weight: float = 1.0
    """Q diagonal for the other nine states."""
    final_position_weight: float = 100.0
    """Q_T diagonal for the three position states."""
    final_other_state_weight: float = 10.0
    """Q_T diagonal for the other nine states."""
    control_weight: float = 1.0
    """R = control_weight * I_4."""
    horizon_steps: int = 40
    """Receding-horizon length in control steps (not in the paper)."""
    max_iterations: int = 3
    """iLQR iterations per outer augmented-Lagrangian iteration, per control step (not in the
    paper): each step warm-starts from the last one's solution, so a few iterations suffice."""
    max_outer_iterations: int = 2
    """Augmented-Lagrangian outer iterations per control step (not in the paper)."""
    penalty_initial: float = 1.0
    """Initial AL penalty mu (not in the paper)."""
    penalty_scaling: float = 10.0
    """Penalty growth factor per outer iteration (not in the paper)."""
    constraint_tolerance: float = 1e-4
    """Largest allowed control-bound violation before another outer iteration."""

    def __post_init__(self) -> None:
        check_numbers(
            self,
            positive=("horizon_steps", "max_iterations", "max_outer_iterations", "penalty_initial",
                      "penalty_scaling", "constraint_tolerance"),
            non_negative=("position_weight", "other_state_weight", "final_position_weight",
                          "final_other_state_weight", "control_weight"),
        )


ROS_BUILT_IN_PARAMETERS = ("use_sim_time",)
"""Top-level keys of the params files that rclpy itself declares, not our settings."""


def load_section(path: Path, section: str) -> dict[str, Any]:
    """Read ``section`` of a ROS 2 params YAML (or of a plain mapping) as a dict.

    ``section`` ``""`` reads the file's top-level values that are not sections (a node's own
    settings, declared as bare parameters), without rclpy's own (``use_sim_time``).

    Raises:
        InputError: the file is missing or unreadable, or the section is absent.
    """
    try:
        document = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"parameter file not found: {path}") from None
    except yaml.YAMLError as error:
        raise InputError(f"parameter file {path} is not valid YAML: {str(error).splitlines()[0]}") from None
    if not isinstance(document, dict):
        raise InputError(f"parameter file {path} does not hold a mapping")
    if "/**" in document:
        document = document["/**"].get("ros__parameters", {})
    if section == "":
        return {key: value for key, value in document.items()
                if not isinstance(value, dict) and key not in ROS_BUILT_IN_PARAMETERS}
    if section not in document or not isinstance(document[section], dict):
        raise InputError(f"parameter file {path} has no section '{section}'")
    return dict(document[section])


def from_mapping(cls: type[T], values: dict[str, Any]) -> T:
    """Build dataclass ``cls`` from ``values``, converting numbers and refusing unknown keys.

    Raises:
        InputError: an unknown key, a value of the wrong kind (``mass: heavy``) or one the
            dataclass's own checks refuse; always one line.
    """
    fields = {field.name: field for field in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise InputError(f"unknown {cls.__name__} parameter(s): {', '.join(unknown)}")
    converted = {name: _converted(cls, name, value) for name, value in values.items()}
    try:
        return cls(**converted)
    except InputError:
        raise
    except (TypeError, ValueError) as error:
        raise InputError(f"{cls.__name__}: {error}") from None


def _converted(cls: type, name: str, value: Any) -> Any:
    """``value`` as the type of field ``name``'s default (YAML gives ``1`` for ``1.0``).

    Raises:
        InputError: the value is not of that kind (``true`` for a number, ``1.5`` for an integer).
    """
    default = getattr(cls, name, None)
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, bool):
        accepted, kind = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        accepted, kind = number and float(value).is_integer(), "an integer"
    elif isinstance(default, float):
        accepted, kind = number, "a number"
    elif isinstance(default, tuple):
        accepted, kind = isinstance(value, (list, tuple)), "a list"
    elif isinstance(default, str):
        accepted, kind = isinstance(value, str), "a string"
    else:
        return value
    if not accepted:
        raise InputError(f"{cls.__name__}.{name} must be {kind}, got {value!r}")
    return type(default)(value)


def load_params(cls: type[T], section: str, path: Path | None = None) -> T:
    """Load ``section`` of ``path`` (default ``config/<section>.yaml``) into ``cls`` (``""``: the bare values).

    Raises:
        InputError: the file is missing or unreadable, or a value is refused; the message names
            the file and the section.
    """
    path = Path(path) if path is not None else CONFIG_DIR / f"{section}.yaml"
    values = load_section(path, section)
    try:
        return from_mapping(cls, values)
    except InputError as error:
        raise InputError(f"{path} [{section or 'top level'}]: {error}") from None
