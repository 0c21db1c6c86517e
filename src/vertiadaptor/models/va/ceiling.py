"""The adaptation ceiling: the one coefficient vector per world that minimises the scored rollout MSE itself.

For a VA-type model (``va.VA``, velocity-aware or not) with frozen weights and query
windows, :func:`rollout_optimal_alpha` minimises over alpha ``(k,)`` the
evaluation's ``mse`` (``metrics.accuracy``, logged terrain codes): the squared
world-pose error of the open-loop rollout (m^2 and rad^2, angle errors
wrapped), mean over windows, steps 1..horizon and the six DoFs. The rollout is
nonlinear in alpha (each predicted roll, pitch and, velocity-aware, motion
feeds the next step), so no least squares gives it: L-BFGS with a strong-Wolfe
line search (``torch.optim.LBFGS``) from several starts (the given start
coefficients of the lowest MSE, a seeded perturbation of it, then the other
given starts in MSE order), the best optimum kept.

The optimisation runs on a float64 copy of the model: near the optimum the
line search compares MSEs that differ in the 7th digit, below float32's
rounding of a mean over thousands of squared errors, and the stopping
tolerances below need a gradient accurate beyond float32 (float64 costs about
twice float32 on a CPU). The returned MSE is scored again in the model's own
dtype, as the evaluation scores it.

Fitted to the very windows it is scored on, the result is in-sample: a
ceiling for "one constant coefficient vector per world", never a result, and
no bound for adaptation that changes the coefficients along the drive
(recursive least squares, recent-N re-solves), which can beat it. The MSE is
not convex in alpha and, through the ReLU bases, only piecewise smooth, so
L-BFGS finds a local optimum from each start (at worst that start), not a
certified global one; ``info`` says which rule stopped each run
(:func:`lbfgs_stop_reason`) and the gradient left there.
"""

from __future__ import annotations

import copy
from typing import Mapping

import torch

from ..losses import pose_error
from .model import VA, AdaptedVA

TOLERANCE_GRAD = 1e-9
"""stop when the largest |d f / d alpha_i| of the relative MSE f = mse / mse(start) is at most this"""
TOLERANCE_CHANGE = 1e-12
"""stop when an iteration changes f, or moves every alpha_i, by at most this"""
CHUNK = 64
"""query windows per forward-backward pass (bounds the memory of the rollout graph)"""


def _windows(queries, horizon: int, dtype: torch.dtype, device: torch.device):
    """The first ``horizon`` transitions of the windows: pose ``(Q, h+1, 6)``, control ``(Q, h, 2)``,
    embedding ``(Q, h, E)``, previous pose ``(Q, 6)`` or None, previous commands ``(Q, C, 2)`` or None, in
    ``dtype`` on ``device``."""
    cast = lambda x: None if x is None else x.to(device, dtype)  # noqa: E731
    return (cast(queries.pose[:, :horizon + 1]), cast(queries.control[:, :horizon]),
            cast(queries.embedding[:, :horizon]), cast(queries.previous_pose),
            cast(queries.previous_controls))


def _squared_error_sum(model: VA, alpha: torch.Tensor, windows) -> torch.Tensor:
    """Sum of the squared world-pose errors of the rollouts of ``windows`` with alpha ``(k,)`` (scalar)."""
    pose, control, embedding, previous, commands = windows
    traj = AdaptedVA(model, alpha).rollout(pose[:, 0], control, embedding, previous_pose=previous,
                                           previous_controls=commands)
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
    control ``(Q, H, 2)``, embedding ``(Q, H, E)``, previous_pose ``(Q, 6)`` and previous_controls ``(Q, C, 2)``
    or None), steps 1..horizon."""
    windows = _windows(queries, horizon, model.delta_scale.dtype, model.delta_scale.device)
    return float(sum(_squared_error_sum(model, alpha, w) for w in _chunks(windows)) / _count(windows))


def rollout_mse_and_grad(model: VA, alpha: torch.Tensor, queries, horizon: int) -> tuple[float, torch.Tensor]:
    """:func:`rollout_mse` and its gradient in alpha ``(k,)``, in the model's dtype: what L-BFGS minimises."""
    windows = _windows(queries, horizon, model.delta_scale.dtype, model.delta_scale.device)
    value, grad = _mse_and_grad(model, alpha.to(windows[0]), windows)
    return float(value), grad


STOP_REASONS = ("gradient_tolerance", "max_iter", "max_eval", "change_tolerance", "line_search_stalled",
                "direction_tolerance")
"""why ``torch.optim.LBFGS`` stopped (:func:`lbfgs_stop_reason`)"""
DEFAULT_STARTS = 2
"""L-BFGS runs of the ceiling: the best given start and a perturbation of it"""
PERTURBATION = 0.1
"""standard deviation of a perturbed start's coefficients, relative to the RMS of the best start's"""


def lbfgs_stop_reason(optimizer: torch.optim.LBFGS, loss: float) -> str:
    """Which of :data:`STOP_REASONS` ended the last ``optimizer.step`` (one step call, one parameter), from the
    optimiser's state, with ``loss`` the closure's value at the final point and the parameter's ``grad`` its
    gradient there (evaluate the closure once after the step).

    In the order ``torch.optim.LBFGS`` tests them: ``direction_tolerance`` (the last direction's slope was
    above ``-tolerance_change``, no step taken), ``max_iter``, ``max_eval``, ``gradient_tolerance`` (the
    largest |gradient| at most ``tolerance_grad``, also when the start already met it), then the lack of
    progress: ``line_search_stalled`` when the last step moved no coordinate by more than
    ``tolerance_change`` or the loss did not decrease (the line search found no lower point), else
    ``change_tolerance`` (the loss decreased by less than ``tolerance_change``)."""
    group = optimizer.param_groups[0]
    (param,) = group["params"]
    state = optimizer.state[param]
    grad_max = float(param.grad.abs().max())
    if int(state.get("n_iter", 0)) == 0:
        return "gradient_tolerance"
    direction, step, previous_grad = state["d"], state["t"], state["prev_flat_grad"]
    if float(previous_grad.dot(direction)) > -group["tolerance_change"]:
        return "direction_tolerance"
    if state["n_iter"] >= group["max_iter"]:
        return "max_iter"
    if state["func_evals"] >= group["max_eval"]:
        return "max_eval"
    if grad_max <= group["tolerance_grad"]:
        return "gradient_tolerance"
    if float(direction.mul(step).abs().max()) <= group["tolerance_change"] or loss >= state["prev_loss"]:
        return "line_search_stalled"
    return "change_tolerance"


