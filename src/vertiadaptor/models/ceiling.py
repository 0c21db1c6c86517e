"""The adaptation ceiling: the one coefficient vector per world that minimises the scored rollout MSE itself.

For a VA-type model (``va.VA``, velocity-aware or not) with frozen weights and query
windows, :func:`rollout_optimal_alpha` minimises over alpha ``(k,)`` the
evaluation's ``mse`` (``metrics.accuracy``, logged terrain codes): the squared
world-pose error of the open-loop rollout (m^2 and rad^2, angle errors
wrapped), mean over windows, steps 1..horizon and the six DoFs. The rollout is
nonlinear in alpha (each predicted roll, pitch and, velocity-aware, motion
feeds the next step), so no least squares gives it: L-BFGS with a strong-Wolfe
line search (``torch.optim.LBFGS``) from the best of the given start
coefficients.

The optimisation runs on a float64 copy of the model: near the optimum the
line search compares MSEs that differ in the 7th digit, below float32's
rounding of a mean over thousands of squared errors, and the stopping
tolerances below need a gradient accurate beyond float32 (float64 costs about
twice float32 on a CPU). The returned MSE is scored again in the model's own
dtype, as the evaluation scores it.

Fitted to the very windows it is scored on, the result is in-sample: a
ceiling for "one coefficient vector per world", never a result. The MSE is
not convex in alpha and, through the ReLU bases, only piecewise smooth, so
L-BFGS finds a local optimum from the best start (at worst that start), not a
certified global one; ``info`` says which rule stopped it and the gradient
left there.
"""

from __future__ import annotations

import copy
from typing import Mapping

import torch

from .losses import pose_error
from .va import VA, AdaptedVA

TOLERANCE_GRAD = 1e-9
"""stop when the largest |d f / d alpha_i| of the relative MSE f = mse / mse(start) is at most this"""
TOLERANCE_CHANGE = 1e-12
"""stop when an iteration changes f, or moves every alpha_i, by at most this"""
CHUNK = 64
"""query windows per forward-backward pass (bounds the memory of the rollout graph)"""


def _windows(queries, horizon: int, dtype: torch.dtype, device: torch.device):
    """The first ``horizon`` transitions of the windows: pose ``(Q, h+1, 6)``, control ``(Q, h, 2)``,
    embedding ``(Q, h, E)``, previous pose ``(Q, 6)`` or None, in ``dtype`` on ``device``."""
    cast = lambda x: None if x is None else x.to(device, dtype)  # noqa: E731
    return (cast(queries.pose[:, :horizon + 1]), cast(queries.control[:, :horizon]),
            cast(queries.embedding[:, :horizon]), cast(queries.previous_pose))


def _squared_error_sum(model: VA, alpha: torch.Tensor, windows) -> torch.Tensor:
    """Sum of the squared world-pose errors of the rollouts of ``windows`` with alpha ``(k,)`` (scalar)."""
    pose, control, embedding, previous = windows
    traj = AdaptedVA(model, alpha).rollout(pose[:, 0], control, embedding, previous_pose=previous)
    return pose_error(traj[:, 1:], pose[:, 1:]).pow(2).sum()


def _chunks(windows):
    """The windows in chunks of at most :data:`CHUNK`."""
    for s in range(0, windows[0].shape[0], CHUNK):
        yield tuple(None if x is None else x[s:s + CHUNK] for x in windows)


def _count(windows) -> int:
    """Squared errors the MSE averages: windows x steps x 6."""
    return windows[1].shape[0] * windows[1].shape[1] * 6


def _mse_and_grad(model: VA, alpha: torch.Tensor, windows) -> tuple[torch.Tensor, torch.Tensor]:
    """The MSE (scalar) of ``windows`` with alpha ``(k,)`` and its gradient ``(k,)``, chunk by chunk."""
    a = alpha.detach().requires_grad_(True)
    total, grad = a.new_zeros(()), torch.zeros_like(a)
    with torch.enable_grad():
        for w in _chunks(windows):
            part = _squared_error_sum(model, a, w) / _count(windows)
            grad += torch.autograd.grad(part, a)[0]
            total += part.detach()
    return total, grad


