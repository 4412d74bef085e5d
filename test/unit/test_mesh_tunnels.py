"""Open, holed tunnel networks as scans: the free space is the whole network, and nothing more.

The network is built from 0.5 m cells in its own frame: a 60 m main tunnel open at its portal
(x = 0), a cross branch and a bend at the far end, all 3 m x 3 m, with holes of 1 m to 2 m cut
into the roof and one into a side wall. Its surface is the faces between tunnel and rock
cells, so the tunnels' volume is known exactly. The network is turned by 20 degrees about z and
shifted off the voxel lattice before it is written, so no wall lies along a voxel boundary.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy import ndimage

from underground_ros.core.mapping.frames import core_to_map_points, map_to_core_points
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.worlds.inside import winding_inside, winding_numbers
from underground_ros.core.worlds.mesh import load_scan

RESOLUTION = 0.5
CELL = 0.5
"""Edge of the cells the networks are built from [m; network frame]."""
TURN = np.radians(20.0)
SHIFT = np.array([0.13, 0.27, 0.11])
"""Network frame to map frame: turn about z, then shift [m]."""
FACE_CONNECTIVITY = ndimage.generate_binary_structure(3, 1)


@dataclasses.dataclass(frozen=True)
class Network:
    """Tunnels as boxes of cells, and the openings cut into their surface.

    Attributes:
        tunnels: ((low, high), ...) cell boxes [low, high) [cells; network frame].
        openings: ((axis, level, low, high), ...): the faces whose normal is along ``axis`` at
            coordinate ``level`` [m], within ``low`` .. ``high`` [m] along the other two axes
            (in increasing order), are left out.
        free_point: a point in the tunnels [m; network frame].
        ends: points that must be free, one near each end of the network [m; network frame].
    """

    tunnels: tuple
    openings: tuple
    free_point: tuple
    ends: tuple


# One level: a 60 m main tunnel along x with its portal at x = 0, a cross branch, and a bend at
# the far end; four roof holes (2 m, 1 m, 1.5 m, 1 m x 2 m) and one 1.5 m x 1 m side-wall hole.
LEVEL = Network(
    tunnels=(((0, 0, 0), (120, 6, 6)), ((54, -30, 0), (60, 36, 6)), ((114, 6, 0), (120, 46, 6))),
    openings=(
        (0, 0.0, (0.0, 0.0), (3.0, 3.0)),  # the portal
        (2, 3.0, (10.0, 0.5), (12.0, 2.5)),
        (2, 3.0, (40.0, 1.0), (41.0, 2.0)),
        (2, 3.0, (27.5, -10.0), (29.0, -8.5)),
        (2, 3.0, (58.0, 10.0), (59.0, 12.0)),
        (1, 0.0, (20.0, 1.0), (21.5, 2.0)),
    ),
    free_point=(15.0, 1.5, 1.5),
    ends=((0.75, 1.5, 1.5), (28.5, -14.0, 1.5), (28.5, 17.0, 1.5), (58.5, 22.0, 1.5)),
)
# Two levels, as mines are: the level above, plus a parallel drift beyond a 3 m pillar, and an
# upper drift 3 m above the main tunnel joined to it by a raise. The holes in the main tunnel's
# roof lie under the upper drift, among them a 3 m stretch where the roof is gone, those in its
# side wall face the drift, and the upper drift's floor has holes too: no side of the bounding
# box sees through them, and a closing that seals the 3 m gap seals the 3 m tunnels as well.
MINE = Network(
    tunnels=LEVEL.tunnels + (((20, 12, 0), (100, 18, 6)), ((10, 0, 12), (110, 6, 18)), ((100, 0, 6), (106, 6, 12))),
    openings=LEVEL.openings + (
        (2, 3.0, (16.0, 0.5), (18.0, 2.5)),
        (2, 3.0, (33.0, 1.0), (34.5, 2.5)),
        (2, 6.0, (16.0, 0.5), (17.5, 2.0)),
        (2, 6.0, (45.0, 1.0), (47.0, 2.0)),
        (1, 3.0, (35.0, 1.0), (37.0, 2.0)),
        (1, 3.0, (44.0, 0.5), (45.0, 2.5)),
        (1, 6.0, (30.0, 1.0), (31.5, 2.0)),
        (2, 9.0, (25.0, 1.0), (27.0, 2.0)),
        (2, 3.0, (30.0, -1.0), (33.0, 4.0)),  # a 3 m stretch of the roof gone, under the upper drift
    ),
    free_point=LEVEL.free_point,
    ends=LEVEL.ends + ((10.75, 7.5, 1.5), (49.25, 7.5, 1.5), (5.75, 1.5, 7.5), (54.25, 1.5, 7.5)),
)


def tunnel_cells(network: Network) -> tuple[np.ndarray, np.ndarray]:
    """The tunnel cells (bool, with two rock cells around) and the index of cell (0, 0, 0) in it."""
    low = np.min([box[0] for box in network.tunnels], axis=0) - 2
    high = np.max([box[1] for box in network.tunnels], axis=0) + 2
    cells = np.zeros(high - low, dtype=bool)
    for box_low, box_high in network.tunnels:
        cells[tuple(slice(a - o, b - o) for a, b, o in zip(box_low, box_high, low, strict=True))] = True
    return cells, -low


def tunnel_volume_m3(network: Network) -> float:
    return float(tunnel_cells(network)[0].sum()) * CELL**3


def _cut(network: Network, centres: np.ndarray, axis: int) -> np.ndarray:
    """Which faces (centres [m; network frame], normal along ``axis``) the openings leave out."""
    cut = np.zeros(len(centres), dtype=bool)
    for opening_axis, level, low, high in network.openings:
        if opening_axis != axis:
            continue
        across = centres[:, [a for a in range(3) if a != axis]]
        cut |= np.isclose(centres[:, axis], level) & np.all((across > low) & (across < high), axis=1)
    return cut


def network_frame_to_map(points: np.ndarray) -> np.ndarray:
    c, s = np.cos(TURN), np.sin(TURN)
    return points @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + SHIFT


def map_to_network_frame(points: np.ndarray) -> np.ndarray:
    c, s = np.cos(TURN), np.sin(TURN)
    return (points - SHIFT) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def network_mesh(network: Network, cut: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The network's surface: vertices (n, 3) [m; map frame] and triangles (m, 3), normals facing
    out of the tunnels (the winding number is +1 inside)."""
    cells, origin = tunnel_cells(network)
    quads = []
    for axis in range(3):
        b, c = (axis + 1) % 3, (axis + 2) % 3
        here = np.take(cells, range(cells.shape[axis] - 1), axis=axis)
        there = np.take(cells, range(1, cells.shape[axis]), axis=axis)
        for leaving, mask in ((True, here & ~there), (False, ~here & there)):
            corner = np.argwhere(mask) - origin
            corner[:, axis] += 1
            order = [(0, 0), (1, 0), (1, 1), (0, 1)] if leaving else [(0, 0), (0, 1), (1, 1), (1, 0)]
            quad = np.repeat(corner[:, None, :], 4, axis=1)
            for k, (db, dc) in enumerate(order):
                quad[:, k, b] += db
                quad[:, k, c] += dc
            if cut:
                quad = quad[~_cut(network, quad.mean(axis=1) * CELL, axis)]
            quads.append(quad)
    quads = np.concatenate(quads)
    vertices, index = np.unique(quads.reshape(-1, 3), axis=0, return_inverse=True)
    index = index.reshape(-1, 4)
    triangles = np.concatenate([index[:, [0, 1, 2]], index[:, [0, 2, 3]]])
    return network_frame_to_map(vertices * CELL), triangles


