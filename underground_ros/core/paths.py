"""Where the repository's data lives and where caches go."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["REPO_ROOT", "CONFIG_DIR", "MAPS_DIR", "MODELS_DIR", "TASKS_DIR", "cache_dir"]

def _data_root() -> Path:
    """Where ``config/``, ``maps/`` and ``models/`` are: the source tree this package runs from,
    or, installed (``pip install .``, colcon), the ``share/underground_ros`` of its prefix."""
    here = Path(__file__).resolve()
    source = here.parents[2]
    if (source / "config").is_dir() and (source / "package.xml").is_file():
        return source
    for prefix in here.parents:
        share = prefix / "share" / "underground_ros"
        if (share / "config").is_dir():
            return share
    return source  # neither: the missing files are reported where they are read


REPO_ROOT = _data_root()
"""The source tree, or the installed package's share directory (its data files only)."""
CONFIG_DIR = Path(os.environ.get("UNDERGROUND_ROS_CONFIG_DIR") or REPO_ROOT / "config")
"""The parameter files: ``config/`` of the package, or ``UNDERGROUND_ROS_CONFIG_DIR`` (a whole
copy of it, e.g. to try other settings without editing the package's)."""
MAPS_DIR = REPO_ROOT / "maps"
MODELS_DIR = REPO_ROOT / "models"
TASKS_DIR = MAPS_DIR / "tasks"


def cache_dir() -> Path:
    """Directory for cached voxel maps and distance fields.

    ``UNDERGROUND_ROS_CACHE`` wins; otherwise ``$XDG_CACHE_HOME/underground_ros``
    (``~/.cache/underground_ros``). Created on first use.
    """
    explicit = os.environ.get("UNDERGROUND_ROS_CACHE")
    if explicit:
        path = Path(explicit)
    else:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        path = Path(base) / "underground_ros"
    path.mkdir(parents=True, exist_ok=True)
    return path
