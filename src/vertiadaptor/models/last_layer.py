"""The MLP baseline's last layer in closed form (``adapt_solver = "ridge"``, the tuned configuration).

The features entering the last layer are fixed during last-layer adaptation,
so the layer (bias as a ones column) has a closed form towards the trained
one, ``W = argmin ||F W - Y||^2 / M + lam ||W - W_trained||^2``, solved by
``least_squares.solve_ridge_columns``; ``lam`` is chosen by contiguous K-fold
cross-validation over ``tuning_grids.RIDGE_LAMBDAS`` (``inf``, the trained
layer, included).
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import nn

from .least_squares import solve_ridge_columns
from .tuning_grids import RIDGE_LAMBDAS

RIDGE_FOLDS = 5
"""contiguous cross-validation folds of the buffer (fewer if it has fewer transitions)"""


def ridge_solve(feats: torch.Tensor, y: torch.Tensor, w0: torch.Tensor, lam: float) -> torch.Tensor:
    """``argmin_W ||feats W - y||^2 / M + lam ||W - w0||^2`` for feats ``(M, d)``, y ``(M, o)``, w0 ``(d, o)``
    (``least_squares.solve_ridge_columns``: float64, Cholesky, no inverse); ``lam = inf`` gives ``w0``."""
    return _ridge_from_sums(feats.T @ feats, feats.T @ y, feats.shape[0], w0, lam)


def _ridge_from_sums(gram: torch.Tensor, cross: torch.Tensor, m: int, w0: torch.Tensor, lam: float) -> torch.Tensor:
    """:func:`ridge_solve` from ``gram = F^T F`` ``(d, d)`` and ``cross = F^T y`` ``(d, o)`` over ``m`` samples."""
    if math.isinf(lam):
        return w0.clone()
    return solve_ridge_columns(gram / m, cross / m, lam, w0)


def ridge_cv(feats: torch.Tensor, y: torch.Tensor, w0: torch.Tensor, lambdas=RIDGE_LAMBDAS,
             folds: int = RIDGE_FOLDS) -> tuple[float, list[float]]:
    """The lambda of ``lambdas`` with the lowest K-fold cross-validated loss (mean over held-out samples, sum
    over outputs, of the squared error; folds contiguous, ``K = min(folds, M)``), and every lambda's CV loss
    (ties: the larger lambda, the one closer to the trained layer). With one example: the largest finite lambda."""
    m = feats.shape[0]
    k = min(folds, m)
    if k < 2:
        finite = [lam for lam in lambdas if math.isfinite(lam)]
        return max(finite) if finite else math.inf, []
    parts = [(feats[idx], y[idx]) for idx in torch.arange(m, device=feats.device).tensor_split(k)]
    sums = [(f.T @ f, f.T @ t) for f, t in parts]  # per fold, so each complement is total - fold
    gram, cross = sum(g for g, _ in sums), sum(c for _, c in sums)
    cv = []
    for lam in lambdas:
        err = 0.0
        for (f, t), (g, c) in zip(parts, sums):
            w = _ridge_from_sums(gram - g, cross - c, m - f.shape[0], w0, lam)
            err += float((f @ w - t).pow(2).sum())
        cv.append(err / m)
    best = min(range(len(cv)), key=lambda i: (cv[i], -lambdas[i]))
    return lambdas[best], cv


def ridge_last_layer(feats: torch.Tensor, y: torch.Tensor, w: nn.Parameter, b: nn.Parameter,
                     holdout: Callable[[], float] | None) -> tuple[float, list[float], list[float]]:
    """Write the ridge last layer (:func:`ridge_solve` at the :func:`ridge_cv` lambda, bias as a ones column)
    into ``w`` ``(1, h, o)`` / ``b`` ``(1, 1, o)`` from features ``(M, h)`` and targets ``(M, o)``; with
    ``holdout``, keep the trained layer if the ridge one is not strictly better on it. Returns the lambda, its
    CV loss per :data:`RIDGE_LAMBDAS` entry and the held-out losses (trained layer, ridge layer; empty without
    ``holdout``)."""
    fa = torch.cat([feats, feats.new_ones(feats.shape[0], 1)], dim=1).double()
    w0 = torch.cat([w[0], b[0]], dim=0).double()
    lam, cv = ridge_cv(fa, y.double(), w0)
    sol = ridge_solve(fa, y.double(), w0, lam).to(w.dtype)
    losses = [holdout()] if holdout is not None else []
    with torch.no_grad():
        w[0].copy_(sol[:-1])
        b[0].copy_(sol[-1:])
        if holdout is not None:
            losses.append(holdout())
            if not losses[1] < losses[0]:  # the prior wins
                w[0].copy_(w0[:-1].to(w.dtype))
                b[0].copy_(w0[-1:].to(b.dtype))
    return lam, cv, losses
