"""Figures of the benchmark: every method's driven paths on each world's terrain, a frame strip of one trial."""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..errors import InputError  # noqa: E402
from ..sim.render import render_frames, save_frame_strip  # noqa: E402
from ..sim.simulator import Simulator  # noqa: E402
from ..worlds.plot import draw_heights  # noqa: E402
from ..worlds.world import World  # noqa: E402
from .benchmark import load_trajectory  # noqa: E402
from .table import robot_labels  # noqa: E402


def outcomes(trials: list[dict]) -> str:
    """What ``trials`` (of one method) ended in: ``reached`` or the failure cause, each with its count of the
    trials when there are several (``reached 2/3, flipped 1/3``)."""
    ends = Counter("reached" if t["success"] else t["failure"] for t in trials)
    return ", ".join(end if len(trials) == 1 else f"{end} {n}/{len(trials)}" for end, n in ends.most_common())


def paths_figure(world: World, trials: list[dict], out_dir: Path):
    """The figure of :func:`plot_paths` (a pyplot figure: close it)."""
    fig, ax = plt.subplots(figsize=(7.5, 7.5), constrained_layout=True)
    draw_heights(ax, world)
    methods = list(dict.fromkeys(t["method"] for t in trials))
    colours = {m: plt.cm.tab10(i % 10) for i, m in enumerate(methods)}
    labels = {m: f"{m}: {outcomes([t for t in trials if t['method'] == m])}" for m in methods}
    drawn = set()
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for t in trials:
        record, traj = load_trajectory(out_dir / t["file"])
        xy = traj.pose[:, :2]
        label = None if t["method"] in drawn else labels[t["method"]]
        drawn.add(t["method"])
        ax.plot(xy[:, 0], xy[:, 1], color=colours[t["method"]], lw=1.4, label=label)
        ax.plot(*xy[-1], "o" if record["success"] else "x", color=colours[t["method"]], ms=6, mec="k")
        route = record["route"]
        if record.get("guidance"):
            ax.plot(*np.array(record["guidance"]["points"]).T, "--", color="white", lw=1.0, zorder=1)
        ax.plot(*route["start"], "o", color="lime", mec="k", ms=7)
        ax.plot(*route["goal"], "*", color="red", mec="k", ms=13)
        ends = np.array([route["start"], route["goal"]])
        lo, hi = np.minimum(lo, np.vstack([xy, ends]).min(0)), np.maximum(hi, np.vstack([xy, ends]).max(0))
    if np.isfinite(lo).all():  # a square view of everything driven, never beyond the world
        side, mid, h = float((hi - lo).max()) + 8.0, (lo + hi) / 2, world.half_m
        ax.set_xlim(max(-h, mid[0] - side / 2), min(h, mid[0] + side / 2))
        ax.set_ylim(max(-h, mid[1] - side / 2), min(h, mid[1] + side / 2))
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=8,
              title="method: outcome (o reached, x failed)")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    robots = sorted({r for r in robot_labels(trials) if r is not None})
    ax.set_title(f"{world.name}, {world.level} level, robot {', '.join(robots) or 'not recorded'}: driven paths",
                 fontsize=9)
    return fig


def plot_paths(world: World, trials: list[dict], out_dir: Path, path: Path) -> Path:
    """Hillshaded terrain of ``world`` with the driven path of every trial in ``trials`` (summaries
    of navigation.json, files under ``out_dir``), one colour per method; ends marked by outcome; the global
    path of a guided route dashed. Titled with the world, its level and the robot; the legend gives each
    method's outcome (:func:`outcomes`)."""
    fig = paths_figure(world, trials, out_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def frame_strip(world: World, trial_file: Path, path: Path, count: int = 6) -> Path:
    """``count`` frames of one trial, replayed from its recorded MuJoCo state, side by side (PNG).
    Raises InputError when offscreen rendering is unavailable."""
    _, traj = load_trajectory(trial_file)
    if traj.qpos is None:
        raise InputError("trial has no recorded state (qpos file missing)", trial_file)
    steps = np.linspace(0, len(traj.qpos) - 1, min(count, len(traj.qpos))).round().astype(int)
    frames = render_frames(Simulator(world), dataclasses.replace(traj, qpos=traj.qpos[steps]))
    return save_frame_strip(frames, path, count)
