"""Inside and outside of open, holed triangle meshes on a voxel grid, by generalized winding numbers.

The generalized winding number ``w(q)`` of a triangle mesh at a point ``q`` is the signed solid
angle its triangles subtend at ``q``, over 4 pi (Jacobson, Kavan and Sorkine-Hornung, "Robust
inside-outside segmentation using generalized winding numbers", SIGGRAPH 2013). For a closed,
consistently oriented surface it is 1 inside and 0 outside (-1 inside when the normals face
inwards, as a cave seen from inside often has them). It jumps by exactly 1 across the surface and
is smooth (harmonic) everywhere else, so a hole or an open end of any size makes it fall smoothly
from about 1 to about 0 across the opening: the level set ``|w| = 0.5`` spans every opening with a
film resting on its rim, where the missing surface would be. A voxel is inside where ``|w| > 0.5``
at its centre. Nothing is dilated, so a tunnel keeps its width whatever the holes in its walls.

libigl's Barnes-Hut fast winding number costs about 15 us of CPU a point far from the surface,
50 us near it, and 35 ms a call (it builds its tree each time), so ``w`` is evaluated only where
the side is not known already, in few calls:

1. Orientation: vertices at the same position are welded, and each connected patch of triangles
   (across edges shared by exactly two triangles) is oriented consistently, keeping the
   orientation most of its triangles have; a flipped triangle would otherwise punch a hole of
   the wrong sign into ``w``.
2. Blocks: the scan's box is covered by blocks of about :data:`TOP_BLOCK_M`, halved while
   needed. A block holding no surface voxel (so ``w`` is smooth in it) whose 8 corner values
   lie on one side of 0.5, each by more than :data:`CORNER_MARGIN`, is that side throughout. A
   surface-free block that a film crosses is halved down to :data:`FILM_BLOCK_VOXELS`, whose
   voxels take the side of the corners' trilinear interpolation. The blocks of
   :data:`BAND_BLOCK_VOXELS` that hold surface are the *band*; their corners (those not in the
   surface) are evaluated, as samples.
3. Band: every band voxel takes the side of the nearest voxel already known, both sides growing
   at once one face step per round; surface voxels are walls, and the layer around the box is
   outside (nothing outside the scan's bounding box is cave). Away from the rims of holes this
   is right: the surface keeps the two sides apart, and ``w`` changes little along it. Band
   voxels that nothing reaches are evaluated.
4. Interface: where an inside and an outside voxel face each other and one of them is in the
   band (at a hole's rim the two sides of step 3 meet wherever their growth happened to meet),
   both are evaluated; a voxel found on the other side is switched, and the voxels around it
   are evaluated in the next round, until no voxel switches. So where the band's guess was
   wrong (at a rim, or along a passage too narrow for decided blocks, that one side claimed
   through a hole) the interface moves to where ``w`` crosses 0.5, and the inside cannot leak
   through a hole. A film away from the surface keeps its interpolated place (within a block
   of :data:`FILM_BLOCK_VOXELS`).

On the SubT tiles at 0.5 m this evaluates 32 000 and 42 000 points instead of all 1.6 and 1.8
million voxels of their boxes, and the cave's component is the same as with every voxel
evaluated (the straight tile's exactly, the corner tile's but for 195 voxels of 548 500).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

__all__ = [
    "WINDING_THRESHOLD",
    "TOP_BLOCK_M",
    "BAND_BLOCK_VOXELS",
    "FILM_BLOCK_VOXELS",
    "CORNER_MARGIN",
    "OrientedMesh",
    "WindingInside",
    "oriented_mesh",
    "winding_numbers",
    "winding_inside",
]

WINDING_THRESHOLD = 0.5
"""A point is inside where the magnitude of its winding number exceeds this."""
TOP_BLOCK_M = 8.0
"""Edge of the coarsest blocks [m], rounded up to a power of two voxels."""
BAND_BLOCK_VOXELS = 4
"""Edge of the blocks [voxels] that make up the band along the surface (a power of two >= 2)."""
FILM_BLOCK_VOXELS = 4
"""Edge of the smallest surface-free blocks [voxels] a film crosses (a power of two >= 2): their
voxels are interpolated from the corners."""
CORNER_MARGIN = 0.02
"""How far from :data:`WINDING_THRESHOLD` all 8 corners of a surface-free block must lie, on one
side, for the whole block to be taken as that side."""
_INSIDE, _OUTSIDE, _WALL = np.int8(1), np.int8(2), np.int8(3)
"""States of a voxel in :func:`winding_inside` (0: not known yet)."""
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int64)
_MAX_REACH = 8
"""Largest half-edge [voxels] of the cube evaluated around a voxel that switched sides (step 4)."""
_ROUND_BUDGET = 4096
"""Voxels a round of step 4 may gather around the voxels that switched in the last one: a round
costs about as much as evaluating a thousand voxels, so few switches are followed up widely."""


def _trilinear(edge: int) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Voxel offsets (edge^3, 3) in a block of ``edge`` voxels, and their corners' weights (edge^3, 8)."""
    span = np.arange(edge)
    offsets = np.stack(np.meshgrid(span, span, span, indexing="ij"), axis=-1).reshape(-1, 3)
    t = offsets[:, None, :] / edge
    weights = np.prod(np.where(_CORNERS[None, :, :] == 1, t, 1.0 - t), axis=2)
    return offsets, weights


