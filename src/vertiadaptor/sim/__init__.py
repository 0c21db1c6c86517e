"""MuJoCo simulator of a 1/10-scale four-wheeler on a World.

Public surface::

    sim = Simulator(world, SimConfig())
    pose = sim.reset(x, y, yaw)            # (6,) [x, y, z, roll, pitch, yaw]
    info = sim.step(np.array([steer, speed]))  # StepInfo(pose, speed_mps, outcome)
    policy = SinusoidExploration.sample(rng)  # or ConstantPolicy(steer, speed_mps)
    traj = drive(world, policy, seconds, start=(x, y, yaw))  # Trajectory
"""

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    # headless machine: offscreen rendering through EGL. MuJoCo reads this once, at import,
    # so it only takes effect when this package is what first imports mujoco.
    os.environ["MUJOCO_GL"] = "egl"

from .exploration import ConstantPolicy, SinusoidExploration
from .simulator import OUTCOMES, SimConfig, Simulator, StepInfo, Trajectory, drive
from .surfaces import SurfaceConfig
from .vehicle import VehicleConfig

__all__ = ["OUTCOMES", "ConstantPolicy", "SimConfig", "Simulator", "SinusoidExploration", "StepInfo", "SurfaceConfig",
           "Trajectory", "VehicleConfig", "drive"]
