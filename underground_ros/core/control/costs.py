"""The one trajectory cost shared by MPPI, FlowMPPI and their training.

For a control sequence u_1..u_H and the states it produces s_1..s_H (the start state s_0 is
not charged: no sample can change it), the cost of one trajectory is

    C = sum_{h=1}^{H} c(s_h, u_h)

    c(s, u) = c_goal + c_stop + c_yaw + c_tilt + c_speed + c_brake + c_collision + c_barrier + c_control  [-]

with p = s[0:3] the position [m; core NED], d = |p - g| the distance to the goal g [m],
v = s[6:9] [m/s], (r_y, r_x) = s[4], s[5] pitch and roll [rad], w = s[9:12] [rad/s], phi(p)
the signed distance field [m] and r the vehicle radius [m]:

    c_goal      = w_goal (sqrt(d^2 + eps^2) - eps + E_g(p))            w_goal [1/m], eps [m]
                  (distance to the goal, smoothed so it is differentiable and exactly 0 there,
                  plus, with ``goal_term: geodesic``, the detour E_g >= 0 [m] that rock forces
                  on the way, from :mod:`underground_ros.core.planning.geodesic`: the sum is the
                  distance through free space, with no local minimum behind a wall; with
                  ``goal_term: euclidean`` E_g = 0)
    c_stop      = beta(d) (w_vel |v|^2 + w_att 2 (1 - cos r_x cos r_y) + w_rate |w|^2)
                  w_vel [s^2/m^2], w_att [1/rad^2], w_rate [s^2/rad^2],
                  beta(d) = clip(1 - d / R_stop, 0, 1) [-]
                  (fades in within R_stop [m] of the goal so the vehicle can come to rest there,
                  and leaves it free to fly fast and tilt on the way; cos r_x cos r_y is the
                  cosine of the tilt, so the attitude part is r_x^2 + r_y^2 to second order and
                  periodic: the Euler angles are not wrapped, and after a full roll r_x = 2 pi
                  would otherwise charge an upright hover 39 w_att per step, a ring at R_stop
                  that the vehicle hovered on until the time limit)
    c_yaw       = w_yaw max(0, |w_z| - w_free)^2                    w_yaw [s^2/rad^2], w_free [rad/s]
                  (nothing else in c charges yaw, so the samples' random yaw torques add up
                  and the vehicle spins up to 10 rad/s; off (w_yaw = 0) in config/mppi.yaml,
                  which the results in docs/EXPERIMENTS.md were flown with, see there)
    c_tilt      = w_tilt max(0, cos theta_max - cos r_x cos r_y)^2        w_tilt [-], theta_max [rad]
                  (everywhere: the sampling controllers tilt the vehicle past 90 degrees at
                  6-8 m/s; off (w_tilt = 0) in config/mppi.yaml: on Block it slowed the flights
                  and did not remove the collisions at speed, see docs/EXPERIMENTS.md)
    c_speed     = w_spd max(0, |v| - v_max)^2                       w_spd [s^2/m^2], v_max [m/s]
                  (a plain speed limit)
    c_brake     = w_brk max(0, v_n t_react + v_n^2 / (2 a_brk) - (phi(p) - r))^2    w_brk [1/m^2]
                  v_n = max(0, -v . grad phi(p)) [m/s], the speed towards the nearest rock;
                  t_react [s], a_brk [m/s^2]
                  (the room to stop: charges a state that could not stop before rock even if
                  the rollout ends before it gets there, and leaves speed along a wall free,
                  so the vehicle may fly fast down a corridor and slows near rock)
                  With ``brake_lookahead``, the shortfall is the larger of that and
                  max(0, r - phi(p + v (t_react + |v| / (2 a_brk)))), the depth in rock of the
                  point where the vehicle would stop braking straight ahead: the nearest rock
                  is not always the rock ahead (a wall at the end of a corridor, beyond a
                  block passed close by). Head-on at a flat wall the two shortfalls are equal.
    c_collision = W_col [phi(p) <= r]                               W_col [-]
                  (the task's collision rule; a step spent inside rock costs W_col)
    c_barrier   = w_bar (max(0, 1 - (phi(p) - r) / delta_g))^2      w_bar [-], delta [m]
                  (soft barrier from delta_g metres of clearance down to contact; it gives the
                  differentiable training loss a gradient where the indicator has none).
                  With ``goal_relative_barrier``, delta_g = clip(phi(g) - r, delta_min, delta),
                  delta_min = 0.05 m: the barrier starts at the goal's own clearance where that
                  is less than r + delta, so hovering at the goal costs no barrier and the cost
                  is lowest there. Stored tasks have goals 2r from rock; with a plain delta the
                  barrier's push outweighed the goal term's pull, and a hover settled 0.13 m
                  away from such a goal (Pillars task 16), outside the r/2 success radius.
                  Otherwise delta_g = delta.
    c_control   = w_u |u - u_hover|^2                               w_u [-]
                  (effort as deviation from the hover command u_hover = m g / (4 k))

The cost is dimensionless; its scale matters only relative to the MPPI temperature lambda
(``config/mppi.yaml`` explains the choice). All K*H positions go through one SDF query.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf_torch import TorchSdf
from underground_ros.core.params import QuadrotorParams, check_numbers

__all__ = ["CostParams", "TrajectoryCost", "GOAL_TERMS", "MIN_BARRIER_MARGIN", "barrier_margin_at"]

GOAL_TERMS = ("geodesic", "euclidean")
MIN_BARRIER_MARGIN = 0.05
"""delta_min: the goal-relative barrier's narrowest margin [m] (a goal closer than r + delta_min to rock)."""


