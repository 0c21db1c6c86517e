"""The MLP baseline's last layer in closed form (``adaptation.solver = "ridge"``, the tuned configuration).

The features entering the last layer are fixed during last-layer adaptation,
so the layer (bias as a ones column) has a closed form towards the trained
one, ``W = argmin ||F W - Y||^2 / M + lam ||W - W_trained||^2``, solved by
``least_squares.solve_ridge_columns``; ``lam`` is chosen by contiguous K-fold
cross-validation (``least_squares.ridge_cv``) over ``tuning_grids.RIDGE_LAMBDAS`` (``inf``, the trained
layer, included).
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

from ..tuning_grids import RIDGE_LAMBDAS
from .least_squares import ridge_cv, ridge_solve


def ridge_last_layer(feats: torch.Tensor, y: torch.Tensor, w: nn.Parameter, b: nn.Parameter,
                     holdout: Callable[[], float] | None) -> tuple[float, list[float], list[float]]:
    """Write the ridge last layer (:func:`ridge_solve` at the :func:`ridge_cv` lambda, bias as a ones column)
    into ``w`` ``(1, h, o)`` / ``b`` ``(1, 1, o)`` from features ``(M, h)`` and targets ``(M, o)``; with
    ``holdout``, keep the trained layer if the ridge one is not strictly better on it. Returns the lambda, its
    CV loss per :data:`RIDGE_LAMBDAS` entry and the held-out losses (trained layer, ridge layer; empty without
    ``holdout``)."""
    fa = torch.cat([feats, feats.new_ones(feats.shape[0], 1)], dim=1).double()
    w0 = torch.cat([w[0], b[0]], dim=0).double()
    lam, cv = ridge_cv(fa, y.double(), w0, RIDGE_LAMBDAS)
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
