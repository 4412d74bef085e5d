"""Draw a voxel world as a three-view map (PNG): top view plus two side views, in the map frame.

The top view (x right, y up) shows, for every vertical column, how many metres of it are free,
hill-shaded so that domes, debris and ramps stand out; solid columns are drawn as rock. Below it
the front view (x-z, looking along +y) and to its right the side view (z-y, looking along -x)
show what fraction of each line of sight is free, with z up so that caves look upright. Task
starts (green) and goals (red) are marked in every view. Uses matplotlib's Agg backend only.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import colors  # noqa: E402
from numpy.typing import NDArray  # noqa: E402
from scipy import ndimage  # noqa: E402

from underground_ros.core.mapping.frames import core_to_map_points  # noqa: E402
from underground_ros.core.mapping.voxels import VoxelGrid  # noqa: E402

__all__ = ["render_world"]

_ROCK_RGB = np.array([0.23, 0.21, 0.2])
_FREE_CMAP = "viridis"
_SIGHT_CMAP = "bone"


def _as_points(points: NDArray[np.float64] | None) -> NDArray[np.float64]:
    if points is None:
        return np.zeros((0, 3))
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return core_to_map_points(points)


def _shaded(
    values: NDArray[np.float64], relief: NDArray[np.float64], solid: NDArray[np.bool_], resolution: float
) -> NDArray[np.float64]:
    """RGB image (rows = y, cols = x): ``values`` coloured, hill-shaded by ``relief`` [m].

    ``solid`` cells are drawn as rock.
    """
    top = max(float(values.max()), 1e-9)
    rgb = plt.get_cmap(_FREE_CMAP)(values / top)[..., :3]
    light = colors.LightSource(azdeg=315, altdeg=35)
    # Rock columns take the highest floor so the walls do not cast artificial cliffs, and the
    # relief is smoothed over ~0.3 m so that voxel steps do not print as contour lines.
    filled = np.where(solid, relief[~solid].max() if (~solid).any() else 0.0, relief)
    filled = ndimage.gaussian_filter(filled, sigma=max(1.0, 0.3 / resolution))
    # LightSource takes row 0 as north; these images are drawn with origin="lower", so flip.
    shaded = light.shade_rgb(
        rgb[::-1], filled[::-1], vert_exag=1.5, dx=resolution, dy=resolution, blend_mode="soft"
    )[::-1].copy()
    shaded[solid] = _ROCK_RGB
    return shaded


def _sight(free: NDArray[np.bool_], axis: int) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Free fraction along ``axis`` and the mask of lines of sight that are entirely rock."""
    count = free.sum(axis=axis)
    fraction = count / max(int(count.max()), 1)
    return fraction, count == 0


def _show_sight(axes, sight: NDArray[np.float64], solid: NDArray[np.bool_], extent: tuple[float, ...]) -> None:
    """Draw a side view: free line-of-sight depth (rows, columns as ``extent`` says) shaded, solid columns as rock."""
    rgb = plt.get_cmap(_SIGHT_CMAP)(0.3 + 0.7 * np.sqrt(sight))[..., :3]
    rgb[solid] = _ROCK_RGB
    axes.imshow(rgb, origin="lower", extent=extent, interpolation="nearest", aspect="equal")


