"""``vertiadaptor sim drive``: drive the vehicle on a world and summarise the run."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..cli import Command, OutputOptions
from ..errors import InputError
from ..worlds.world import World, resolve_world

POLICIES = ("sinusoid", "constant")


@dataclass(kw_only=True)
class DriveConfig(OutputOptions):
    """Drive the four-wheeler on a world with an exploration or constant policy."""

    world: Path
    """world file (.world.npz, suffix optional)"""
    seconds: float = 20.0
    """simulated seconds to drive (stops early on flipped / stuck / out_of_bounds / diverged)"""
    policy: str = "sinusoid"
    """sinusoid (the paper's exploration, sampled from --seed) or constant (--steer, --speed)"""
    seed: int = 0
    speed: float = 1.5
    """constant policy: speed command, m/s"""
    steer: float = 0.0
    """constant policy: steering command in [-1, 1] (fraction of 30 deg, positive = left)"""
    start_x: float | None = None
    start_y: float | None = None
    start_yaw: float | None = None
    """start pose (m, m, rad); default: the world's first start of its start/goal pairs, else the centre"""
    settle_s: float = 1.0
    cone: Literal["elliptic", "pyramidal"] = "elliptic"
    plot: Path | None = None
    """write a top-down trajectory plot (PNG)"""
    frames: Path | None = None
    """write a strip of offscreen-rendered frames (PNG; needs MUJOCO_GL=egl or osmesa)"""
    video: Path | None = None
    """write an animation (.gif via Pillow, .mp4 if imageio-ffmpeg is installed)"""


def _start(world: World, cfg: DriveConfig) -> tuple[float, float, float]:
    x, y, yaw = 0.0, 0.0, 0.0
    if len(world.start_goal):
        (sx, sy, _), (gx, gy, _) = world.start_goal[0].tolist()
        x, y, yaw = sx, sy, math.atan2(gy - sy, gx - sx)
    return (x if cfg.start_x is None else cfg.start_x, y if cfg.start_y is None else cfg.start_y,
            yaw if cfg.start_yaw is None else cfg.start_yaw)


def run_drive(cfg: DriveConfig) -> dict:
    from ..collect.exploration import ConstantPolicy, SinusoidExploration
    from .simulator import SimConfig, Simulator, drive

    if cfg.policy not in POLICIES:
        raise InputError(f"unknown policy {cfg.policy!r}; choose one of {', '.join(POLICIES)}")
    if not (math.isfinite(cfg.seconds) and cfg.seconds > 0):
        raise InputError(f"--seconds must be a positive number, got {cfg.seconds}")
    if not (math.isfinite(cfg.settle_s) and cfg.settle_s >= 0):
        raise InputError(f"--settle-s must be >= 0, got {cfg.settle_s}")
    if cfg.policy == "constant" and not (math.isfinite(cfg.speed) and math.isfinite(cfg.steer)):
        raise InputError("--speed and --steer must be finite numbers")
    for name, p in (("--video", cfg.video),):
        if p is not None and p.suffix.lower() not in (".gif", ".mp4"):
            raise InputError(f"{name} must end in .gif or .mp4", p)
    world = World.load(resolve_world(cfg.world))
    policy = (SinusoidExploration.sample(np.random.default_rng(cfg.seed)) if cfg.policy == "sinusoid"
              else ConstantPolicy(cfg.steer, cfg.speed))
    start = _start(world, cfg)
    sim = Simulator(world, SimConfig(settle_s=cfg.settle_s, cone=cfg.cone))
    traj = drive(world, policy, cfg.seconds, start=start, sim=sim,
                 record_state=cfg.frames is not None or cfg.video is not None)
    result = {"world": world.name, "policy": policy.to_dict(), "start": list(start), **traj.summary()}
    if traj.detail:
        result["detail"] = traj.detail
    if cfg.plot is not None:
        from .render import plot_trajectory

        result["plot"] = str(plot_trajectory(
            world, traj, cfg.plot, title=f"{world.name}: {cfg.policy} policy (seed {cfg.seed}), "
                                         f"{traj.sim_seconds:.1f} s, {traj.outcome}"))
    if cfg.frames is not None or cfg.video is not None:
        from .render import render_frames, save_frame_strip, save_video

        frames = render_frames(sim, traj, every=1)
        if cfg.frames is not None:
            result["frames"] = str(save_frame_strip(frames, cfg.frames))
        if cfg.video is not None:
            result["video"] = str(save_video(frames, cfg.video, fps=1.0 / sim.config.control_dt_s))
    result["config"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(cfg).items()}
    return result


COMMANDS = {"drive": Command(DriveConfig, run_drive, "drive the vehicle on a world; prints a run summary")}