@dataclasses.dataclass(frozen=True)
class CostParams:
    """Weights of :class:`TrajectoryCost` (``config/mppi.yaml``, section ``cost``; not in the paper)."""

    goal_weight: float = 10.0
    """w_goal: cost per metre of distance to the goal, per step [1/m]."""
    goal_smoothing: float = 0.05
    """eps: the goal term is sqrt(d^2 + eps^2) - eps [m]."""
    stop_radius: float = 1.0
    """R_stop: the stopping terms fade in linearly within this distance of the goal [m]."""
    velocity_weight: float = 0.5
    """w_vel: cost of squared speed near the goal, per step [s^2/m^2]."""
    attitude_weight: float = 1.0
    """w_att: cost of squared roll and pitch near the goal, per step [1/rad^2]."""
    angular_rate_weight: float = 0.15
    """w_rate: cost of squared body rates near the goal, per step [s^2/rad^2]."""
    yaw_rate_weight: float = 0.0
    """w_yaw: cost of the squared excess of |w_z| over w_free, everywhere, per step [s^2/rad^2] (0: off)."""
    yaw_rate_free: float = 1.0
    """w_free: the yaw rate below which c_yaw is 0 [rad/s]."""
    tilt_weight: float = 0.0
    """w_tilt: cost of the squared excess of the tilt's cosine below cos theta_max, everywhere, per step [-] (0: off)."""
    tilt_limit: float = 1.0
    """theta_max: the tilt from upright below which c_tilt is 0 [rad]."""
    goal_term: str = "geodesic"
    """``geodesic`` (Euclidean distance plus the detour through free space) or ``euclidean``."""
    geodesic_stride: int = 2
    """Node spacing of the geodesic search, in map voxels (2 on a 0.2 m map: 0.4 m)."""
    max_speed: float = 6.0
    """v_max: speed above which c_speed applies [m/s]."""
    speed_weight: float = 3.0
    """w_spd: cost of the squared speed excess over v_max, per step [s^2/m^2]."""
    brake_weight: float = 50.0
    """w_brk: cost of the squared shortfall of room to stop, per step [1/m^2] (0: off)."""
    brake_acceleration: float = 4.0
    """a_brk: deceleration the stopping distance assumes [m/s^2]."""
    reaction_time: float = 0.2
    """t_react: time before the braking starts (tilting takes time) [s]."""
    brake_lookahead: bool = False
    """Whether c_brake also charges rock at the stopping point straight ahead (see the module docstring)."""
    collision_cost: float = 3000.0
    """W_col: cost of one step with phi(p) <= r [-]."""
    barrier_margin: float = 0.3
    """delta: clearance beyond r over which the soft barrier rises from 0 [m]."""
    goal_relative_barrier: bool = True
    """Whether the barrier's margin is at most the goal's own clearance, so hovering at the goal
    costs no barrier (delta_g in the module docstring); False: the margin is delta everywhere."""
    barrier_weight: float = 60.0
    """w_bar: soft-barrier cost at contact (phi(p) = r), per step [-]."""
    control_weight: float = 0.03
    """w_u: cost of the squared deviation from hover, per rotor and step [-]."""

    def __post_init__(self) -> None:
        numeric = tuple(field.name for field in dataclasses.fields(self) if not isinstance(getattr(self, field.name), str))
        check_numbers(self, positive=("stop_radius", "barrier_margin", "brake_acceleration", "geodesic_stride"),
                      non_negative=numeric)
        if self.goal_term not in GOAL_TERMS:
            raise InputError(f"CostParams.goal_term must be one of {', '.join(GOAL_TERMS)}, got {self.goal_term!r}")

    @property
    def geodesic(self) -> bool:
        """Whether the goal term adds the detour through free space."""
        return self.goal_term == "geodesic"


def barrier_margin_at(params: CostParams, goal_clearance):
    """delta_g [m] for a goal whose clearance phi(g) - r is ``goal_clearance`` [m] (float, array or tensor, any shape).

    ``params.barrier_margin`` when ``goal_relative_barrier`` is off, else the clearance clipped
    to [MIN_BARRIER_MARGIN, barrier_margin]; arrays and tensors keep their type and shape.
    """
    if not params.goal_relative_barrier:
        return goal_clearance * 0.0 + params.barrier_margin
    low, high = min(MIN_BARRIER_MARGIN, params.barrier_margin), params.barrier_margin
    if isinstance(goal_clearance, torch.Tensor):
        return torch.clamp(goal_clearance, min=low, max=high)
    return np.clip(goal_clearance, low, high)


