"""Figures of worlds: hillshaded height map and class map with start/goal pairs."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LightSource, ListedColormap  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from .classes import CLASSES, PALETTE, Hardness  # noqa: E402
from .world import World  # noqa: E402

MAX_PLOT_CELLS = 800  # downsample larger maps for plotting


def _extent(world: World) -> list[float]:
    return [-world.half_m, world.half_m, -world.half_m, world.half_m]


def draw_heights(ax, world: World) -> None:
    """Hillshaded height map (terrain colours) on ``ax`` with a colour bar."""
    step = max(1, world.n // MAX_PLOT_CELLS)
    h = world.heights[::step, ::step]
    rgb = LightSource(azdeg=315, altdeg=45).shade(h, cmap=plt.cm.terrain, blend_mode="soft",
                                                  vert_exag=2.0, dx=world.cell_m * step, dy=world.cell_m * step)
    ax.imshow(rgb, origin="lower", extent=_extent(world))
    sm = plt.cm.ScalarMappable(cmap=plt.cm.terrain, norm=plt.Normalize(h.min(), h.max()))
    plt.colorbar(sm, ax=ax, fraction=0.046, pad=0.04, label="height [m]")


def draw_classes(ax, world: World) -> None:
    """Class map with hardness shading on deformable patches and a legend."""
    step = max(1, world.n // MAX_PLOT_CELLS)
    cls = world.class_map[::step, ::step]
    ax.imshow(cls, origin="lower", extent=_extent(world), cmap=ListedColormap(PALETTE / 255.0),
              vmin=-0.5, vmax=len(CLASSES) - 0.5, interpolation="nearest")
    p = world.num_patches
    half_grid = p * world.patch_m / 2
    soft = np.ma.masked_where(world.patch_hardness != Hardness.SOFT, np.ones_like(world.patch_hardness))
    ax.imshow(soft, origin="lower", extent=[-half_grid, half_grid, -half_grid, half_grid], cmap="Greys",
              alpha=0.25, vmin=0, vmax=1, interpolation="nearest")
    present = sorted(set(np.unique(world.patch_class).tolist()))
    handles = [Patch(facecolor=PALETTE[c] / 255.0, edgecolor="k", label=CLASSES[c].name) for c in present]
    if (world.patch_hardness == Hardness.SOFT).any():
        handles.append(Patch(facecolor="grey", alpha=0.4, label="soft (shaded)"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, title="class")


def draw_start_goal(ax, world: World) -> None:
    """Start (circle, numbered) and goal (star) markers, pairs joined by faint lines."""
    if not len(world.start_goal):
        return
    sg = world.start_goal
    for k, (s, g) in enumerate(sg):
        ax.plot([s[0], g[0]], [s[1], g[1]], color="w", lw=0.5, alpha=0.5)
        ax.annotate(str(k), s[:2], color="w", fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.scatter(sg[:, 1, 0], sg[:, 1, 1], marker="*", c="red", edgecolors="k", s=110, label="goal", zorder=3)
    ax.scatter(sg[:, 0, 0], sg[:, 0, 1], marker="o", c="lime", edgecolors="k", s=18, label="start k", zorder=4)


def plot_world(world: World, out: str | Path) -> Path:
    """Save a two-panel figure (heights, classes) of ``world`` as PNG."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5), constrained_layout=True)
    draw_heights(axes[0], world)
    draw_classes(axes[1], world)
    for ax in axes:
        draw_start_goal(ax, world)
        ax.set_xlabel("x (east) [m]")
        ax.set_ylabel("y (north) [m]")
    axes[0].set_title("height (hillshade)")
    axes[1].set_title("surface class")
    s = world.slope_stats()
    fig.suptitle(f"{world.name}: {world.level} level, {world.kind}, {world.source}; "
                 f"slope mean {s['slope_mean_deg']:.1f} deg, p95 {s['slope_p95_deg']:.1f} deg")
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
