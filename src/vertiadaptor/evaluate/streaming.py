"""The streaming protocol: along each test drive, every model adapted only on what came before each query.

``evaluate --protocol streaming`` cuts the problems of the same-drive protocol
(one per long enough drive: the buffer is its first ``examples`` transitions,
query windows start at every step after it) and scores every query window
with the predictor each adaptation mode has in effect when the window starts,
having observed only the transitions before that step:

* ``once`` (VA*, and every baseline's one adaptation): adapted on the buffer,
  then fixed (the same-drive number);
* ``dagger`` (VA-dagger, and the baselines' dagger variants): adapted again
  every ``stream_period_s`` on the last ``examples`` transitions, with the
  model's own settings (tuned ones for a tuned label);
* ``rls`` (VA-double-dagger, VA-type models only): recursive least squares
  (``models.va.rls``) from VA* on the buffer, updated after every transition,
  forgetting factor ``stream_forgetting``.

Every mode has seen the same buffer when its first window is scored. Each
update's wall time is recorded (``update_s``: the mean; ``update_share``: of
the 100 ms control period).
"""

from __future__ import annotations

import math
import time
from typing import Sequence

import numpy as np
import torch

from ..control import DT_S
from ..dataset.contract import Transitions
from ..errors import DegenerateDataError
from ..models import VA, RLSAdapter, RLSConfig
from ..models.metrics import accuracy
from ..models.predictor import Predictor
from ..models.va.model import AdaptedVA
from .protocol import EvalProtocol, EvalWorld

STREAM_MODES = ("once", "dagger", "rls")


def streams(model) -> tuple[str, ...]:
    """The modes a model streams in: all three for an adapting VA-type model, ``once`` and ``dagger`` else."""
    return STREAM_MODES if isinstance(model, VA) and model.fixed_alpha is None else STREAM_MODES[:2]


@torch.no_grad()
def stream_predictors(model, drive: Transitions, buffer: int, starts: Sequence[int], period: int,
                      rls: RLSConfig | None = None) -> tuple[dict[str, list[Predictor]], dict[str, list[float]]]:
    """Per mode of :func:`streams`, the predictor in effect at each of ``starts`` (steps of the contiguous
    ``drive`` ``(M, ·)`` with previous poses and commands, ascending, each at least ``buffer``), and each update's
    seconds.

    ``dagger`` re-adapts at steps ``buffer + j * period`` on the ``buffer`` transitions before them; ``rls``
    observes every transition before a start. A drive with no room for the buffer raises
    ``DegenerateDataError``."""
    starts = _checked_starts(drive, buffer, starts)
    seconds: dict[str, list[float]] = {mode: [] for mode in streams(model)}
    timed = _timer(seconds)
    first = drive.slice(slice(0, buffer))
    once = timed("once", model.adapt, first)
    out: dict[str, list[Predictor]] = {"once": [once] * len(starts), "dagger": []}
    current = {buffer: once}
    for t in starts:
        tau = buffer + (t - buffer) // period * period
        if tau not in current:
            current = {tau: timed("dagger", model.adapt, drive.slice(slice(tau - buffer, tau)))}
        out["dagger"].append(current[tau])
    if "rls" in seconds:
        adapter = timed("rls", RLSAdapter, model, rls, first)
        out["rls"], seen = [], buffer
        for t in starts:
            for s in range(seen, t):
                timed("rls", adapter.observe, drive.pose[s], drive.control[s], drive.embedding[s], drive.next_pose[s],
                      drive.previous_pose[s], _row(drive.previous_controls, s))
            seen = max(seen, t)
            out["rls"].append(adapter.predictor)
    return out, seconds


