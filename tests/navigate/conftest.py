"""A stand-in planner (pure pursuit, the planner's act/reset/set_predictor/plan interface) and tiny flat worlds."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vertiadaptor.worlds.world import World


class PurePursuit:
    """Steer toward the goal at a constant speed; ``rollouts`` is the straight line it would drive, ``plan``
    ``(1, 2)`` its command (held)."""

    def __init__(self, speed_mps: float = 1.5, gain: float = 2.0):
        self.speed_mps, self.gain = speed_mps, gain
        self.predictors, self.resets, self.previous = [], 0, []
        self.rollouts, self.plan = None, torch.zeros(1, 2)

    def reset(self) -> None:
        self.resets += 1

    def set_predictor(self, predictor) -> None:
        self.predictors.append(predictor)

    def act(self, pose: torch.Tensor, goal: torch.Tensor, previous_pose: torch.Tensor | None = None,
            previous_controls: torch.Tensor | None = None, elapsed_steps: int = 1) -> torch.Tensor:
        heading = math.atan2(float(goal[1] - pose[1]), float(goal[0] - pose[0]))
        error = math.remainder(heading - float(pose[5]), 2 * math.pi)
        self.rollouts = torch.stack([pose, pose])
        self.previous.append(previous_pose)
        self.plan = torch.tensor([[max(-1.0, min(1.0, self.gain * error)), self.speed_mps]])
        return self.plan[0].clone()


def _flat_world(size_m: float = 30.0, name: str = "flat", level: str = "low", cell_m: float = 0.1) -> World:
    """A flat rigid (concrete) world of ``size_m``."""
    n = int(round(size_m / cell_m)) + 1
    p = max(1, int(math.ceil(size_m / 8.0)))
    return World(heights=np.zeros((n, n), np.float32), patch_class=np.ones((p, p), np.uint8),
                 patch_friction=np.full((p, p), 0.85, np.float32), patch_hardness=np.full((p, p), -1, np.int8),
                 level=level, seed=3, name=name, kind="rigid", cell_m=cell_m)


@pytest.fixture(scope="session")
def flat_world():
    """``flat_world(size_m=30, name="flat", level="low")``: a flat rigid (concrete) world."""
    return _flat_world


@pytest.fixture
def stand_in():
    """The stand-in planner class: ``stand_in(speed_mps=1.5, gain=2.0)``."""
    return PurePursuit