@dataclasses.dataclass(frozen=True, eq=False)
class OrientedMesh:
    """A triangle mesh with every connected patch consistently oriented.

    Attributes:
        triangles: (m, 3) int64 vertex indices into the mesh's points, some reversed.
        flipped: how many triangles were reversed.
        open_edges: edges (welded) that do not have exactly two triangles: the rims of holes
            and openings, and edges of three or more triangles.
    """

    triangles: NDArray[np.int64]
    flipped: int
    open_edges: int


@dataclasses.dataclass(frozen=True, eq=False)
class WindingInside:
    """Which voxels a mesh encloses (see the module docstring).

    Attributes:
        inside: bool, the grid's shape: voxels in the box, holding no surface, with
            ``|w| > 0.5`` at their centres.
        evaluations: winding numbers evaluated.
        flipped: triangles reversed to orient the mesh's patches consistently.
        open_edges: the mesh's edges without exactly two triangles (welded).
    """

    inside: NDArray[np.bool_]
    evaluations: int
    flipped: int
    open_edges: int


def winding_numbers(points: NDArray[np.float64], triangles: NDArray[np.int64], queries: NDArray[np.float64]) -> NDArray[np.float64]:
    """Generalized winding numbers (q,) of a triangle mesh at query points (libigl, Barnes-Hut).

    Args:
        points: (n, 3) vertices [m].
        triangles: (m, 3) int vertex indices; their orientation gives the sign.
        queries: (q, 3) query points [m; the vertices' frame].
    """
    import igl  # noqa: PLC0415 -- about 0.6 s to import, and only meshes need it

    queries = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    if len(queries) == 0 or len(triangles) == 0:
        return np.zeros(len(queries), dtype=np.float64)
    vertices = np.ascontiguousarray(points, dtype=np.float64)
    faces = np.ascontiguousarray(triangles, dtype=np.int64)
    return np.asarray(igl.fast_winding_number(vertices, faces, queries), dtype=np.float64)


