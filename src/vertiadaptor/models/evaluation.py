"""Adapt-then-roll-out accuracy of any method on held-out worlds, through the shared interface only.

Per batch: F worlds x N windows of L transitions; the first N_ex windows of a
world are its adaptation examples, each other window is rolled out T steps
from its first pose (offset 0). The same numbers are computed for the
adapted predictors and for the model's unadapted prior. The trainer
validates with it; the evaluate stage reports it per level.
"""

from __future__ import annotations

import dataclasses
import time

import torch

from ..dataset.contract import TrajectorySampler
from ..errors import ConfigError
from .config import TrainConfig
from .losses import motion_query_windows, pose_error, query_windows, weighted_loss
from .predictor import Adaptable, Predictor


@dataclasses.dataclass
class RolloutProtocol:
    """Which windows an evaluation draws, and how many."""

    num_worlds: int = 5
    """F: worlds per batch (at most the sampler's)"""
    num_trajectories: int = 10
    """N: windows per world"""
    num_examples: int = 4
    """N_ex: adaptation windows per world; the others are queries"""
    horizon: int = 8
    """T: rollout steps per query"""
    trajectory_length: int = 16
    """L: transitions per window"""
    batches: int = 4
    """batches averaged"""
    seed: int = 1234
    """seed of the window draws"""

    def __post_init__(self) -> None:
        if not 1 <= self.num_examples < self.num_trajectories or not 1 <= self.horizon <= self.trajectory_length \
                or self.num_worlds < 1 or self.batches < 1:
            raise ConfigError(f"invalid RolloutProtocol: need 1 <= num_examples < num_trajectories, "
                              f"1 <= horizon <= trajectory_length, num_worlds, batches >= 1; got {self}")

    @classmethod
    def of_training(cls, cfg: TrainConfig, batches: int, seed: int) -> "RolloutProtocol":
        """The windows a run was trained on (F, N, N_ex, T_pred, L of its ``TrainConfig``)."""
        return cls(cfg.num_worlds, cfg.num_trajectories, cfg.num_examples, cfg.horizon, cfg.trajectory_length,
                   batches, seed)


def _errors(predictor: Predictor, poses: torch.Tensor, controls: torch.Tensor, embeddings: torch.Tensor,
            previous: torch.Tensor | None = None):
    """Pose errors ``(F, B, T, 6)`` of ``predictor.rollout`` from ``poses[:, :, 0]`` (and the pose before)."""
    return pose_error(predictor.rollout(poses[:, :, 0], controls, embeddings, previous_pose=previous)[:, :, 1:],
                      poses[:, :, 1:])


@torch.no_grad()
def evaluate(model: Adaptable, sampler: TrajectorySampler, protocol: RolloutProtocol,
             device: torch.device | str = "cpu") -> dict:
    """Means over ``protocol.batches`` batches: ``loss`` / ``loss_prior`` (sigma-weighted, as in
    training; adapted / prior), ``pos_err_m`` (position error at the last step), ``yaw_err_rad``,
    ``rp_err_rad`` (roll/pitch, RMS) and the same for the prior; ``adapt_s`` (wall seconds of
    adaptation per world) and ``adapt_steps`` (gradient steps per world; 0 for a closed form)."""
    gen = torch.Generator().manual_seed(protocol.seed)
    was_training = model.training
    model.eval()
    sums: dict[str, float] = {}
    nw = min(protocol.num_worlds, sampler.num_worlds)
    adapt_s = adapt_steps = 0.0
    for _ in range(protocol.batches):
        batch = sampler.sample(nw, protocol.num_trajectories, protocol.trajectory_length, gen).to(device)
        if getattr(model, "motion_input", False):
            batch = batch.with_previous_pose()
        examples = batch.select(slice(0, protocol.num_examples)).transitions()
        queries = batch.select(slice(protocol.num_examples, None))
        windows = (motion_query_windows if queries.previous_pose is not None else query_windows)(
            queries, protocol.horizon, 1, None)
        t0 = time.perf_counter()
        adapted = model.adapt(examples)
        adapt_s += time.perf_counter() - t0
        adapt_steps += adapted.adapt_steps
        for tag, predictor in (("", adapted), ("_prior", model.prior())):
            err = _errors(predictor, *windows)
            last = err[:, :, -1]
            vals = {"loss": float(weighted_loss(err, model.delta_scale)),
                    "pos_err_m": float(last[..., :3].norm(dim=-1).mean()),
                    "yaw_err_rad": float(last[..., 5].abs().mean()),
                    "rp_err_rad": float(last[..., 3:5].pow(2).mean().sqrt())}
            for k, v in vals.items():
                sums[k + tag] = sums.get(k + tag, 0.0) + v / protocol.batches
    n_adapt = protocol.batches * nw
    sums["adapt_s"], sums["adapt_steps"] = adapt_s / n_adapt, adapt_steps / n_adapt
    model.train(was_training)
    return sums
