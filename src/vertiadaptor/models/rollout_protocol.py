"""Adapt-then-roll-out accuracy of any method on held-out worlds, through the shared interface only.

Per batch: F worlds x N windows of L transitions; the first N_ex windows of a
world are its adaptation examples, each other window is rolled out T steps
from its first pose (offset 0) and scored by ``metrics.accuracy``, the
metrics of ``vertiadaptor evaluate``. The same numbers are computed for the
adapted predictors and for the model's unadapted prior. The trainer
validates with it; the evaluate stage reports it per level.
"""

from __future__ import annotations

import dataclasses
import time

import torch

from ..dataset.contract import ExampleSource, TrajectoryBatch, TrajectorySampler
from ..errors import ConfigError
from .config import TrainConfig
from .metrics import accuracy
from .predictor import Adaptable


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
    example_source: ExampleSource = "any"
    """where a world's adaptation windows come from relative to its queries (``dataset.contract.EXAMPLE_SOURCES``)"""

    def __post_init__(self) -> None:
        if not 1 <= self.num_examples < self.num_trajectories or not 1 <= self.horizon <= self.trajectory_length \
                or self.num_worlds < 1 or self.batches < 1:
            raise ConfigError(f"invalid RolloutProtocol: need 1 <= num_examples < num_trajectories, "
                              f"1 <= horizon <= trajectory_length, num_worlds, batches >= 1; got {self}")

    @classmethod
    def of_training(cls, cfg: TrainConfig, batches: int, seed: int) -> "RolloutProtocol":
        """The windows a run was trained on (F, N, N_ex, T_pred, L and the example source of its ``TrainConfig``)."""
        return cls(cfg.num_worlds, cfg.num_trajectories, cfg.num_examples, cfg.horizon, cfg.trajectory_length,
                   batches, seed, cfg.example_source)


@torch.no_grad()
def protocol_metrics(model: Adaptable, sampler: TrajectorySampler, protocol: RolloutProtocol,
             device: torch.device | str = "cpu") -> dict:
    """Means over ``protocol.batches`` batches of :func:`metrics.accuracy` (the metrics of ``vertiadaptor
    evaluate``: ``mse``, ``loss``, ``one_step_rmse``, ``pos_err_m`` and ``ang_err_rad`` per step) of the
    adapted model on the query windows' first T steps, the same with the suffix ``_prior`` for the unadapted
    prior, ``adapt_s`` (wall seconds of adaptation per world) and ``adapt_steps`` (gradient steps per world;
    0 for a closed form)."""
    gen = torch.Generator().manual_seed(protocol.seed)
    was_training = model.training
    model.eval()
    sums: dict[str, float | list[float]] = {}
    nw = min(protocol.num_worlds, sampler.num_worlds)
    adapt_s = adapt_steps = 0.0
    T = protocol.horizon
    for _ in range(protocol.batches):
        batch = sampler.sample(nw, protocol.num_trajectories, protocol.trajectory_length, gen, protocol.num_examples,
                               protocol.example_source).to(device)
        if model.motion_input or model.command_history:
            batch = batch.with_history(model.command_history)
        examples = batch.select(slice(0, protocol.num_examples)).transitions()
        q = batch.select(slice(protocol.num_examples, None))
        queries = TrajectoryBatch(q.pose[:, :, :T + 1], q.control[:, :, :T], q.embedding[:, :, :T],
                                  q.world_ids, q.previous_pose, q.previous_controls)
        t0 = time.perf_counter()
        adapted = model.adapt(examples)
        adapt_s += time.perf_counter() - t0
        adapt_steps += adapted.adapt_steps
        for tag, predictor in (("", adapted), ("_prior", model.prior())):
            for k, v in accuracy(predictor, queries, T, model.delta_scale).items():
                key = k + tag
                if isinstance(v, list):
                    sums[key] = [a + b / protocol.batches for a, b in zip(sums.get(key, [0.0] * len(v)), v)]
                else:
                    sums[key] = sums.get(key, 0.0) + v / protocol.batches
    n_adapt = protocol.batches * nw
    sums["adapt_s"], sums["adapt_steps"] = adapt_s / n_adapt, adapt_steps / n_adapt
    model.train(was_training)
    return sums
