"""Real scans as worlds: the SubT cave tiles, synthetic rooms, point clouds, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from scipy import ndimage

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.frames import map_to_core_points
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.worlds.mesh import (
    closing_radii,
    file_to_map_frame,
    load_scan,
    load_scan_world,
    map_to_file_frame,
    read_scan,
)

TILES = Path(__file__).resolve().parents[2] / "maps" / "subt_cave_tiles"
STRAIGHT = TILES / "cavestraight02.obj"
CORNER = TILES / "cavecorner01.obj"
STRAIGHT_FREE_POINT = (0.0, 10.0, 0.0)  # file frame, +Y up
CORNER_FREE_POINT = (20.0, 10.0, 0.0)
FACE_CONNECTIVITY = ndimage.generate_binary_structure(3, 1)

# The room: a closed box whose faces sit off the 0.5 m voxel boundaries, so that every face
# lies inside one layer of voxels: the free voxels are exactly those strictly between them.
ROOM_LOW = np.array([0.1, 0.1, 0.1])
ROOM_SIZE = np.array([10.0, 8.0, 6.0])
ROOM_CENTRE = ROOM_LOW + ROOM_SIZE / 2
RESOLUTION = 0.5


def room_mesh(size=ROOM_SIZE, low=ROOM_LOW, subdivisions: int = 3) -> o3d.geometry.TriangleMesh:
    """A closed box [low, low + size] [m], subdivided so that holes can be cut into it."""
    mesh = o3d.geometry.TriangleMesh.create_box(*np.asarray(size, dtype=float))
    mesh = mesh.subdivide_midpoint(number_of_iterations=subdivisions)
    mesh.translate(np.asarray(low, dtype=float))
    return mesh


def without_triangles(mesh: o3d.geometry.TriangleMesh, drop: np.ndarray) -> o3d.geometry.TriangleMesh:
    """A copy of the mesh without the triangles where ``drop`` is True."""
    triangles = np.asarray(mesh.triangles)[~drop]
    return o3d.geometry.TriangleMesh(mesh.vertices, o3d.utility.Vector3iVector(triangles))


def centroids(mesh: o3d.geometry.TriangleMesh) -> np.ndarray:
    return np.asarray(mesh.vertices)[np.asarray(mesh.triangles)].mean(axis=1)


def write_mesh(path: Path, mesh: o3d.geometry.TriangleMesh) -> Path:
    if path.suffix == ".stl":
        mesh.compute_triangle_normals()  # the STL writer needs them
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return path


def room_interior_volume(resolution: float = RESOLUTION) -> float:
    """Volume [m^3] of the voxels strictly between the room's face layers."""
    first = np.floor(ROOM_LOW / resolution) + 1
    last = np.floor((ROOM_LOW + ROOM_SIZE) / resolution) - 1
    return float(np.prod(last - first + 1)) * resolution**3


def free_is_enclosed(grid: VoxelGrid) -> bool:
    occupied = grid.occupied
    faces = (occupied[0], occupied[-1], occupied[:, 0], occupied[:, -1], occupied[:, :, 0], occupied[:, :, -1])
    return all(face.all() for face in faces)


def free_components(grid: VoxelGrid) -> int:
    return ndimage.label(~grid.occupied, structure=FACE_CONNECTIVITY)[1]


def to_core(points_file, up_axis: str = "z") -> np.ndarray:
    return map_to_core_points(file_to_map_frame(points_file, up_axis))


@pytest.fixture(scope="module")
def straight():
    return load_scan(STRAIGHT, RESOLUTION, free_point=STRAIGHT_FREE_POINT, up_axis="y")


# --- the real SubT tiles --------------------------------------------------------------------


def test_straight_tile_is_one_enclosed_passage(straight):
    grid = straight.grid
    # At 0.5 m the passage holds about 57 200 m^3 (59 200 m^3 at 0.2 m) and runs the tile's
    # whole 80.4 m length along x.
    assert 50_000 < grid.free_volume_m3 < 62_000
    extents = grid.free_extents_m()
    assert 79.0 <= extents[0] <= 81.0
    assert 40.0 < extents[1] < 50.0 and 40.0 < extents[2] < 50.0
    assert free_components(grid) == 1
    assert free_is_enclosed(grid)
    assert not grid.is_occupied(to_core(STRAIGHT_FREE_POINT, "y"))
    # The tile's winding number (its normals face the passage) settles it: no closing, no caps.
    assert straight.method == "winding" and straight.closing_radius_voxels == 0 and straight.capped_voxels == 0