@torch.no_grad()
def rollout_mse(model: VA, alpha: torch.Tensor, queries, horizon: int) -> float:
    """The evaluation's ``mse`` of ``model`` with alpha ``(k,)`` on ``queries`` (pose ``(Q, H+1, 6)``,
    control ``(Q, H, 2)``, embedding ``(Q, H, E)``, previous_pose ``(Q, 6)`` or None), steps 1..horizon."""
    windows = _windows(queries, horizon, model.delta_scale.dtype, model.delta_scale.device)
    return float(sum(_squared_error_sum(model, alpha, w) for w in _chunks(windows)) / _count(windows))


def rollout_mse_and_grad(model: VA, alpha: torch.Tensor, queries, horizon: int) -> tuple[float, torch.Tensor]:
    """:func:`rollout_mse` and its gradient in alpha ``(k,)``, in the model's dtype: what L-BFGS minimises."""
    windows = _windows(queries, horizon, model.delta_scale.dtype, model.delta_scale.device)
    value, grad = _mse_and_grad(model, alpha.to(windows[0]), windows)
    return float(value), grad


def rollout_optimal_alpha(model: VA, queries, horizon: int, start_alphas: Mapping[str, torch.Tensor],
                          max_iter: int = 100) -> tuple[torch.Tensor, float, dict]:
    """The alpha ``(k,)`` minimising :func:`rollout_mse` on ``queries``, its MSE and how it was found.

    L-BFGS (history 20, strong-Wolfe line search, step 1) on f = mse / mse(start) in float64, from the
    start (of ``start_alphas``, each ``(k,)``) of the lowest MSE. Stopping rule: ``max_iter`` iterations,
    ``2 * max_iter`` evaluations of f, the largest |gradient| of f at most :data:`TOLERANCE_GRAD`, or an
    iteration changing f or every alpha_i by at most :data:`TOLERANCE_CHANGE`. The result is the lowest of
    the optimum and the starts in the model's own dtype (never worse than a start by rounding). ``info``:
    ``start`` (name), ``start_mse``, ``starts`` (every start's MSE), ``iterations``, ``evaluations`` (of f
    and its gradient, the final one at the optimum included), ``stopped`` (``tolerance``, ``max_iter`` or
    ``max_eval``: which rule ended it), ``grad_max`` (of f at the optimum) and ``mse_float64``.
    """
    if not start_alphas:
        raise ValueError("rollout_optimal_alpha needs at least one start coefficient vector")
    starts = {name: rollout_mse(model, a, queries, horizon) for name, a in start_alphas.items()}
    start = min(starts, key=starts.get)
    work = copy.deepcopy(model).double().requires_grad_(False)
    windows = _windows(queries, horizon, torch.float64, work.delta_scale.device)
    norm = max(starts[start], torch.finfo(torch.float64).tiny)
    alpha = start_alphas[start].detach().to(windows[0]).clone().requires_grad_(True)
    opt = torch.optim.LBFGS([alpha], lr=1.0, max_iter=max_iter, max_eval=2 * max_iter,
                            tolerance_grad=TOLERANCE_GRAD, tolerance_change=TOLERANCE_CHANGE, history_size=20,
                            line_search_fn="strong_wolfe")
    evaluations = 0

    def closure() -> torch.Tensor:
        nonlocal evaluations
        evaluations += 1
        value, grad = _mse_and_grad(work, alpha, windows)
        alpha.grad = grad / norm
        return value / norm

    opt.step(closure)
    f = closure()
    found = alpha.detach().to(model.delta_scale)
    mse = rollout_mse(model, found, queries, horizon)
    if mse > starts[start]:
        found, mse = start_alphas[start].detach().clone(), starts[start]
    state = opt.state[alpha]
    iterations, stopped = int(state.get("n_iter", 0)), "tolerance"
    if iterations >= max_iter:
        stopped = "max_iter"
    elif state.get("func_evals", 0) >= 2 * max_iter:
        stopped = "max_eval"
    info = {"start": start, "start_mse": starts[start], "starts": starts, "iterations": iterations,
            "evaluations": evaluations, "stopped": stopped, "grad_max": float(alpha.grad.abs().max()),
            "mse_float64": float(f) * norm}
    return found, mse, info
