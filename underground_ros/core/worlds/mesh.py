"""Real scans (triangle meshes and point clouds) as enclosed voxel worlds.

A scan is a surface: the rock as seen from inside the cave. It is rarely watertight (holes
where the scanner saw nothing, a mine's open portal, the open ends of a tile's passage), so the
free space is found by voxelising the surface, telling the cave's side of it from the outside
across its openings, and flood-filling from a point known to lie in the cave. Everything the
fill does not reach becomes rock, so the world is enclosed.

Frames: coordinates are read in the file's own frame. With ``up_axis="z"`` (the default) that
frame is the map frame (z up). With ``up_axis="y"`` (the Blender/OBJ export convention, used by
the DARPA SubT cave tiles) the file is rotated by +90 deg about x, the proper rotation

    (x, y, z)_file -> (x, -z, y)_map,

which takes file +y (up) to map +z and file +z to map -y. It is the inverse of Blender's
Z-up to Y-up export, so a tile exported from Blender comes back as it was modelled. The free
point is given in the file's frame and goes through the same rotation. The returned grid is in
the core (NED) frame, built with :meth:`VoxelGrid.from_map_frame`.

The algorithm:

1. Surface voxels: every voxel a triangle passes through, found by sampling each triangle on a
   barycentric lattice with spacing at most a quarter voxel (point clouds: the points' voxels),
   in a grid that pads the scan's bounding box by the largest closing radius plus 2 voxels on
   each side.

A triangle mesh is told inside from outside by its generalized winding number ``w``
(:mod:`underground_ros.core.worlds.inside`):

W1. Inside: the voxels of the scan's bounding box whose centres have ``|w| > 0.5``, after each
    connected patch of triangles is oriented consistently. ``w`` jumps by 1 across the surface
    and falls smoothly across every hole and open end, so the inside is bounded by the surface
    and, at an opening of any size, by a film spanning the opening's rim where the surface
    would be. Nothing is dilated: a 3 m tunnel keeps its width past a 3 m gap in its roof, a
    portal is closed in its own plane, and a closed box comes back exactly. ``w`` is evaluated
    (libigl's Barnes-Hut fast winding number) only where the side is not known already: at
    block corners, and where the two sides meet near the surface (about 2 % of the voxels of
    the SubT tiles at 0.5 m, 0.6 % at 0.2 m).
W2. Flood fill: the inside voxels (none holds surface) are labelled with face (6-)connectivity
    and the free point's component is taken (the nearest one within a voxel); without a free
    point, the largest. When the mesh encloses nothing, or the free point is not inside it (the
    cave lies outside the mesh's volume, as in a model of solid rock with its tunnels cut out),
    the closing below decides instead, as it does for a point cloud.

A point cloud (it has no triangles, so no winding number) is sealed by a closing, for closing
radii ``r`` [voxels] tried in turn from :func:`closing_radii` (0.5 m up to 2 m, so the result
does not depend on the resolution):

C1. Closing: the surface is dilated by a ball of radius ``r`` (a threshold on its Euclidean
    distance transform), which seals holes and slits narrower than about ``2 r`` voxels.
C2. Opening caps: openings too large to close (the ends of a tile's passage) are capped where
    they face a side of the scan's bounding box. For each of the six sides, layers are swept
    from the side inwards while the projection of the dilated surface onto that side is
    accumulated; a pixel that becomes enclosed by the projection (a hole not connected to the
    image border) has no surface between the current layer and the side, i.e. free space there
    looks out of the scan through an opening. It is capped (marked occupied) where it first
    becomes enclosed, moved ``r`` layers inwards so the cap sits at the opening's rim rather
    than at the rim's dilation. A cap only ever lands on a column with a surface-free line of
    sight to a side of the bounding box, so it never cuts into a part of the cave that is
    closed towards that side.
C3. Flood fill: free voxels (neither dilated surface nor cap) are labelled with face
    (6-)connectivity, so the fill cannot slip diagonally between surface voxels. The free
    point's component is taken (the nearest one if the point lies in the dilation); if it
    touches the padded grid's outer border the fill leaked, and the next radius is tried. If
    every radius leaks, :class:`InputError` is raised. An opening that no side of the bounding
    box sees, wider than the tunnels, can only be sealed by a radius that seals the tunnels too:
    that is why meshes use the winding number.
C4. Growing back: the dilation shrank the free space by ``r`` voxels along every wall. A
    breadth-first search over the band (voxels neither original surface, nor cap, nor free after
    the closing) grows the cave's component and all other free components at once, one face
    step per round, each band voxel going to whichever reaches it first. So the cave regains its
    true width up to the original surface voxels (a closed box comes back exactly), while at a
    sealed hole the cave and the outside meet half way and the cave cannot leak out.
    Without a free point, the enclosed free components (those that do not touch the border) are
    compared over the closing radii and the largest is used (the first that fills
    :data:`AUTO_ACCEPT_FRACTION` of the bounding box ends the search early).

2. Everything outside the cave's component, or outside the scan's bounding box, is occupied;
   the grid is cropped to the scan's bounding box plus :data:`MARGIN_VOXELS` on each side.
   Without a free point, the free point reported is the cave's voxel farthest from its walls
   (for the closing: from the dilated surface).

Cost of :func:`load_scan` on the SubT tiles (straight, corner), measured on a 2-core machine
shared with other work (so to about +-30 %): at 0.5 m (2.2 and 2.4 million voxels of padded grid)
1.5 s and 2.5 to 3 s, against 0.8 s and 1.0 s for the closing alone; at 0.25 m 5 s and 8 to 9 s
(the closing: 6 to 9 s and 7 s); at 0.2 m (32 and 36 million voxels) 7 s and 13 s (the closing:
10 s and 12 s). Memory: about 20 bytes per voxel of the padded grid either way (a peak of 0.6 GB
for the corner tile at 0.2 m).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path

import edt
import numpy as np
import open3d as o3d
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.voxels import MAX_VOXELS, VoxelGrid, checked_resolution, map_frame_axes
from underground_ros.core.worlds.inside import winding_inside

__all__ = [
    "build_scan",
    "MESH_SUFFIXES",
    "CLOUD_SUFFIXES",
    "SCAN_SUFFIXES",
    "MARGIN_VOXELS",
    "MIN_CLOSING_M",
    "MAX_CLOSING_M",
    "AUTO_ACCEPT_FRACTION",
    "Scan",
    "ScanWorld",
    "closing_radii",
    "file_to_map_frame",
    "map_to_file_frame",
    "read_scan",
    "load_scan",
    "load_scan_world",
]

LOG = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".stl", ".ply")
"""File suffixes read as triangle meshes (a .ply without faces is read as a point cloud)."""
CLOUD_SUFFIXES = (".pcd",)
"""File suffixes read as point clouds."""
SCAN_SUFFIXES = MESH_SUFFIXES + CLOUD_SUFFIXES
"""Every suffix :func:`read_scan` accepts."""
MARGIN_VOXELS = 2
"""Rock voxels kept around the scan's bounding box in the returned grid, per side."""
MIN_CLOSING_M = 0.5
"""Smallest closing radius [m] (at least one voxel): holes narrower than about twice this are
sealed at every resolution, so a scan gives the same cave at 0.5 m and at 0.2 m."""
MAX_CLOSING_M = 2.0
"""Largest closing radius [m] tried (at least two voxels more than the smallest)."""
AUTO_ACCEPT_FRACTION = 0.05
"""Without a free point, the first enclosed component holding this fraction of the scan's
bounding box is taken; when none does, the largest over all closing radii."""
_SAMPLE_SPACING = 0.25
"""Largest lattice spacing of the triangle samples [voxels]."""
_SAMPLE_CHUNK = 2_000_000
"""Most triangle sample points held at once."""
_UP_AXES = ("z", "y")
_Y_UP_TO_MAP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Rotation by +90 deg about x: (x, y, z)_file -> (x, -z, y)_map."""
_FACE_6 = ndimage.generate_binary_structure(3, 1)


@dataclasses.dataclass(frozen=True, eq=False)
class Scan:
    """A scan's geometry in the map frame.

    Attributes:
        points: (n, 3) vertices or cloud points [m; map frame, z up].
        triangles: (m, 3) int vertex indices; (0, 3) for a point cloud.
    """

    points: NDArray[np.float64]
    triangles: NDArray[np.int64]

    @property
    def is_mesh(self) -> bool:
        """Whether the scan has triangles (else it is a point cloud)."""
        return len(self.triangles) > 0


@dataclasses.dataclass(frozen=True, eq=False)
class ScanWorld:
    """A loaded scan world and how it was made.

    Attributes:
        grid: enclosed occupancy [core NED frame].
        free_point_map: the free point used [m; map frame], the given one or the automatic one.
        free_point_file: the same point [m; the file's own frame].
        method: how the cave was told from the outside: "winding" (a mesh's generalized
            winding number) or "closing" (a point cloud, or a mesh whose winding number does not
            enclose the free point).
        closing_radius_voxels: closing radius that sealed the scan [voxels]; 0 for "winding".
        capped_voxels: voxels marked occupied to cap openings facing the bounding box (0 for
            "winding").
        winding_evaluations: winding numbers evaluated (0 for a point cloud).
        is_mesh: whether the file was a triangle mesh (else a point cloud).
        build_s: wall time [s].
    """

    grid: VoxelGrid
    free_point_map: NDArray[np.float64]
    free_point_file: NDArray[np.float64]
    method: str
    closing_radius_voxels: int
    capped_voxels: int
    winding_evaluations: int
    is_mesh: bool
    build_s: float

    @property
    def closing_radius_m(self) -> float:
        """Closing radius that sealed the scan [m] (0 for "winding")."""
        return self.closing_radius_voxels * self.grid.resolution


def _up_axis(up_axis: str) -> str:
    axis = str(up_axis).strip().lower().lstrip("+")
    if axis not in _UP_AXES:
        raise InputError(f"unsupported up axis {up_axis!r}: expected 'z' or 'y'")
    return axis


def file_to_map_frame(points: ArrayLike, up_axis: str = "z") -> NDArray[np.float64]:
    """Positions (..., 3) [m; the file's frame] to positions [m; map frame, z up], same shape.

    ``up_axis="z"``: identity. ``up_axis="y"``: (x, y, z) -> (x, -z, y), a rotation by +90 deg
    about x.
    """
    points = np.asarray(points, dtype=np.float64)
    if _up_axis(up_axis) == "z":
        return points.copy()
    return points @ _Y_UP_TO_MAP.T


def map_to_file_frame(points: ArrayLike, up_axis: str = "z") -> NDArray[np.float64]:
    """The inverse of :func:`file_to_map_frame`: positions [m; map frame] to the file's frame."""
    points = np.asarray(points, dtype=np.float64)
    if _up_axis(up_axis) == "z":
        return points.copy()
    return points @ _Y_UP_TO_MAP


def closing_radii(resolution: float) -> tuple[int, ...]:
    """Closing radii [voxels] tried in turn, from :data:`MIN_CLOSING_M` to :data:`MAX_CLOSING_M`.

    The first is ``max(1, ceil(MIN_CLOSING_M / resolution))`` voxels, each next one about 1.5
    times the last, the largest ``max(first + 2, ceil(MAX_CLOSING_M / resolution))``; e.g.
    (1, 2, 3, 4) at 0.5 m and (3, 5, 8, 10) at 0.2 m.
    """
    first = max(1, math.ceil(MIN_CLOSING_M / resolution - 1e-9))
    largest = max(first + 2, math.ceil(MAX_CLOSING_M / resolution - 1e-9))
    radii = [first]
    while radii[-1] < largest:
        radii.append(min(largest, max(radii[-1] + 1, math.ceil(1.5 * radii[-1]))))
    return tuple(radii)


def read_scan(path: str | Path, up_axis: str = "z") -> Scan:
    """Read a triangle mesh (.obj, .stl, .ply with faces) or a point cloud (.ply, .pcd).

    Args:
        path: the file.
        up_axis: the file's up axis, "z" (map frame) or "y" (see :func:`file_to_map_frame`).

    Returns:
        The geometry [m; map frame].

    Raises:
        InputError: missing file, unsupported suffix, or a file open3d reads as empty, corrupt
            or with non-finite coordinates.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise InputError(f"unsupported scan format {suffix or path.name!r}: expected one of {', '.join(SCAN_SUFFIXES)}")
    if not path.is_file():
        raise InputError(f"scan file not found: {path}")
    axis = _up_axis(up_axis)
    triangles = np.zeros((0, 3), dtype=np.int64)
    # open3d reports read failures as warnings on stdout, which would corrupt --json output;
    # an empty result is turned into an InputError below instead.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        if suffix in MESH_SUFFIXES:
            mesh = o3d.io.read_triangle_mesh(str(path))
            points = np.asarray(mesh.vertices, dtype=np.float64)
            triangles = np.asarray(mesh.triangles, dtype=np.int64).reshape(-1, 3)
            if len(triangles) == 0 and suffix == ".ply":
                points = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
        else:
            points = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float64)
    points = points.reshape(-1, 3)
    if len(points) == 0:
        raise InputError(f"open3d read no points from {path}: the file is empty or corrupt")
    if len(triangles) and (triangles.min() < 0 or triangles.max() >= len(points)):
        raise InputError(f"corrupt mesh {path}: a triangle refers to a vertex that does not exist")
    if not np.all(np.isfinite(points)):
        raise InputError(f"corrupt scan {path}: some coordinates are not finite")
    return Scan(points=file_to_map_frame(points, axis), triangles=triangles)


def _surface_voxels(scan: Scan, lower: NDArray[np.float64], resolution: float, shape: tuple[int, ...]) -> NDArray[np.bool_]:
    """Voxels holding the scan's surface: triangle samples (spacing <= a quarter voxel) or points.

    Args:
        scan: the geometry [m; map frame], inside the grid.
        lower: (3,) the grid's lower corner [m; map frame].
        resolution: voxel edge [m].
        shape: the grid's voxel counts.
    """
    surface = np.zeros(shape, dtype=np.bool_)
    flat_surface = surface.reshape(-1)
    dims = np.array(shape)
    # Vertex positions in voxel units: a sample's voxel index is its coordinates truncated.
    voxel_units = (scan.points - lower) / resolution
    points = np.clip(np.floor(voxel_units).astype(np.int64), 0, dims - 1)
    flat_surface[np.ravel_multi_index(points.T, shape)] = True
    if not scan.is_mesh:
        return surface
    first, second, third = (voxel_units[scan.triangles[:, i]] for i in range(3))
    edge_u, edge_w = second - first, third - first
    longest = np.max([np.linalg.norm(edge_u, axis=1), np.linalg.norm(edge_w, axis=1), np.linalg.norm(third - second, axis=1)], axis=0)
    # k segments per edge put the lattice points at most longest / k apart along every edge.
    segments = np.maximum(np.ceil(longest / _SAMPLE_SPACING).astype(np.int64), 1)
    strides = (shape[1] * shape[2], shape[2], 1)
    for count in np.unique(segments):
        u, w = np.meshgrid(np.arange(count + 1), np.arange(count + 1), indexing="ij")
        keep = (u + w) <= count
        u = u[keep].astype(np.float64) / count
        w = w[keep].astype(np.float64) / count
        chosen = np.flatnonzero(segments == count)
        per_chunk = max(1, _SAMPLE_CHUNK // len(u))
        for start in range(0, len(chosen), per_chunk):
            rows = chosen[start : start + per_chunk]
            flat = np.zeros((len(rows), len(u)), dtype=np.int64)
            for axis in range(3):
                coordinate = first[rows, axis, None] + edge_u[rows, axis, None] * u + edge_w[rows, axis, None] * w
                flat += coordinate.astype(np.int64) * strides[axis]  # truncation is floor: all >= 0
            flat_surface[flat.ravel()] = True
    return surface


def _holes_2d(image: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Background pixels of a 2-D image that are enclosed (not 4-connected to its border)."""
    labels, count = ndimage.label(~image)
    if count == 0:
        return np.zeros_like(image)
    open_to_border = np.zeros(count + 1, dtype=np.bool_)
    for edge in (labels[0], labels[-1], labels[:, 0], labels[:, -1]):
        open_to_border[edge] = True
    open_to_border[0] = True
    return ~open_to_border[labels]


def _opening_caps(blocked: NDArray[np.bool_], radius: int) -> NDArray[np.bool_]:
    """Caps over openings that face a side of the grid (step C2 of the module docstring).

    Args:
        blocked: (nx, ny, nz) bool, the surface dilated by ``radius``.
        radius: the dilation [voxels]. A cap is placed this many layers inside the layer where
            the dilated rim closes, i.e. at the original rim rather than at its dilation; the
            original surface is absent from that deeper part of the column too, since any
            surface voxel there would have put dilated surface into the column.

    Returns:
        (nx, ny, nz) bool, the cap voxels (some may lie in ``blocked`` already).
    """
    caps = np.zeros_like(blocked)
    for axis in range(3):
        layers = np.moveaxis(blocked, axis, 0)
        cap_layers = np.moveaxis(caps, axis, 0)
        footprint = layers.any(axis=0)
        if not footprint.any():
            continue
        # Work on the footprint's bounding box plus a free border, to keep each 2-D step cheap.
        rows = np.flatnonzero(footprint.any(axis=1))
        cols = np.flatnonzero(footprint.any(axis=0))
        window = (slice(max(rows[0] - 1, 0), rows[-1] + 2), slice(max(cols[0] - 1, 0), cols[-1] + 2))
        occupied_layers = np.flatnonzero(layers.any(axis=(1, 2)))
        first, last = int(occupied_layers[0]), int(occupied_layers[-1])
        middle = (first + last) // 2
        for order, inward in ((range(first, middle + 1), radius), (range(last, middle, -1), -radius)):
            projection = np.zeros(footprint[window].shape, dtype=np.bool_)
            capped = np.zeros_like(projection)
            for index in order:
                layer = layers[index][window]
                if not np.any(layer & ~projection):
                    continue
                projection |= layer
                holes = _holes_2d(projection)
                new = holes & ~capped
                if new.any():
                    # Two pixels over the rim, so a slightly tilted rim is still met by the cap.
                    target = min(max(index + inward, first), last)
                    cap_layers[target][window] |= ndimage.binary_dilation(new, iterations=2) & (holes | projection)
                    capped |= holes
    return caps


def _touches_border(labels: NDArray[np.int32]) -> NDArray[np.int64]:
    """Labels (>0) of the components that reach the grid's outer layer."""
    faces = [labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]]
    found = np.unique(np.concatenate([face.ravel() for face in faces]))
    return found[found > 0]


def _edt(mask: NDArray[np.bool_]) -> NDArray[np.float32]:
    """Distance [voxels] of every True voxel to the nearest False voxel (0 on False voxels)."""
    return edt.edt(np.ascontiguousarray(mask), black_border=False, parallel=max(os.cpu_count() or 1, 1))


def _seed_component(labels: NDArray[np.int32], seed: NDArray[np.int64], radius: int) -> int:
    """Label of the free component at ``seed``, or of the nearest one within ``radius + 1`` voxels.

    The seed may lie in the dilated surface (a free point close to a wall); 0 if none is near.
    """
    label = int(labels[tuple(seed)])
    if label:
        return label
    reach = radius + 1
    low = np.maximum(seed - reach, 0)
    high = np.minimum(seed + reach + 1, np.array(labels.shape))
    window = labels[low[0] : high[0], low[1] : high[1], low[2] : high[2]]
    candidates = np.argwhere(window > 0)
    if len(candidates) == 0:
        return 0
    offsets = candidates + low - seed
    nearest = candidates[np.argmin(np.einsum("ij,ij->i", offsets, offsets))]
    return int(window[tuple(nearest)])


def _deepest_voxel(component: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Index (3,) of the component's voxel farthest from everything outside it."""
    spans = [np.flatnonzero(component.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
    low = np.array([span[0] for span in spans])
    box = tuple(slice(span[0], span[-1] + 1) for span in spans)
    depth = _edt(np.pad(component[box], 1))
    return np.array(np.unravel_index(int(np.argmax(depth)), depth.shape), dtype=np.int64) - 1 + low


def _grow_back(labels: NDArray[np.int32], component: int, walls: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Step C4 of the module docstring: undo the closing's erosion of the free component.

    A breadth-first search over the band (voxels neither free after the closing nor walls)
    grows the component and all other free components at once, one face step per round;
    each band voxel goes to whichever reaches it first (the other components on a tie), so a
    sealed hole is split half way between the cave and the outside.

    Args:
        labels: (nx, ny, nz) int32 free components after the closing (0: blocked).
        component: the cave's label.
        walls: (nx, ny, nz) bool, the original surface and the caps.

    Returns:
        (nx, ny, nz) bool, the grown component.
    """
    owner = np.where(labels == component, np.int8(1), np.where(labels > 0, np.int8(2), np.int8(0)))
    band = (labels == 0) & ~walls
    for face in (band[0], band[-1], band[:, 0], band[:, -1], band[:, :, 0], band[:, :, -1]):
        face[...] = False  # so that a face step from a band voxel never leaves the grid
    flat_owner = owner.reshape(-1)
    unclaimed = band.reshape(-1)
    strides = np.array(owner.strides, dtype=np.int64) // owner.itemsize
    steps = np.concatenate([strides, -strides])
    frontier = np.flatnonzero(unclaimed)
    neighbours = flat_owner[frontier[:, None] + steps[None, :]]
    by_others = (neighbours == 2).any(axis=1)
    by_cave = (neighbours == 1).any(axis=1) & ~by_others
    cave_front, other_front = frontier[by_cave], frontier[by_others]
    while cave_front.size or other_front.size:
        flat_owner[other_front] = 2
        flat_owner[cave_front] = 1
        unclaimed[other_front] = False
        unclaimed[cave_front] = False
        next_others = (other_front[:, None] + steps[None, :]).ravel()
        next_others = np.unique(next_others[unclaimed[next_others]])
        next_cave = (cave_front[:, None] + steps[None, :]).ravel()
        next_cave = np.unique(next_cave[unclaimed[next_cave]])
        cave_front = np.setdiff1d(next_cave, next_others, assume_unique=True)
        other_front = next_others
    return owner == 1


@dataclasses.dataclass(frozen=True, eq=False)
class _WorkingGrid:
    """The padded working grid of :func:`load_scan` [map frame, z up].

    Attributes:
        lower: (3,) the grid's lower corner [m]; voxel (i, j, k) spans ``lower + (i, j, k) * resolution``
            up by one voxel.
        resolution: voxel edge [m].
        shape: the grid's voxel counts (nx, ny, nz).
        scan_lower: (3,) the scan's bounding box, lower corner [m].
        scan_upper: (3,) the scan's bounding box, upper corner [m].
        box_low: (3,) int64 index of the voxel holding ``scan_lower``.
        box_high: (3,) int64 index of the voxel holding ``scan_upper`` (inclusive).
    """

    lower: NDArray[np.float64]
    resolution: float
    shape: tuple[int, ...]
    scan_lower: NDArray[np.float64]
    scan_upper: NDArray[np.float64]
    box_low: NDArray[np.int64]
    box_high: NDArray[np.int64]


@dataclasses.dataclass(frozen=True, eq=False)
class _Closed:
    """The closing :func:`load_scan` keeps (steps C1 to C3 of the module docstring).

    Attributes:
        radius: the closing radius [voxels].
        labels: (nx, ny, nz) int32 face-connected free components after the closing (0: blocked).
        caps: (nx, ny, nz) bool, the cap voxels (none inside the dilated surface).
        component: the cave's label in ``labels``.
    """

    radius: int
    labels: NDArray[np.int32]
    caps: NDArray[np.bool_]
    component: int


@dataclasses.dataclass(frozen=True, eq=False)
class _Cave:
    """The cave's free space in the working grid, and how it was found.

    Attributes:
        free: (nx, ny, nz) bool, the cave's free voxels, inside the scan's bounding box.
        core: (nx, ny, nz) bool, where to put an automatic free point: the component before
            growing back (closing), or ``free`` itself (winding).
        method: "winding" or "closing".
        radius: the closing radius [voxels] (0 for "winding").
        capped: cap voxels (0 for "winding").
        evaluations: winding numbers evaluated.
    """

    free: NDArray[np.bool_]
    core: NDArray[np.bool_]
    method: str
    radius: int
    capped: int
    evaluations: int


def _checked_free_point(free_point: Sequence[float] | None) -> NDArray[np.float64] | None:
    """The free point (3,) [m; the file's own frame] as a float array, or None when not given.

    Raises:
        InputError: not three numbers, or not finite.
    """
    if free_point is None:
        return None
    try:
        seed_file = np.asarray(free_point, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise InputError(f"free point must be three numbers X Y Z, got {free_point!r}") from None
    if not np.all(np.isfinite(seed_file)):
        raise InputError(f"free point must be finite, got {seed_file.tolist()}")
    return seed_file


def _working_grid(scan: Scan, resolution: float, pad: int, name: str, max_voxels: int) -> _WorkingGrid:
    """Step 1's grid: the scan's bounding box snapped to voxels and padded by ``pad`` voxels a side.

    Args:
        scan: the geometry [m; map frame].
        resolution: voxel edge [m].
        pad: padding [voxels] per side (the largest closing radius plus 2, so no dilation reaches
            the border).
        name: the file's name, for the error message.
        max_voxels: the most voxels the grid may have.

    Raises:
        InputError: the grid has more than ``max_voxels`` voxels.
    """
    scan_lower = scan.points.min(axis=0)
    scan_upper = scan.points.max(axis=0)
    lower = (np.floor(scan_lower / resolution) - pad) * resolution
    upper = (np.floor(scan_upper / resolution) + 1 + pad) * resolution
    axes = map_frame_axes(lower, upper, resolution)
    shape = tuple(len(a) for a in axes)
    total = math.prod(shape)
    if total > max_voxels:
        raise InputError(
            f"scan {name} at {resolution:g} m needs a {shape[0]} x {shape[1]} x {shape[2]} grid "
            f"({total:,} voxels, more than max_voxels={max_voxels:,}): use a coarser resolution"
        )
    return _WorkingGrid(
        lower=lower,
        resolution=resolution,
        shape=shape,
        scan_lower=scan_lower,
        scan_upper=scan_upper,
        box_low=np.floor((scan_lower - lower) / resolution).astype(np.int64),
        box_high=np.floor((scan_upper - lower) / resolution).astype(np.int64),
    )


def _seed_voxel(
    seed_file: NDArray[np.float64], seed_map: NDArray[np.float64], grid: _WorkingGrid, axis: str, name: str
) -> NDArray[np.int64]:
    """Index (3,) of the free point's voxel in the working grid.

    Args:
        seed_file: (3,) the free point [m; the file's frame], for the error message.
        seed_map: (3,) the same point [m; map frame].
        grid: the working grid.
        axis: the file's up axis, to give the bounding box in the file's frame.
        name: the file's name, for the error message.

    Raises:
        InputError: the point lies outside the scan's bounding box.
    """
    seed = np.floor((seed_map - grid.lower) / grid.resolution).astype(np.int64)
    if np.any(seed < grid.box_low) or np.any(seed > grid.box_high):
        corners = map_to_file_frame(np.stack([grid.scan_lower, grid.scan_upper]), axis)
        raise InputError(
            f"free point {seed_file.tolist()} lies outside the scan {name}, whose bounding box is "
            f"{corners.min(axis=0).round(2).tolist()} .. {corners.max(axis=0).round(2).tolist()} (file frame)"
        )
    return seed


class _Closing:
    """Closings of one surface at any radius (steps C1 to C3 of the module docstring).

    The surface's distance transform is made on first need and shared by every radius above 1.

    Args:
        surface: (nx, ny, nz) bool, the surface voxels.
    """

    def __init__(self, surface: NDArray[np.bool_]) -> None:
        self.surface = surface
        self._distance: NDArray[np.float32] | None = None

    def dilated(self, radius: int) -> NDArray[np.bool_]:
        """(nx, ny, nz) bool: voxels within ``radius`` [voxels] of the surface (a fresh array)."""
        if radius == 1:  # the radius-1 ball is the face neighbourhood: cheaper than a transform
            return ndimage.binary_dilation(self.surface, structure=_FACE_6)
        if self._distance is None:
            self._distance = _edt(~self.surface)
        return self._distance <= radius

    def close(self, radius: int) -> tuple[NDArray[np.int32], NDArray[np.bool_], NDArray[np.int64]]:
        """Dilate by ``radius`` [voxels], cap the openings and label the free space.

        Returns:
            The free components (nx, ny, nz) int32 (face connectivity, 0: blocked), the caps
            (nx, ny, nz) bool (outside the dilation), and the labels that touch the grid's border.
        """
        blocked = self.dilated(radius)
        caps = _opening_caps(blocked, radius) & ~blocked
        blocked |= caps
        labels, _ = ndimage.label(~blocked, structure=_FACE_6)
        return labels, caps, _touches_border(labels)


def _enclosed_sizes(labels: NDArray[np.int32], leaked: NDArray[np.int64]) -> NDArray[np.int64]:
    """Voxel count per label, 0 for the blocked label 0 and for the components in ``leaked``."""
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    sizes[leaked] = 0
    return sizes


def _close_around_seed(
    closing: _Closing,
    radii: Sequence[int],
    seed: NDArray[np.int64],
    seed_file: NDArray[np.float64],
    resolution: float,
    name: str,
) -> _Closed:
    """The smallest closing radius that encloses the free point's component.

    The component is the one at ``seed``, or the nearest within ``radius + 1`` voxels when the
    seed lies in the dilation. A radius leaves it either gone or leaking out through the border;
    then the next one is tried. Warns when the component holds less than a tenth of the largest
    enclosed one (the point may be in a rock's hollow).

    Args:
        closing: the surface's closings.
        radii: closing radii [voxels], increasing.
        seed: (3,) the free point's voxel.
        seed_file: (3,) the free point [m; the file's frame], for the messages.
        resolution: voxel edge [m], for the messages.
        name: the file's name, for the messages.

    Raises:
        InputError: every radius leaves the free point's space leaking or gone.
    """
    for radius in radii:
        labels, caps, leaked = closing.close(radius)
        component = _seed_component(labels, seed, radius)
        if component == 0:
            LOG.debug("closing radius %d voxels: no free space left near the free point", radius)
        elif component in leaked:
            LOG.debug("closing radius %d voxels: the free space leaks out of the scan", radius)
        else:
            sizes = _enclosed_sizes(labels, leaked)
            if sizes[component] < 0.1 * sizes.max():
                LOG.warning(
                    "the free point's space in %s holds %.0f m^3, the largest enclosed space %.0f m^3: "
                    "is the point inside a rock?", name, sizes[component] * resolution**3,
                    sizes.max() * resolution**3,
                )
            return _Closed(radius, labels, caps, component)
    raise InputError(
        f"the free space around free point {seed_file.tolist()} in {name} is not enclosed even after "
        f"closing gaps up to {radii[-1] * resolution:g} m: give a point inside the cave, or the scan has a "
        "wide opening that does not face a side of its bounding box"
    )


def _close_largest_enclosed(closing: _Closing, radii: Sequence[int], grid: _WorkingGrid, name: str) -> _Closed:
    """The largest enclosed free component over the closing radii (no free point given).

    The first radius whose largest enclosed component fills :data:`AUTO_ACCEPT_FRACTION` of the
    scan's bounding box ends the search; otherwise the largest over all radii wins (the
    smallest radius on a tie).

    Args:
        closing: the surface's closings.
        radii: closing radii [voxels], increasing.
        grid: the working grid (for the bounding box's volume [voxels]).
        name: the file's name, for the error message.

    Raises:
        InputError: no radius leaves an enclosed free component.
    """
    chosen = None
    best_size = 0
    enough = AUTO_ACCEPT_FRACTION * math.prod((grid.box_high - grid.box_low + 1).tolist())
    for radius in radii:
        labels, caps, leaked = closing.close(radius)
        sizes = _enclosed_sizes(labels, leaked)
        biggest = int(np.argmax(sizes))
        LOG.debug("closing radius %d voxels: largest enclosed component %d voxels", radius, sizes[biggest])
        if sizes[biggest] > best_size:
            best_size = int(sizes[biggest])
            chosen = _Closed(radius, labels, caps, biggest)
        if best_size >= enough:
            break
        del labels, caps  # so that a rejected closing is freed before the next one is made
    if chosen is None:
        raise InputError(
            f"found no enclosed free space in {name} at {grid.resolution:g} m: give a point inside the cave "
            "with --free-point X Y Z (file frame)"
        )
    return chosen


def _cave_free_space(closed: _Closed, surface: NDArray[np.bool_], grid: _WorkingGrid) -> NDArray[np.bool_]:
    """Steps C4 and 2: grow the cave's component back over the closing's band, inside the scan's box.

    Args:
        closed: the chosen closing.
        surface: (nx, ny, nz) bool, the original surface voxels.
        grid: the working grid.

    Returns:
        (nx, ny, nz) bool, the cave's free voxels.
    """
    free = _grow_back(closed.labels, closed.component, surface | closed.caps)
    # Nothing outside the scan's bounding box is cave (caps may leave a sliver beyond a rim).
    low, high = grid.box_low, grid.box_high
    inside_box = np.zeros(grid.shape, dtype=np.bool_)
    inside_box[low[0] : high[0] + 1, low[1] : high[1] + 1, low[2] : high[2] + 1] = True
    free &= inside_box
    return free


def _winding_cave(
    scan: Scan,
    surface: NDArray[np.bool_],
    grid: _WorkingGrid,
    seed: NDArray[np.int64] | None,
    seed_file: NDArray[np.float64] | None,
    name: str,
) -> tuple[_Cave | None, int]:
    """Steps W1 and W2 of the module docstring: the cave as the mesh's winding number sees it.

    Args:
        scan: the mesh [m; map frame].
        surface: (nx, ny, nz) bool, the surface voxels.
        grid: the working grid.
        seed: (3,) the free point's voxel, or None (the largest inside component is taken).
        seed_file: (3,) the free point [m; the file's frame], for the messages.
        name: the file's name, for the messages.

    Returns:
        The cave, or None when nothing is inside or the free point is not (then the closing
        decides); and the winding numbers evaluated.
    """
    found = winding_inside(scan.points, scan.triangles, surface, grid.lower, grid.resolution, grid.box_low, grid.box_high)
    if found.flipped:
        LOG.info("scan %s: reversed %d triangles to orient the mesh's patches consistently", name, found.flipped)
    labels, count = ndimage.label(found.inside, structure=_FACE_6)
    if count == 0:
        LOG.info("scan %s: the mesh's winding number encloses nothing; sealing it by closing instead", name)
        return None, found.evaluations
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    if seed is None:
        component = int(np.argmax(sizes))
    else:
        component = _seed_component(labels, seed, 0)
        if component == 0:
            LOG.info(
                "scan %s: free point %s is not inside the mesh by its winding number; sealing it by closing instead",
                name, seed_file.tolist(),
            )
            return None, found.evaluations
        if sizes[component] < 0.1 * sizes.max():
            LOG.warning(
                "the free point's space in %s holds %.0f m^3, the largest enclosed space %.0f m^3: "
                "is the point inside a rock?", name, sizes[component] * grid.resolution**3,
                sizes.max() * grid.resolution**3,
            )
    free = labels == component
    return _Cave(free=free, core=free, method="winding", radius=0, capped=0, evaluations=found.evaluations), found.evaluations


def _closing_cave(
    surface: NDArray[np.bool_],
    grid: _WorkingGrid,
    seed: NDArray[np.int64] | None,
    seed_file: NDArray[np.float64] | None,
    name: str,
    evaluations: int,
) -> _Cave:
    """Steps C1 to C4 of the module docstring: the cave sealed by the closing.

    Args:
        surface: (nx, ny, nz) bool, the surface voxels.
        grid: the working grid.
        seed: (3,) the free point's voxel, or None (automatic).
        seed_file: (3,) the free point [m; the file's frame], for the messages.
        name: the file's name, for the messages.
        evaluations: winding numbers evaluated before (a mesh the winding number did not settle).

    Raises:
        InputError: as :func:`_close_around_seed` and :func:`_close_largest_enclosed`.
    """
    radii = closing_radii(grid.resolution)
    closing = _Closing(surface)
    if seed is not None:
        closed = _close_around_seed(closing, radii, seed, seed_file, grid.resolution, name)
    else:
        closed = _close_largest_enclosed(closing, radii, grid, name)
    del closing  # frees the distance transform
    core = closed.labels == closed.component
    free = _cave_free_space(closed, surface, grid)
    return _Cave(free=free, core=core, method="closing", radius=closed.radius, capped=int(closed.caps.sum()),
                 evaluations=evaluations)


def _cropped_occupancy(free: NDArray[np.bool_], grid: _WorkingGrid) -> VoxelGrid:
    """Step 2's crop: occupancy of the scan's box plus :data:`MARGIN_VOXELS` a side [core NED frame].

    Args:
        free: (nx, ny, nz) bool, the cave's free voxels in the working grid [map-frame axes].
        grid: the working grid.
    """
    low = grid.box_low - MARGIN_VOXELS
    high = grid.box_high + MARGIN_VOXELS + 1
    free_map = free[low[0] : high[0], low[1] : high[1], low[2] : high[2]]
    origin_map = grid.lower + (low + 0.5) * grid.resolution
    return VoxelGrid.from_map_frame(~free_map, origin_map, grid.resolution)


def load_scan(
    path: str | Path,
    resolution: float,
    free_point: Sequence[float] | None = None,
    up_axis: str = "z",
    max_voxels: int = MAX_VOXELS,
) -> ScanWorld:
    """Load a mesh or point cloud as an enclosed voxel world (the algorithm: module docstring).

    Args:
        path: .obj, .stl, .ply (mesh or cloud) or .pcd file.
        resolution: voxel edge [m], > 0.
        free_point: (3,) a point in the cave's free space [m; the file's own frame]; None to pick
            the deepest point of the largest enclosed free component.
        up_axis: the file's up axis, "z" (the map frame) or "y" (Blender/OBJ exports).
        max_voxels: the most voxels the padded working grid may have.

    Returns:
        The world and how it was made.

    Raises:
        InputError: bad file, resolution or up axis; a grid above ``max_voxels``; a free point
            outside the scan, in its surface, or whose free space cannot be sealed; no enclosed
            free space when no free point is given.
    """
    started = time.perf_counter()
    resolution = checked_resolution(resolution)
    axis = _up_axis(up_axis)
    _checked_free_point(free_point)
    path = Path(path)
    return build_scan(read_scan(path, axis), path.name, resolution, free_point, axis, max_voxels, started)


def build_scan(
    scan: Scan,
    name: str,
    resolution: float,
    free_point: Sequence[float] | None = None,
    up_axis: str = "z",
    max_voxels: int = MAX_VOXELS,
    started: float | None = None,
) -> ScanWorld:
    """The enclosed voxel world of geometry already read (a file's, or a PointCloud2's).

    Args:
        scan: the geometry [m; map frame].
        name: what messages call it (a file name, a topic).
        resolution: voxel edge [m], > 0.
        free_point: (3,) a point in free space [m; the source's own frame], or None (automatic).
        up_axis: the source's up axis ("z": the source is in the map frame).
        max_voxels: the most voxels the padded working grid may have.
        started: ``time.perf_counter()`` when the work began (for ``build_s``; default now).

    Raises:
        InputError: as :func:`load_scan`.
    """
    started = time.perf_counter() if started is None else started
    resolution = checked_resolution(resolution)
    axis = _up_axis(up_axis)
    seed_file = _checked_free_point(free_point)
    if len(scan.points) == 0 or not np.all(np.isfinite(scan.points)):
        raise InputError(f"{name}: no points, or points that are not finite")
    path = Path(name)
    radii = closing_radii(resolution)
    grid = _working_grid(scan, resolution, radii[-1] + 2, path.name, max_voxels)
    seed = seed_map = None
    if seed_file is not None:
        seed_map = file_to_map_frame(seed_file, axis)
        seed = _seed_voxel(seed_file, seed_map, grid, axis, path.name)

    surface = _surface_voxels(scan, grid.lower, resolution, grid.shape)
    if seed is not None and surface[tuple(seed)]:
        raise InputError(f"free point {seed_file.tolist()} lies in an obstacle: its voxel holds the scan's surface")
    cave, evaluations = _winding_cave(scan, surface, grid, seed, seed_file, path.name) if scan.is_mesh else (None, 0)
    if cave is None:
        cave = _closing_cave(surface, grid, seed, seed_file, path.name, evaluations)
    if seed_map is None:
        seed_map = grid.lower + (_deepest_voxel(cave.core) + 0.5) * resolution
    occupancy = _cropped_occupancy(cave.free, grid)
    elapsed = time.perf_counter() - started
    world = ScanWorld(
        grid=occupancy,
        free_point_map=np.asarray(seed_map, dtype=np.float64),
        free_point_file=map_to_file_frame(seed_map, axis),
        method=cave.method,
        closing_radius_voxels=cave.radius,
        capped_voxels=cave.capped,
        winding_evaluations=cave.evaluations,
        is_mesh=scan.is_mesh,
        build_s=elapsed,
    )
    LOG.info(
        "scan %s: %d x %d x %d voxels at %g m, free %.0f m^3 by %s (closing radius %d voxels, %d cap voxels, "
        "%d winding numbers), free point %s (file frame), %.2f s",
        path.name, *occupancy.shape, resolution, occupancy.free_volume_m3, world.method, world.closing_radius_voxels,
        world.capped_voxels, world.winding_evaluations, np.round(world.free_point_file, 2).tolist(), elapsed,
    )
    return world


def load_scan_world(
    path: str | Path,
    resolution: float,
    free_point: Sequence[float] | None = None,
    up_axis: str = "z",
    max_voxels: int = MAX_VOXELS,
) -> VoxelGrid:
    """Load a mesh or point cloud as an enclosed occupancy grid [core NED frame].

    Args:
        path: .obj, .stl, .ply (mesh or cloud) or .pcd file.
        resolution: voxel edge [m], > 0.
        free_point: (3,) a point in the cave's free space [m; the file's own frame]; None to pick
            one automatically (the deepest point of the largest enclosed free component).
        up_axis: the file's up axis: "z" (the file is in the map frame) or "y" (Blender/OBJ
            exports such as the SubT cave tiles; (x, y, z)_file -> (x, -z, y)_map).
        max_voxels: the most voxels the padded working grid may have.

    Returns:
        The grid: free exactly where the flood fill reached, rock elsewhere.

    Raises:
        InputError: see :func:`load_scan`.
    """
    return load_scan(path, resolution, free_point=free_point, up_axis=up_axis, max_voxels=max_voxels).grid
