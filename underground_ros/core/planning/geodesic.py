r"""Distance to a goal through free space, as a field the sampling controllers' cost can query.

A Euclidean goal term has a local minimum wherever rock stands between the vehicle and the
goal (a junction's far wall, the back of Block's cube): every rollout that turns away from the
goal costs more, so MPPI stalls there. The geodesic distance G(p), the length of the shortest
collision-free path from p to the goal, has no such minimum. It is computed once per goal:

    G = Dijkstra from the goal over the nodes of a coarse grid (every ``stride``-th voxel of the
        SDF), 26-connected with edges of Euclidean length, on the nodes with phi > r (the map
        dilated by the vehicle radius, the same rule as :mod:`astar`).

The cost does not use G itself but its **detour** over the obstacle-free 26-connected
(octile) distance O from the seed node:

    E(node) = G(node) - O(node - seed) >= 0        [m]

E is exactly 0 wherever the octile paths to the goal are unobstructed (the grid metric's
direction-dependent error of up to about 10% cancels) and equals the extra length rock forces
everywhere else. The goal term adds E, interpolated trilinearly, to the exact smooth Euclidean
distance, so it stays exact and smooth near the goal. Nodes the search cannot reach (rock,
the dilated margin, pockets cut off from the goal) take the value of the nearest reached node,
which keeps the interpolant continuous up to the walls; the collision terms charge being there.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from underground_ros.core.errors import InputError, format_point
from underground_ros.core.mapping.sdf import SignedDistanceField, trilinear_at
from underground_ros.core.planning.astar import _heap_pop, _heap_push, _octile, neighbour_steps

__all__ = ["GoalDetourCache", "GoalDetourField", "goal_detour_field", "geodesic_distances", "detour_at"]


@dataclasses.dataclass(frozen=True, eq=False)
class GoalDetourField:
    """Detour E [m] of the free-space path to one goal over the octile distance, on a coarse grid.

    Attributes:
        values: (nx, ny, nz) float32 detour [m] at the grid's nodes.
        origin: (3,) position of node (0, 0, 0) [m; core NED].
        resolution: node spacing [m].
        goal: (3,) the goal [m; core NED].
        reachable_fraction: share of the free (phi > r) nodes the search reached [-].
    """

    values: NDArray[np.float32]
    origin: NDArray[np.float64]
    resolution: float
    goal: NDArray[np.float64]
    reachable_fraction: float

    @property
    def shape(self) -> tuple[int, int, int]:
        """Node counts (nx, ny, nz)."""
        return tuple(int(n) for n in self.values.shape)  # type: ignore[return-value]

    @property
    def upper(self) -> NDArray[np.float64]:
        """Position of the last node [m; core NED]: queries are clamped to [origin, upper]."""
        return self.origin + (np.array(self.shape) - 1) * self.resolution

    def query(self, points: ArrayLike) -> NDArray[np.float64]:
        """Trilinear detour E (...) [m] at positions (..., 3) [m; core NED], clamped to the grid."""
        points = np.asarray(points, dtype=np.float64)
        flat = points.reshape(-1, 3)
        out = np.empty(len(flat))
        for n in range(len(flat)):
            out[n] = detour_at(self.values, self.origin, 1.0 / self.resolution, flat[n, 0], flat[n, 1], flat[n, 2])
        return out.reshape(points.shape[:-1])


@numba.njit(cache=True, inline="always")
def detour_at(values: NDArray[np.float32], origin: NDArray[np.float64], inverse_resolution: float,
              x: float, y: float, z: float) -> float:  # pragma: no cover - compiled
    """Trilinear value of a node grid at (x, y, z) [m], the point clamped to the grid's box.

    The same cell arithmetic as :func:`underground_ros.core.mapping.sdf.distance_at`, without its
    outside-the-grid term (a detour is not a distance to rock).
    """
    return trilinear_at(values, origin, inverse_resolution, x, y, z)[0]


@numba.njit(cache=True)
def _dijkstra(blocked: NDArray[np.uint8], nx: int, ny: int, nz: int, seed: int) -> NDArray[np.float64]:  # pragma: no cover - compiled
    """Shortest 26-connected path lengths [node] from flat node ``seed`` to every node (inf: unreached)."""
    n = nx * ny * nz
    distance = np.full(n, np.inf)
    stride_i = ny * nz
    d_i, d_j, d_k, step = neighbour_steps()
    heap = np.empty((4096, 3), dtype=np.float64)
    distance[seed] = 0.0
    size = _heap_push(heap, 0, 0.0, 0.0, seed)
    while size > 0:
        g_node = heap[0, 1]
        node = np.int64(heap[0, 2])
        size = _heap_pop(heap, size)
        if g_node > distance[node]:
            continue  # stale entry
        i = node // stride_i
        j = (node - i * stride_i) // nz
        k = node - i * stride_i - j * nz
        for e in range(26):
            ni, nj, nk = i + d_i[e], j + d_j[e], k + d_k[e]
            if ni < 0 or nj < 0 or nk < 0 or ni >= nx or nj >= ny or nk >= nz:
                continue
            neighbour = ni * stride_i + nj * nz + nk
            if blocked[neighbour]:
                continue
            candidate = g_node + step[e]
            if candidate < distance[neighbour] - 1e-12:
                distance[neighbour] = candidate
                if size == heap.shape[0]:
                    grown = np.empty((2 * heap.shape[0], 3), dtype=np.float64)
                    grown[:size] = heap[:size]
                    heap = grown
                size = _heap_push(heap, size, candidate, candidate, neighbour)
    return distance


@numba.njit(cache=True)
def _octile_from(nx: int, ny: int, nz: int, si: int, sj: int, sk: int) -> NDArray[np.float64]:  # pragma: no cover - compiled
    """Obstacle-free 26-connected distance [node] of every node from node (si, sj, sk)."""
    out = np.empty((nx, ny, nz))
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                out[i, j, k] = _octile(i - si, j - sj, k - sk)
    return out


def _coarse_nodes(field: SignedDistanceField, stride: int) -> tuple[NDArray[np.float32], NDArray[np.float64], float]:
    """Signed distances at every ``stride``-th voxel centre, their origin and spacing."""
    return field.values[::stride, ::stride, ::stride], np.asarray(field.origin, dtype=np.float64), field.resolution * stride


def geodesic_distances(field: SignedDistanceField, goal: ArrayLike, radius: float, stride: int = 1
                       ) -> tuple[NDArray[np.float64], tuple[int, int, int]]:
    """Free-space path lengths G [m] from the goal to every coarse node (inf where unreached), and the seed node.

    Args:
        field: the map.
        goal: (3,) [m; core NED], with phi(goal) > radius.
        radius: the vehicle radius r [m]: nodes with phi <= r are blocked.
        stride: node spacing in voxels.

    Raises:
        InputError: when no free node lies in the goal's cell.
    """
    goal = np.asarray(goal, dtype=np.float64).reshape(3)
    values, origin, spacing = _coarse_nodes(field, stride)
    blocked = values <= radius
    shape = values.shape
    cell = np.floor((goal - origin) / spacing).astype(np.int64)
    corners = np.array([[a, b, c] for a in range(2) for b in range(2) for c in range(2)]) + cell
    corners = corners[np.all((corners >= 0) & (corners < np.array(shape)), axis=1)]
    free = [tuple(int(v) for v in corner) for corner in corners if not blocked[tuple(corner)]]
    if not free:
        raise InputError(f"goal {format_point(goal)} has no free node of the {spacing:.2f} m geodesic grid around it")
    seed = min(free, key=lambda node: float(np.linalg.norm(origin + np.array(node) * spacing - goal)))
    flat_seed = int(np.ravel_multi_index(seed, shape))
    lengths = _dijkstra(np.ascontiguousarray(blocked, dtype=np.uint8).reshape(-1), *shape, flat_seed)
    return lengths.reshape(shape) * spacing, seed


def goal_detour_field(field: SignedDistanceField, goal: ArrayLike, radius: float, stride: int = 2) -> GoalDetourField:
    """The detour field E of ``goal`` (see the module docstring).

    Args:
        field: the map.
        goal: (3,) [m; core NED], with phi(goal) > radius.
        radius: the vehicle radius r [m].
        stride: node spacing in voxels (2 on a 0.2 m map: 0.4 m nodes, an eighth of the voxels).
    """
    lengths, seed = geodesic_distances(field, goal, radius, stride)
    values, origin, spacing = _coarse_nodes(field, stride)
    shape = values.shape
    reached = np.isfinite(lengths)
    detour = lengths - _octile_from(*shape, *seed) * spacing
    # Round-off may leave -1e-12 where the two metrics agree.
    detour = np.maximum(np.where(reached, detour, 0.0), 0.0)
    nearest = ndimage.distance_transform_edt(~reached, return_distances=False, return_indices=True)
    detour = detour[tuple(nearest)]
    free = values > radius
    return GoalDetourField(
        values=np.ascontiguousarray(detour, dtype=np.float32), origin=origin.copy(), resolution=spacing,
        goal=np.asarray(goal, dtype=np.float64).reshape(3).copy(),
        reachable_fraction=float(reached[free].mean()) if free.any() else 0.0,
    )


class GoalDetourCache:
    """Detour fields of recently used goals, stacked for the fused kernel (least recently used goes first).

    Args:
        field: the map.
        radius: the vehicle radius r [m].
        stride: node spacing of the search, in map voxels.
        capacity: goals kept at once (one (nx, ny, nz) float32 grid each).
    """

    def __init__(self, field: SignedDistanceField, radius: float, stride: int, capacity: int = 4):
        if capacity < 1:
            raise ValueError("capacity must be at least 1")
        self.field = field
        self.radius = float(radius)
        self.stride = int(stride)
        self.capacity = int(capacity)
        values, self.origin, self.resolution = _coarse_nodes(field, self.stride)
        self.stack = np.zeros((self.capacity, *values.shape), dtype=np.float32)
        """(capacity, nx, ny, nz) the cached detours [m]; row i belongs to the goal in slot i."""
        self._slots: OrderedDict[bytes, int] = OrderedDict()
        self.computed = 0
        """Searches run so far (a measure of the cache's misses)."""

    def indices(self, goals: ArrayLike) -> NDArray[np.int64]:
        """Row of ``stack`` for each goal (S, 3) [m; core NED], computing the missing ones.

        Raises:
            ValueError: when one call needs more distinct goals than the capacity.
            InputError: for a goal with no free node around it.
        """
        goals = np.ascontiguousarray(np.asarray(goals, dtype=np.float64).reshape(-1, 3))
        keys = [goal.tobytes() for goal in goals]
        distinct = list(dict.fromkeys(keys))
        if len(distinct) > self.capacity:
            raise ValueError(f"{len(distinct)} distinct goals in one call, but the detour cache holds {self.capacity}")
        for key in distinct:  # refresh the hits first, so a miss never evicts a goal of this call
            if key in self._slots:
                self._slots.move_to_end(key)
        rows: dict[bytes, int] = {}
        for key, goal in zip(keys, goals, strict=True):
            if key in rows:
                continue
            if key not in self._slots:
                if len(self._slots) == self.capacity:
                    _, slot = self._slots.popitem(last=False)
                else:
                    slot = len(self._slots)
                self.stack[slot] = goal_detour_field(self.field, goal, self.radius, self.stride).values
                self.computed += 1
                self._slots[key] = slot
            rows[key] = self._slots[key]
        return np.array([rows[key] for key in keys], dtype=np.int64)

    def detour_field(self, goal: ArrayLike) -> GoalDetourField:
        """The detour field of one goal (3,) [m; core NED], from the cache (computed on a miss).

        The returned field shares the cache's memory: it is valid until the goal is evicted.
        """
        goal = np.asarray(goal, dtype=np.float64).reshape(3)
        row = int(self.indices(goal)[0])
        return GoalDetourField(values=self.stack[row], origin=self.origin, resolution=self.resolution, goal=goal.copy(),
                               reachable_fraction=float("nan"))
