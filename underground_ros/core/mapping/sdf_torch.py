"""The signed distance field of :mod:`underground_ros.core.mapping.sdf` as a torch tensor, for batched, differentiable queries.

The same trilinear interpolant as :meth:`SignedDistanceField.query` (outside the grid is rock),
for the learned parts: the VAE's patches and the differentiable trajectory cost.
"""

from __future__ import annotations

import torch

from underground_ros.core.mapping.sdf import SignedDistanceField, patch_offsets

__all__ = ["TorchSdf"]


class TorchSdf:
    """The same field as a torch tensor, for batched queries on the controllers' hot path.

    Args:
        field: the numpy field.
        dtype: floating dtype of the queries and results.
        device: where the tensor lives.
    """

    def __init__(self, field: SignedDistanceField, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu"):
        self.field = field
        self.dtype = dtype
        self.device = torch.device(device)
        self._values = torch.as_tensor(field.values, dtype=dtype, device=self.device).contiguous()
        self._flat = self._values.reshape(-1)
        shape = field.shape
        self._shape = torch.tensor(shape, device=self.device)
        self._strides = torch.tensor([shape[1] * shape[2], shape[2], 1], device=self.device)
        self._max_base = torch.clamp(self._shape - 2, min=0)
        self._origin = torch.as_tensor(field.origin, dtype=dtype, device=self.device)
        self._upper = torch.as_tensor(field.upper, dtype=dtype, device=self.device)
        self._inverse_resolution = 1.0 / field.resolution
        corner_offsets = torch.tensor([[a, b, c] for a in range(2) for b in range(2) for c in range(2)], device=self.device)
        self._corner_linear = (corner_offsets * self._strides).sum(-1)[None, :]

    @classmethod
    def of(cls, sdf: SignedDistanceField | TorchSdf, dtype: torch.dtype = torch.float32) -> TorchSdf:
        """``sdf`` itself when it is already a torch field of ``dtype``, else a torch field of its values."""
        if isinstance(sdf, TorchSdf):
            return sdf if sdf.dtype == dtype else cls(sdf.field, dtype, sdf.device)
        return cls(sdf, dtype)

    def _corners(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Clamped points, the 8 corner values (N, 2, 2, 2) and cell fractions (N, 3) of (N, 3) points."""
        clamped = torch.maximum(torch.minimum(points, self._upper), self._origin)
        coords = (clamped - self._origin) * self._inverse_resolution
        base = torch.minimum(coords.detach().floor().long().clamp_(min=0), self._max_base)
        frac = coords - base.to(self.dtype)
        linear = (base * self._strides).sum(-1)
        corner = self._flat[linear[:, None] + self._corner_linear].reshape(-1, 2, 2, 2)
        return clamped, corner, frac, coords

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance (...) [m] at positions (..., 3) [m; core NED]; differentiable in points.

        This is the controllers' hot path: values only, one gather of the 8 cell corners.
        """
        leading = points.shape[:-1]
        flat = points.reshape(-1, 3).to(self.dtype)
        clamped, corner, frac, _ = self._corners(flat)
        fx, fy, fz = frac.unbind(-1)
        # corner[n, a, b, c]: a, b, c index the x, y, z neighbours.
        along_z = torch.lerp(corner[..., 0], corner[..., 1], fz[:, None, None])
        along_yz = torch.lerp(along_z[..., 0], along_z[..., 1], fy[:, None])
        distance = torch.lerp(along_yz[:, 0], along_yz[:, 1], fx)
        distance = distance - torch.linalg.vector_norm(flat - clamped, dim=-1)
        return distance.reshape(leading)

    def interpolate(self, points: torch.Tensor) -> torch.Tensor:
        """The trilinear interpolant (...) at positions (..., 3) clamped to the grid, without the outside term.

        For node grids that are not distances to rock (a goal's detour field,
        :class:`underground_ros.core.planning.geodesic.GoalDetourField`, which this class also wraps).
        """
        leading = points.shape[:-1]
        _, corner, frac, _ = self._corners(points.reshape(-1, 3).to(self.dtype))
        fx, fy, fz = frac.unbind(-1)
        along_z = torch.lerp(corner[..., 0], corner[..., 1], fz[:, None, None])
        along_yz = torch.lerp(along_z[..., 0], along_z[..., 1], fy[:, None])
        return torch.lerp(along_yz[:, 0], along_yz[:, 1], fx).reshape(leading)

    def query_with_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Distance (...) [m] and gradient (..., 3) of the trilinear interpolant.

        The distance is built from differentiable tensor operations, so autograd through it
        agrees with the returned analytic gradient.
        """
        leading = points.shape[:-1]
        flat = points.reshape(-1, 3).to(self.dtype)
        clamped, corner, frac, _ = self._corners(flat)
        fx, fy, fz = frac.unbind(-1)
        along_z = torch.lerp(corner[..., 0], corner[..., 1], fz[:, None, None])  # (N, 2, 2)
        along_yz = torch.lerp(along_z[..., 0], along_z[..., 1], fy[:, None])  # (N, 2)
        distance = torch.lerp(along_yz[:, 0], along_yz[:, 1], fx)
        grad_x = along_yz[:, 1] - along_yz[:, 0]
        grad_y_at_x = along_z[..., 1] - along_z[..., 0]  # (N, 2)
        grad_y = torch.lerp(grad_y_at_x[:, 0], grad_y_at_x[:, 1], fx)
        d_dz = corner[..., 1] - corner[..., 0]  # (N, 2, 2)
        grad_z_at_x = torch.lerp(d_dz[..., 0], d_dz[..., 1], fy[:, None])  # (N, 2)
        grad_z = torch.lerp(grad_z_at_x[:, 0], grad_z_at_x[:, 1], fx)
        gradient = torch.stack([grad_x, grad_y, grad_z], dim=-1) * self._inverse_resolution
        excess = flat - clamped
        outside = torch.linalg.vector_norm(excess, dim=-1)
        distance = distance - outside
        is_clamped = excess != 0
        # A unit denominator inside the grid (where excess is 0): dividing by a tiny one would
        # give autograd an infinite factor, and inf * 0 = nan in the braking term's gradient.
        direction = excess / torch.where(outside > 0, outside, torch.ones_like(outside))[:, None]
        gradient = torch.where(is_clamped, torch.zeros_like(gradient), gradient) - direction
        return distance.reshape(leading), gradient.reshape(*leading, 3)

    def patches(self, centers: torch.Tensor, size_m: float, points_per_axis: int) -> torch.Tensor:
        """Signed-distance patches (B, n, n, n) [m] centred at positions (B, 3) [m; core NED]."""
        offsets = torch.as_tensor(patch_offsets(size_m, points_per_axis), dtype=self.dtype, device=self.device)
        points = centers.to(self.dtype)[:, None, None, None, :] + offsets
        return self.query(points)
