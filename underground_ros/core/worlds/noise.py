"""Seeded, continuous value noise in metres, and the grid-sampling helpers the generators share.

The noise is a sum of octaves of *value noise*: each octave draws i.i.d. uniform values in
[-1, 1] on a coarse regular lattice (spacing ``cell_m / lacunarity**octave``) anchored at the
recipe's bounding box, and blends them with uniform cubic B-spline weights. The result is a
C2-continuous function of position [m] that depends only on the seed and the box in metres,
never on the voxel resolution, so a world sampled at 0.2 m and at 0.1 m has the same geometry.
Because B-spline weights are non-negative and sum to one, and the octave amplitudes are
normalised to sum to one, every value lies in [-1, 1]. Smoothing averages the lattice values, so
the spatial standard deviation is smaller (about 0.26 in 1-D, 0.18 in 2-D, 0.125 in 3-D for three
octaves); :attr:`NoiseField.std` gives it exactly, and :meth:`NoiseField.standard_grid` returns
the noise divided by it and clipped to +-3, so a recipe's amplitude is the *typical* (one-sigma)
displacement and three times it a hard bound.

Two ways of sampling give identical values:

* :meth:`NoiseField.sample` at scattered points (``scipy.ndimage.map_coordinates`` of order 3
  without prefilter, which is exactly the B-spline blend), and
* :meth:`NoiseField.sample_grid` on the tensor grid of per-axis coordinates (separable: one
  float32 matrix product per axis), which the world generators use.

:func:`sample_in_slabs` evaluates a boolean field over a large grid slab by slab along z so
that the float temporaries stay small (chamber at 0.1 m has about 43 M voxels).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

__all__ = [
    "NoiseField",
    "sample_in_slabs",
    "stamp_box",
    "enclose",
    "keep_largest_free_component",
    "smooth_min",
    "smoothstep",
]

_TAPS = 4
"""A cubic B-spline touches four lattice values per axis."""

_BSPLINE_SQUARED_WEIGHTS = 151.0 / 315.0
"""Mean over the fractional offset of the sum of squared cubic B-spline weights (= beta_7(0))."""

STANDARD_CLIP = 3.0
"""|standardised noise| is clipped here, so a recipe's amplitude times this bounds a displacement."""


