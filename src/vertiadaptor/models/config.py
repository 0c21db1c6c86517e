"""Settings of the kinodynamic trainer (``training.py``), shared by every method, and its presets; the loop's
own options (steps, lr, intervals, precision, seed, device) are ``vertiadaptor.trainer.LoopConfig``'s."""

from __future__ import annotations

import dataclasses
from typing import Literal

from ..dataset.contract import ExampleSource
from ..errors import ConfigError
from ..trainer import LoopConfig

PRESETS = ("tiny", "demo", "paper")
"""``paper``: Table I. ``demo``: ~15 min on 2 CPU cores. ``tiny``: CI, well under a minute."""


@dataclasses.dataclass
class TrainConfig(LoopConfig):
    """The loop's options plus the batches and the loss of Algorithm 1 (defaults: the paper's Table I)."""

    num_worlds: int = 5
    """F: environments per batch"""
    num_trajectories: int = 10
    """N: windows per environment"""
    num_examples: int = 4
    """N_ex: the first N_ex windows give the coefficients, the other N_q = N - N_ex are queries"""
    example_source: ExampleSource = "other-drive"
    """where a world's example windows come from: other-drive (one drive; the queries from the world's other
    drives, as the test's buffer is always another drive's), same-drive (the queries later in the same drive,
    as the physical experiment), any (any drive, disjoint windows)"""
    rollouts_per_query: int = 2
    """S: rollouts per query window, from random start offsets"""
    horizon: int = 8
    """T_pred: rollout steps"""
    trajectory_length: int = 32
    """L: transitions per sampled window (>= horizon)"""
    grad_accum: int = 1
    """micro-batches (of F worlds each) per optimizer step"""
    grad_clip: float | None = None
    """clip the gradient norm (None: off, as in the paper; FunctionEncoder clips at 1)"""
    loss_weighting: Literal["sigma", "unweighted"] = "sigma"
    """rollout loss per DoF: in units of the target scale sigma, or unweighted m^2 + rad^2 (the paper)"""
    validation_batches: int = 4
    """batches of F worlds per validation"""
    stats_batches: int = 8
    """training batches used to estimate the normaliser"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 1 <= self.num_examples < self.num_trajectories:
            raise ConfigError(f"need 1 <= num_examples < num_trajectories, got {self.num_examples}, "
                              f"{self.num_trajectories}")
        if not 1 <= self.horizon <= self.trajectory_length:
            raise ConfigError(f"horizon {self.horizon} must be in [1, trajectory_length={self.trajectory_length}]")
        positive = ("num_worlds", "rollouts_per_query", "grad_accum", "validation_batches", "stats_batches")
        bad = [f for f in positive if getattr(self, f) < 1]
        if bad or (self.grad_clip is not None and self.grad_clip <= 0):
            raise ConfigError(f"need positive {', '.join(positive)} and grad_clip > 0 (or None); got {self}")

    @classmethod
    def preset(cls, name: str) -> "TrainConfig":
        """The loop settings of a preset (the same for every method)."""
        if name == "paper":
            return cls()
        if name == "demo":
            # validation adapts every method on every validation world (monitoring only, no checkpoint is
            # chosen by it): every 100 steps it was measured at half of MAML's and NODE's training time with
            # one validation world (the demo), three quarters with three (the study)
            return cls(steps=1000, trajectory_length=16, validate_every=250, checkpoint_every=100)
        if name == "tiny":
            return cls(steps=150, num_worlds=4, trajectory_length=12, validate_every=50, validation_batches=2,
                       checkpoint_every=50, stats_batches=2)
        raise ConfigError(f"unknown preset {name!r} ({', '.join(PRESETS)})")
