"""Righting a tumbling vehicle on the rotation itself, before the tracker takes it on.

The tracker's AL-iLQR linearises the Euler-angle model, which is singular at a pitch of
+-90 degrees, and from a vehicle rolled far over its hover reference asks for torques that roll
it on through full turns (Table I, the combined controller's Block tasks 54 and 73: handed over at
63 and 115 degrees of tilt, into the floor 2.8 and 2.9 s later). An LQR hold in Euler angles righted
task 54 and failed at a pitch of 90 degrees (Pillars task 11). This law works on the rotation
matrix R (body FRD to world NED) and never forms Euler rates:

- The thrust axis is brought to a desired one by the shortest rotation: with b3 = R e3 (the
  body z axis in the world) and b3_d = (g e3 - a_d) / |g e3 - a_d|, where a_d = -k_v v brakes
  the velocity (at most ``brake_acceleration``), the error is the rotation vector
  e = angle(b3, b3_d) * (b3 x b3_d) / |b3 x b3_d| (world frame; about the body x axis when the two
  are opposite, where the cross product vanishes). It is perpendicular to b3, so righting
  leaves the heading alone.
- The body rates are driven to a rate that brakes in time, w_d = R^T e / |e| * min(sqrt(2 a |e|),
  ``max_rate``, a / |w_z|) (the last: a spinning vehicle turns w_d in its frame at |w_z| w_d),
  with a = ``rate_braking_share`` of the rotors' largest angular acceleration, by a rate loop, alpha = ``rate_gain`` (w_d - w) (yaw rate: damped to 0), and the torque is
  tau = I alpha + w x I w (the model's Euler equations).
- The thrust is the projection of the desired force on the thrust axis, T = m (g e3 - a_d) . b3,
  at least the thrust that leaves the rotors room for the torque.
- The mixer inverts the model's rotor equations (thrust linear, torques quadratic in u) about
  the mean command by fixed-point passes, and clips to [u_min, u_max].

The safety controller engages it above ``engage_tilt_rad`` of tilt (the angle between b3 and
the world's down axis) and hands back to the tracker once b3 is within ``release_tilt_rad`` of
b3_d with the roll and pitch rates under ``release_rate``, re-planning from there (a vehicle
still fast is handed back braking, tilted up to atan(``brake_acceleration`` / g), 22 degrees:
the tracker's braking line, unlike this law, sees the map).

Its weakness: torque costs rotor thrust in this model, so turning an inverted vehicle against its
own roll pushes it down. Table I's Pillars tasks 65 and 92, handed over inverted and rolling at
8 rad/s, collided with the law, where the tracker alone had cut the thrust and let the roll carry
the vehicle upright (docs/RESULTS.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from underground_ros.core.params import QuadrotorParams, check_numbers
from underground_ros.core.vehicle.dynamics import euler_zyx_to_matrix

__all__ = ["RightingParams", "AttitudeRighting", "tilt_angle"]


@dataclasses.dataclass(frozen=True)
class RightingParams:
    """When and how the safety controller rights a tumbling vehicle (not in the paper;
    ``config/tracker.yaml``, section ``righting``)."""

    engage_tilt_rad: float = 1.2
    """Right the vehicle when its tilt exceeds this [rad] (about 69 degrees); 0: never."""
    release_tilt_rad: float = 0.35
    """Hand back to the tracker once the thrust axis is within this [rad] (about 20 degrees) of
    the one the law steers to (level, or tilted back against the velocity while braking) ..."""
    release_rate: float = 1.5
    """... with the roll and pitch rates below this [rad/s] (the tracker takes on a yaw rate)."""
    max_rate: float = 12.0
    """Largest roll or pitch rate it asks for [rad/s]."""
    rate_braking_share: float = 0.5
    """Share of the rotors' largest angular acceleration that the rate plan brakes with [-]."""
    rate_gain: float = 25.0
    """Rate loop gain [1/s]."""
    velocity_gain: float = 1.0
    """a_d = -velocity_gain * v [1/s], braking the velocity while righting ..."""
    brake_acceleration: float = 4.0
    """... at most this hard [m/s^2]."""

    def __post_init__(self) -> None:
        check_numbers(self, non_negative=("engage_tilt_rad", "velocity_gain", "brake_acceleration"),
                      positive=("release_tilt_rad", "release_rate", "max_rate", "rate_braking_share", "rate_gain"))


def tilt_angle(state: NDArray[np.float64]) -> float:
    """Angle [rad] between the body z axis and the world's down axis of ``state`` (12,): 0 level, pi inverted."""
    return math.acos(max(-1.0, min(1.0, math.cos(float(state[4])) * math.cos(float(state[5])))))


