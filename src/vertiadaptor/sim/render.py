"""Looking at a run: a top-down trajectory plot and offscreen-rendered frames.

- :func:`plot_trajectory` draws the path (coloured by measured speed) on the
  world's height map with the surface classes tinted over it (matplotlib, Agg).
- :func:`render_frames` replays a trajectory recorded with
  ``drive(..., record_state=True)`` through MuJoCo's offscreen renderer from a
  chase camera; :func:`save_frame_strip` tiles a few frames into one PNG and
  :func:`save_video` writes an animated GIF (Pillow) or, when ``imageio`` with
  ffmpeg is installed, an MP4. Offscreen rendering needs an OpenGL backend: set
  ``MUJOCO_GL=egl`` (works on these machines, software EGL) or ``osmesa``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..worlds.classes import CLASS_NAMES, PALETTE


def plot_trajectory(world, traj, path: str | Path, title: str | None = None) -> Path:
    """Save a top-down plot of ``traj`` on ``world`` to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Patch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h = world.half_m
    ext = (-h, h, -h, h)
    fig, ax = plt.subplots(figsize=(7.5, 6.5), dpi=120)
    im = ax.imshow(world.heights, origin="lower", extent=ext, cmap="gray", interpolation="nearest")
    cls = world.class_map
    ax.imshow(PALETTE[cls], origin="lower", extent=ext, alpha=0.35, interpolation="nearest")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="height [m]")
    xy = traj.pose[:, :2]
    if len(xy) > 1:
        seg = np.stack([xy[:-1], xy[1:]], 1)
        lc = LineCollection(seg, cmap="viridis", linewidths=2.0)
        lc.set_array(np.asarray(traj.speed_mps[1:]))
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, fraction=0.046, pad=0.12, label="measured speed [m/s]",
                     orientation="horizontal")
    ax.plot(*xy[0], "o", color="white", mec="black", label="start")
    ax.plot(*xy[-1], "X", color="red", mec="black", ms=9, label=f"end ({traj.outcome})")
    present = np.unique(cls)
    handles = [Patch(color=PALETTE[c] / 255.0, label=CLASS_NAMES[c]) for c in present]
    ax.legend(handles=ax.get_legend_handles_labels()[0] + handles, loc="upper right", fontsize=7)
    # zoom to the run with a margin, never beyond the world
    lo, hi = xy.min(0) - 3.0, xy.max(0) + 3.0
    side = max(float((hi - lo).max()), 8.0)
    mid = (lo + hi) / 2
    ax.set_xlim(max(-h, mid[0] - side / 2), min(h, mid[0] + side / 2))
    ax.set_ylim(max(-h, mid[1] - side / 2), min(h, mid[1] + side / 2))
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    s = traj.summary()
    ax.set_title(title or f"{world.name}: {s['sim_seconds']:.1f} s, {s['distance_m']:.1f} m, {traj.outcome}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


NEAR_PLANE_M = 0.2
"""distance of the near clipping plane from the camera"""


def render_frames(sim, traj, every: int = 1, width: int = 480, height: int = 360,
                  camera: str = "chase") -> list[np.ndarray]:
    """RGB frames (height, width, 3) uint8 replaying ``traj.qpos`` in ``sim``'s model.

    Raises InputError when the trajectory has no recorded state or no OpenGL
    backend is available (set MUJOCO_GL=egl or osmesa).
    """
    import mujoco

    if traj.qpos is None:
        raise InputError("trajectory has no recorded state: drive(..., record_state=True)")
    # MuJoCo's near clipping plane is znear x the scene extent (1.8 m on a 129 m world), which hides the
    # car from the chase camera 1 m behind it: put it NEAR_PLANE_M in front of the camera instead
    sim.model.vis.map.znear = NEAR_PLANE_M / sim.model.stat.extent
    try:
        renderer = mujoco.Renderer(sim.model, height, width)
    except Exception as e:  # no GL context
        raise InputError(f"offscreen rendering unavailable ({type(e).__name__}: {e}); "
                         f"MUJOCO_GL={os.environ.get('MUJOCO_GL', '(unset)')}, try egl or osmesa") from None
    data = mujoco.MjData(sim.model)
    frames = []
    try:
        for q in traj.qpos[::max(1, every)]:
            data.qpos[:] = q
            mujoco.mj_forward(sim.model, data)
            renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return frames


def save_frame_strip(frames: list[np.ndarray], path: str | Path, count: int = 6) -> Path:
    """Tile ``count`` evenly spaced frames side by side into one PNG."""
    from PIL import Image

    if not frames:
        raise InputError("no frames to save")
    idx = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    strip = np.concatenate([frames[i] for i in idx], axis=1)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(strip).save(path)
    return path


def save_video(frames: list[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """Animated GIF (``.gif``, Pillow) or MP4 (``.mp4``, needs imageio + imageio-ffmpeg)."""
    path = Path(path)
    if not frames:
        raise InputError("no frames to save")
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        from PIL import Image

        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
        return path
    if path.suffix.lower() == ".mp4":
        try:
            import imageio.v2 as imageio
        except ImportError:
            raise InputError("writing .mp4 needs imageio and imageio-ffmpeg; use a .gif path instead",
                             path) from None
        imageio.mimwrite(path, frames, fps=fps)
        return path
    raise InputError("video path must end in .gif or .mp4", path)
