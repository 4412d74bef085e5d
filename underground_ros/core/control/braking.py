"""Braking to rest straight ahead: the reference the safety controller's and the failsafe's hovers start from.

A hover taken up at speed that holds the point where it began asks the vehicle to reverse: from
7 m/s the safety controller's AL-iLQR pitched it through 90 degrees (the Euler model's
singularity) and into the floor, and the failsafe's LQR tilted it 91 degrees and lost 5.7 m of
altitude. Braking straight along the velocity to where the vehicle comes to rest asks for a
deceleration the rotors can give level-ish instead.

A hover that comes to rest close to rock can be a trap for the safety planner: from a hover
0.31 m from rock (0.06 m beyond the vehicle radius), every plan came within the radius of rock,
in every corridor tried (Pillars task 1), so the vehicle hovered there until its time ran out.
:func:`backoff_reference` moves such a hover up the distance field's gradient to where a plan
has room to start.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from underground_ros.core.vehicle import dynamics

if TYPE_CHECKING:  # the failsafe imports this module without the map's machinery
    from underground_ros.core.mapping.sdf import SignedDistanceField

__all__ = ["BACKOFF_SPEED", "BRAKE_MIN_SPEED", "backoff_reference", "braking_reference"]

BRAKE_MIN_SPEED = 0.05
"""Below this speed [m/s] a hover is held where the vehicle is (no braking reference)."""

BACKOFF_SPEED = 0.5
"""Speed [m/s] of a hover reference moving away from rock (:func:`backoff_reference`)."""


def braking_reference(state: NDArray[np.float64], deceleration: float, dt: float) -> NDArray[np.float64]:
    """Reference states (N, 12) [core NED] from ``state`` (12,) to rest: braking straight along
    its velocity at ``deceleration`` [m/s^2], level, at its heading, then a hover where it stops.

    The position after t [s] is p + v_hat (|v| t - a t^2 / 2) until t = |v| / a, so a vehicle handed
    over at 7 m/s stops 6.1 m further on in 1.75 s (a = 4) instead of being pulled back to where the
    hover began: that manoeuvre pitched the vehicle through 90 degrees (the Euler model's
    singularity) and into the floor (Pillars task 6, Tunnels tasks 8 and 12 of the benchmark).
    """
    state = np.asarray(state, dtype=np.float64)
    velocity = state[6:9]
    speed = float(np.linalg.norm(velocity))
    hover = dynamics.hover_state(state[:3], yaw=float(state[3]))
    if speed < BRAKE_MIN_SPEED:
        return hover[None, :]
    direction = velocity / speed
    stop_s = speed / deceleration
    times = np.arange(int(np.ceil(stop_s / dt)) + 1) * dt
    times = np.minimum(times, stop_s)
    travelled = speed * times - 0.5 * deceleration * times**2
    states = np.tile(hover, (len(times), 1))
    states[:, 0:3] = state[:3] + travelled[:, None] * direction
    states[:, 6:9] = (speed - deceleration * times)[:, None] * direction
    return states


def backoff_reference(hover: NDArray[np.float64], field: SignedDistanceField, clearance: float,
                      max_distance: float, dt: float) -> NDArray[np.float64]:
    """Reference states (N, 12) [core NED] from the hover state ``hover`` (12,) up the distance
    field's gradient at :data:`BACKOFF_SPEED` until the clearance reaches ``clearance`` [m], the
    path ``max_distance`` [m], or the field stops rising (a passage narrower than twice
    ``clearance``: the reference stops where it is widest along the way), then a hover there,
    level and at ``hover``'s heading. A hover already ``clearance`` from rock is returned alone (1, 12).

    Each step moves ``BACKOFF_SPEED * dt`` along the normalised gradient of the trilinear field,
    so the clearance rises monotonically along the path.
    """
    hover = np.asarray(hover, dtype=np.float64)
    step = BACKOFF_SPEED * dt
    point = hover[:3].copy()
    distance, gradient = field.query_with_gradient(point)
    points = [point]
    while float(distance) < clearance and len(points) * step <= max_distance:
        norm = float(np.linalg.norm(gradient))
        if norm < 1e-9:
            break
        candidate = point + step * gradient / norm
        next_distance, next_gradient = field.query_with_gradient(candidate)
        if next_distance <= distance:
            break
        point, distance, gradient = candidate, next_distance, next_gradient
        points.append(point)
    states = np.tile(dynamics.hover_state(hover[:3], yaw=float(hover[3])), (len(points), 1))
    states[:, 0:3] = points
    states[:-1, 6:9] = np.diff(states[:, 0:3], axis=0) / dt
    return states
