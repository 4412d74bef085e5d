"""Braking to rest straight ahead: the reference the safety controller's and the failsafe's hovers start from.

A hover taken up at speed that holds the point where it began asks the vehicle to reverse: from
7 m/s the safety controller's AL-iLQR pitched it through 90 degrees (the Euler model's
singularity) and into the floor, and the failsafe's LQR tilted it 91 degrees and lost 5.7 m of
altitude. Braking straight along the velocity to where the vehicle comes to rest asks for a
deceleration the rotors can give level-ish instead.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from underground_ros.core.vehicle import dynamics

__all__ = ["BRAKE_MIN_SPEED", "braking_reference"]

BRAKE_MIN_SPEED = 0.05
"""Below this speed [m/s] a hover is held where the vehicle is (no braking reference)."""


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