def _bspline_weights(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Uniform cubic B-spline weights (4, n) for fractional offsets t in [0, 1)."""
    t2 = t * t
    t3 = t2 * t
    one_minus = 1.0 - t
    return np.stack(
        [
            one_minus**3 / 6.0,
            (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
            (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
            t3 / 6.0,
        ]
    )


class NoiseField:
    """Fractal value noise over an n-D box [m], values in [-1, 1].

    Args:
        seed: integer seed or a ``np.random.Generator`` to draw the lattice values from (a
            generator is advanced, so several fields drawn in a fixed order are independent and
            reproducible).
        lower_m: (d,) lower corner of the box where the noise is defined [m]; outside the box
            the lattice coordinate is clamped (the noise is continuous, not periodic).
        upper_m: (d,) upper corner [m].
        cell_m: lattice spacing of the first (coarsest) octave [m]: the feature size.
        octaves: number of octaves summed.
        persistence: amplitude ratio between successive octaves.
        lacunarity: frequency ratio between successive octaves.
    """

    def __init__(
        self,
        seed: int | np.random.Generator,
        lower_m: ArrayLike,
        upper_m: ArrayLike,
        cell_m: float,
        octaves: int = 1,
        persistence: float = 0.5,
        lacunarity: float = 2.0,
    ) -> None:
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.lower = np.atleast_1d(np.asarray(lower_m, dtype=np.float64))
        self.upper = np.atleast_1d(np.asarray(upper_m, dtype=np.float64))
        if self.lower.shape != self.upper.shape or np.any(self.upper <= self.lower):
            raise ValueError("noise box needs lower < upper with matching dimensions")
        if cell_m <= 0 or octaves < 1:
            raise ValueError("noise needs cell_m > 0 and octaves >= 1")
        self.dims = int(self.lower.size)
        amplitudes = persistence ** np.arange(octaves, dtype=np.float64)
        self.amplitudes = amplitudes / amplitudes.sum()
        self.cells = [cell_m / lacunarity**octave for octave in range(octaves)]
        self.lattices: list[NDArray[np.float32]] = []
        self.lattice_origins: list[NDArray[np.float64]] = []
        for cell in self.cells:
            # One lattice point below the box and two above it, so every point of the box has
            # its four taps inside the lattice.
            counts = np.ceil((self.upper - self.lower) / cell).astype(int) + _TAPS
            self.lattice_origins.append(self.lower - cell)
            self.lattices.append(rng.uniform(-1.0, 1.0, size=tuple(counts)).astype(np.float32))

    @property
    def std(self) -> float:
        """Spatial standard deviation of the noise (lattice values are uniform, variance 1/3)."""
        per_octave = (1.0 / 3.0) * _BSPLINE_SQUARED_WEIGHTS**self.dims
        return float(np.sqrt(per_octave * np.sum(self.amplitudes**2)))

    def standard_grid(self, *axes: ArrayLike) -> NDArray[np.float32]:
        """:meth:`sample_grid` divided by :attr:`std` and clipped to +-``STANDARD_CLIP``."""
        values = self.sample_grid(*axes)
        values *= np.float32(1.0 / self.std)
        return np.clip(values, -STANDARD_CLIP, STANDARD_CLIP, out=values)

    def _lattice_coordinates(
        self, octave: int, axis: int, values: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Continuous lattice coordinate of positions along ``axis``, clamped inside the lattice."""
        cell = self.cells[octave]
        count = self.lattices[octave].shape[axis]
        u = (np.asarray(values, dtype=np.float64) - self.lattice_origins[octave][axis]) / cell
        return np.clip(u, 1.0, count - 3.0)  # taps floor(u)-1 .. floor(u)+2 stay inside

    def _weight_matrix(self, octave: int, axis: int, values: NDArray[np.float64]) -> NDArray[np.float32]:
        """Dense (len(values), lattice count) B-spline weights: four non-zeros per row.

        A dense product lets BLAS do the blending, which beats four gathers by a wide margin.
        """
        count = self.lattices[octave].shape[axis]
        u = self._lattice_coordinates(octave, axis, values)
        base = np.minimum(np.floor(u).astype(np.int64), count - 3)
        taps = _bspline_weights(u - base)
        matrix = np.zeros((len(values), count), dtype=np.float32)
        rows = np.arange(len(values))
        for tap in range(_TAPS):
            matrix[rows, base - 1 + tap] = taps[tap]
        return matrix

    def sample(self, points: ArrayLike) -> NDArray[np.float32]:
        """Noise at scattered positions (..., d) [m] -> (...) float32 in [-1, 1]."""
        points = np.asarray(points, dtype=np.float64)
        if points.shape[-1] != self.dims:
            raise ValueError(f"points must have a last axis of length {self.dims}")
        flat = points.reshape(-1, self.dims)
        total = np.zeros(flat.shape[0], dtype=np.float64)
        for octave, (lattice, amplitude) in enumerate(zip(self.lattices, self.amplitudes, strict=True)):
            coordinates = np.stack(
                [self._lattice_coordinates(octave, axis, flat[:, axis]) for axis in range(self.dims)]
            )
            values = ndimage.map_coordinates(
                lattice.astype(np.float64), coordinates, order=3, prefilter=False, mode="nearest"
            )
            total += amplitude * values
        return total.reshape(points.shape[:-1]).astype(np.float32)

    def sample_grid(self, *axes: ArrayLike) -> NDArray[np.float32]:
        """Noise on the tensor grid of per-axis coordinates [m] -> float32 (len(a0), len(a1), ...).

        Separable evaluation: the lattice is contracted with the B-spline weights of one axis at a
        time (a matrix product), last axis first, so the cost is small per output value.
        """
        if len(axes) != self.dims:
            raise ValueError(f"expected {self.dims} axes, got {len(axes)}")
        axes_f = [np.atleast_1d(np.asarray(axis, dtype=np.float64)) for axis in axes]
        # Contract every axis but the first per octave; then one product with the first axis'
        # weights (amplitudes folded in), stacked over octaves, sums the octaves for free.
        partials = []
        first_weights = []
        for octave, (lattice, amplitude) in enumerate(zip(self.lattices, self.amplitudes, strict=True)):
            field: NDArray[np.float32] = lattice
            for axis in reversed(range(1, self.dims)):
                weights = self._weight_matrix(octave, axis, axes_f[axis])
                field = np.moveaxis(np.tensordot(weights, field, axes=([1], [axis])), 0, axis)
            partials.append(np.ascontiguousarray(field).reshape(field.shape[0], -1))
            first_weights.append(self._weight_matrix(octave, 0, axes_f[0]) * np.float32(amplitude))
        total = np.concatenate(first_weights, axis=1) @ np.concatenate(partials, axis=0)
        return total.reshape(tuple(len(axis) for axis in axes_f))


def smoothstep(edge0: float, edge1: float, values: NDArray[np.floating]) -> NDArray[np.floating]:
    """Hermite step: 0 below ``edge0``, 1 above ``edge1``, C1 in between (same dtype)."""
    t = np.clip((values - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def smooth_min(a: NDArray[np.floating], b: NDArray[np.floating], blend_m: float) -> NDArray[np.floating]:
    """Polynomial smooth minimum of two signed fields: a union whose seam is rounded by ``blend_m``."""
    if blend_m <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / blend_m, 0.0, 1.0)
    return b + (a - b) * h - blend_m * h * (1.0 - h)


def sample_in_slabs(
    axes: Sequence[NDArray[np.float64]],
    slab_fn: Callable[[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]], NDArray[np.bool_]],
    slab_voxels: int = 2_000_000,
) -> NDArray[np.bool_]:
    """Evaluate a boolean field over the grid ``axes`` (x, y, z) one z-slab at a time.

    Args:
        axes: voxel-centre coordinates along x, y, z [m].
        slab_fn: called as ``slab_fn(x, y, z)`` with float32 arrays shaped (nx, 1, 1), (1, ny, 1)
            and (1, 1, nz_slab); returns a bool array broadcastable to (nx, ny, nz_slab).
        slab_voxels: rough number of voxels evaluated per call (bounds the float temporaries).

    Returns:
        (nx, ny, nz) bool.
    """
    x_axis, y_axis, z_axis = (np.asarray(axis) for axis in axes)
    nx, ny, nz = len(x_axis), len(y_axis), len(z_axis)
    out = np.empty((nx, ny, nz), dtype=np.bool_)
    step = max(1, slab_voxels // max(1, nx * ny))
    x = x_axis.astype(np.float32).reshape(-1, 1, 1)
    y = y_axis.astype(np.float32).reshape(1, -1, 1)
    for start in range(0, nz, step):
        stop = min(nz, start + step)
        z = z_axis[start:stop].astype(np.float32).reshape(1, 1, -1)
        out[:, :, start:stop] = slab_fn(x, y, z)
    return out


def stamp_box(
    occupied: NDArray[np.bool_],
    axes: Sequence[NDArray[np.float64]],
    lower_m: ArrayLike,
    upper_m: ArrayLike,
    solid_fn: Callable[[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]], NDArray[np.bool_]],
) -> None:
    """OR a small solid object into ``occupied`` (in place), evaluating it only inside its box.

    Args:
        occupied: (nx, ny, nz) bool occupancy over the grid ``axes``.
        axes: voxel-centre coordinates along x, y, z [m].
        lower_m, upper_m: the object's bounding box [m]; voxels outside it are untouched.
        solid_fn: ``solid_fn(x, y, z)`` on float32 arrays (n, 1, 1), (1, m, 1), (1, 1, k) ->
            bool, True inside the object.
    """
    lower = np.asarray(lower_m, dtype=np.float64)
    upper = np.asarray(upper_m, dtype=np.float64)
    slices = []
    for axis in range(3):
        coordinates = np.asarray(axes[axis])
        start = int(np.searchsorted(coordinates, lower[axis], side="left"))
        stop = int(np.searchsorted(coordinates, upper[axis], side="right"))
        if stop <= start:
            return
        slices.append(slice(start, stop))
    x = np.asarray(axes[0])[slices[0]].astype(np.float32).reshape(-1, 1, 1)
    y = np.asarray(axes[1])[slices[1]].astype(np.float32).reshape(1, -1, 1)
    z = np.asarray(axes[2])[slices[2]].astype(np.float32).reshape(1, 1, -1)
    region = occupied[slices[0], slices[1], slices[2]]
    region |= np.broadcast_to(solid_fn(x, y, z), region.shape)


def enclose(
    occupied: NDArray[np.bool_], axes: Sequence[NDArray[np.float64]], lower_m: ArrayLike, upper_m: ArrayLike
) -> None:
    """Mark every voxel whose centre lies outside the box [lower, upper] [m] as rock (in place)."""
    lower = np.asarray(lower_m, dtype=np.float64)
    upper = np.asarray(upper_m, dtype=np.float64)
    for axis in range(3):
        coordinates = np.asarray(axes[axis])
        outside = (coordinates < lower[axis]) | (coordinates > upper[axis])
        index: list[slice | NDArray[np.bool_]] = [slice(None)] * 3
        index[axis] = outside
        occupied[tuple(index)] = True


def keep_largest_free_component(occupied: NDArray[np.bool_]) -> int:
    """Fill every free pocket not face-connected to the largest free region (in place).

    Noise can leave a few isolated bubbles of free space behind a wall; a vehicle could never
    reach them, and tasks must not be drawn inside them.

    Returns:
        The number of free voxels that were filled.
    """
    labels, count = ndimage.label(~occupied)
    if count <= 1:
        return 0
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    keep = int(np.argmax(sizes))
    filled = int(sizes.sum() - sizes[keep])
    occupied |= labels != keep
    return filled