def write_network(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> Path:
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return path


def free_centres_network(grid: VoxelGrid) -> np.ndarray:
    """Centres of the free voxels [m; network frame]."""
    free = np.argwhere(~grid.occupied)
    centres_core = grid.lower + (free + 0.5) * grid.resolution
    return map_to_network_frame(core_to_map_points(centres_core))


def in_cells(points: np.ndarray, cells: np.ndarray, origin: np.ndarray) -> np.ndarray:
    index = np.floor(points / CELL).astype(int) + origin
    inside = np.all((index >= 0) & (index < cells.shape), axis=1)
    result = np.zeros(len(points), dtype=bool)
    result[inside] = cells[tuple(index[inside].T)]
    return result


def must_be_free(network: Network, grid: VoxelGrid) -> np.ndarray:
    """(nx, ny, nz) bool: voxels whose whole cube lies inside the tunnels (so no wall touches them)."""
    cells, origin = tunnel_cells(network)
    index = np.argwhere(np.ones(grid.shape, dtype=bool))
    centres_map = core_to_map_points(grid.lower + (index + 0.5) * grid.resolution)
    index = index[in_cells(map_to_network_frame(centres_map), cells, origin)]
    centres_map = core_to_map_points(grid.lower + (index + 0.5) * grid.resolution)
    inside = np.ones(len(index), dtype=bool)
    for corner in np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1])).reshape(3, -1).T:
        inside &= in_cells(map_to_network_frame(centres_map + corner * grid.resolution / 2), cells, origin)
    needed = np.zeros(grid.shape, dtype=bool)
    needed[tuple(index[inside].T)] = True
    return needed


def free_point_map(network: Network) -> np.ndarray:
    return network_frame_to_map(np.array(network.free_point))


@pytest.fixture(scope="module", params=["level", "mine"])
def network(request, tmp_path_factory):
    """(network, its file, the loaded world)."""
    network = {"level": LEVEL, "mine": MINE}[request.param]
    path = write_network(tmp_path_factory.mktemp("network") / f"{request.param}.ply", *network_mesh(network))
    return network, path, load_scan(path, RESOLUTION, free_point=free_point_map(network))


