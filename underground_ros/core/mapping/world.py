"""A world: occupancy grid plus signed distance field, built from a recipe or a scan, cached on disk.

``load_world("chamber")`` builds the procedural chamber; ``load_world("cave.ply")`` loads a scan.
Both are cached under :func:`underground_ros.core.paths.cache_dir`, keyed by a SHA-256 of
everything that went into them: the recipe or the file's bytes, the resolution, the free point,
and the source code of the modules that build them (so a code change never serves a stale map).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.sdf import SignedDistanceField
from underground_ros.core.mapping.voxels import MAX_VOXELS, VoxelGrid, checked_resolution
from underground_ros.core.params import DEFAULT_RESOLUTION_M
from underground_ros.core.paths import CONFIG_DIR, cache_dir

__all__ = ["World", "load_world", "world_from_points", "check_world_spec", "SCAN_SUFFIXES", "CACHE_FORMAT"]

LOG = logging.getLogger(__name__)
SCAN_SUFFIXES = (".obj", ".stl", ".ply", ".pcd")
CACHE_FORMAT = 1
_CORE_DIR = Path(__file__).resolve().parents[1]
_BYTES_PER_VOXEL = 1 + 4 + 4 + 4  # occupancy, distance field, and two edt work arrays


@dataclasses.dataclass(frozen=True, eq=False)
class World:
    """A map ready for planning and control.

    Attributes:
        name: world name ("chamber") or the scan's file stem.
        grid: occupancy [core NED frame].
        sdf: signed distance field on the same grid.
        source: "procedural" or the scan's path.
        build_s: wall time to build or load [s].
        cached: whether it came from the disk cache.
        key: the cache key (hex SHA-256).
    """

    name: str
    grid: VoxelGrid
    sdf: SignedDistanceField
    source: str
    build_s: float
    cached: bool
    key: str

    @property
    def resolution(self) -> float:
        """Voxel edge [m]."""
        return self.grid.resolution


def _source_digest() -> str:
    """Hash of the code that builds maps, so the cache follows code changes."""
    digest = hashlib.sha256()
    files = sorted((_CORE_DIR / "worlds").glob("*.py")) + [_CORE_DIR / "mapping" / "voxels.py",
                                                           _CORE_DIR / "mapping" / "sdf.py"]
    for path in files:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _cache_path(key: str) -> Path:
    return cache_dir() / f"world-{key[:32]}.npz"


def _save(path: Path, world_grid: VoxelGrid, sdf: SignedDistanceField, key: str) -> None:
    """Write atomically (temporary file, then rename) so a crash never leaves half a cache file."""
    handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            np.savez(
                stream,
                key=np.array(key),
                format=np.array(CACHE_FORMAT),
                shape=np.array(world_grid.shape),
                occupied_bits=np.packbits(world_grid.occupied, axis=None),
                values=sdf.values,
                origin=world_grid.origin,
                resolution=np.array(world_grid.resolution),
            )
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _load(path: Path, key: str) -> tuple[VoxelGrid, SignedDistanceField] | None:
    """Read a cache file; None (and a warning) when it is missing, corrupt or not ours."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["key"]) != key or int(data["format"]) != CACHE_FORMAT:
                return None
            shape = tuple(int(n) for n in data["shape"])
            count = int(np.prod(shape))
            occupied = np.unpackbits(data["occupied_bits"], count=count).astype(bool).reshape(shape)
            values = np.ascontiguousarray(data["values"], dtype=np.float32)
            origin = data["origin"].astype(np.float64)
            resolution = float(data["resolution"])
        if values.shape != shape:
            raise ValueError("distance field shape does not match occupancy")
    except Exception as error:  # a damaged cache is rebuilt, never trusted
        LOG.warning("ignoring unreadable map cache %s (%s)", path.name, error)
        return None
    grid = VoxelGrid(occupied=occupied, origin=origin, resolution=resolution)
    return grid, SignedDistanceField(values=values, origin=origin.copy(), resolution=resolution)


def _procedural_recipe(name: str) -> dict:
    from underground_ros.core.params import load_section

    recipes = load_section(CONFIG_DIR / "worlds.yaml", "worlds")
    return dict(recipes.get(name, {}))


def _estimate_voxels(name: str, resolution: float) -> int:
    """Voxel count of a procedural world at ``resolution``, from a cheap 1 m build."""
    from underground_ros.core.worlds import generate_world

    coarse = generate_world(name, 1.0)
    extent = coarse.upper - coarse.lower
    return int(np.prod(np.ceil(extent / resolution) + 1))


