"""Velocity-aware neural ODE (``node-vel``): the ``node`` baseline with the previous step's motion as input.

The same treatment as ``va_vel`` so the comparison is fair: the network
``[30, h, h, h, h, 6]`` receives VA's 24 inputs and the body-frame delta of
the step before (``world_to_body_delta(pose_{t-1}, pose_t) / sigma``), held over
the RK4 step with the control and the terrain codes. Training (the rollout
loss, ``baseline.RolloutObjective``), adaptation (fine-tuning all weights,
the tuned options), the interface and the rollouts that feed predicted motion
back are the ``node`` baseline's (``baseline.py``).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

from .baseline import Baseline
from .baseline_config import NODEConfig
from .conditioning import INPUT_DIM, MOTION_DIM, STATE_DIM


@dataclasses.dataclass
class NODEVelConfig(NODEConfig):
    """The ``node`` baseline's settings; the network takes the 6 motion inputs after the 24."""

    method: ClassVar[str] = "node-vel"

    @property
    def layer_sizes(self) -> list[int]:
        return [INPUT_DIM + MOTION_DIM] + [self.hidden] * self.hidden_layers + [STATE_DIM]


class NODEVel(Baseline):
    """The neural-ODE baseline with the previous step's motion as an input (module docstring)."""

    motion_input = True
