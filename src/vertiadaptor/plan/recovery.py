"""Recovery when stuck: a wrapper that takes over from any planner when the car stops advancing.

``RecoveringPlanner(planner, RecoveryConfig())`` has the planner interface (``act``, ``reset``,
``set_predictor``, ``plan``). It keeps no clock: each ``act`` says how many control steps (``control.DT_S``)
passed since the call before (``elapsed_steps``, 1 when it plans every step; more in a realtime trial, where
a slow planner is called only when its last plan applies), and it sees only the poses it is asked to act
from and the commands the planner returned. Each call, at time t (the sum of the elapsed steps):

1. during a manoeuvre: the manoeuvre's command, for ``manoeuvre_s`` in all (counted in elapsed steps, the
   call that started it included); the call after its end resets the planner (its warm start was planned
   for the stuck pose) and hands control back;
2. otherwise (t, pose) joins the window of poses and (t, speed) the window of the planner's commands. Once
   the window spans at least W = ``window_s`` / DT_S steps, if the xy displacement from the latest pose at
   least W steps old to this one is below ``min_progress_m`` while the commands of those W steps asked
   for a mean speed of at least ``min_command_mps``, a manoeuvre starts and both windows are emptied (the
   next check is W steps after the hand-back); else the planner acts.

The manoeuvre is ``[s, speed_mps]`` with s = -``steer`` * sign(the planner's last steer) (+``steer``
after a straight command): the steering opposite to the last. The simulator's speed range
(``control.SPEED_RANGE_MPS``, 0 to 3 m/s) has no reverse, so the car cannot back off; the default is
a turn away at full lock and full speed, which takes the car off the line it stalled on (a slope it
could not climb, a soft patch) before the planner replans. ``speed_mps`` is checked against the speed
range: a negative (reversing) value is refused until the simulator can reverse.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import torch

from ..control import DT_S, SPEED_RANGE_MPS
from ..errors import ConfigError
from ..models.predictor import Predictor


@dataclasses.dataclass(frozen=True)
class RecoveryConfig:
    """When a ``RecoveringPlanner`` takes over and what it commands (module docstring)."""

    window_s: float = 2.0
    """seconds of poses over which the progress is measured"""
    min_progress_m: float = 0.25
    """xy displacement over ``window_s`` below which the car counts as stuck, m"""
    min_command_mps: float = 0.2
    """mean commanded speed over the window from which the car counts as commanded forward (the simulator's
    stuck rule uses the same 0.2 m/s)"""
    manoeuvre_s: float = 1.5
    """seconds of the manoeuvre before the planner takes over again"""
    steer: float = 1.0
    """steering magnitude of the manoeuvre, fraction of the steering limit, in [0, 1]"""
    speed_mps: float = SPEED_RANGE_MPS[1]
    """speed command of the manoeuvre, inside ``control.SPEED_RANGE_MPS`` (no reverse: the range starts at 0)"""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and self.window_s >= DT_S
                and math.isfinite(self.manoeuvre_s) and self.manoeuvre_s >= DT_S):
            raise ConfigError(f"recovery window_s and manoeuvre_s must be >= one control step ({DT_S} s), got "
                              f"{self.window_s}, {self.manoeuvre_s}")
        if not (math.isfinite(self.min_progress_m) and self.min_progress_m >= 0
                and math.isfinite(self.min_command_mps) and self.min_command_mps >= 0):
            raise ConfigError(f"recovery min_progress_m and min_command_mps must be finite and >= 0, got "
                              f"{self.min_progress_m}, {self.min_command_mps}")
        if not 0 <= self.steer <= 1:
            raise ConfigError(f"recovery steer must be in [0, 1], got {self.steer}")
        lo, hi = SPEED_RANGE_MPS
        if not lo <= self.speed_mps <= hi:
            raise ConfigError(f"recovery speed_mps must be inside the simulator's speed range [{lo}, {hi}] m/s "
                              f"(a negative speed needs a simulator that reverses), got {self.speed_mps}")

    @property
    def window_steps(self) -> int:
        """W, control steps in ``window_s``"""
        return round(self.window_s / DT_S)

    @property
    def manoeuvre_steps(self) -> int:
        """control steps in ``manoeuvre_s``"""
        return round(self.manoeuvre_s / DT_S)


class RecoveringPlanner:
    """``planner`` (anything with ``act(pose, goal, previous_pose=None, ...)``, ``reset()`` and
    ``set_predictor(predictor)``, e.g. ``MPPI``) with the recovery of the module docstring. ``recoveries``
    counts the manoeuvres since the last ``reset``."""

    def __init__(self, planner, config: RecoveryConfig = RecoveryConfig()):
        self.planner, self.config = planner, config
        self.reset()

    def reset(self) -> None:
        """New trial: reset the planner and forget the windows, any manoeuvre and the count."""
        self.planner.reset()
        self._time = 0
        self._xy: collections.deque[tuple[int, float, float]] = collections.deque()
        self._speeds: collections.deque[tuple[int, float]] = collections.deque()
        self._last_steer = 0.0
        self._manoeuvre_left = 0
        self._hand_back = False
        self.recoveries = 0

    @property
    def plan(self) -> torch.Tensor:
        """The sequence in force ``(H, 2)``: the manoeuvre's command for its remaining steps, else the planner's
        plan."""
        if self._manoeuvre_left > 0:
            return self._command()[None].expand(self._manoeuvre_left, 2).clone()
        return self.planner.plan

    def set_predictor(self, predictor: Predictor) -> None:
        """Hand ``predictor`` to the planner."""
        self.planner.set_predictor(predictor)

    def act(self, pose: torch.Tensor, goal: torch.Tensor, previous_pose: torch.Tensor | None = None,
            elapsed_steps: int = 1, **options) -> torch.Tensor:
        """Command ``(2,)`` [steer, speed] for world pose ``(6,)`` and goal, ``elapsed_steps`` control steps
        after the call before: the manoeuvre's, or the planner's (``act(pose, goal,
        previous_pose=previous_pose, elapsed_steps=elapsed_steps, **options)``)."""
        if elapsed_steps < 1:
            raise ValueError(f"elapsed_steps must be >= 1, got {elapsed_steps}")
        self._time += elapsed_steps
        if self._manoeuvre_left > 0:
            self._manoeuvre_left = max(self._manoeuvre_left - elapsed_steps, 0)
            if self._manoeuvre_left > 0:
                return self._command()
            self._hand_back = True
        if self._hand_back:
            self.planner.reset()
            self._hand_back = False
            self._xy.clear()
            self._speeds.clear()
            elapsed_steps = 1  # the planner starts afresh: its warm start was reset
        xy = torch.as_tensor(pose).reshape(-1)[:2].tolist()
        self._xy.append((self._time, xy[0], xy[1]))
        if self._stuck():
            self._xy.clear()
            self._speeds.clear()
            self.recoveries += 1
            self._manoeuvre_left = self.config.manoeuvre_steps
            return self._command()
        u = self.planner.act(pose, goal, previous_pose=previous_pose, elapsed_steps=elapsed_steps, **options)
        steer, speed = torch.as_tensor(u).reshape(-1).tolist()
        self._last_steer = steer
        self._speeds.append((self._time, speed))
        return u

    def _stuck(self) -> bool:
        """Whether the window shows W steps of commanded motion with too little displacement (module docstring)."""
        c, now = self.config, self._time
        old = [entry for entry in self._xy if entry[0] <= now - c.window_steps]
        if not old:
            return False
        while self._xy[0][0] < old[-1][0]:  # keep the latest pose at least W steps old as the window's start
            self._xy.popleft()
        _, x0, y0 = self._xy[0]
        _, x1, y1 = self._xy[-1]
        commanded = [v for t, v in self._speeds if t >= now - c.window_steps]
        return bool(commanded) and math.hypot(x1 - x0, y1 - y0) < c.min_progress_m \
            and sum(commanded) / len(commanded) >= c.min_command_mps

    def _command(self) -> torch.Tensor:
        """The manoeuvre's command: the steering opposite to the last, at the manoeuvre's speed."""
        steer = -math.copysign(self.config.steer, self._last_steer) if self._last_steer != 0 else self.config.steer
        return torch.tensor([steer, self.config.speed_mps], dtype=torch.float32)