class AttitudeRighting:
    """The righting law of the module docstring.

    Args:
        quadrotor: the vehicle's model (mass, inertias, thrust and drag coefficients, arm, bounds).
        params: the law's settings.
    """

    def __init__(self, quadrotor: QuadrotorParams, params: RightingParams) -> None:
        self.quadrotor = quadrotor
        self.params = params
        self.inertia = np.array([quadrotor.inertia_x, quadrotor.inertia_y, quadrotor.inertia_z])
        arm_torque = quadrotor.thrust_coefficient * quadrotor.radius * quadrotor.u_max ** 2
        self._rate_braking = params.rate_braking_share * arm_torque / max(quadrotor.inertia_x, quadrotor.inertia_y)

    def _desired_force(self, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """m (g e3 - a_d) (3,) [N; world NED]: the force the thrust must give, a_d braking the velocity."""
        q, p = self.quadrotor, self.params
        desired_acceleration = -p.velocity_gain * np.asarray(state[6:9], dtype=np.float64)
        norm = float(np.linalg.norm(desired_acceleration))
        if norm > p.brake_acceleration:
            desired_acceleration *= p.brake_acceleration / norm
        return q.mass * (q.gravity * np.array([0.0, 0.0, 1.0]) - desired_acceleration)

    def axis_error(self, state: NDArray[np.float64]) -> float:
        """Angle [rad] between the thrust axis of ``state`` (12,) and the one the law steers it to."""
        force = self._desired_force(state)
        axis = euler_zyx_to_matrix(*state[3:6])[:, 2]
        return math.acos(max(-1.0, min(1.0, float(axis @ force) / float(np.linalg.norm(force)))))

    def command(self, state: NDArray[np.float64]) -> NDArray[np.float64]:
        """Rotor commands (4,) in [u_min, u_max] for ``state`` (12,) [core NED]."""
        p = self.params
        rotation = euler_zyx_to_matrix(*state[3:6])
        rates = np.asarray(state[9:12], dtype=np.float64)
        force = self._desired_force(state)  # T b3 must equal this [N]
        axis_desired = force / np.linalg.norm(force)
        axis = rotation[:, 2]
        cross = np.cross(axis, axis_desired)
        sine, cosine = float(np.linalg.norm(cross)), float(axis @ axis_desired)
        angle = math.atan2(sine, cosine)
        if sine > 1e-6:
            error = cross * (angle / sine)
        else:  # aligned, or opposite: roll about the body x axis
            error = rotation[:, 0] * angle
        rate_desired = np.zeros(3)
        if angle > 1e-9:
            # A spinning vehicle turns the asked rate with it in its own frame, at |w_z| times
            # the rate: keep that within the same share of the rotors' acceleration.
            spin_limit = self._rate_braking / max(abs(float(rates[2])), 1e-9)
            speed = min(math.sqrt(2.0 * self._rate_braking * angle), p.max_rate, spin_limit)
            rate_desired = rotation.T @ error * (speed / angle)
            rate_desired[2] = 0.0  # the error is perpendicular to b3: nothing about the body z axis
        acceleration = p.rate_gain * (rate_desired - rates)
        torque = self.inertia * acceleration + np.cross(rates, self.inertia * rates)
        thrust = float(force @ axis)
        return self._mix(thrust, torque)

    def _mix(self, thrust: float, torque: NDArray[np.float64]) -> NDArray[np.float64]:
        """Rotor commands for total thrust ``thrust`` [N] and body torque ``torque`` (3,) [N m],
        the model's equations inverted about the mean command (torque first where the bounds bind).

        With u_1,3 = u0 - e -+ a and u_2,4 = u0 + e -+ c the model gives thrust 4 k u0, roll
        torque 4 k r (u0 - e) a, pitch torque 4 k r (u0 + e) c and yaw torque
        b (8 u0 e + 2 c^2 - 2 a^2), solved here by fixed-point passes.
        """
        q = self.quadrotor
        kr = q.thrust_coefficient * q.radius
        low, high = q.u_min, q.u_max
        middle = 0.5 * (low + high)
        # The roll and pitch torque need |a|, |c| <= u0 - u_min and <= u_max - u0: the torque
        # takes priority over the thrust where the two do not fit.
        needed = 1.25 * math.sqrt(max(abs(float(torque[0])), abs(float(torque[1]))) / (4.0 * kr))  # room for e
        u0 = min(max(thrust / (4.0 * q.thrust_coefficient), min(low + needed, middle)), max(high - needed, middle))
        if u0 <= low + 1e-9:  # no thrust asked for and no torque: all rotors at their least
            return np.full(4, low)
        a = c = e = 0.0
        for _ in range(8):
            e = float(np.clip((torque[2] / q.yaw_drag - 2.0 * c * c + 2.0 * a * a) / (8.0 * u0), -0.5 * u0, 0.5 * u0))
            a = torque[0] / (4.0 * kr * (u0 - e))
            c = torque[1] / (4.0 * kr * (u0 + e))
        commands = np.array([u0 - e - a, u0 + e - c, u0 - e + a, u0 + e + c])
        return np.clip(commands, low, high)