def test_tile_surface_is_occupied(straight):
    vertices_core = map_to_core_points(read_scan(STRAIGHT, up_axis="y").points)
    assert straight.grid.contains(vertices_core).all()
    assert straight.grid.is_occupied(vertices_core).all()


def test_corner_tile_finds_its_passage_without_a_free_point():
    automatic = load_scan(CORNER, RESOLUTION, up_axis="y")
    given = load_scan_world(CORNER, RESOLUTION, free_point=CORNER_FREE_POINT, up_axis="y")
    assert np.array_equal(automatic.grid.occupied, given.occupied)
    assert 55_000 < given.free_volume_m3 < 72_000
    assert free_components(given) == 1 and free_is_enclosed(given)
    assert not given.is_occupied(to_core(automatic.free_point_file, "y"))
    np.testing.assert_allclose(file_to_map_frame(automatic.free_point_file, "y"), automatic.free_point_map)


def test_free_point_outside_the_tile_passage_is_rejected():
    # Inside the tile's bounding box, but above and beside the passage: the fill leaks out.
    with pytest.raises(InputError, match="not enclosed"):
        load_scan_world(STRAIGHT, RESOLUTION, free_point=(0.0, 40.0, 20.0), up_axis="y")


# --- synthetic rooms -------------------------------------------------------------------------


def test_closed_room_has_its_interior_volume(tmp_path):
    path = write_mesh(tmp_path / "room.obj", room_mesh())
    grid = load_scan_world(path, RESOLUTION, free_point=ROOM_CENTRE)
    # Every voxel strictly between the face layers is free: growing back after the closing
    # returns exactly the layers the closing took, and the analytic volume is within one voxel
    # per face.
    assert grid.free_volume_m3 == pytest.approx(room_interior_volume())
    analytic = float(np.prod(ROOM_SIZE))
    face_area = 2 * (ROOM_SIZE[0] * ROOM_SIZE[1] + ROOM_SIZE[1] * ROOM_SIZE[2] + ROOM_SIZE[0] * ROOM_SIZE[2])
    assert analytic - RESOLUTION * face_area <= grid.free_volume_m3 <= analytic
    assert free_components(grid) == 1 and free_is_enclosed(grid)
    # Without a free point the room is the only enclosed space.
    automatic = load_scan_world(path, RESOLUTION)
    assert np.array_equal(automatic.occupied, grid.occupied)


def test_open_face_is_spanned_without_leaking(tmp_path):
    mesh = room_mesh()
    top = ROOM_LOW[2] + ROOM_SIZE[2]
    path = write_mesh(tmp_path / "open_top.ply", without_triangles(mesh, np.isclose(centroids(mesh)[:, 2], top)))
    world = load_scan(path, RESOLUTION, free_point=ROOM_CENTRE)
    # The winding number falls to one half across the missing face, where the face was: the
    # free space is the closed room's, to the voxel.
    assert world.method == "winding" and world.capped_voxels == 0
    assert free_is_enclosed(world.grid) and free_components(world.grid) == 1
    assert world.grid.free_volume_m3 == pytest.approx(room_interior_volume())


def test_open_face_of_a_point_cloud_is_capped_without_leaking(tmp_path):
    path = tmp_path / "open_top.pcd"
    assert o3d.io.write_point_cloud(str(path), room_cloud(without_top=True))
    world = load_scan(path, RESOLUTION, free_point=ROOM_CENTRE)
    assert world.method == "closing" and world.capped_voxels > 0
    assert free_is_enclosed(world.grid) and free_components(world.grid) == 1
    assert abs(world.grid.free_volume_m3 - room_interior_volume()) <= RESOLUTION * ROOM_SIZE[0] * ROOM_SIZE[1]


