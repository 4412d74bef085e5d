"""The failsafe: a hover that holds attitude and position when no controller answers.

Constant hover thrust holds neither: any tilt at the moment the commands stop grows into a flip
(the rotors keep pushing along a tilted body axis). Like PX4's offboard-loss failsafe, the
vehicle instead holds where it was, with an infinite-horizon discrete LQR about hover:

    u = u_hover - K (s - s_ref),   K = (R + B^T P B)^{-1} B^T P A,

where (A, B) are the step Jacobians (:func:`dynamics.step_jacobians`) at hover with the
reference yaw, P solves the discrete algebraic Riccati equation, and s_ref is the hold point
at rest, level, with the yaw it had when the failsafe engaged. Commands are clamped to
[u_min, u_max]; the yaw error is wrapped to [-pi, pi].

The hold point is where the vehicle would come to rest braking straight ahead at
``brake_deceleration`` (:func:`~underground_ros.core.control.braking.braking_reference`; where it
engaged, for a vehicle at rest). Holding the engage point itself asks a fast vehicle to turn
back: engaged at 7 m/s in open space the hold tilted it 91 degrees and lost 5.7 m of altitude,
against 48 degrees and 1.3 m with the braking stop point (4 m/s^2; 6.1 m on). The failsafe has
no map: the stop point is not checked against rock, so at speed it may lie beyond a wall that
the engage point was short of.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.control.braking import braking_reference
from underground_ros.core.params import QuadrotorParams, check_numbers
from underground_ros.core.vehicle import dynamics

__all__ = ["FailsafeParams", "HoverHold"]


@dataclasses.dataclass(frozen=True)
class FailsafeParams:
    """LQR weights of the hold (state cost per step; control cost per rotor and step;
    ``config/failsafe.yaml``, section ``failsafe``)."""

    position_weight: float = 1.0
    """Q on x, y, z [1/m^2]."""
    attitude_weight: float = 2.0
    """Q on yaw, pitch, roll [1/rad^2]."""
    velocity_weight: float = 1.0
    """Q on the velocity [s^2/m^2]."""
    rate_weight: float = 0.2
    """Q on the body rates [s^2/rad^2]."""
    control_weight: float = 20.0
    """R on each rotor command's deviation from hover [-]: large, so the hold is gentle."""
    brake_deceleration: float = 4.0
    """The hold point is where braking straight ahead at this deceleration stops [m/s^2]; 0 holds
    the point where the failsafe engaged."""

    def __post_init__(self) -> None:
        check_numbers(self, non_negative=("position_weight", "attitude_weight", "velocity_weight", "rate_weight",
                                          "brake_deceleration"),
                      positive=("control_weight",))


class HoverHold:
    """Attitude- and position-holding hover about a hold point; see the module docstring.

    Args:
        params: the vehicle's model.
        weights: the LQR weights.
    """

    def __init__(self, params: QuadrotorParams, weights: FailsafeParams) -> None:
        self.params = params
        self.weights = weights
        self.reference = dynamics.hover_state()
        self.gain = self._gain(0.0)
        self.engaged = False

    def _gain(self, yaw: float) -> NDArray[np.float64]:
        w = self.weights
        a, b = dynamics.step_jacobians(dynamics.hover_state(yaw=yaw), dynamics.hover_control(self.params), self.params)
        q = np.diag([w.position_weight] * 3 + [w.attitude_weight] * 3 + [w.velocity_weight] * 3 + [w.rate_weight] * 3)
        r = w.control_weight * np.eye(4)
        p = scipy.linalg.solve_discrete_are(a, b, q, r)
        return np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)

    def engage(self, state: ArrayLike) -> None:
        """From now on hold, at rest and level with ``state``'s yaw, where ``state`` (12,) [core NED]
        stops braking straight ahead (its position, at rest or with ``brake_deceleration`` 0)."""
        state = dynamics.canonical_attitude(state)
        yaw = float(state[3])
        if self.weights.brake_deceleration > 0.0:
            self.reference = braking_reference(state, self.weights.brake_deceleration, self.params.dt)[-1]
        else:
            self.reference = dynamics.hover_state(state[0:3], yaw=yaw)
        self.gain = self._gain(yaw)
        self.engaged = True

    def release(self) -> None:
        """A controller answers again: the next :meth:`command` engages afresh."""
        self.engaged = False

    def command(self, state: ArrayLike) -> NDArray[np.float64]:
        """Rotor commands (4,) in [u_min, u_max] that hold the hold point; engages at ``state`` if not engaged."""
        state = dynamics.canonical_attitude(state)  # roll and pitch errors within the hold's reach
        if not self.engaged:
            self.engage(state)
        error = state - self.reference
        error[3] = (error[3] + np.pi) % (2.0 * np.pi) - np.pi
        command = dynamics.hover_control(self.params) - self.gain @ error
        return np.clip(command, self.params.u_min, self.params.u_max)
