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
(recursive least squares, recent-N re-solves), which can beat it.
:func:`path_optimal_alpha` is that bound for a given speed: the same MSE over
coefficient paths, one vector per query window, whose change between
consecutive windows of a drive is at most b per step (b from a start path,
:func:`path_rate`: a path at most as fast as recursive least squares' own,
started there, is never beaten by it). The MSE is
not convex in alpha and, through the ReLU bases, only piecewise smooth, so
L-BFGS finds a local optimum from each start (at worst that start), not a
certified global one; ``info`` says which rule stopped each run
(:func:`lbfgs_stop_reason`) and the gradient left there.
"""

from __future__ import annotations

import copy
import math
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
    """Sum of the squared world-pose errors of the rollouts of ``windows`` with alpha ``(k,)``, or ``(Q, k)`` one
    per window (scalar)."""
    pose, control, embedding, previous, commands = windows
    traj = AdaptedVA(model, alpha).rollout(pose[:, 0], control, embedding, previous_pose=previous,
                                           previous_controls=commands)
    return pose_error(traj[:, 1:], pose[:, 1:]).pow(2).sum()


def _chunks(alpha: torch.Tensor, windows):
    """Alpha and the windows in chunks of at most :data:`CHUNK` windows (alpha ``(k,)`` whole in each, ``(Q, k)``
    cut with the windows)."""
    for s in range(0, windows[0].shape[0], CHUNK):
        yield (alpha if alpha.dim() == 1 else alpha[s:s + CHUNK],
               tuple(None if x is None else x[s:s + CHUNK] for x in windows))


def _count(windows) -> int:
    """Squared errors the MSE averages: windows x steps x 6."""
    return windows[1].shape[0] * windows[1].shape[1] * 6


def _mse_and_grad(model: VA, alpha: torch.Tensor, windows) -> tuple[torch.Tensor, torch.Tensor]:
    """The MSE (scalar) of ``windows`` with alpha ``(k,)`` or ``(Q, k)`` and its gradient (alpha's shape), chunk
    by chunk."""
    a = alpha.detach().requires_grad_(True)
    total, grad = a.new_zeros(()), torch.zeros_like(a)
    with torch.enable_grad():
        for part_alpha, w in _chunks(a, windows):
            part = _squared_error_sum(model, part_alpha, w) / _count(windows)
            grad += torch.autograd.grad(part, a)[0]
            total += part.detach()
    return total, grad


@torch.no_grad()
def rollout_mse(model: VA, alpha: torch.Tensor, queries, horizon: int) -> float:
    """The evaluation's ``mse`` of ``model`` with alpha ``(k,)`` (or ``(Q, k)``, one per window) on ``queries``
    (pose ``(Q, H+1, 6)``, control ``(Q, H, 2)``, embedding ``(Q, H, E)``, previous_pose ``(Q, 6)`` and
    previous_controls ``(Q, C, 2)`` or None), steps 1..horizon."""
    windows = _windows(queries, horizon, model.delta_scale.dtype, model.delta_scale.device)
    alpha = alpha.to(windows[0].device)
    return float(sum(_squared_error_sum(model, a, w) for a, w in _chunks(alpha, windows)) / _count(windows))


def rollout_mse_and_grad(model: VA, alpha: torch.Tensor, queries, horizon: int) -> tuple[float, torch.Tensor]:
    """:func:`rollout_mse` and its gradient in alpha ``(k,)`` or ``(Q, k)``, in the model's dtype: what L-BFGS
    minimises."""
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


def _lbfgs(value_and_grad, x0: torch.Tensor, norm: float, max_iter: int) -> tuple[torch.Tensor, float, dict]:
    """One L-BFGS run on f = value / ``norm`` from ``x0`` (float64, any shape), ``value_and_grad(x) -> (value,
    its gradient)``: the optimum, f there and how it stopped."""
    x = x0.detach().clone().requires_grad_(True)
    opt = torch.optim.LBFGS([x], lr=1.0, max_iter=max_iter, max_eval=2 * max_iter,
                            tolerance_grad=TOLERANCE_GRAD, tolerance_change=TOLERANCE_CHANGE, history_size=20,
                            line_search_fn="strong_wolfe")
    evaluations = 0

    def closure() -> torch.Tensor:
        nonlocal evaluations
        evaluations += 1
        value, grad = value_and_grad(x.detach())
        x.grad = grad / norm
        return value / norm

    opt.step(closure)
    f = float(closure())
    state = opt.state[x]
    return x.detach(), f, {"iterations": int(state.get("n_iter", 0)), "evaluations": evaluations,
                           "stopped": lbfgs_stop_reason(opt, f), "grad_max": float(x.grad.abs().max())}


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
    points = {name: p.to(windows[0]) for name, p in start_points(start_alphas, given, starts).items()}
    return _best_run(model, queries, horizon, points, lambda a: _mse_and_grad(work, a, windows),
                     lambda a: a.to(model.delta_scale), given, norm, max_iter,
                     start_alphas[best_start].detach().clone())


def _best_run(model: VA, queries, horizon: int, points: Mapping[str, torch.Tensor], value_and_grad,
              to_alpha, given: Mapping[str, float], norm: float, max_iter: int,
              start: torch.Tensor) -> tuple[torch.Tensor, float, dict]:
    """L-BFGS (:func:`_lbfgs`) from each of ``points`` (name -> parameters, in order), each optimum mapped to
    coefficients by ``to_alpha`` and scored by :func:`rollout_mse` in the model's dtype; the lowest kept, never
    worse than the best given start (``given``: start name -> MSE; ``start``: its coefficients), a tie going to
    the earlier run. Returns the coefficients, their MSE and the ``info`` of :func:`rollout_optimal_alpha`."""
    best_start = min(given, key=given.get)
    found, mse, winner, runs = start, given[best_start], None, []
    for name, point in points.items():
        x, f, run = _lbfgs(value_and_grad, point, norm, max_iter)
        alpha = to_alpha(x)
        run = {"start": name, "mse": rollout_mse(model, alpha, queries, horizon), "mse_float64": f * norm, **run}
        runs.append(run)
        if run["mse"] < mse or (winner is None and run["mse"] <= mse):
            found, mse, winner = alpha, run["mse"], run
    chosen = winner or min(runs, key=lambda r: r["mse"])
    return found, mse, {"start": best_start if winner is None else winner["start"], "start_mse": given[best_start],
                        "starts": dict(given), "runs": runs, "evaluations": sum(r["evaluations"] for r in runs),
                        **{key: chosen[key] for key in ("iterations", "stopped", "grad_max", "mse_float64")}}


RATE_SLACK = 1e-6
""":func:`path_rate`'s default margin: the start path's own rate times 1 + this, so that its fastest increment
lies inside the ball of :func:`path_optimal_alpha`'s parametrisation (at s = asin(1 / (1 + 1e-6)), about
pi/2 - 1.4e-3, where the radial derivative cos(s) is about 1.4e-3, not zero)"""


def _chains(source) -> list[list[int]]:
    """The window indices of each episode of ``source`` ``(Q, 2)`` (episode, start step) in start order, episodes
    ascending."""
    pairs = sorted((int(e), int(t), q) for q, (e, t) in enumerate(source))
    chains: dict[int, list[int]] = {}
    for e, _, q in pairs:
        chains.setdefault(e, []).append(q)
    return list(chains.values())


def path_rate(alpha: torch.Tensor, source, slack: float = RATE_SLACK) -> dict[int, float]:
    """Per episode of ``source`` ``(Q, 2)`` (episode, start step), the largest change per step of the path alpha
    ``(Q, k)`` between consecutive windows, ||alpha_w - alpha_prev||_2 / (t_w - t_prev), times 1 + ``slack``
    (0 for an episode of one window; windows of one start step are skipped: the path must not change there)."""
    steps = {q: int(t) for q, (_, t) in enumerate(source)}
    rates = {}
    for chain in _chains(source):
        pairs = [(a, b) for a, b in zip(chain, chain[1:]) if steps[b] > steps[a]]
        change = [float((alpha[b].double() - alpha[a].double()).norm()) / (steps[b] - steps[a]) for a, b in pairs]
        rates[int(source[chain[0]][0])] = max(change, default=0.0) * (1 + slack)
    return rates


def _ball(z: torch.Tensor) -> torch.Tensor:
    """phi(z) = z sin(|z|) / |z| ``(..., k)``: R^k onto the closed unit ball (phi(0) = 0, smooth everywhere)."""
    s2 = z.square().sum(-1, keepdim=True)
    s = torch.where(s2 > 0, s2, torch.ones_like(s2)).sqrt()  # the norm with a finite gradient at z = 0
    return z * torch.where(s2 > 0, torch.sin(s) / s, torch.ones_like(s))


class _Path:
    """The coefficient paths of windows ``source`` ``(Q, 2)`` whose change per step is at most ``rate`` (per
    episode), as a map from free parameters z ``(Q, k)`` in alpha's units: the first window of an episode takes
    its row of z itself, each later one moves from the previous window's alpha towards its row, squashed into the
    ball of radius rate x (t_w - t_prev): alpha_w = alpha_prev + radius x :func:`_ball` ((z_w - alpha_prev) /
    radius) (no move where the radius is 0)."""

    def __init__(self, source, rate: float | Mapping[int, float], device: torch.device):
        chains = _chains(source)
        self.rate = {}
        """b per episode"""
        radius = torch.zeros(len(source), dtype=torch.float64)
        for chain in chains:
            episode = int(source[chain[0]][0])
            b = self.rate[episode] = float(rate[episode] if isinstance(rate, Mapping) else rate)
            if b < 0:
                raise ValueError(f"path rate must be >= 0, got {b} for episode {episode}")
            for a, w in zip(chain, chain[1:]):
                radius[w] = b * (int(source[w][1]) - int(source[a][1]))
        self.radius = radius.to(device)[:, None]
        self.first = torch.tensor([c[0] for c in chains], device=device)
        self.steps = []
        """per position i >= 1 along the chains: (the chains that long, their i-th windows)"""
        for i in range(1, max(map(len, chains))):
            long = [j for j, c in enumerate(chains) if len(c) > i]
            self.steps.append((torch.tensor(long, device=device), torch.tensor([chains[j][i] for j in long],
                                                                               device=device)))
        order = torch.cat([self.first, *(w for _, w in self.steps)])
        self.inverse = torch.argsort(order)
        self.previous = {w: a for c in chains for a, w in zip(c, c[1:])}

    def alphas(self, z: torch.Tensor) -> torch.Tensor:
        """The path ``(Q, k)`` of parameters z ``(Q, k)`` (differentiable)."""
        radius = self.radius.to(z.dtype)
        current = z[self.first]  # (chains, k): each chain's alpha at its last window so far
        rows = [current]
        for long, windows in self.steps:
            rho, previous = radius[windows], current[long]
            moved = previous + rho * _ball((z[windows] - previous) / torch.where(rho > 0, rho, 1.0))
            current = current.index_copy(0, long, moved)
            rows.append(moved)
        return torch.cat(rows)[self.inverse]

    def parameters(self, alpha: torch.Tensor) -> torch.Tensor:
        """Parameters z ``(Q, k)`` whose path is alpha ``(Q, k)`` (float64): each increment d = alpha_w -
        alpha_prev as z_w = alpha_prev + d / |d| x radius x asin(|d| / radius); ValueError for an increment
        beyond its radius (beyond rounding, 1e-9 relative)."""
        alpha = alpha.double()
        z = alpha.clone()
        for w, a in self.previous.items():
            d, r = alpha[w] - alpha[a], float(self.radius[w])
            norm = float(d.norm())
            if norm > r * (1 + 1e-9):
                raise ValueError(f"the start path changes by {norm:.6g} between windows {a} and {w}, beyond the "
                                 f"bound {r:.6g}")
            if norm > 0:
                z[w] = alpha[a] + d / norm * r * math.asin(min(norm / r, 1.0))
        return z

    def ratio(self, alpha: torch.Tensor) -> torch.Tensor:
        """|alpha_w - alpha_prev| / radius of every window after the first of its episode (``(n,)``; 0 / 0 = 0)."""
        out = [float((alpha[w] - alpha[a]).norm()) / float(self.radius[w]) if float(self.radius[w]) > 0
               else (0.0 if bool((alpha[w] == alpha[a]).all()) else float("inf")) for w, a in self.previous.items()]
        return torch.tensor(out, dtype=torch.float64)


AT_BOUND = 1 - 1e-3
"""an increment of :func:`path_optimal_alpha`'s result counts as at its bound from this fraction of the radius"""