@torch.no_grad()
def rls_predictors(model: VA, drive: Transitions, buffer: int, starts: Sequence[int],
                   configs: Sequence[RLSConfig]) -> list[list[AdaptedVA]]:
    """Per RLS setting of ``configs``, the predictor :func:`stream_predictors`' ``rls`` mode has in effect at
    each of ``starts`` (ascending, each at least ``buffer``), the buffer's inner products and the drive's
    least-squares terms computed once for all settings (``VA.transition_terms``; equal to the per-transition ones to
    rounding). What chooses the forgetting factor on validation drives (:func:`tune_forgetting`)."""
    starts = _checked_starts(drive, buffer, starts)
    first = drive.slice(slice(0, buffer))
    first.check_finite()
    rows = drive.slice(slice(buffer, max(starts, default=buffer)))
    with model.adaptation_autocast():
        products = model.inner_products(first)
        G, y = model.transition_terms(rows) if len(rows) else (None, None)
    out = []
    for config in configs:
        adapter, path, seen = RLSAdapter(model, config, products=products), [], buffer
        for t in starts:
            for s in range(seen, t):
                adapter.absorb(G[s - buffer], y[s - buffer])
            seen = max(seen, t)
            path.append(adapter.predictor)
        out.append(path)
    return out


def tune_forgetting(model: VA, worlds: Sequence[EvalWorld], protocol: EvalProtocol,
                    candidates: Sequence[float]) -> tuple[float, list[dict]]:
    """The forgetting factor of ``candidates`` with the lowest mean streaming ``rls`` MSE over ``worlds``
    (validation worlds under the streaming protocol, ``protocol``: each problem's drive from its buffer on, the
    first ``protocol.horizon`` steps of its windows scored); ties go to the earlier candidate. Returns the choice
    and one row per candidate: ``forgetting``, ``mse`` (mean over worlds), ``mse_worlds`` (name -> MSE)."""
    scores: dict[float, dict[str, list[float]]] = {f: {} for f in candidates}
    for w in worlds:
        ep = w.buffer_episode
        drive = w.stretch(ep, 0, len(w.episodes[ep].control))
        paths = rls_predictors(model, drive, protocol.examples, w.queries.source[:, 1],
                               [RLSConfig(forgetting=f) for f in candidates])
        head = w.queries.head(protocol.horizon)
        for f, path in zip(candidates, paths):
            mse = accuracy(WindowPredictors(path, protocol.horizon), head, protocol.horizon, model.delta_scale)["mse"]
            scores[f].setdefault(w.name, []).append(mse if math.isfinite(mse) else math.inf)
    table = [{"forgetting": f, "mse_worlds": {n: float(np.mean(v)) for n, v in by_world.items()}}
             for f, by_world in scores.items()]
    for row in table:
        row["mse"] = float(np.mean(list(row["mse_worlds"].values())))
    best = min(range(len(table)), key=lambda i: table[i]["mse"])
    return float(table[best]["forgetting"]), table


def _checked_starts(drive: Transitions, buffer: int, starts: Sequence[int]) -> list[int]:
    """``starts`` as ints; DegenerateDataError unless the drive has room for the buffer and the starts ascend
    from it."""
    starts = [int(t) for t in starts]
    if not 1 <= buffer <= len(drive) or any(t < buffer for t in starts) or starts != sorted(starts):
        raise DegenerateDataError(f"a drive of {len(drive)} transitions has no room for a buffer of {buffer} before "
                                  "ascending query starts: give a longer drive, or a buffer of 1 .. M")
    return starts


def _row(x: torch.Tensor | None, index: int) -> torch.Tensor | None:
    return None if x is None else x[index]


def _timer(seconds: dict[str, list[float]]):
    def timed(mode: str, fn, *args):
        t0 = time.perf_counter()
        result = fn(*args)
        seconds[mode].append(time.perf_counter() - t0)
        return result
    return timed


def update_times(seconds: list[float]) -> dict:
    """``updates`` (count), ``update_s`` (mean seconds) and ``update_share`` (of the control period)."""
    mean = sum(seconds) / len(seconds) if seconds else 0.0
    return {"updates": len(seconds), "update_s": mean, "update_share": mean / DT_S}