def test_hole_hidden_behind_a_plate_is_closed(tmp_path):
    # A 2 m x 2 m hole in the +x wall, shielded by a plate one free voxel outside it: no side of
    # the bounding box sees through the hole. The winding number spans it where the wall was.
    mesh = room_mesh()
    middle = centroids(mesh)
    wall_x = ROOM_LOW[0] + ROOM_SIZE[0]
    hole = np.isclose(middle[:, 0], wall_x) & (np.abs(middle[:, 1] - ROOM_CENTRE[1]) < 1.0) & (np.abs(middle[:, 2] - ROOM_CENTRE[2]) < 1.0)
    assert hole.sum() >= 4
    room = without_triangles(mesh, hole)
    plate = o3d.geometry.TriangleMesh.create_box(0.01, 4.0, 4.0).subdivide_midpoint(2)
    plate.translate([wall_x + 1.1, ROOM_CENTRE[1] - 2.0, ROOM_CENTRE[2] - 2.0])
    path = write_mesh(tmp_path / "shielded.stl", room + plate)
    world = load_scan(path, RESOLUTION, free_point=ROOM_CENTRE)
    grid = world.grid
    assert world.method == "winding" and world.capped_voxels == 0
    assert free_is_enclosed(grid) and free_components(grid) == 1
    # The room to the voxel: nothing of the slit behind the hole, nor of the hole itself (its
    # voxels' centres lie beyond the wall's plane, where the winding number is below one half).
    assert grid.free_volume_m3 == pytest.approx(room_interior_volume())
    assert not grid.is_occupied(to_core(ROOM_CENTRE))


def room_cloud(without_top: bool = False, spacing: float = 0.1) -> o3d.geometry.PointCloud:
    """Points on the room's faces, ``spacing`` [m] apart (without its top face if asked)."""
    faces = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        u = np.arange(0.0, ROOM_SIZE[others[0]] + 1e-9, spacing)
        w = np.arange(0.0, ROOM_SIZE[others[1]] + 1e-9, spacing)
        uu, ww = np.meshgrid(u, w, indexing="ij")
        for level in (0.0, ROOM_SIZE[axis]):
            if without_top and axis == 2 and level > 0.0:
                continue
            face = np.zeros((uu.size, 3))
            face[:, others[0]], face[:, others[1]], face[:, axis] = uu.ravel(), ww.ravel(), level
            faces.append(face + ROOM_LOW)
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(faces)))


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_point_cloud_of_the_room(tmp_path, suffix):
    path = tmp_path / f"room{suffix}"
    assert o3d.io.write_point_cloud(str(path), room_cloud())
    world = load_scan(path, RESOLUTION, free_point=ROOM_CENTRE)
    assert not world.is_mesh and world.method == "closing" and world.winding_evaluations == 0
    assert world.grid.free_volume_m3 == pytest.approx(room_interior_volume())
    assert free_is_enclosed(world.grid)


# --- frames ----------------------------------------------------------------------------------


def test_y_up_is_a_proper_rotation_taking_file_y_to_map_z():
    rotation = file_to_map_frame(np.eye(3), "y").T  # columns: images of the file's axes
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(file_to_map_frame([1.0, 2.0, 3.0], "y"), [1.0, -3.0, 2.0])
    points = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_allclose(map_to_file_frame(file_to_map_frame(points, "y"), "y"), points)
    np.testing.assert_allclose(file_to_map_frame(points, "z"), points)


def test_y_up_file_stands_upright(tmp_path):
    # A room 4 m wide (x), 20 m tall (file +y), 6 m deep (file z), in the file's Y-up frame.
    size, low = np.array([4.0, 20.0, 6.0]), np.array([0.1, 0.1, 0.1])
    path = write_mesh(tmp_path / "tall.obj", room_mesh(size=size, low=low, subdivisions=2))
    inside_file = low + np.array([2.0, 15.0, 1.0])  # high up, near the file's z = 0 wall
    grid = load_scan_world(path, RESOLUTION, free_point=inside_file, up_axis="y")
    extents = grid.free_extents_m()  # core x, y, z
    assert extents[2] > 18.0 and extents[0] < 4.0 and extents[1] < 6.0
    # (x, y, z)_file -> (x, -z, y)_map: the point is free, its mirror image across map y = 0 is not.
    inside_map = file_to_map_frame(inside_file, "y")
    np.testing.assert_allclose(inside_map, [2.1, -1.1, 15.1])
    assert not grid.is_occupied(map_to_core_points(inside_map))
    assert grid.is_occupied(map_to_core_points(inside_map * [1.0, -1.0, 1.0]))
    # Heights [m; map z] of the free voxels span the file's y range.
    occupied_map, origin_map = grid.to_map_frame()
    heights = origin_map[2] + np.flatnonzero((~occupied_map).any(axis=(0, 1))) * RESOLUTION
    assert heights.min() < 1.0 and heights.max() > 19.0
    # Read as z up, the same file is a 20 m long room lying on its side.
    flat = load_scan_world(path, RESOLUTION, free_point=inside_file, up_axis="z")
    assert flat.free_extents_m()[1] > 18.0 and flat.free_extents_m()[2] < 6.0


