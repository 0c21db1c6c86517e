"""The baselines' *tuned* adaptation: settings chosen on validation worlds only (issue 9, DESIGN.md section 6b).

The paper's settings (the configs' defaults, "paper") fine-tune on the whole
buffer for a fixed budget and early-stop on the example loss, which overfits
a 281-transition buffer. The "tuned" configuration of each method is
:data:`TUNED_GRIDS`: a few fixed options plus a small grid of learning rates
and step budgets, from which :func:`tune_adaptation` picks the point with the
lowest query MSE on the *validation* worlds (the caller passes
``EvalWorld``s of the validation split; test worlds never choose anything).

Grids (a list is a set of candidates, anything else a fixed value, a
:class:`SameAs` a copy of another field of the trained model's config):

* ``mlp``: ``adapt_solver = "ridge"`` (closed-form last layer towards the
  trained one; lambda by 5-fold contiguous cross-validation over 1e-6..1e3
  and inf, inside ``Baseline.adapt``, so nothing to grid), with and without
  a 20% holdout that can reject the ridge layer for the trained one
  (``adapt_holdout`` in {0, 0.2}). Two candidates, milliseconds each.
* ``node``: 20% holdout (stop on its 8-step rollout loss, keep the best
  weights, the prior included), compressors frozen (the 2 x 64 -> 8 embedding
  MLPs are what carries across terrains; adapting them on one buffer fits
  that buffer's terrain), an L2 pull of 1e-3 towards the trained weights,
  Adam lr in {1e-4, 3e-4, 1e-3} (the paper's 5e-3 leaves the prior within
  tens of steps) and budgets {100, 500} (500 = the paper's). Six candidates.
  The pull was measured, not gridded (synthetic family, a demo-width NODE
  trained 300 steps, two unseen worlds, 281-transition buffers, the other
  settings as here, 500 steps): query MSE 1.31e-3 / 1.28e-3 / 1.35e-3 /
  2.20e-3 at pull 0 / 1e-3 / 1e-2 / 1e-1 with lr 3e-4 (prior 1.12e-2; lr 1e-3
  worse at every pull, held-out best at ~230 of 500 steps, ~490 at lr 3e-4):
  1e-3 costs nothing where adaptation helps and bounds the drift where it
  does not (the holdout is the main guard there). Cost: at most 1,800 steps
  per validation world, fewer with the held-out stop; a demo-width NODE step
  on 281 transitions takes 20-50 ms (1 torch thread, or 2 on an idle 2-core
  machine; with 2 threads on cores shared with other jobs, 1.5 s).
* ``maml``: the meta-trained inner loop as a budget (``adapt_steps =
  inner_steps``: what MAML was meta-trained to do), 20% holdout (the prior
  and the adapted weights are the two candidates), SGD lr in {2.5e-3, 5e-3,
  1e-2} (5e-3 = the meta-training inner lr). Three cheap candidates.
* ``va`` (and ``va-vel``), given the same care as the baselines: the ridge
  lambda of the least-squares solve in {1e-3 (the paper's), 1e-2, 0.1, 1, 10,
  100}, pulling the coefficients towards zero (the paper) or towards the
  prior, the pooled training fit (``adapt_towards_prior``: Bayesian linear
  regression with the prior as its mean, so that a large lambda keeps the
  prior where a buffer from elsewhere on the world misleads).
  Twelve closed-form candidates.

Only a run whose label is its bare method gets a tuned configuration (not
the ablations or the capacity-matched ``va-fixed``, which does not adapt).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from typing import Any, Iterable, Protocol

import numpy as np

from ..dataset.contract import Transitions
from ..errors import ConfigError, DivergedError
from ..models.metrics import accuracy
from .protocol import EvalProtocol, QueryWindows


@dataclasses.dataclass(frozen=True)
class SameAs:
    """A grid value that copies the field ``field`` of the model's config (e.g. maml's budget = ``inner_steps``)."""

    field: str


TUNED_GRIDS: dict[str, dict[str, Any]] = {
    "mlp": {"adapt_solver": "ridge", "adapt_holdout": [0.0, 0.2]},
    "node": {"adapt_holdout": 0.2, "adapt_freeze_conditioning": True, "adapt_pull": 1e-3,
             "adapt_lr": [1e-4, 3e-4, 1e-3], "adapt_steps": [100, 500]},
    "maml": {"adapt_steps": SameAs("inner_steps"), "adapt_holdout": 0.2, "adapt_lr": [2.5e-3, 5e-3, 1e-2]},
}
"""the tuned configuration of each method (module docstring)"""
TUNED_GRIDS["node-vel"] = TUNED_GRIDS["node"]  # the velocity-aware neural ODE is tuned as the neural ODE
TUNED_GRIDS["va"] = {"adapt_towards_prior": [False, True], "adapt_ridge": [1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0]}
TUNED_GRIDS["va-vel"] = TUNED_GRIDS["va"]


class TuningWorld(Protocol):
    """What :func:`tune_adaptation` reads of a world (an :class:`~.protocol.EvalWorld` offers it)."""

    name: str
    queries: QueryWindows

    def buffer(self, examples: int | None) -> Transitions:
        ...


def grid_points(grid: dict[str, Any], config: Any) -> list[dict[str, Any]]:
    """Every point of ``grid`` (Cartesian product in key order; lists / tuples are candidates, other values
    fixed, :class:`SameAs` read from ``config``) as a dict of config overrides."""
    def values(v: Any) -> list:
        v = list(v) if isinstance(v, (list, tuple)) else [v]
        if not v:
            raise ConfigError("an empty list of candidates in a tuning grid")
        return [getattr(config, x.field) if isinstance(x, SameAs) else x for x in v]

    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(values(grid[k]) for k in keys))]


def tuned_config(model_config: Any, overrides: dict[str, Any]) -> Any:
    """``model_config`` with ``overrides`` (``dataclasses.replace``: validated again by ``__post_init__``)."""
    names = {f.name for f in dataclasses.fields(model_config)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ConfigError(f"{type(model_config).__name__} has no field {', '.join(unknown)}")
    return dataclasses.replace(model_config, **overrides)


def _adapting(model, overrides: dict[str, Any]):
    if not overrides:
        return model
    if not hasattr(model, "with_adaptation"):
        raise ConfigError(f"{type(model).__name__} has no adaptation settings to tune ({sorted(overrides)})")
    return model.with_adaptation(tuned_config(model.config, overrides))


def tune_adaptation(model, worlds: Iterable[TuningWorld], protocol: EvalProtocol,
                    grid: dict[str, Any]) -> tuple[dict[str, Any], list[dict]]:
    """The adaptation overrides of ``grid`` with the lowest mean query MSE over ``worlds`` (validation worlds).

    For each grid point, every world's buffer (``world.buffer(protocol.examples)``) adapts the model and the
    query MSE is ``metrics.accuracy(...)["mse"]`` (T_pred = ``protocol.horizon``). A point whose adaptation
    diverges or whose MSE is not finite scores inf; ties go to the earlier point. Returns the chosen overrides
    (fixed and swept values; feed them to :func:`tuned_config`) and one row per point: ``overrides``, ``mse``
    (mean over worlds), ``mse_worlds`` (name -> MSE), ``adapt_steps`` / ``steps_run`` / ``adapt_s`` (means).
    """
    worlds = list(worlds)
    if not worlds:
        raise ConfigError("tune_adaptation needs at least one validation world")
    was_training = model.training
    model.eval()
    table = []
    try:
        for point in grid_points(grid, model.config):
            adapting = _adapting(model, point)
            mse, steps, run, secs = {}, [], [], []
            for w in worlds:
                t0 = time.perf_counter()
                try:
                    pred = adapting.adapt(w.buffer(protocol.examples))
                except DivergedError:
                    mse[w.name] = math.inf
                    continue
                secs.append(time.perf_counter() - t0)
                steps.append(pred.adapt_steps)
                run.append(getattr(pred, "steps_run", pred.adapt_steps))
                value = accuracy(pred, w.queries.head(protocol.horizon), protocol.horizon, model.delta_scale)["mse"]
                mse[w.name] = value if math.isfinite(value) else math.inf
            table.append({"overrides": point, "mse": float(np.mean(list(mse.values()))), "mse_worlds": mse,
                          "adapt_steps": float(np.mean(steps)) if steps else math.nan,
                          "steps_run": float(np.mean(run)) if run else math.nan,
                          "adapt_s": float(np.mean(secs)) if secs else math.nan})
    finally:
        model.train(was_training)
    best = min(range(len(table)), key=lambda i: table[i]["mse"])
    return dict(table[best]["overrides"]), table