class WindowPredictors:
    """Q query windows of H steps, each rolled out by its own predictor (``predictors[q]``): the
    ``rollout`` / ``predict`` of the shared interface on states ``(Q, 6)`` (window q: row q) or ``(Q*H, 6)``
    (the windows' transitions in order: row // H), as ``models.metrics.accuracy`` calls them. Windows of one
    predictor are rolled out together; VA predictors of one model (RLS gives every window its own
    coefficients) all at once, as one VA with a coefficient vector per window."""

    adapt_steps = 0

    def __init__(self, predictors: Sequence[Predictor], steps: int):
        self.predictors, self.steps = list(predictors), steps
        self.motion_input = self.predictors[0].motion_input
        self.command_history = self.predictors[0].command_history
        groups: dict[int, list[int]] = {}
        for q, p in enumerate(self.predictors):
            groups.setdefault(id(p), []).append(q)
        self.groups = [(self.predictors[qs[0]], torch.tensor(qs)) for qs in groups.values()]
        first = self.predictors[0]
        self.stacked = AdaptedVA(first.model, torch.stack([p.alpha for p in self.predictors]), first.precision) \
            if len(self.groups) > 1 and all(isinstance(p, AdaptedVA) and p.model is first.model
                                            and p.precision == first.precision and p.alpha.dim() == 1
                                            for p in self.predictors) else None
        """one VA with a coefficient vector per window (alpha ``(Q, k)``): every window in one batched call"""

    def _window_of_row(self, rows: int) -> torch.Tensor:
        Q = len(self.predictors)
        if rows == Q:
            return torch.arange(Q)
        if rows == Q * self.steps:
            return torch.arange(rows) // self.steps
        raise ValueError(f"{rows} states are neither the {Q} windows nor their {Q * self.steps} transitions")

    def _by_group(self, call, first: torch.Tensor, *rest: torch.Tensor | None) -> torch.Tensor:
        window = self._window_of_row(first.shape[0])
        out = None
        for predictor, qs in self.groups:
            rows = torch.isin(window, qs)
            part = call(predictor, first[rows], *(None if r is None else r[rows] for r in rest))
            if out is None:
                out = part.new_zeros(first.shape[0], *part.shape[1:])
            out[rows] = part
        return out

    def _windows_first(self, x: torch.Tensor | None) -> torch.Tensor | None:
        """Rows ``(Q, ·)`` or ``(Q*H, ·)`` as ``(Q, 1 or H, ·)``: the leading problem index of ``stacked``."""
        return None if x is None else x.reshape(len(self.predictors), -1, *x.shape[1:])

    def predict(self, state, control, embedding, previous_pose=None, previous_controls=None) -> torch.Tensor:
        if self.stacked is not None:
            self._window_of_row(state.shape[0])  # checks the row count
            return self.stacked.predict(*map(self._windows_first, (state, control, embedding)),
                                        previous_pose=self._windows_first(previous_pose),
                                        previous_controls=self._windows_first(previous_controls)).reshape(state.shape)
        return self._by_group(lambda p, x, u, e, prev, cmds: p.predict(x, u, e, previous_pose=prev,
                                                                       previous_controls=cmds),
                              state, control, embedding, previous_pose, previous_controls)

    def rollout(self, x0, controls, embeddings, previous_pose=None, previous_controls=None) -> torch.Tensor:
        if self.stacked is not None:
            self._window_of_row(x0.shape[0])
            one = lambda x: None if x is None else x[:, None]  # noqa: E731
            return self.stacked.rollout(x0[:, None], controls[:, None], embeddings[:, None], one(previous_pose),
                                        one(previous_controls))[:, 0]
        return self._by_group(lambda p, x, u, e, prev, cmds: p.rollout(x, u, e, previous_pose=prev,
                                                                       previous_controls=cmds),
                              x0, controls, embeddings, previous_pose, previous_controls)
