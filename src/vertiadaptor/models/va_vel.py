"""Velocity-aware VA (``va-vel``): VA whose input also carries the previous step's motion.

The paper's state is pose only, ``[0, 0, 0, roll, pitch, 0]``, so the model
cannot see how fast the vehicle already moves (on the demo data the command
explains ~7% of the variance of the next step's forward speed, command plus
previous speed ~95%). Here each basis network also receives the body-frame
delta of the step *before* (``world_to_body_delta(pose_{t-1}, pose_t) / sigma``,
the gravity-aligned frame and units of the outputs), held over the step like
the control: input ``[s (6), e_elev (8), e_sem (8), steer, speed, motion (6)]``
(30; ``conditioning.Conditioning.inputs`` with previous poses).

Everything else is VA's: the k bases and RK4, the least squares, Algorithm 1
(``va.VAObjective``: example transitions carry their previous pose, query
rollouts start from a window's previous pose), the prior, ``adapt`` and
``RLSAdapter``. In a rollout (``predictor.DeltaPredictor.rollout``) the previous
pose of step t + 1 is the *predicted* pose of step t, so the predicted motion
feeds the next input and a rollout stays open loop from the start state and
the pose before it. Data without a previous pose for a window's first step
spends that step (``TrajectoryBatch.with_previous_pose``).
"""

from __future__ import annotations

import dataclasses

from .conditioning import INPUT_DIM, MOTION_DIM, STATE_DIM
from .va import VA, VAConfig


@dataclasses.dataclass
class VAVelConfig(VAConfig):
    """VA's settings; the bases take the 6 motion inputs after VA's 24."""

    @property
    def layer_sizes(self) -> list[int]:
        return [INPUT_DIM + MOTION_DIM] + [self.hidden_dim] * self.hidden_layers + [STATE_DIM]


class VAVel(VA):
    """VA with the previous step's motion as an input (module docstring)."""

    motion_input = True
