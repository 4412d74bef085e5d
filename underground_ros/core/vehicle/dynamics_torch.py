"""The Appendix model of :mod:`underground_ros.core.vehicle.dynamics` as batched, differentiable torch.

Torch functions keep the dtype and device of their inputs and are differentiable with autograd.
The control step's rollouts do not use this model (they run in the fused kernel,
:mod:`underground_ros.core.control.rollout_kernel`); it is the reference where gradients are
needed and in tests.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

from underground_ros.core.params import QuadrotorParams
from underground_ros.core.vehicle.dynamics import CONTROL_DIM, STATE_DIM

__all__ = ["QuadrotorTorch", "step_torch", "rollout_torch"]


class QuadrotorTorch:
    """Batched, differentiable torch version of :func:`step` (the MPPI hot path).

    Scalar constants are Python floats (so they follow any dtype); the few tensor constants
    (thrust and torque maps, gravity) are cached per (dtype, device). ``dtype`` and ``device``
    given to the constructor only pre-build that cache; outputs always follow the inputs'
    dtype and device.

    The evaluation is written for small batches on a CPU, where per-operation overhead
    dominates: sin/cos run once on a contiguous copy of the three angles, products use fused
    ``addcmul``, the rotor terms are two small matrix products and the derivative is built by
    one ``torch.stack``.

    Example:
        >>> model = QuadrotorTorch(quadrotor, torch.float32)
        >>> next_states = model.step(states, controls)          # (K, 12), (K, 4) -> (K, 12)
        >>> trajectories = model.rollout(state, sequences)      # (12,), (K, H, 4) -> (K, H+1, 12)
    """

    def __init__(
        self,
        quadrotor: QuadrotorParams,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
    ) -> None:
        self.quadrotor = quadrotor
        self._dt = float(quadrotor.dt)
        ix, iy, iz = quadrotor.inertia_x, quadrotor.inertia_y, quadrotor.inertia_z
        self._gyro = ((iy - iz) / ix, (iz - ix) / iy, (ix - iy) / iz)
        kr = quadrotor.thrust_coefficient * quadrotor.radius
        b = quadrotor.yaw_drag
        # -k/m per rotor: sum(u) -> minus the specific thrust [m/s^2].
        self._negative_thrust_numpy = np.full(CONTROL_DIM, -quadrotor.thrust_coefficient / quadrotor.mass)
        # Rows u1^2..u4^2; columns their contributions to w_x', w_y', w_z' [rad/s^2].
        self._torque_map_numpy = np.array(
            [
                [-kr / ix, 0.0, -b / iz],
                [0.0, -kr / iy, b / iz],
                [kr / ix, 0.0, -b / iz],
                [0.0, kr / iy, b / iz],
            ]
        )
        self._constants: dict[tuple[torch.dtype, torch.device], tuple[torch.Tensor, ...]] = {}
        self._constants_for(dtype, torch.device(device))

    def _constants_for(self, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, ...]:
        key = (dtype, device)
        cached = self._constants.get(key)
        if cached is None:
            cached = (
                torch.as_tensor(self._negative_thrust_numpy, dtype=dtype, device=device),
                torch.as_tensor(self._torque_map_numpy, dtype=dtype, device=device),
                torch.tensor(self.quadrotor.gravity, dtype=dtype, device=device),
            )
            self._constants[key] = cached
        return cached

    def derivative(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """f(s, u) for states (..., 12) and controls (..., 4) (broadcast); returns (..., 12).

        Inputs must share dtype and device; the result has them too. The result may be a
        non-contiguous view (call ``.contiguous()`` if that matters).
        """
        if states.shape[-1] != STATE_DIM or controls.shape[-1] != CONTROL_DIM:
            raise ValueError(
                f"expected states (..., {STATE_DIM}) and controls (..., {CONTROL_DIM}), "
                f"got {tuple(states.shape)} and {tuple(controls.shape)}"
            )
        if states.dtype != controls.dtype:
            raise ValueError(f"states and controls dtypes differ: {states.dtype} vs {controls.dtype}")
        if states.shape[:-1] != controls.shape[:-1]:
            batch = torch.broadcast_shapes(states.shape[:-1], controls.shape[:-1])
            states = states.expand(*batch, STATE_DIM)
            controls = controls.expand(*batch, CONTROL_DIM)
        negative_thrust_map, torque_map, gravity = self._constants_for(controls.dtype, controls.device)
        gyro_x, gyro_y, gyro_z = self._gyro

        # sin/cos are several times slower on strided views than on contiguous memory.
        angles = states[..., 3:6].contiguous()
        sz, sy, sx = torch.sin(angles).unbind(-1)
        cz, cy, cx = torch.cos(angles).unbind(-1)
        vx, vy, vz = states[..., 6:9].unbind(-1)
        wx, wy, wz = states[..., 9:12].unbind(-1)

        negative_thrust = torch.matmul(controls, negative_thrust_map)  # -k sum(u) / m
        torque_x, torque_y, torque_z = torch.matmul(controls.square(), torque_map).unbind(-1)

        inv_cy = torch.reciprocal(cy)
        coupled = torch.addcmul(wy * sx, wz, cx)  # w_y sin r_x + w_z cos r_x
        cx_sy = cx * sy
        rows = (
            vx,
            vy,
            vz,
            coupled * inv_cy,
            torch.addcmul(wy * cx, wz, sx, value=-1.0),
            torch.addcmul(wx, coupled, sy * inv_cy),
            torch.addcmul(sx * sz, cz, cx_sy) * negative_thrust,
            torch.addcmul(cx_sy * sz, cz, sx, value=-1.0) * negative_thrust,
            torch.addcmul(gravity, cx * cy, negative_thrust),
            torch.addcmul(torque_x, wy, wz, value=gyro_x),
            torch.addcmul(torque_y, wx, wz, value=gyro_y),
            torch.addcmul(torque_z, wx, wy, value=gyro_z),
        )
        # Stacking along a new leading axis is a few contiguous copies; the transposed view is
        # read once by the caller (stacking along the last axis is several times slower).
        return torch.stack(rows, dim=0).movedim(0, -1)

    def step(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """One explicit-Euler step: states (..., 12), controls (..., 4) -> (..., 12).

        Leading dimensions broadcast; dtype and device follow the inputs. Not clamped.
        """
        return torch.add(states, self.derivative(states, controls), alpha=self._dt)

    def rollout(self, state: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """Apply control sequences: state (..., 12), controls (..., N, 4) -> (..., N + 1, 12).

        The leading dimensions of ``state`` and ``controls.shape[:-2]`` broadcast, so one
        start state (12,) with K sequences (K, N, 4) gives (K, N + 1, 12). Element 0 along
        the time axis is the start state.
        """
        if controls.dim() < 2:
            raise ValueError(f"controls must have shape (..., N, {CONTROL_DIM}), got {tuple(controls.shape)}")
        batch = torch.broadcast_shapes(state.shape[:-1], controls.shape[:-2])
        current = state.expand(*batch, state.shape[-1])
        states = [current]
        for control in controls.unbind(-2):
            current = self.step(current, control)
            states.append(current)
        return torch.stack(states, dim=-2)


@functools.lru_cache(maxsize=16)
def _cached_model(quadrotor: QuadrotorParams) -> QuadrotorTorch:
    return QuadrotorTorch(quadrotor)


def step_torch(states: torch.Tensor, controls: torch.Tensor, quadrotor: QuadrotorParams) -> torch.Tensor:
    """Batched, differentiable explicit-Euler step (see :class:`QuadrotorTorch`).

    Args:
        states: (..., 12) states [core frame], float32 or float64, any device.
        controls: (..., 4) rotor commands [-], same dtype and device; not clamped.
        quadrotor: model constants (the torch model built from them is cached).

    Returns:
        (..., 12) next states, dtype and device of the inputs.
    """
    return _cached_model(quadrotor).step(states, controls)


def rollout_torch(state: torch.Tensor, controls: torch.Tensor, quadrotor: QuadrotorParams) -> torch.Tensor:
    """Batched rollout: state (..., 12), controls (..., N, 4) -> states (..., N + 1, 12).

    See :meth:`QuadrotorTorch.rollout`.
    """
    return _cached_model(quadrotor).rollout(state, controls)
