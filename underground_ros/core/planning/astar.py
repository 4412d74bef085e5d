r"""A* shortest path on the voxel map dilated by the vehicle radius (paper, section "Sequential
Convex Programming for Trajectory Optimization").

Problem: on the graph whose nodes are the free voxels of the *dilated* map (a voxel is blocked
when the signed distance at its centre is at most the vehicle radius ``r``, i.e.
:meth:`SignedDistanceField.dilated_occupancy`), with 26-connected edges of Euclidean length
(1, sqrt 2 or sqrt 3 voxels times the resolution), find::

    minimise   sum_i |c_{i+1} - c_i|    over voxel sequences c_0 = snap(start), ..., c_M = snap(goal)

The heuristic is the 3-D octile distance (the exact obstacle-free 26-connected distance), so it
is admissible and consistent and the returned voxel path is a shortest one.

Implementation: the search runs in numba on the flattened blocked array (flat indices, a binary
heap of interleaved (f, g, node) rows with lazy deletion, re-opening when a cheaper route is
found; per voxel only the cost and a one-byte parent direction are stored).
Keys are ``f`` rounded down to ``1e-9`` voxel and ties are broken towards larger ``g`` (nodes
nearer the goal), which keeps the expansions few on the many equal-cost octile paths; the
rounding costs at most ``1e-9`` voxel of optimality. The compiled search is cached on disk
(``cache=True``): the first process after a change to this file pays the compile (about 5 s of
CPU), later ones load it (well under 1 s).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from underground_ros.core.errors import InputError, format_point
from underground_ros.core.mapping.sdf import SignedDistanceField

__all__ = ["AstarPlanner", "AstarResult", "NoPathError", "plan_astar"]

_SQRT2 = math.sqrt(2.0)
_SQRT3 = math.sqrt(3.0)
_QUANTUM = 1e-9  # key rounding [voxel]: optimality is kept to within this
_IMPROVE = 1e-12  # a route must be this much cheaper [voxel] to replace the known one


class NoPathError(InputError):
    """Start and goal are both free but no collision-free voxel path joins them."""


@dataclasses.dataclass(frozen=True, eq=False)
class AstarResult:
    """A shortest path on the dilated voxel map.

    Attributes:
        positions: (N, 3) the exact start, the centres of the path's voxels, the exact goal
            [m; core NED]; a centre that coincides with the start or goal is not repeated.
        indices: (M, 3) int64 voxel indices of the path, start voxel to goal voxel; consecutive
            rows are 26-neighbours.
        length_m: length of the polyline ``positions`` [m].
        expanded: nodes taken off the open list and expanded.
        seconds: wall time of the whole plan (snapping, search, reconstruction) [s].
    """

    positions: NDArray[np.float64]
    indices: NDArray[np.int64]
    length_m: float
    expanded: int
    seconds: float


# --- numba core -------------------------------------------------------------------------------


@numba.njit(cache=True)
def _heap_push(heap, size, key, g, node):
    """Insert (key, g, node) into the binary heap of ``size`` rows (key, g, node); returns the new size.

    Order: smaller key first, then larger g. Rows are interleaved, so an entry is one memory access.
    """
    i = size
    while i > 0:
        up = (i - 1) >> 1
        up_key = heap[up, 0]
        if key < up_key or (key == up_key and g > heap[up, 1]):
            heap[i, 0] = up_key
            heap[i, 1] = heap[up, 1]
            heap[i, 2] = heap[up, 2]
            i = up
        else:
            break
    heap[i, 0] = key
    heap[i, 1] = g
    heap[i, 2] = node
    return size + 1


@numba.njit(cache=True)
def _heap_pop(heap, size):
    """Remove the top row (read it first); returns the new size."""
    size -= 1
    key = heap[size, 0]
    g = heap[size, 1]
    node = heap[size, 2]
    i = 0
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        right = child + 1
        if right < size:
            right_key = heap[right, 0]
            if right_key < heap[child, 0] or (right_key == heap[child, 0] and heap[right, 1] > heap[child, 1]):
                child = right
        child_key = heap[child, 0]
        if child_key < key or (child_key == key and heap[child, 1] > g):
            heap[i, 0] = child_key
            heap[i, 1] = heap[child, 1]
            heap[i, 2] = heap[child, 2]
            i = child
        else:
            break
    heap[i, 0] = key
    heap[i, 1] = g
    heap[i, 2] = node
    return size


@numba.njit(cache=True)
def neighbour_steps() -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:  # pragma: no cover - compiled
    """The 26 neighbour offsets (d_i, d_j, d_k) in a fixed order and their lengths [voxel]."""
    d_i = np.empty(26, dtype=np.int64)
    d_j = np.empty(26, dtype=np.int64)
    d_k = np.empty(26, dtype=np.int64)
    step = np.empty(26, dtype=np.float64)
    count = 0
    for a in range(-1, 2):
        for b in range(-1, 2):
            for c in range(-1, 2):
                if a == 0 and b == 0 and c == 0:
                    continue
                d_i[count] = a
                d_j[count] = b
                d_k[count] = c
                step[count] = math.sqrt(a * a + b * b + c * c)
                count += 1
    return d_i, d_j, d_k, step


@numba.njit(cache=True)
def _octile(di, dj, dk):
    """Obstacle-free 26-connected distance [voxel] of an index offset."""
    a = abs(di)
    b = abs(dj)
    c = abs(dk)
    if a > b:
        a, b = b, a
    if b > c:
        b, c = c, b
    if a > b:
        a, b = b, a
    return (_SQRT3 - _SQRT2) * a + (_SQRT2 - 1.0) * b + c


@numba.njit(cache=True)
def _astar_search(blocked, nx, ny, nz, start, goal):
    """A* over flat voxel indices of a C-ordered (nx, ny, nz) grid.

    Args:
        blocked: (nx * ny * nz,) uint8, nonzero where a vehicle centre may not go.
        start, goal: flat indices of free voxels.

    Returns:
        (path, cost, expanded): flat indices start..goal (empty when unreachable), path cost
        [voxel] (inf when unreachable) and the number of expanded nodes.
    """
    n = nx * ny * nz
    came_from = np.full(n, 255, dtype=np.uint8)  # step index from the parent; 255 unseen, 26 start
    g_cost = np.empty(n, dtype=np.float64)  # valid where seen
    stride_i = ny * nz
    d_i, d_j, d_k, step = neighbour_steps()
    offset = d_i * stride_i + d_j * nz + d_k
    goal_i = goal // stride_i
    goal_j = (goal - goal_i * stride_i) // nz
    goal_k = goal - goal_i * stride_i - goal_j * nz
    start_i = start // stride_i
    start_j = (start - start_i * stride_i) // nz
    start_k = start - start_i * stride_i - start_j * nz
    inverse_quantum = 1.0 / _QUANTUM

    capacity = 4096
    heap = np.empty((capacity, 3), dtype=np.float64)
    came_from[start] = 26
    g_cost[start] = 0.0
    start_key = np.floor(_octile(start_i - goal_i, start_j - goal_j, start_k - goal_k) * inverse_quantum)
    size = _heap_push(heap, 0, start_key, 0.0, start)
    expanded = 0
    found = False
    while size > 0:
        g_node = heap[0, 1]
        node = np.int64(heap[0, 2])
        size = _heap_pop(heap, size)
        if g_node > g_cost[node]:
            continue  # stale entry: a cheaper route was pushed later
        expanded += 1
        if node == goal:
            found = True
            break
        i = node // stride_i
        j = (node - i * stride_i) // nz
        k = node - i * stride_i - j * nz
        interior = 0 < i < nx - 1 and 0 < j < ny - 1 and 0 < k < nz - 1
        for d in range(26):
            ii = i + d_i[d]
            jj = j + d_j[d]
            kk = k + d_k[d]
            if not interior and (ii < 0 or ii >= nx or jj < 0 or jj >= ny or kk < 0 or kk >= nz):
                continue
            neighbour = node + offset[d]
            if blocked[neighbour]:
                continue
            g_new = g_node + step[d]
            if came_from[neighbour] == 255 or g_new < g_cost[neighbour] - _IMPROVE:
                came_from[neighbour] = d
                g_cost[neighbour] = g_new
                key = np.floor((g_new + _octile(ii - goal_i, jj - goal_j, kk - goal_k)) * inverse_quantum)
                if size == capacity:
                    capacity *= 2
                    grown = np.empty((capacity, 3), dtype=np.float64)
                    grown[:size] = heap[:size]
                    heap = grown
                size = _heap_push(heap, size, key, g_new, neighbour)
    if not found:
        return np.empty(0, dtype=np.int64), np.inf, expanded
    length = 1
    node = goal
    while came_from[node] != 26:
        node = node - offset[came_from[node]]
        length += 1
    path = np.empty(length, dtype=np.int64)
    node = goal
    for position in range(length - 1, -1, -1):
        path[position] = node
        if position > 0:
            node = node - offset[came_from[node]]
    return path, g_cost[goal], expanded


# --- Python interface ---------------------------------------------------------------------------


class AstarPlanner:
    """A* on one map and vehicle radius; the dilated map is computed once for many plans.

    Args:
        sdf: the map's signed distance field [m; core NED].
        vehicle_radius: ``r`` [m]: a voxel is blocked when the distance at its centre is <= r.
    """

    def __init__(self, sdf: SignedDistanceField, vehicle_radius: float):
        if not vehicle_radius >= 0:
            raise InputError(f"vehicle radius must be >= 0 m, got {vehicle_radius}")
        self.sdf = sdf
        self.vehicle_radius = float(vehicle_radius)
        self._blocked = np.ascontiguousarray(sdf.dilated_occupancy(self.vehicle_radius))
        self._blocked_flat = self._blocked.reshape(-1).view(np.uint8)

    @property
    def blocked(self) -> NDArray[np.bool_]:
        """(nx, ny, nz) bool: voxels a vehicle centre may not occupy (the dilated map)."""
        return self._blocked

    def _snap(self, point: ArrayLike, name: str) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """The point (3,) and the free voxel index (3,) it starts from; InputError if not free."""
        sdf = self.sdf
        position = np.asarray(point, dtype=np.float64).reshape(-1)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            raise InputError(f"{name} must be 3 finite coordinates [m], got {np.asarray(point).tolist()}")
        shape = np.array(sdf.shape)
        lower = sdf.origin - 0.5 * sdf.resolution
        upper = sdf.origin + (shape - 0.5) * sdf.resolution
        where = format_point(position)
        if np.any(position < lower) or np.any(position >= upper):
            raise InputError(
                f"{name} {where} m lies outside the map (box {format_point(lower)} to {format_point(upper)} m)"
            )
        clearance = float(sdf.query(position))
        if clearance <= 0.0:
            raise InputError(f"{name} {where} m is inside rock (signed distance {clearance:.3f} m)")
        if clearance <= self.vehicle_radius:
            raise InputError(
                f"{name} {where} m is within the vehicle radius {self.vehicle_radius:.3f} m of rock "
                f"(clearance {clearance:.3f} m)"
            )
        index = np.minimum(np.floor((position - lower) / sdf.resolution).astype(np.int64), shape - 1)
        if not self._blocked[tuple(index)]:
            return position, index
        # The point is free but its voxel's centre is not: take the nearest free neighbour.
        offsets = np.stack(np.meshgrid(*([np.arange(-1, 2)] * 3), indexing="ij"), axis=-1).reshape(-1, 3)
        candidates = index + offsets
        candidates = candidates[np.all((candidates >= 0) & (candidates < shape), axis=1)]
        candidates = candidates[~self._blocked[candidates[:, 0], candidates[:, 1], candidates[:, 2]]]
        if len(candidates) == 0:
            raise InputError(
                f"{name} {where} m has no free voxel within one voxel on the map dilated by "
                f"{self.vehicle_radius:.3f} m"
            )
        centres = sdf.origin + candidates * sdf.resolution
        return position, candidates[int(np.argmin(np.linalg.norm(centres - position, axis=1)))]

    def plan(self, start: ArrayLike, goal: ArrayLike) -> AstarResult:
        """Shortest collision-free voxel path from ``start`` to ``goal`` [m; core NED].

        Raises:
            InputError: start or goal outside the map, in rock, or within the vehicle radius of rock.
            NoPathError: both are free but not connected on the dilated map.
        """
        began = time.perf_counter()
        start_position, start_index = self._snap(start, "start")
        goal_position, goal_index = self._snap(goal, "goal")
        nx, ny, nz = self.sdf.shape
        flat_start = int(np.ravel_multi_index(tuple(start_index), (nx, ny, nz)))
        flat_goal = int(np.ravel_multi_index(tuple(goal_index), (nx, ny, nz)))
        path, _, expanded = _astar_search(self._blocked_flat, nx, ny, nz, flat_start, flat_goal)
        if len(path) == 0:
            raise NoPathError(
                f"no collision-free path from start {format_point(start_position)} m to goal "
                f"{format_point(goal_position)} m (map dilated by {self.vehicle_radius:.3f} m)"
            )
        indices = np.stack(np.unravel_index(path, (nx, ny, nz)), axis=-1).astype(np.int64)
        centres = self.sdf.origin + indices * self.sdf.resolution
        if np.allclose(centres[0], start_position, rtol=0.0, atol=1e-12):
            centres = centres[1:]
        if len(centres) and np.allclose(centres[-1], goal_position, rtol=0.0, atol=1e-12):
            centres = centres[:-1]
        positions = np.concatenate([start_position[None], centres, goal_position[None]], axis=0)
        length = float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
        return AstarResult(
            positions=positions,
            indices=indices,
            length_m=length,
            expanded=int(expanded),
            seconds=time.perf_counter() - began,
        )


def plan_astar(sdf: SignedDistanceField, start: ArrayLike, goal: ArrayLike, vehicle_radius: float) -> AstarResult:
    """One A* plan; see :meth:`AstarPlanner.plan` (build an :class:`AstarPlanner` to plan many)."""
    return AstarPlanner(sdf, vehicle_radius).plan(start, goal)