def check_world_spec(spec: str | os.PathLike) -> bool:
    """Whether ``spec`` names a scan file (True) or a generated world (False).

    Raises:
        InputError: neither a world name nor an existing scan file of a known type.
    """
    from underground_ros.core.worlds import WORLD_NAMES

    spec_text = os.fspath(spec)
    if spec_text in WORLD_NAMES:
        return False
    path = Path(spec_text)
    if path.suffix.lower() not in SCAN_SUFFIXES:
        raise InputError(f"unknown world '{spec_text}': use one of {', '.join(WORLD_NAMES)} "
                         f"or a scan file ({', '.join(SCAN_SUFFIXES)})")
    if not path.is_file():
        raise InputError(f"scan file not found: {spec_text}")
    return True


def load_world(
    spec: str | os.PathLike,
    resolution: float = DEFAULT_RESOLUTION_M,
    free_point: Sequence[float] | None = None,
    up_axis: str = "z",
    use_cache: bool = True,
    max_voxels: int = MAX_VOXELS,
) -> World:
    """Build or load a world by name or scan path.

    Args:
        spec: a procedural world name (block, pillars, tunnels, chamber) or a path to a mesh
            (.obj, .stl, .ply) or point cloud (.ply, .pcd).
        resolution: voxel edge [m].
        free_point: for scans, a point in free space [m; the file's own frame, z up by default].
        up_axis: for scans, the file's up axis ("z", or "y" for Blender/OBJ exports).
        use_cache: read and write the disk cache.
        max_voxels: refuse grids larger than this (memory guard).

    Raises:
        InputError: unknown world, unreadable scan, bad free point or resolution.
    """
    resolution = checked_resolution(resolution)
    started = time.perf_counter()
    spec_text = os.fspath(spec)
    is_scan = check_world_spec(spec_text)
    if is_scan:
        path = Path(spec_text)
        name = path.stem
        if up_axis not in ("z", "y"):
            raise InputError(f"up axis must be 'z' or 'y', got '{up_axis}'")
        point = None if free_point is None else [float(value) for value in free_point]
        if point is not None and (len(point) != 3 or not all(math.isfinite(v) for v in point)):
            raise InputError(f"free point must be three finite numbers, got {free_point}")
        inputs = {"scan_sha256": _file_digest(path), "free_point": point, "up_axis": up_axis}
    else:
        name = spec_text
        inputs = {"recipe": _procedural_recipe(name)}
    key_source = {"name": name, "resolution": resolution, "code": _source_digest(), "format": CACHE_FORMAT, **inputs}
    key = hashlib.sha256(json.dumps(key_source, sort_keys=True).encode()).hexdigest()
    cache_file = _cache_path(key)

    if use_cache:
        loaded = _load(cache_file, key)
        if loaded is not None:
            grid, sdf = loaded
            return World(name, grid, sdf, "procedural" if not is_scan else spec_text,
                         time.perf_counter() - started, True, key)

    if is_scan:
        from underground_ros.core.worlds.mesh import load_scan_world

        grid = load_scan_world(spec_text, resolution, free_point=free_point, up_axis=up_axis, max_voxels=max_voxels)
    else:
        from underground_ros.core.worlds import generate_world

        voxels = _estimate_voxels(name, resolution)
        if voxels > max_voxels:
            gigabytes = voxels * _BYTES_PER_VOXEL / 1e9
            raise InputError(
                f"resolution {resolution} m gives {voxels:,} voxels for {name} (about {gigabytes:.0f} GB); "
                f"the limit is {max_voxels:,}: use a coarser resolution"
            )
        grid = generate_world(name, resolution)
    sdf = SignedDistanceField.from_grid(grid)
    if use_cache:
        try:
            _save(cache_file, grid, sdf, key)
        except OSError as error:
            LOG.warning("could not write map cache %s (%s)", cache_file, error)
    return World(name, grid, sdf, "procedural" if not is_scan else spec_text, time.perf_counter() - started, False, key)


def world_from_points(
    points: NDArray[np.floating],
    name: str,
    resolution: float = DEFAULT_RESOLUTION_M,
    free_point: Sequence[float] | None = None,
    max_voxels: int = MAX_VOXELS,
) -> World:
    """A world from a point cloud already in memory (a PointCloud2 topic), sealed as scans are.

    Args:
        points: (N, 3) points on the cave's surface [m; map frame, z up].
        name: the world's name (the topic, say).
        resolution: voxel edge [m].
        free_point: a point in free space [m; map frame]; None to pick one automatically.
        max_voxels: refuse grids larger than this.

    Raises:
        InputError: no or non-finite points, a bad free point, or no enclosed free space.
    """
    from underground_ros.core.worlds.mesh import Scan, build_scan

    started = time.perf_counter()
    cloud = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    scan = Scan(points=cloud, triangles=np.zeros((0, 3), dtype=np.int64))
    grid = build_scan(scan, name, resolution, free_point=free_point, max_voxels=max_voxels, started=started).grid
    return World(name, grid, SignedDistanceField.from_grid(grid), "point cloud", time.perf_counter() - started,
                 False, "")
