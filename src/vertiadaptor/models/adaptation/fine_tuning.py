"""Fine-tuning adaptation of the baselines: gradient steps on the buffer, stopped early.

Adaptation minimises the one-step loss on the examples: mean over samples,
sum over the six outputs, of ``(pred/sigma - y/sigma)^2`` (the residual that
VA's least squares minimises), plus ``pull * sum ||p - p_trained||^2``
over the adapted weights. It stops early when the mean loss over a window of
``window`` steps improves on the previous window's by less than
``tol`` (relative); with a holdout (``holdout.py``) also after
``patience`` held-out checks without improvement, keeping the best
weights seen. What is adapted: ``mlp`` the last layer only (by Adam, or in
closed form with ``solver = "ridge"``, ``last_layer.py``); ``node`` and
``maml`` all weights (less the embedding compressors with
``freeze_conditioning``), by the config's optimizer. The settings are the
config's ``adaptation`` (``adaptation_config.FineTuneAdaptation``).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import Callable

import torch
from torch import nn

from ...dataset.contract import Transitions
from ...errors import DivergedError
from .holdout import holdout_loss, split_holdout
from .last_layer import ridge_last_layer


@dataclasses.dataclass
class FitResult:
    """What an adaptation did. ``steps``: gradient steps behind the returned weights (0: the prior won, or a
    closed form); ``steps_run``: gradient steps computed; ``loss_first`` / ``loss_last``: adaptation loss at the
    first step and mean over the last early-stop window; ``holdout_steps`` / ``holdout_losses``: the held-out
    checks (step 0 = the unadapted model; empty without a holdout); ``ridge_lambda``: the lambda chosen by
    cross-validation (ridge only) and ``ridge_cv`` its CV loss per :data:`RIDGE_LAMBDAS` entry."""

    steps: int
    steps_run: int
    loss_first: float
    loss_last: float
    holdout_steps: list[int] = dataclasses.field(default_factory=list)
    holdout_losses: list[float] = dataclasses.field(default_factory=list)
    diverged: bool = False
    ridge_lambda: float | None = None
    ridge_cv: list[float] = dataclasses.field(default_factory=list)


def descend_with_early_stop(loss_fn: Callable[[], torch.Tensor], opt: torch.optim.Optimizer, budget: int,
                            window: int, tol: float, holdout: Callable[[], float] | None = None,
                            patience: int = 3) -> FitResult:
    """Minimise ``loss_fn`` with ``opt`` for at most ``budget`` steps, stopping early when the mean loss
    of a window of ``window`` steps improves on the previous window's by less than ``tol`` (relative).

    With ``holdout`` (a held-out loss of the current weights): it is checked before the first step, at the
    end of every window and after the last step; adaptation also stops after ``patience`` checks in a row
    without a strict improvement, or at a non-finite loss (instead of raising), and the weights of the best
    check are written back into the optimizer's parameters (ties go to the earlier check, so to the prior)."""
    params = [p for group in opt.param_groups for p in group["params"]]
    checks = None if holdout is None else _HeldOutChecks(holdout, params)
    steps, first, prev, acc, n, stale, diverged = 0, math.nan, None, 0.0, 0, 0, False
    last = math.nan
    if checks is not None:
        checks.check(0)
    while steps < budget:
        opt.zero_grad(set_to_none=True)
        loss = loss_fn()
        value = float(loss.detach())
        if not math.isfinite(value):
            if checks is None:
                raise DivergedError(f"adaptation loss is {value} at step {steps}")
            diverged = True
            break
        loss.backward()
        opt.step()
        if steps == 0:
            first = value
        steps += 1
        acc, n = acc + value, n + 1
        if n == window:
            last = acc / n
            stop = prev is not None and prev - last < tol * prev
            if checks is not None:
                stale = 0 if checks.check(steps) else stale + 1
                stop = stop or stale >= patience
            if stop:
                break
            prev, acc, n = last, 0.0, 0
    if n and (last != last or n < window):  # partial last window
        last = acc / n
    if checks is None:
        return FitResult(steps, steps, first, last)
    if not diverged and checks.steps[-1] != steps:
        checks.check(steps)
    return FitResult(checks.restore_best(), steps, first, last, checks.steps, checks.losses, diverged)