class TrajectoryCost:
    """Batched cost of state and control sequences (see the module docstring for the math).

    Args:
        sdf: the map's torch field (its dtype is the cost's dtype).
        quadrotor: vehicle radius r and hover command.
        params: the weights.

    Example:
        >>> cost = TrajectoryCost(TorchSdf(field), QuadrotorParams(), CostParams())
        >>> total = cost(states, controls, goal)     # (K, H, 12), (K, H, 4), (3,) -> (K,)
    """

    def __init__(self, sdf: TorchSdf, quadrotor: QuadrotorParams, params: CostParams):
        self.sdf = sdf
        self.quadrotor = quadrotor
        self.params = params
        self._radius = float(quadrotor.radius)
        self._hover = float(quadrotor.hover_command)

    def running(self, states: torch.Tensor, controls: torch.Tensor, goal: torch.Tensor,
                detour: TorchSdf | None = None) -> torch.Tensor:
        """Per-step cost c(s_h, u_h): states (..., 12), controls (..., 4), goal (3,) -> (...).

        Leading dimensions of states and controls must match; differentiable in both. The goal
        may also carry leading dimensions that broadcast against the states' (one goal per
        batch row, as in training). ``detour`` wraps the goal's
        :class:`~underground_ros.core.planning.geodesic.GoalDetourField` (E_g; ``None``: E_g = 0).
        """
        if states.shape[-1] != 12 or controls.shape[-1] != 4 or states.shape[:-1] != controls.shape[:-1]:
            raise ValueError(f"expected states (..., 12) and controls (..., 4), got {tuple(states.shape)}, {tuple(controls.shape)}")
        p = self.params
        position = states[..., 0:3]
        goal = goal.to(dtype=states.dtype, device=states.device)
        distance_sq = (position - goal).square().sum(-1)
        eps = p.goal_smoothing
        distance = torch.sqrt(distance_sq + eps * eps)
        total = (distance - eps) * p.goal_weight
        if detour is not None:
            total = total + detour.interpolate(position).to(states.dtype) * p.goal_weight

        gate = torch.clamp(1.0 - distance / p.stop_radius, min=0.0)
        speed_sq = states[..., 6:9].square().sum(-1)
        excess = torch.clamp(torch.sqrt(speed_sq + 1e-12) - p.max_speed, min=0.0)
        total = total + excess.square() * p.speed_weight
        stop = speed_sq * p.velocity_weight
        tilt_cosine = torch.cos(states[..., 4]) * torch.cos(states[..., 5])
        stop = stop + (1.0 - tilt_cosine) * (2.0 * p.attitude_weight)
        stop = stop + states[..., 9:12].square().sum(-1) * p.angular_rate_weight
        total = total + gate * stop
        if p.yaw_rate_weight > 0.0:  # off: not even a 0 * inf = nan from a diverged rollout
            excess_yaw_rate = torch.clamp(states[..., 11].abs() - p.yaw_rate_free, min=0.0)
            total = total + excess_yaw_rate.square() * p.yaw_rate_weight
        if p.tilt_weight > 0.0:
            excess_tilt = torch.clamp(math.cos(p.tilt_limit) - tilt_cosine, min=0.0)
            total = total + excess_tilt.square() * p.tilt_weight

        distance_to_rock, normal = self.sdf.query_with_gradient(position)
        clearance = distance_to_rock.to(states.dtype) - self._radius
        if p.brake_weight > 0.0:
            velocity = states[..., 6:9]
            approach = torch.clamp(-(velocity * normal.to(states.dtype)).sum(-1), min=0.0)
            stopping = approach * p.reaction_time + approach.square() / (2.0 * p.brake_acceleration)
            shortfall = torch.clamp(stopping - clearance, min=0.0)
            if p.brake_lookahead:
                # The stopping point p + v (t_react + |v| / (2 a_brk)): |v| t_react + |v|^2 / (2 a_brk) ahead.
                reach = p.reaction_time + torch.sqrt(speed_sq + 1e-12) / (2.0 * p.brake_acceleration)
                stop_point = position + velocity * reach.unsqueeze(-1)
                overshoot = torch.clamp(self._radius - self.sdf.query(stop_point).to(states.dtype), min=0.0)
                shortfall = torch.maximum(shortfall, overshoot)
            total = total + shortfall.square() * p.brake_weight
        total = total + (clearance <= 0).to(states.dtype) * p.collision_cost
        margin = barrier_margin_at(p, self.sdf.query(goal).to(states.dtype) - self._radius)
        total = total + torch.clamp(1.0 - clearance / margin, min=0.0).square() * p.barrier_weight

        total = total + (controls - self._hover).square().sum(-1) * p.control_weight
        return total

    def __call__(self, states: torch.Tensor, controls: torch.Tensor, goal: torch.Tensor,
                 detour: TorchSdf | None = None) -> torch.Tensor:
        """Total cost sum_h c(s_h, u_h): states (..., H, 12), controls (..., H, 4), goal (3,) -> (...).

        ``states`` are s_1..s_H, the states *after* each control (drop the start state of a
        :meth:`QuadrotorTorch.rollout`); ``detour`` as in :meth:`running`.
        """
        return self.running(states, controls, goal, detour).sum(-1)
