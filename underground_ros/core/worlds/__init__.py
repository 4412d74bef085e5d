"""The paper's four procedural worlds (Figure 2), built from recipes in ``config/worlds.yaml``.

Each generator module holds a frozen ``<Name>Recipe`` (seed and geometry in metres, map frame)
and ``build(recipe, resolution) -> VoxelGrid``. The geometry is a function of position in
metres and of the seed only, so one world voxelised at different resolutions agrees.

Example:
    >>> grid = generate_world("block", 0.5)
    >>> grid.free_extents_m()
    array([30., 30., 30.])
"""

from __future__ import annotations

import math
from pathlib import Path
from types import ModuleType
from typing import Any

from underground_ros.core.errors import InputError
from underground_ros.core.mapping.voxels import VoxelGrid
from underground_ros.core.params import from_mapping, load_section
from underground_ros.core.paths import CONFIG_DIR
from underground_ros.core.worlds import block, chamber, pillars, tunnels

__all__ = ["WORLD_NAMES", "WORLDS_CONFIG", "generate_world", "world_recipe", "world_module"]

WORLD_NAMES = ("block", "pillars", "tunnels", "chamber")
"""Names of the built-in worlds, in the paper's order."""

WORLDS_CONFIG = CONFIG_DIR / "worlds.yaml"
"""Where the recipes live (ROS 2 params-file layout, section ``worlds``)."""

_MODULES: dict[str, ModuleType] = {"block": block, "pillars": pillars, "tunnels": tunnels, "chamber": chamber}
_RECIPES: dict[str, type] = {
    "block": block.BlockRecipe,
    "pillars": pillars.PillarsRecipe,
    "tunnels": tunnels.TunnelsRecipe,
    "chamber": chamber.ChamberRecipe,
}


def world_module(name: str) -> ModuleType:
    """The generator module of world ``name``.

    Raises:
        InputError: ``name`` is not one of :data:`WORLD_NAMES`.
    """
    if name not in _MODULES:
        raise InputError(f"unknown world {name!r}; valid worlds: {', '.join(WORLD_NAMES)}")
    return _MODULES[name]


def world_recipe(
    name: str, recipe_overrides: dict[str, Any] | None = None, config_path: Path | None = None
) -> Any:
    """The recipe of world ``name``: its section of ``config/worlds.yaml`` with overrides applied.

    Keys missing from the file take the recipe's defaults; unknown keys are an error.

    Raises:
        InputError: unknown world, unreadable file, or a bad recipe value.
    """
    world_module(name)
    worlds = load_section(config_path or WORLDS_CONFIG, "worlds")
    section = worlds.get(name) or {}
    if not isinstance(section, dict):
        raise InputError(f"the {name} recipe in the worlds file must be a mapping")
    values = dict(section)
    values.update(recipe_overrides or {})
    try:
        return from_mapping(_RECIPES[name], values)
    except (TypeError, ValueError) as error:
        raise InputError(f"{config_path or WORLDS_CONFIG} [worlds.{name}]: {error}") from None


def generate_world(name: str, resolution: float, recipe_overrides: dict[str, Any] | None = None) -> VoxelGrid:
    """Build world ``name`` at ``resolution`` [m] from its recipe in ``config/worlds.yaml``.

    Args:
        name: one of :data:`WORLD_NAMES`.
        resolution: voxel edge [m], > 0.
        recipe_overrides: recipe fields to replace, e.g. ``{"seed": 3}``.

    Raises:
        InputError: unknown world, non-positive resolution, or a bad recipe.
    """
    module = world_module(name)
    try:
        resolution = float(resolution)
    except (TypeError, ValueError):
        raise InputError(f"resolution must be a number of metres, got {resolution!r}") from None
    if not (math.isfinite(resolution) and resolution > 0):
        raise InputError(f"resolution must be positive, got {resolution}")
    return module.build(world_recipe(name, recipe_overrides), resolution)