class _HeldOutChecks:
    """The held-out checks of :func:`descend_with_early_stop`: every check's step and loss, and the weights of the best one."""

    def __init__(self, holdout: Callable[[], float], params: list[torch.Tensor]):
        self.holdout, self.params = holdout, params
        self.steps: list[int] = []
        self.losses: list[float] = []
        self.best: tuple[float, int, list[torch.Tensor]] | None = None

    def check(self, step: int) -> bool:
        """Record the held-out loss at ``step`` (non-finite: inf); True if it strictly beats every earlier one."""
        value = float(self.holdout())
        value = value if math.isfinite(value) else math.inf
        self.steps.append(step)
        self.losses.append(value)
        if self.best is None or value < self.best[0]:
            self.best = (value, step, [p.detach().clone() for p in self.params])
            return True
        return False

    def restore_best(self) -> int:
        """Write the best check's weights back into the parameters; returns its step."""
        with torch.no_grad():
            for p, v in zip(self.params, self.best[2]):
                p.copy_(v)
        return self.best[1]


def adapted_parameters(model: nn.Module) -> dict[str, nn.Parameter]:
    """The parameters of a baseline ``model`` that adaptation changes (module docstring), name -> parameter:
    ``mlp`` its last layer, ``node`` / ``maml`` all (less the embedding compressors with
    ``adaptation.freeze_conditioning``)."""
    cfg = model.config
    if cfg.method == "mlp":
        last = {id(p) for p in model.last_layer()}
        return {n: p for n, p in model.named_parameters() if id(p) in last}
    return {n: p for n, p in model.named_parameters()
            if not (cfg.adaptation.freeze_conditioning and n.startswith("conditioning."))}


def fine_tune(model: nn.Module, examples: Transitions, budget: int) -> tuple[nn.Module, FitResult]:
    """A copy of the baseline ``model`` fine-tuned on ``examples`` ``(M, ·)`` per its config for at most
    ``budget`` steps (module docstring), and what the adaptation did; ``model`` is unchanged."""
    cfg, settings = model.config, model.config.adaptation
    train, held = split_holdout(examples.to(model.delta_scale.device), settings.holdout)
    fast = copy.deepcopy(model).eval()
    for p in fast.parameters():
        p.requires_grad_(False)
    holdout = None if held is None else lambda: holdout_loss(fast, held, settings.holdout_horizon)  # noqa: E731
    if cfg.method != "mlp":
        params = list(adapted_parameters(fast).values())
        return fast, _gradient_fit(cfg, lambda: fast.example_loss(train), params, budget, holdout)
    with torch.no_grad():  # last layer only: the features are fixed, computed once
        feats = fast.features(train.pose, train.control, train.embedding, train.previous_pose,
                              train.previous_controls)
        y = fast.conditioning.normalized_targets(train.pose, train.next_pose)
    w, b = fast.last_layer()
    if settings.solver == "ridge":
        lam, cv, losses = ridge_last_layer(feats, y, w, b, holdout)
        return fast, FitResult(0, 0, math.nan, math.nan, [0, 0] if losses else [], losses, ridge_lambda=lam,
                               ridge_cv=cv)
    loss_fn = lambda: (torch.matmul(feats, w[0]) + b[0] - y).pow(2).sum(-1).mean()  # noqa: E731
    return fast, _gradient_fit(cfg, loss_fn, [w, b], budget, holdout)


def _gradient_fit(cfg, loss_fn: Callable[[], torch.Tensor], params: list[nn.Parameter], budget: int,
                  holdout: Callable[[], float] | None) -> FitResult:
    """:func:`descend_with_early_stop` of ``params`` with the config's optimizer and its adaptation's learning
    rate, early stop and L2 pull."""
    settings = cfg.adaptation
    if settings.pull > 0:
        anchors = [p.detach().clone() for p in params]
        data_loss = loss_fn
        loss_fn = lambda: data_loss() + settings.pull * sum(  # noqa: E731
            (p - a).pow(2).sum() for p, a in zip(params, anchors))
    with torch.enable_grad():
        for p in params:
            p.requires_grad_(True)
        result = descend_with_early_stop(loss_fn, cfg.adapt_optimizer(params, lr=settings.lr), budget,
                                         settings.window, settings.tol, holdout, settings.patience)
        for p in params:
            p.requires_grad_(False)
    return result