def oriented_mesh(points: NDArray[np.float64], triangles: NDArray[np.int64]) -> OrientedMesh:
    """Orient every connected patch of a mesh consistently (step 1 of the module docstring).

    Vertices at the same position are one vertex. Two triangles sharing an edge agree when they
    run along it in opposite directions. A patch is reached across edges shared by exactly two
    triangles; it keeps the orientation most of its triangles have (the authored one on a tie),
    and the rest are reversed. A non-orientable patch is left as it is.

    Args:
        points: (n, 3) vertices [m].
        triangles: (m, 3) int vertex indices.
    """
    count = len(triangles)
    _, welded = np.unique(points, axis=0, return_inverse=True)
    corners = welded.reshape(-1)[triangles]
    proper = (corners[:, 0] != corners[:, 1]) & (corners[:, 1] != corners[:, 2]) & (corners[:, 2] != corners[:, 0])
    owner = np.repeat(np.flatnonzero(proper), 3)
    tails = corners[proper].reshape(-1)
    heads = np.roll(corners[proper], -1, axis=1).reshape(-1)
    forward = tails < heads  # the direction along the undirected edge (low, high)
    keys = np.minimum(tails, heads) * np.int64(len(points) + 1) + np.maximum(tails, heads)
    order = np.argsort(keys, kind="stable")
    _, starts, uses = np.unique(keys[order], return_index=True, return_counts=True)

    pairs = starts[uses == 2]
    first, second = order[pairs], order[pairs + 1]
    agree = forward[first] != forward[second]
    tri_a, tri_b = owner[first], owner[second]
    # Two copies of every triangle, as authored (t) and reversed (t + count): an agreeing pair
    # links copies of the same kind, a disagreeing pair copies of opposite kinds.
    rows = np.concatenate([tri_a, tri_a + count])
    cols = np.concatenate([np.where(agree, tri_b, tri_b + count), np.where(agree, tri_b + count, tri_b)])
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(2 * count, 2 * count))
    _, labels = connected_components(graph, directed=False)
    authored, reversed_ = labels[:count], labels[count:]
    orientable = authored != reversed_
    patch = np.minimum(authored, reversed_)
    on_low = authored == patch
    low_votes = np.bincount(patch[orientable], weights=on_low[orientable], minlength=2 * count)
    votes = np.bincount(patch[orientable], minlength=2 * count)
    flip = orientable & (on_low != (2 * low_votes >= votes)[patch])
    oriented = triangles.astype(np.int64, copy=True)
    oriented[flip] = oriented[flip][:, [0, 2, 1]]
    return OrientedMesh(triangles=oriented, flipped=int(flip.sum()), open_edges=int(np.sum(uses != 2)))


class _Evaluator:
    """``|w|`` at voxel centres, each evaluated at most once.

    Args:
        points: (n, 3) vertices [m; map frame].
        triangles: (m, 3) the oriented triangles.
        centre: (3,) centre of the voxel (0, 0, 0) [m; map frame].
        resolution: voxel edge [m].
        shape: the voxel counts where values may be asked.
    """

    def __init__(self, points: NDArray[np.float64], triangles: NDArray[np.int64], centre: NDArray[np.float64],
                 resolution: float, shape: tuple[int, ...]) -> None:
        self.points, self.triangles = points, triangles
        self.centre, self.resolution, self.shape = centre, resolution, shape
        self.values = np.full(shape, np.nan, dtype=np.float32)
        self.evaluations = 0

    def magnitudes(self, voxels: NDArray[np.int64]) -> NDArray[np.float32]:
        """``|w|`` (k,) at voxels (k, 3), evaluating those not known yet."""
        flat = np.ravel_multi_index(tuple(voxels.T), self.shape)
        values = self.values.reshape(-1)
        missing = np.unique(flat[np.isnan(values[flat])])
        if len(missing):
            where = np.stack(np.unravel_index(missing, self.shape), axis=1)
            queries = self.centre + where * self.resolution
            values[missing] = np.abs(winding_numbers(self.points, self.triangles, queries))
            self.evaluations += len(missing)
        return values[flat]


