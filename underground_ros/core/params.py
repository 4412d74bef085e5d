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
    "QuadrotorParams",
    "SdfParams",
    "TaskSetParams",
    "ScpParams",
    "TrackerParams",
    "load_section",
    "from_mapping",
    "load_params",
]

T = TypeVar("T")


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
class SdfParams:
    """Voxel map and signed distance field settings."""

    resolution: float = 0.2
    """Voxel edge length [m]."""
    max_voxels: int = 400_000_000
    """Refuse grids larger than this (about 2 GB of float32 distances)."""
    patch_size_m: float = 6.0
    """Edge of the cubic local neighbourhood around the vehicle [m] (Table II)."""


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
    resolution: float = 0.2
    """Map resolution the tasks are drawn and checked on [m]."""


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
    max_speed: float = 3.0
    """Bound on each velocity component of the plan [m/s] (not in the paper)."""
    max_tilt_rad: float = 0.5
    """Bound on roll and pitch of the plan [rad] (about 29 degrees; not in the paper)."""
    limit_relax_knots: int = 20
    """A start beyond those bounds relaxes them to the bounds over this many knots (not in the paper)."""
    dynamics_tolerance: float = 0.05
    """Largest true knot defect max|F(s_t, u_t) - s_{t+1}| of a converged plan (not in the paper)."""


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
    max_path_segments: int = 3
    """Maximum number of path segments in the tracked reference."""
    points_per_meter: float = 10.0
    """Resampling density of the reference path [1/m]."""
    horizon_steps: int = 40
    """Receding-horizon length in control steps (not in the paper)."""
    max_iterations: int = 10
    """iLQR iterations per outer augmented-Lagrangian iteration (not in the paper)."""
    max_outer_iterations: int = 5
    """Augmented-Lagrangian outer iterations (not in the paper)."""
    penalty_initial: float = 1.0
    """Initial AL penalty mu (not in the paper)."""
    penalty_scaling: float = 10.0
    """Penalty growth factor per outer iteration (not in the paper)."""
    constraint_tolerance: float = 1e-4
    """Largest allowed control-bound violation before another outer iteration."""


def load_section(path: Path, section: str) -> dict[str, Any]:
    """Read ``section`` of a ROS 2 params YAML (or of a plain mapping) as a dict.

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
    if section not in document or not isinstance(document[section], dict):
        raise InputError(f"parameter file {path} has no section '{section}'")
    return dict(document[section])


def from_mapping(cls: type[T], values: dict[str, Any]) -> T:
    """Build dataclass ``cls`` from ``values``, converting numbers and refusing unknown keys."""
    fields = {field.name: field for field in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise InputError(f"unknown {cls.__name__} parameter(s): {', '.join(unknown)}")
    converted: dict[str, Any] = {}
    for name, value in values.items():
        default = getattr(cls, name, None)
        if isinstance(default, bool):
            converted[name] = bool(value)
        elif isinstance(default, int):
            converted[name] = int(value)
        elif isinstance(default, float):
            converted[name] = float(value)
        elif isinstance(default, tuple):
            converted[name] = tuple(value)
        else:
            converted[name] = value
    return cls(**converted)


def load_params(cls: type[T], section: str, path: Path | None = None) -> T:
    """Load ``section`` of ``path`` (default ``config/<section>.yaml``) into ``cls``."""
    path = Path(path) if path is not None else CONFIG_DIR / f"{section}.yaml"
    return from_mapping(cls, load_section(path, section))