def render_world(
    grid: VoxelGrid,
    out_png: Path,
    title: str,
    starts_core: NDArray[np.float64] | None = None,
    goals_core: NDArray[np.float64] | None = None,
) -> None:
    """Write a top view and two side views of ``grid``'s free space to ``out_png``.

    Args:
        grid: the world.
        out_png: PNG path; parent folders are created.
        title: figure title.
        starts_core: optional (N, 3) task starts [m; core NED], drawn green.
        goals_core: optional (N, 3) task goals [m; core NED], drawn red.
    """
    occupied_map, origin_map = grid.to_map_frame()
    free = ~occupied_map
    resolution = grid.resolution
    lower = origin_map - 0.5 * resolution
    upper = lower + np.array(free.shape) * resolution
    starts, goals = _as_points(starts_core), _as_points(goals_core)

    thickness = free.sum(axis=2) * resolution  # (nx, ny) free metres per column
    solid_columns = thickness == 0
    floor = lower[2] + (np.argmax(free, axis=2) * resolution)  # lowest free voxel per column [m]
    top_rgb = _shaded(thickness.T, floor.T, solid_columns.T, resolution)
    front, front_solid = _sight(free, axis=1)  # (nx, nz)
    side, side_solid = _sight(free, axis=0)  # (ny, nz)

    extent = upper - lower
    width_ratios = [extent[0], max(extent[2], 0.25 * extent[0])]
    height_ratios = [extent[1], max(extent[2], 0.25 * extent[1])]
    scale = 9.0 / max(sum(width_ratios), sum(height_ratios))
    figure = plt.figure(
        figsize=(max(sum(width_ratios) * scale, 5.0) + 1.2, max(sum(height_ratios) * scale, 4.0) + 0.9),
        dpi=120,
    )
    layout = figure.add_gridspec(
        2, 2, width_ratios=width_ratios, height_ratios=height_ratios, wspace=0.08, hspace=0.08
    )
    top_axes = figure.add_subplot(layout[0, 0])
    front_axes = figure.add_subplot(layout[1, 0], sharex=top_axes)
    side_axes = figure.add_subplot(layout[0, 1], sharey=top_axes)
    legend_axes = figure.add_subplot(layout[1, 1])
    legend_axes.axis("off")

    top_axes.imshow(
        top_rgb, origin="lower", extent=(lower[0], upper[0], lower[1], upper[1]), interpolation="nearest"
    )
    top_axes.set_ylabel("y [m]")
    top_axes.set_title("top: free height per column, shaded by floor relief", fontsize=8)
    top_axes.tick_params(labelbottom=False)

    _show_sight(front_axes, front.T, front_solid.T, (lower[0], upper[0], lower[2], upper[2]))
    front_axes.set_xlabel("x [m]")
    front_axes.set_ylabel("z [m]")

    _show_sight(side_axes, side, side_solid, (lower[2], upper[2], lower[1], upper[1]))  # rows = y, cols = z
    side_axes.set_xlabel("z [m]")
    side_axes.tick_params(labelleft=False)
    side_axes.set_title("side: free depth", fontsize=8)

    for points, colour, label in ((starts, "limegreen", "start"), (goals, "red", "goal")):
        if len(points) == 0:
            continue
        style = dict(s=14, c=colour, edgecolors="black", linewidths=0.4, zorder=3)
        top_axes.scatter(points[:, 0], points[:, 1], label=label, **style)
        front_axes.scatter(points[:, 0], points[:, 2], **style)
        side_axes.scatter(points[:, 2], points[:, 1], **style)
    if len(starts) or len(goals):
        handles, labels = top_axes.get_legend_handles_labels()
        legend_axes.legend(
            handles, labels, loc="center", bbox_to_anchor=(0.5, 0.5), ncols=2, fontsize=7, frameon=False
        )

    extents = grid.free_extents_m()
    legend_axes.text(
        0.5,
        0.0,
        f"free extents {extents[0]:.1f} x {extents[1]:.1f} x {extents[2]:.1f} m\n"
        f"free volume {grid.free_volume_m3:.0f} m$^3$\nvoxel {resolution:g} m",
        ha="center",
        va="bottom",
        fontsize=7,
        transform=legend_axes.transAxes,
    )
    colourbar = figure.colorbar(
        plt.cm.ScalarMappable(norm=colors.Normalize(0.0, float(thickness.max())), cmap=_FREE_CMAP),
        cax=legend_axes.inset_axes((0.05, 0.8, 0.9, 0.07)),
        orientation="horizontal",
    )
    colourbar.set_label("free height per column [m]", fontsize=7)
    colourbar.ax.tick_params(labelsize=6)
    figure.suptitle(title)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out_png)
    plt.close(figure)