class _Sides:
    """The side of every voxel of the box and a layer around it (steps 2 to 4 of the module docstring).

    The box's voxel ``v`` is the arrays' voxel ``v + 1``. The arrays span ``shape`` voxels, a
    multiple of every block edge and at least two voxels more than the box along each axis;
    the voxels around the box are outside and exact (nothing outside the scan's bounding box is
    cave), so a band region that reaches the box's side meets the outside there, and every face
    step from a voxel of the box lands on the arrays.

    Args:
        surface: (nx, ny, nz) bool, the box's surface voxels.
        shape: the arrays' voxel counts.
        values: the winding numbers, on the arrays' voxels.
    """

    def __init__(self, surface: NDArray[np.bool_], shape: tuple[int, ...], values: _Evaluator) -> None:
        self.values = values
        self.box = tuple(slice(1, n + 1) for n in surface.shape)
        self.state = np.zeros(shape, dtype=np.int8)
        self.state[self.box] = np.where(surface, _WALL, np.int8(0))
        self.exact = np.zeros(shape, dtype=np.bool_)  # evaluated, or in a block decided by its corners
        self.band = np.zeros(shape, dtype=np.bool_)  # what step 3 fills
        strides = np.array(self.state.strides, dtype=np.int64) // self.state.itemsize
        self.steps = np.concatenate([strides, -strides])

    def close_box(self) -> None:
        """Make every voxel around the box outside and exact, whatever the blocks said."""
        around = np.ones(self.state.shape, dtype=np.bool_)
        around[self.box] = False
        self.state[around] = _OUTSIDE
        self.exact[around] = True

    def _blocks(self, array: NDArray, edge: int) -> NDArray:
        """A view (nx / edge, edge, ny / edge, edge, nz / edge, edge) of one of the arrays."""
        nx, ny, nz = array.shape
        return array.reshape(nx // edge, edge, ny // edge, edge, nz // edge, edge)

    def set_blocks(self, origins: NDArray[np.int64], edge: int, states: NDArray[np.int8]) -> None:
        """Give the voxels of the blocks of ``edge`` voxels at ``origins`` (k, 3) ``states`` (k,), as
        decided (walls and voxels evaluated already keep theirs)."""
        if len(origins) == 0:
            return
        bx, by, bz = (origins // edge).T
        state, exact = self._blocks(self.state, edge), self._blocks(self.exact, edge)
        current = state[bx, :, by, :, bz, :]
        free = (current != _WALL) & ~exact[bx, :, by, :, bz, :]
        state[bx, :, by, :, bz, :] = np.where(free, states[:, None, None, None], current)
        exact[bx, :, by, :, bz, :] |= free

    def set_voxels(self, voxels: NDArray[np.int64], states: NDArray[np.int8]) -> None:
        """Give the voxels (k, 3) ``states`` (k,) as guesses that step 4 may change (walls and
        exact voxels keep theirs)."""
        flat = np.ravel_multi_index(tuple(voxels.T), self.state.shape)
        state = self.state.reshape(-1)
        free = (state[flat] != _WALL) & ~self.exact.reshape(-1)[flat]
        state[flat[free]] = states[free]

    def evaluate(self, voxels: NDArray[np.int64]) -> None:
        """Evaluate the non-wall voxels (k, 3) and set their sides."""
        flat = np.unique(np.ravel_multi_index(tuple(voxels.T), self.state.shape))
        self._evaluate_flat(flat[self.state.reshape(-1)[flat] != _WALL])

    def _evaluate_flat(self, flat: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Evaluate voxels (flat indices, no walls, no repeats) and set their sides; True where one changed."""
        voxels = np.stack(np.unravel_index(flat, self.state.shape), axis=1)
        side = np.where(self.values.magnitudes(voxels) > WINDING_THRESHOLD, _INSIDE, _OUTSIDE)
        state = self.state.reshape(-1)
        changed = state[flat] != side
        state[flat] = side
        self.exact.reshape(-1)[flat] = True
        return changed

    def _gather(self, flat: NDArray[np.int64], mask: NDArray[np.bool_]) -> NDArray[np.int64]:
        """The face neighbours of voxels (flat indices) where ``mask`` (flat) holds, once each."""
        around = (flat[:, None] + self.steps[None, :]).ravel()
        around = around[mask[around]]
        if len(around) < len(mask) // 64:
            return np.unique(around)
        pending = np.zeros(mask.shape, dtype=np.bool_)  # cheaper than sorting when there are many
        pending[around] = True
        return np.flatnonzero(pending)

    def grow(self) -> None:
        """Step 3: unknown voxels take the side that reaches them first (face steps; ties: outside)."""
        state = self.state.reshape(-1)
        unknown = state == 0
        self.band = unknown.reshape(self.state.shape).copy()
        candidates = np.flatnonzero(unknown)
        while len(candidates):
            around = state[candidates[:, None] + self.steps[None, :]]
            by_outside = np.any(around == _OUTSIDE, axis=1)
            by_inside = np.any(around == _INSIDE, axis=1) & ~by_outside
            reached = candidates[by_outside | by_inside]
            state[candidates[by_outside]] = _OUTSIDE
            state[candidates[by_inside]] = _INSIDE
            unknown[reached] = False
            candidates = self._gather(reached, unknown)  # only next to what was just reached
        rest = np.flatnonzero(unknown)
        if len(rest):  # pockets that no decided voxel reaches
            self._evaluate_flat(rest)

    def settle_interface(self) -> int:
        """Step 4: evaluate both sides of every inside-outside face near the band until they agree.

        Where a voxel switches, the next round evaluates every voxel not yet exact within a
        cube around it (up to :data:`_MAX_REACH` voxels each way, less when many switched, just
        its face neighbours when very many did), so that a long wrong guess is undone in a few
        rounds rather than one voxel a round.

        Returns:
            The rounds taken.
        """
        state, exact = self.state.reshape(-1), self.exact.reshape(-1)
        marked = np.zeros(self.state.shape, dtype=np.bool_)
        for axis in range(3):
            low, high = [slice(None)] * 3, [slice(None)] * 3
            low[axis], high[axis] = slice(0, -1), slice(1, None)
            a, b = self.state[tuple(low)], self.state[tuple(high)]
            facing = (a != b) & (a != _WALL) & (b != _WALL) & (self.band[tuple(low)] | self.band[tuple(high)])
            marked[tuple(low)] |= facing
            marked[tuple(high)] |= facing
        front = np.flatnonzero(marked.reshape(-1) & ~exact)
        open_ = (state != _WALL) & ~exact  # still to be evaluated
        rounds = 0
        while len(front):
            rounds += 1
            switched = front[self._evaluate_flat(front)]
            open_[front] = False
            if len(switched) == 0:
                break
            reach = int(min((np.cbrt(_ROUND_BUDGET / len(switched)) - 1) // 2, _MAX_REACH))
            if reach < 1:
                front = self._gather(switched, open_)
                continue
            span = np.arange(-reach, reach + 1)
            offsets = np.stack(np.meshgrid(span, span, span, indexing="ij"), axis=-1).reshape(-1, 3)
            where = np.stack(np.unravel_index(switched, self.state.shape), axis=1)
            around = np.clip(where[:, None, :] + offsets[None], 0, np.array(self.state.shape) - 1).reshape(-1, 3)
            around = np.unique(np.ravel_multi_index(tuple(around.T), self.state.shape))
            front = around[open_[around]]
        return rounds

    def inside(self) -> NDArray[np.bool_]:
        """(nx, ny, nz) bool, the box's inside voxels."""
        return self.state[self.box] == _INSIDE


def _closed_block_pyramid(surface: NDArray[np.bool_], shape: tuple[int, ...], top: int) -> dict[int, NDArray[np.bool_]]:
    """Whether each aligned block holds surface, for every edge 2, 4, .. ``top``.

    The block of edge ``e`` at ``e * (i, j, k)`` is closed: it spans voxels ``e * (i, j, k)`` to
    ``e * (i + 1, j + 1, k + 1)`` inclusive, its 8 corners' voxels included.

    Args:
        surface: (nx, ny, nz) bool, the surface voxels, at the arrays' voxel (1, 1, 1) on.
        shape: the working arrays' voxel counts (multiples of ``top``, larger than the box).
        top: the largest edge.

    Returns:
        Edge -> bool array (shape / edge), True where the block holds a surface voxel.
    """
    padded = np.zeros(tuple(n + 1 for n in shape), dtype=np.bool_)
    padded[1 : surface.shape[0] + 1, 1 : surface.shape[1] + 1, 1 : surface.shape[2] + 1] = surface
    # Voxel v holds surface in the 2x2x2 cube from v: an aligned block's closed span is then the
    # union of these cubes over its own voxels.
    cubes = padded[:-1] | padded[1:]
    cubes = cubes[:, :-1] | cubes[:, 1:]
    cubes = cubes[:, :, :-1] | cubes[:, :, 1:]
    pyramid, level, edge = {}, cubes, 1
    while edge < top:
        edge *= 2
        level = level[0::2] | level[1::2]
        level = level[:, 0::2] | level[:, 1::2]
        level = level[:, :, 0::2] | level[:, :, 1::2]
        pyramid[edge] = level
    return pyramid


def winding_inside(
    points: NDArray[np.float64],
    triangles: NDArray[np.int64],
    surface: NDArray[np.bool_],
    lower: NDArray[np.float64],
    resolution: float,
    box_low: NDArray[np.int64],
    box_high: NDArray[np.int64],
) -> WindingInside:
    """The voxels of a box that a (possibly open, holed) mesh encloses (the module docstring).

    Args:
        points: (n, 3) vertices [m; map frame].
        triangles: (m, 3) int vertex indices.
        surface: (nx, ny, nz) bool, the grid's voxels that the triangles pass through.
        lower: (3,) the grid's lower corner [m; map frame]; voxel (i, j, k) starts at
            ``lower + (i, j, k) * resolution``.
        resolution: voxel edge [m].
        box_low: (3,) int, first voxel of the box to classify.
        box_high: (3,) int, last voxel of the box (inclusive).

    Returns:
        The inside voxels on the whole grid (none outside the box) and what it took.
    """
    oriented = oriented_mesh(points, triangles)
    box_low = np.asarray(box_low, dtype=np.int64)
    size = np.asarray(box_high, dtype=np.int64) - box_low + 1
    top = max(2 * BAND_BLOCK_VOXELS, 2 ** math.ceil(math.log2(max(TOP_BLOCK_M / resolution, 1.0))))
    shape = tuple((-(-(size + 2) // top) * top).tolist())  # the box and a layer around it
    box = tuple(slice(int(low), int(low + n)) for low, n in zip(box_low, size, strict=True))
    box_surface = surface[box]
    rough_blocks = _closed_block_pyramid(box_surface, shape, top)
    centre = lower + (box_low - 0.5) * resolution  # of the arrays' voxel (0, 0, 0)
    values = _Evaluator(points, oriented.triangles, centre, resolution, tuple(n + 1 for n in shape))
    sides = _Sides(box_surface, shape, values)
    within = np.array(shape)

    axes = [np.arange(0, n + 1, top) for n in size]
    origins = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    edge = top
    while len(origins):
        smooth = ~rough_blocks[edge][tuple((origins // edge).T)]
        corners = (origins[smooth, None, :] + _CORNERS[None] * edge).reshape(-1, 3)
        magnitude = values.magnitudes(corners).reshape(-1, 8)
        above = magnitude > WINDING_THRESHOLD
        clear = np.all(np.abs(magnitude - WINDING_THRESHOLD) > CORNER_MARGIN, axis=1)
        decided = clear & (above.all(axis=1) | ~above.any(axis=1))
        sides.set_blocks(origins[smooth][decided], edge, np.where(above[decided, 0], _INSIDE, _OUTSIDE))
        rough, crossed = origins[~smooth], origins[smooth][~decided]
        if edge <= FILM_BLOCK_VOXELS:
            # A film crosses these: their voxels take the side of the corners' trilinear
            # interpolation (step 4 checks it where the film meets the band).
            offsets, weights = _trilinear(edge)
            voxels = (crossed[:, None, :] + offsets[None]).reshape(-1, 3)
            guess = (magnitude[~decided] @ weights.T).reshape(-1) > WINDING_THRESHOLD
            keep = np.all(voxels < within, axis=1)
            sides.set_voxels(voxels[keep], np.where(guess[keep], _INSIDE, _OUTSIDE))
            crossed = crossed[:0]
        if edge <= BAND_BLOCK_VOXELS:
            # The band: its blocks' corners are exact samples for step 3 (those in the surface
            # are skipped: a surface voxel's centre may lie on either side of the surface).
            band_corners = (rough[:, None, :] + _CORNERS[None] * edge).reshape(-1, 3)
            sides.evaluate(band_corners[np.all(band_corners < within, axis=1)])
            rough = rough[:0]
        half = edge // 2
        origins = (np.concatenate([rough, crossed])[:, None, :] + _CORNERS[None] * half).reshape(-1, 3)
        origins = origins[np.all(origins <= size, axis=1)]  # blocks that reach into the box
        edge = half
    sides.close_box()
    sides.grow()
    sides.settle_interface()

    inside = np.zeros(surface.shape, dtype=np.bool_)
    inside[box] = sides.inside()
    return WindingInside(inside=inside, evaluations=values.evaluations, flipped=oriented.flipped,
                         open_edges=oriented.open_edges)