def _lbfgs(work: VA, windows, alpha0: torch.Tensor, norm: float, max_iter: int) -> tuple[torch.Tensor, float, dict]:
    """One L-BFGS run on f = mse / ``norm`` from ``alpha0`` ``(k,)``: the optimum (float64), f there and how it
    stopped."""
    alpha = alpha0.detach().to(windows[0]).clone().requires_grad_(True)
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
    f = float(closure())
    state = opt.state[alpha]
    return alpha.detach(), f, {"iterations": int(state.get("n_iter", 0)), "evaluations": evaluations,
                               "stopped": lbfgs_stop_reason(opt, f), "grad_max": float(alpha.grad.abs().max())}


def start_points(start_alphas: Mapping[str, torch.Tensor], mses: Mapping[str, float], count: int,
                 seed: int = 0) -> dict[str, torch.Tensor]:
    """The ``count`` L-BFGS starts: the given start of the lowest MSE, ``perturbed-1`` (it plus Gaussian noise of
    :data:`PERTURBATION` x its RMS, seeded), then the other given starts in MSE order, then more perturbations."""
    order = sorted(start_alphas, key=mses.get)
    best = start_alphas[order[0]].detach()
    scale = PERTURBATION * max(float(best.double().square().mean().sqrt()), 1e-3)
    generator = torch.Generator().manual_seed(seed)

    def perturbed() -> torch.Tensor:
        noise = torch.randn(best.shape, generator=generator, dtype=torch.float64)
        return best + (scale * noise).to(best)

    points = {order[0]: best, "perturbed-1": perturbed()}
    points |= {name: start_alphas[name].detach() for name in order[1:]}
    while len(points) < count:
        points[f"perturbed-{len(points) - len(order) + 1}"] = perturbed()
    return dict(list(points.items())[:count])


def rollout_optimal_alpha(model: VA, queries, horizon: int, start_alphas: Mapping[str, torch.Tensor],
                          max_iter: int = 100, starts: int = DEFAULT_STARTS) -> tuple[torch.Tensor, float, dict]:
    """The alpha ``(k,)`` minimising :func:`rollout_mse` on ``queries``, its MSE and how it was found.

    L-BFGS (history 20, strong-Wolfe line search, step 1) on f = mse / mse(best start) in float64 from each of
    ``starts`` points (:func:`start_points` of ``start_alphas``, each ``(k,)``). Stopping rule of a run:
    ``max_iter`` iterations, ``2 * max_iter`` evaluations of f, the largest |gradient| of f at most
    :data:`TOLERANCE_GRAD`, or an iteration changing f or every alpha_i by at most :data:`TOLERANCE_CHANGE`.
    The result is the lowest of the runs' optima and the given starts in the model's own dtype (never worse
    than a start by rounding). ``info``: ``start`` (the name of the winning run's start, or of the given start
    that no run beat), ``start_mse``, ``starts`` (every given start's MSE), ``runs`` (per L-BFGS run: its
    ``start``, ``mse``, ``iterations``, ``evaluations`` of f and its gradient, the final one at the optimum
    included, ``stopped`` (one of :data:`STOP_REASONS`, :func:`lbfgs_stop_reason`) and ``grad_max`` of f at
    its optimum), the winning run's ``iterations``, ``stopped``, ``grad_max`` and ``mse_float64``, and
    ``evaluations`` over all runs.
    """
    if not start_alphas:
        raise ValueError("rollout_optimal_alpha needs at least one start coefficient vector")
    if starts < 1:
        raise ValueError(f"rollout_optimal_alpha needs starts >= 1, got {starts}")
    given = {name: rollout_mse(model, a, queries, horizon) for name, a in start_alphas.items()}
    best_start = min(given, key=given.get)
    work = copy.deepcopy(model).double().requires_grad_(False)
    windows = _windows(queries, horizon, torch.float64, work.delta_scale.device)
    norm = max(given[best_start], torch.finfo(torch.float64).tiny)
    found, mse, winner, runs = start_alphas[best_start].detach().clone(), given[best_start], None, []
    for name, point in start_points(start_alphas, given, starts).items():
        alpha, f, run = _lbfgs(work, windows, point, norm, max_iter)
        alpha = alpha.to(model.delta_scale)
        run = {"start": name, "mse": rollout_mse(model, alpha, queries, horizon), "mse_float64": f * norm, **run}
        runs.append(run)
        if run["mse"] < mse or (winner is None and run["mse"] <= mse):  # a tie keeps the earlier start
            found, mse, winner = alpha, run["mse"], run
    info = {"start": best_start if winner is None else winner["start"], "start_mse": given[best_start],
            "starts": given, "runs": runs, "evaluations": sum(r["evaluations"] for r in runs)}
    chosen = winner or min(runs, key=lambda r: r["mse"])
    info |= {key: chosen[key] for key in ("iterations", "stopped", "grad_max", "mse_float64")}
    return found, mse, info