# --- bad input -------------------------------------------------------------------------------


@pytest.fixture()
def room_file(tmp_path) -> Path:
    return write_mesh(tmp_path / "room.obj", room_mesh(subdivisions=1))


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_scan_world(tmp_path / "nowhere.obj", RESOLUTION)


def test_unsupported_suffix(tmp_path):
    path = tmp_path / "cave.txt"
    path.write_text("v 0 0 0\n")
    with pytest.raises(InputError, match="unsupported scan format"):
        load_scan_world(path, RESOLUTION)


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl", ".pcd"])
def test_garbage_file(tmp_path, suffix):
    path = tmp_path / f"garbage{suffix}"
    path.write_bytes(np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="empty or corrupt"):
        load_scan_world(path, RESOLUTION)


def test_truncated_and_empty_obj(tmp_path):
    truncated = tmp_path / "truncated.obj"
    truncated.write_bytes(STRAIGHT.read_bytes()[:300_000])
    empty = tmp_path / "empty.obj"
    empty.write_text("")
    for path in (truncated, empty):
        with pytest.raises(InputError, match="empty or corrupt"):
            load_scan_world(path, RESOLUTION)


@pytest.mark.parametrize("point", [ROOM_LOW, ROOM_LOW + [5.0, 4.0, 0.0], ROOM_LOW + [10.0, 4.0, 3.0]])
def test_free_point_in_an_obstacle(room_file, point):
    with pytest.raises(InputError, match="obstacle"):
        load_scan_world(room_file, RESOLUTION, free_point=point)


@pytest.mark.parametrize("point", [(50.0, 4.0, 3.0), (5.0, 4.0, -1.0)])
def test_free_point_outside_the_map(room_file, point):
    with pytest.raises(InputError, match="outside the scan"):
        load_scan_world(room_file, RESOLUTION, free_point=point)


@pytest.mark.parametrize("point", [(1.0, 2.0), (1.0, np.nan, 2.0), "middle"])
def test_free_point_malformed(room_file, point):
    with pytest.raises(InputError, match="free point"):
        load_scan_world(room_file, RESOLUTION, free_point=point)


@pytest.mark.parametrize("resolution", [0.0, -0.5, float("nan"), float("inf"), "fine"])
def test_bad_resolution(room_file, resolution):
    with pytest.raises(InputError, match="resolution"):
        load_scan_world(room_file, resolution)


def test_grid_too_large(room_file):
    with pytest.raises(InputError, match="max_voxels"):
        load_scan_world(room_file, 0.01, max_voxels=10_000_000)


def test_bad_up_axis(room_file):
    with pytest.raises(InputError, match="up axis"):
        load_scan_world(room_file, RESOLUTION, up_axis="x")


def test_no_enclosed_space_asks_for_a_free_point(tmp_path):
    floor = o3d.geometry.TriangleMesh.create_box(10.0, 10.0, 0.01).subdivide_midpoint(2)
    path = write_mesh(tmp_path / "floor.obj", floor)
    with pytest.raises(InputError, match="--free-point"):
        load_scan_world(path, RESOLUTION)


def test_closing_radii_run_from_half_a_metre_to_two_metres():
    assert closing_radii(0.5) == (1, 2, 3, 4)
    assert closing_radii(0.2) == (3, 5, 8, 10)
    for resolution in (1.0, 0.5, 0.45, 0.25, 0.2, 0.1):
        radii = closing_radii(resolution)
        assert list(radii) == sorted(set(radii)) and radii[0] * resolution >= 0.5 - 1e-9
        assert radii[-1] * resolution >= 2.0 - 1e-9 and len(radii) >= 3
