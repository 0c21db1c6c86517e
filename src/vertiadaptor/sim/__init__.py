"""MuJoCo simulator of a 1/10-scale four-wheeler on a World.

Public surface::

    sim = Simulator(world, SimConfig())
    pose = sim.reset(x, y, yaw)            # (6,) [x, y, z, roll, pitch, yaw]
    info = sim.step(np.array([steer, speed]))  # StepInfo(pose, speed_mps, outcome)
    policy = SinusoidExploration.sample(rng)  # or IdentificationExploration.sample(rng), ConstantPolicy(...)
    traj = drive(world, policy, seconds, start=(x, y, yaw))  # Trajectory

The simulator's names (``simulator``) load MuJoCo when first used; the robots (``vehicle``,
``robots``), surfaces and exploration policies are plain data and import without it.
"""

import importlib
import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    # headless machine: offscreen rendering through EGL. MuJoCo reads this once, at import,
    # so it only takes effect when this package is what first imports mujoco.
    os.environ["MUJOCO_GL"] = "egl"

from .exploration import ConstantPolicy, IdentificationExploration, SinusoidExploration
from .surfaces import SurfaceConfig
from .vehicle import VehicleConfig

_SIMULATOR_NAMES = ("OUTCOMES", "SimConfig", "Simulator", "StepInfo", "Trajectory", "drive")

__all__ = ["OUTCOMES", "ConstantPolicy", "IdentificationExploration", "SimConfig", "Simulator", "SinusoidExploration",
           "StepInfo", "SurfaceConfig", "Trajectory", "VehicleConfig", "drive"]


def __getattr__(name: str):
    """``sim.Simulator`` and the other names of ``simulator``, imported (with MuJoCo) on first use."""
    if name in _SIMULATOR_NAMES:
        return getattr(importlib.import_module(".simulator", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