def test_open_holed_network_is_one_free_space(network):
    network, _, world = network
    grid = world.grid
    assert world.method == "winding"
    assert ndimage.label(~grid.occupied, structure=FACE_CONNECTIVITY)[1] == 1
    occupied = grid.occupied
    assert all(face.all() for face in (occupied[0], occupied[-1], occupied[:, 0], occupied[:, -1],
                                        occupied[:, :, 0], occupied[:, :, -1]))
    # Every voxel that no wall touches is free: the tunnels keep their full width past every
    # hole, to the portal and to the end of every branch.
    needed = must_be_free(network, grid)
    assert not (needed & grid.occupied).any()
    assert grid.free_volume_m3 >= needed.sum() * RESOLUTION**3
    assert not grid.is_occupied(map_to_core_points(network_frame_to_map(np.array(network.ends)))).any()


def test_open_holed_network_does_not_leak(network):
    # Every free voxel lies in the tunnels grown by one voxel: nothing beyond the portal, above
    # a roof hole, in the rock between the levels or behind a wall hole is free.
    network, _, world = network
    cells, origin = tunnel_cells(network)
    grown = ndimage.binary_dilation(cells, structure=np.ones((3, 3, 3), dtype=bool))
    centres = free_centres_network(world.grid)
    assert in_cells(centres, grown, origin).all()
    assert centres[:, 0].min() > -CELL
    assert world.grid.free_volume_m3 <= tunnel_volume_m3(network)


def test_network_without_a_free_point_is_the_same(network):
    _, path, world = network
    automatic = load_scan(path, RESOLUTION)
    assert np.array_equal(automatic.grid.occupied, world.grid.occupied)


def test_flipped_triangles_are_reoriented(tmp_path):
    # A scan's normals may face into the cave, and some triangles may be the wrong way round:
    # the loader orients every connected patch by its majority, so the result is the same.
    vertices, triangles = network_mesh(LEVEL)
    reference = load_scan(write_network(tmp_path / "level.ply", vertices, triangles), RESOLUTION,
                          free_point=free_point_map(LEVEL))
    triangles = triangles[:, [0, 2, 1]]  # normals into the tunnels
    flip = np.random.default_rng(3).random(len(triangles)) < 0.1
    triangles[flip] = triangles[flip][:, [0, 2, 1]]
    world = load_scan(write_network(tmp_path / "flipped.obj", vertices, triangles), RESOLUTION,
                      free_point=free_point_map(LEVEL))
    assert world.method == "winding"
    assert np.array_equal(world.grid.occupied, reference.grid.occupied)


def test_closed_network_is_the_open_one_without_the_openings(tmp_path, network):
    # With the portal and the holes closed, the free space is the same tunnels, less at most the
    # voxels in the openings' planes.
    network, _, world = network
    path = write_network(tmp_path / "closed.ply", *network_mesh(network, cut=False))
    closed = load_scan(path, RESOLUTION, free_point=free_point_map(network)).grid
    assert np.array_equal(closed.lower, world.grid.lower) and closed.shape == world.grid.shape
    assert not (~closed.occupied & world.grid.occupied).any()
    assert world.grid.free_volume_m3 - closed.free_volume_m3 < 0.05 * closed.free_volume_m3


@pytest.mark.parametrize("network", [LEVEL, MINE], ids=["level", "mine"])
def test_winding_inside_matches_evaluating_every_voxel(network):
    # The loader evaluates the winding number at a few per cent of the voxels (block corners,
    # where the band's two sides meet); the cave it finds is the one that evaluating every voxel
    # of the box gives.
    vertices, triangles = network_mesh(network)
    lower = np.floor(vertices.min(axis=0) / RESOLUTION) * RESOLUTION - RESOLUTION
    shape = tuple((np.floor((vertices.max(axis=0) - lower) / RESOLUTION) + 2).astype(int))
    lattice = np.array([(i, j) for i in range(5) for j in range(5 - i)]) / 4.0  # a quarter voxel apart
    corners = vertices[triangles]
    samples = (corners[:, None, 0] + lattice[None, :, :1] * (corners[:, None, 1] - corners[:, None, 0])
               + lattice[None, :, 1:] * (corners[:, None, 2] - corners[:, None, 0])).reshape(-1, 3)
    surface = np.zeros(shape, dtype=bool)
    surface[tuple(np.floor((samples - lower) / RESOLUTION).astype(int).T)] = True
    box_low, box_high = np.ones(3, dtype=int), np.array(shape) - 2
    found = winding_inside(vertices, triangles, surface, lower, RESOLUTION, box_low, box_high)
    everywhere = np.zeros(shape, dtype=bool)
    index = np.argwhere(np.ones(tuple(box_high - box_low + 1), dtype=bool)) + box_low
    magnitude = np.abs(winding_numbers(vertices, triangles, lower + (index + 0.5) * RESOLUTION))
    everywhere[tuple(index.T)] = magnitude > 0.5
    everywhere &= ~surface
    seed = tuple(np.floor((free_point_map(network) - lower) / RESOLUTION).astype(int))
    caves = []
    for inside in (found.inside, everywhere):
        labels = ndimage.label(inside, structure=FACE_CONNECTIVITY)[0]
        caves.append(labels == labels[seed])
    assert caves[0].sum() > 0.5 * tunnel_volume_m3(network) / RESOLUTION**3
    assert np.array_equal(caves[0], caves[1])
    assert found.evaluations < 0.2 * len(index)
