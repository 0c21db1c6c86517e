"""The report's figures (matplotlib, Agg canvas, no pyplot state), each returned as PNG bytes."""

from __future__ import annotations

import io

import numpy as np

from ..control import DT_S
from .labels import name
from .tables import DOFS, accuracy_labels, best_baseline, figure_level, sweep_sizes

HORIZONS = (16, 32, 64)
"""prediction horizons of the trajectory figure (the paper's Fig. 4), those within the shown rollout"""
DPI = 100


def _figure(figsize):
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, constrained_layout=True)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return buf.getvalue()


def _colours(labels: list[str]) -> dict[str, tuple]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {lb: cmap(i % 10) for i, lb in enumerate(labels)}


def one_step_bars(results: dict) -> bytes | None:
    """Grouped bars: one-step RMSE per DoF, one bar per method (Fig. 3 left)."""
    level = figure_level(results)
    per_dof = results.get("mse_per_dof_one_step") or {}
    labels = [lb for lb in accuracy_labels(results) if level in per_dof.get(lb, {})]
    if not labels:
        return None
    fig = _figure((10, 4))
    ax = fig.subplots()
    width = 0.8 / len(labels)
    colours = _colours(labels)
    for i, lb in enumerate(labels):
        ax.bar(np.arange(6) + (i - (len(labels) - 1) / 2) * width, per_dof[lb][level], width,
               label=name(results, lb), color=colours[lb])
    ax.set_xticks(np.arange(6), DOFS)
    ax.set_ylabel("one-step RMSE")
    ax.set_title(f"One-step error per DoF, {level} level")
    ax.legend(fontsize=8, ncols=min(len(labels), 5))
    return _png(fig)


def error_vs_step(results: dict) -> bytes | None:
    """Position and angle error vs prediction step, mean ± std bands (Fig. 3 middle and right)."""
    level = figure_level(results)
    curves = results.get("error_vs_step") or {}
    labels = [lb for lb in accuracy_labels(results) if level in curves.get(lb, {})]
    if not labels:
        return None
    fig = _figure((11, 4))
    axes = fig.subplots(1, 2)
    colours = _colours(labels)
    for ax, key, unit in zip(axes, ("pos_err_m", "ang_err_rad"), ("position error [m]", "angle error [rad]")):
        for lb in labels:
            mean = np.asarray(curves[lb][level][key]["mean"], float)
            std = np.asarray(curves[lb][level][key]["std"], float)
            t = np.arange(1, len(mean) + 1) * DT_S
            ax.plot(t, mean, color=colours[lb], label=name(results, lb))
            ax.fill_between(t, mean - std, mean + std, color=colours[lb], alpha=0.15)
        ax.set_xlabel("prediction time [s]")
        ax.set_ylabel(unit)
        ax.set_ylim(bottom=0)
    axes[0].set_title(f"Position, {level} level")
    axes[1].set_title(f"Angle, {level} level")
    axes[0].legend(fontsize=8)
    return _png(fig)


def examples_sweep(results: dict) -> bytes | None:
    """MSE over all test worlds vs adaptation buffer size, one line per method."""
    sweep = results.get("examples_sweep") or {}
    sizes = sweep_sizes(results)
    labels = [lb for lb in sweep if any(m in sweep[lb].get("all", {}) for m in sizes)]
    if not sizes or not labels:
        return None
    fig = _figure((7, 4))
    ax = fig.subplots()
    colours = _colours(labels)
    for lb in labels:
        ax.plot(range(len(sizes)), [sweep[lb]["all"].get(m, np.nan) for m in sizes], "o-", color=colours[lb],
                label=name(results, lb))
    ax.set_xticks(range(len(sizes)), [m if int(m) else "episode" for m in sizes])
    ax.set_xlabel("adaptation buffer M [transitions]")
    ax.set_ylabel("MSE, all test worlds")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    return _png(fig)


def trajectories(results: dict) -> bytes | None:
    """Ground truth, VA and the best baseline from one query on its terrain at horizons 16, 32, 64 (Fig. 4)."""
    from matplotlib import colormaps
    from matplotlib.colors import LightSource

    traj = results.get("trajectories")
    if not isinstance(traj, dict) or "ground_truth" not in traj:
        return None
    truth = np.asarray(traj["ground_truth"], float)
    horizons = [h for h in HORIZONS if h < len(truth)] or [len(truth) - 1]
    shown = [lb for lb in ("va", best_baseline(results)) if lb in traj.get("predicted", {})]
    colours = {"va": "tab:red", **{lb: "tab:blue" for lb in shown if lb != "va"}}
    fig = _figure((4.2 * len(horizons) + 1.4, 4.4))
    axes = np.atleast_1d(fig.subplots(1, len(horizons)))
    terrain = traj.get("terrain")
    for ax, h in zip(axes, horizons):
        if terrain:
            heights = np.asarray(terrain["heights"], float)
            cell = terrain["cell_m"]
            extent = [terrain["x_min"] - cell / 2, terrain["x_min"] + cell * (heights.shape[1] - 0.5),
                      terrain["y_min"] - cell / 2, terrain["y_min"] + cell * (heights.shape[0] - 0.5)]
            rgb = LightSource(azdeg=315, altdeg=45).shade(heights, cmap=colormaps["terrain"], blend_mode="soft",
                                                          vert_exag=2.0, dx=cell, dy=cell)
            ax.imshow(rgb, origin="lower", extent=extent)
            ax.set_xlim(extent[:2])
            ax.set_ylim(extent[2:])
        ax.plot(truth[:h + 1, 0], truth[:h + 1, 1], "k-", lw=2, label="ground truth")
        for lb in shown:
            pred = np.asarray(traj["predicted"][lb], float)
            ax.plot(pred[:h + 1, 0], pred[:h + 1, 1], "--", color=colours[lb], lw=2, label=name(results, lb))
        ax.plot(*truth[0, :2], "wo", mec="k", label="start")
        ax.set_title(f"horizon {h} ({h * traj.get('dt_s', 0.1):.1f} s)")
        ax.set_xlabel("x (east) [m]")
        ax.set_aspect("equal")
    axes[0].set_ylabel("y (north) [m]")
    axes[0].legend(fontsize=8, loc="best")
    if terrain:
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

        fig.colorbar(ScalarMappable(Normalize(heights.min(), heights.max()), colormaps["terrain"]), ax=list(axes),
                     shrink=0.8, label="height [m]")
    fig.suptitle(f"{traj.get('world', '')} ({traj.get('level', '')}, {traj.get('kind', '')}): episode "
                 f"{traj.get('episode', '')}, from step {traj.get('start', '')}")
    return _png(fig)
