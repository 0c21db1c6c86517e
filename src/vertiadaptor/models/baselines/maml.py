"""First-order MAML, the meta-training objective of the ``maml`` baseline (paper section IV-C)."""

from __future__ import annotations

import torch

from ...dataset.contract import TrajectoryBatch
from ...errors import ConfigError
from ..config import TrainConfig
from ..losses import Objective, rollout_loss
from .config import MAMLConfig
from .networks import Baseline


class MAMLObjective(Objective):
    """First-order MAML: per world, ``inner_steps`` SGD steps (lr ``adaptation.lr``) on the one-step loss of
    its N_ex example windows, then the rollout loss of its N_q query windows at the adapted (fast)
    weights, averaged over worlds.

    The fast weights enter the query loss as ``meta + (fast - meta).detach()``: equal to the fast
    weights in value, with an identity Jacobian to the meta-weights, so ``backward`` gives the
    first-order meta-gradient (the query gradient at the fast weights) without a graph through the
    inner updates.
    """

    def __init__(self, model: Baseline, cfg: TrainConfig):
        if not isinstance(model.config, MAMLConfig):
            raise ConfigError(f"MAMLObjective needs a MAMLConfig, got {type(model.config).__name__}")
        super().__init__(model, cfg)

    def loss(self, batch: TrajectoryBatch, generator: torch.Generator) -> torch.Tensor:
        model, cfg = self.model, self.cfg
        meta = dict(model.named_parameters())
        F = batch.pose.shape[0]
        total = batch.pose.new_zeros(())
        for f in range(F):
            world = TrajectoryBatch(*(None if t is None else t[f:f + 1] for t in (
                batch.pose, batch.control, batch.embedding, None, batch.previous_pose, batch.previous_controls)))
            if model.config.reads_history:
                world = world.with_history(model.command_history)
            ex = world.select(slice(0, cfg.num_examples)).transitions().problem(0)
            fast = {n: p.detach().clone().requires_grad_(True) for n, p in meta.items()}
            for _ in range(model.config.inner_steps):  # inner SGD, first order: no graph through the updates
                grads = torch.autograd.grad(model.example_loss(ex, fast), list(fast.values()))
                fast = {n: (p - model.config.adaptation.lr * g).detach().requires_grad_(True)
                        for (n, p), g in zip(fast.items(), grads)}
            at_fast = {n: meta[n] + (fast[n] - meta[n]).detach() for n in meta}
            delta = lambda x, u, e, **history: model.predict_delta(x, u, e, at_fast, **history)  # noqa: E731
            total = total + rollout_loss(delta, self.scale, world.select(slice(cfg.num_examples, None)),
                                         cfg.horizon, cfg.rollouts_per_query, generator,
                                         model.command_history if model.config.reads_history else None) / F
        return total
