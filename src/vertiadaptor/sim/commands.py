"""``vertiadaptor sim drive``: drive the vehicle on a world and summarise the run."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from .. import validate
from ..commandline import Command, OutputOptions
from ..errors import ConfigError
from ..files import FIGURE_SUFFIXES, check_output_path
from ..worlds.world import World, resolve_world
from .exploration import EXPLORATIONS, ConstantPolicy, IdentificationExploration, SinusoidExploration
from .robots import NOMINAL, RobotChoice, robot_record
from .simulator import SimConfig, Simulator, drive


@dataclass(kw_only=True)
class DriveConfig:
    """One drive: the policy and its parameters, the start pose and the simulator options."""

    seconds: float = 20.0
    """simulated seconds to drive (stops early on flipped / stuck / out_of_bounds / diverged)"""
    policy: Literal["sinusoid", "identification", "constant"] = "sinusoid"
    """sinusoid (the paper's exploration, sampled from --seed), identification (chirps, steps and sums of sines
    over 0.1-2.5 Hz, sampled from --seed) or constant (--steer, --speed)"""
    seed: int = 0
    """seed the exploration's parameters are drawn from (also the sensor noise and a random robot)"""
    speed: float = 1.5
    """constant policy: speed command, m/s"""
    steer: float = 0.0
    """constant policy: steering command in [-1, 1] (fraction of the robot's steering limit, positive = left)"""
    start_x: Annotated[float | None, tyro.conf.arg(
        help_behavior_hint="(default: the world's first start of its start/goal pairs, else the centre)")] = None
    """start x (m)"""
    start_y: Annotated[float | None, tyro.conf.arg(help_behavior_hint="(default: as --start-x)")] = None
    """start y (m)"""
    start_yaw: Annotated[float | None, tyro.conf.arg(
        help_behavior_hint="(default: facing the first goal, else 0, east)")] = None
    """start heading (rad)"""
    settle_s: float = 1.0
    """seconds the vehicle settles on its suspension before driving"""
    cone: Literal["elliptic", "pyramidal"] = "elliptic"
    """friction cone: elliptic (accurate) or pyramidal (faster, approximate)"""
    robot: RobotChoice = NOMINAL
    """the robot: a name (nominal, target), a .json / .toml file of VehicleConfig fields, or random[:RANGES]
    (one draw seeded by --seed and the world); see docs/simulator.md"""

    def __post_init__(self):
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ConfigError(f"--seconds must be a positive number, got {self.seconds}")
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ConfigError(f"--settle-s must be >= 0, got {self.settle_s}")
        if not (math.isfinite(self.speed) and math.isfinite(self.steer)):
            raise ConfigError("--speed and --steer must be finite numbers")
        validate.seed(self.seed, "--seed")

    def make_policy(self) -> SinusoidExploration | IdentificationExploration | ConstantPolicy:
        if self.policy in EXPLORATIONS:
            return EXPLORATIONS[self.policy].sample(np.random.default_rng(self.seed))
        return ConstantPolicy(self.steer, self.speed)

    def start(self, world: World) -> tuple[float, float, float]:
        """``(x, y, yaw)``: the given values, the rest from the world's first start/goal pair (else the centre)."""
        x, y, yaw = 0.0, 0.0, 0.0
        if len(world.start_goal):
            (sx, sy, _), (gx, gy, _) = world.start_goal[0].tolist()
            x, y, yaw = sx, sy, math.atan2(gy - sy, gx - sx)
        return (x if self.start_x is None else self.start_x, y if self.start_y is None else self.start_y,
                yaw if self.start_yaw is None else self.start_yaw)


@dataclass(kw_only=True)
class DriveCommand(OutputOptions):
    """Drive the four-wheeler on a world with an exploration or constant policy."""

    world: Path
    """world file (.world.npz, suffix optional)"""
    drive: Annotated[DriveConfig, tyro.conf.arg(name="")] = field(default_factory=DriveConfig)
    plot: Path | None = None
    """write a top-down trajectory plot (PNG)"""
    frames: Path | None = None
    """write a strip of offscreen-rendered frames (PNG; needs MUJOCO_GL=egl or osmesa)"""
    video: Path | None = None
    """write an animation (.gif via Pillow, .mp4 if imageio-ffmpeg is installed)"""

    def __post_init__(self):
        for path, suffixes, flag in ((self.plot, FIGURE_SUFFIXES, "--plot"), (self.frames, (".png",), "--frames"),
                                     (self.video, (".gif", ".mp4"), "--video")):
            if path is not None:
                check_output_path(path, suffixes, flag)


def run_drive(cmd: DriveCommand) -> dict:
    cfg = cmd.drive
    world = World.load(resolve_world(cmd.world))
    policy = cfg.make_policy()
    start = cfg.start(world)
    robot = cfg.robot.for_world(world, cfg.seed)
    sim = Simulator(world, SimConfig(settle_s=cfg.settle_s, cone=cfg.cone, vehicle=robot))
    traj = drive(world, policy, cfg.seconds, start=start, sim=sim,
                 record_state=cmd.frames is not None or cmd.video is not None, noise_seed=cfg.seed)
    result = {"world": world.name, "robot": robot_record(robot), "policy": policy.to_dict(), "start": list(start),
              **traj.summary()}
    if traj.detail:
        result["detail"] = traj.detail
    if cmd.plot is not None:
        from .render import plot_trajectory

        result["plot"] = str(plot_trajectory(
            world, traj, cmd.plot, title=f"{world.name}: {cfg.policy} policy (seed {cfg.seed}), "
                                         f"{traj.sim_seconds:.1f} s, {traj.outcome}"))
    if cmd.frames is not None or cmd.video is not None:
        from .render import render_frames, save_frame_strip, save_video

        frames = render_frames(sim, traj, every=1)
        if cmd.frames is not None:
            result["frames"] = str(save_frame_strip(frames, cmd.frames))
        if cmd.video is not None:
            result["video"] = str(save_video(frames, cmd.video, fps=1.0 / sim.config.control_dt_s))
    result["config"] = {"world": str(cmd.world), **asdict(cfg), "robot": cfg.robot.spec}
    return result


COMMANDS = {"drive": Command(DriveCommand, run_drive, "drive the vehicle on a world; prints a run summary")}