def path_optimal_alpha(model: VA, queries, horizon: int, start_paths: Mapping[str, torch.Tensor],
                       rate: float | Mapping[int, float], max_iter: int = 100) -> tuple[torch.Tensor, float, dict]:
    """The coefficient path alpha ``(Q, k)``, one vector per query window, minimising :func:`rollout_mse` on
    ``queries`` among the paths whose change between consecutive windows of an episode (``queries.source``
    ``(Q, 2)``: episode, start step; a chain per episode in start order) is bounded,
    ||alpha_w - alpha_prev||_2 <= b (t_w - t_prev), b = ``rate`` per step (one for every episode, or a mapping
    episode -> b, e.g. :func:`path_rate` of a start); the first window of an episode is free. Its MSE and how it
    was found.

    Parametrisation (unconstrained, for L-BFGS): z ``(Q, k)`` in alpha's units; the first window of an episode
    is its z, each later window alpha_w = alpha_prev + rho phi((z_w - alpha_prev) / rho), rho = b (t_w - t_prev),
    with phi(x) = x sin(|x|) / |x|. Where the bound is loose (|z_w - alpha_prev| << rho) alpha_w ~ z_w: the
    windows keep their own, uncoupled scaling (increments as parameters would couple every window to all before
    it through their sum, with a condition number growing as the chain length squared). phi is smooth (sin(s) / s
    is an even entire function of s), maps R^k onto the closed unit ball (|phi| = |sin|x|| <= 1 along x / |x|),
    and reaches the sphere at the finite |x| = pi / 2 with a vanishing radial derivative: an optimum with an
    active bound is an ordinary stationary point (a minimum along |x|) that L-BFGS converges to, where a map onto
    the open ball (x tanh|x| / |x|) would send |x| to infinity with gradients vanishing like exp(-2|x|). Every z
    is feasible. An increment exactly at the bound maps to |x| = pi / 2 (asin(1)) where its radial gradient is
    zero, so the optimiser could not move it inward by the gradient: give a start strictly inside
    (:func:`path_rate`'s slack). b = 0 leaves one constant vector per episode.

    L-BFGS as :func:`rollout_optimal_alpha` (float64 copy of the model, windows in chunks, f = mse / mse(best
    start), its tolerances, at most ``max_iter`` iterations) from each of ``start_paths`` (each ``(Q, k)`` and
    feasible, else ValueError; in MSE order), the best kept (:func:`_best_run`, the same rule); the result is
    never worse than the best start: a start no run beats is returned itself. In-sample and a local optimum, as
    the constant ceiling. The path is float64 (the model casts it when it rolls out; scored in the model's
    dtype). ``info``: ``starts`` (each start's MSE), ``start`` (the winning run's start or the start no run
    beat), ``start_mse`` (the best start's), ``runs`` (per start: ``mse``, ``mse_float64``, ``iterations``,
    ``evaluations``, ``stopped``, ``grad_max``), the winning run's ``iterations``, ``stopped``, ``grad_max`` and
    ``mse_float64``, ``evaluations`` over all runs, ``rate`` (b per episode), ``max_ratio`` (the largest
    |increment| / its bound, at most 1) and ``at_bound`` (the share of increments at :data:`AT_BOUND` of their
    bound or more).
    """
    if not start_paths:
        raise ValueError("path_optimal_alpha needs at least one start path")
    source = queries.source
    device = model.delta_scale.device
    path = _Path(source, rate, device)
    points = {name: path.parameters(p.to(device)) for name, p in start_paths.items()}  # refuses infeasible starts
    given = {name: rollout_mse(model, p, queries, horizon) for name, p in start_paths.items()}
    best_start = min(given, key=given.get)
    work = copy.deepcopy(model).double().requires_grad_(False)
    windows = _windows(queries, horizon, torch.float64, device)
    norm = max(given[best_start], torch.finfo(torch.float64).tiny)

    def value_and_grad(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = z.detach().requires_grad_(True)
        with torch.enable_grad():
            alpha = path.alphas(z)
            value, grad_alpha = _mse_and_grad(work, alpha, windows)
            return value, torch.autograd.grad(alpha, z, grad_alpha)[0]

    in_order = {name: points[name] for name in sorted(points, key=given.get)}
    found, mse, info = _best_run(model, queries, horizon, in_order, value_and_grad, lambda z: path.alphas(z).detach(),
                                 given, norm, max_iter, start_paths[best_start].detach().double().to(device))
    ratio = path.ratio(found)
    return found, mse, {**info, "rate": path.rate, "max_ratio": float(ratio.max()) if len(ratio) else 0.0,
                        "at_bound": float((ratio >= AT_BOUND).double().mean()) if len(ratio) else 0.0}
