"""Tuned adaptation: settings chosen on validation worlds only (docs/design.md section 6b).

The paper's settings (the configs' defaults, "paper") fine-tune on the whole
buffer for a fixed budget and early-stop on the example loss, which overfits
a 281-transition buffer. The "tuned" configuration of each method is a point
of its grid in ``models.tuning_grids.TUNED_GRIDS`` (the one place the grids
are defined; their rationale is there): :func:`tune_adaptation` picks the
point with the lowest query MSE on the *validation* worlds (the caller
passes ``EvalWorld``s of the validation split; test worlds never choose
anything).

Only a run whose label is its bare method gets a tuned configuration (not
the ablations or the capacity-matched ``va-fixed``, which does not adapt).
"""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path
from typing import Any, Iterable, Protocol

import numpy as np

from .. import validate
from ..dataset.contract import Transitions
from ..errors import ConfigError, DivergedError
from ..models.metrics import accuracy
from ..models.tuning_grids import SameAs
from .protocol import EvalProtocol, QueryWindows


class TuningWorld(Protocol):
    """What :func:`tune_adaptation` reads of a world (an :class:`~.protocol.EvalWorld` offers it)."""

    name: str
    queries: QueryWindows

    def buffer(self, examples: int | None) -> Transitions:
        ...


def grid_points(grid: dict[str, Any], config: Any) -> list[dict[str, Any]]:
    """Every point of ``grid`` (Cartesian product in key order; lists / tuples are candidates, other values
    fixed, :class:`SameAs` read from the model config ``config``) as a dict of adaptation overrides."""
    def values(v: Any) -> list:
        v = list(v) if isinstance(v, (list, tuple)) else [v]
        if not v:
            raise ConfigError("an empty list of candidates in a tuning grid")
        return [getattr(config, x.field) if isinstance(x, SameAs) else x for x in v]

    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(values(grid[k]) for k in keys))]


def tuned_adaptation(model_config: Any, overrides: dict[str, Any], field: str = "overrides",
                     path: str | Path | None = None) -> Any:
    """The adaptation settings of ``model_config`` (its ``adaptation``) with ``overrides`` (their field names),
    each checked for type, finiteness and range (``validate.replaced``; errors name ``field`` and ``path``: the
    results file the overrides were read from)."""
    return validate.replaced(model_config.adaptation, overrides, field, path)


def _adapting(model, overrides: dict[str, Any]):
    if not overrides:
        return model
    if not hasattr(model, "with_adaptation"):
        raise ConfigError(f"{type(model).__name__} has no adaptation settings to tune ({sorted(overrides)})")
    return model.with_adaptation(tuned_adaptation(model.config, overrides))


def tune_adaptation(model, worlds: Iterable[TuningWorld], protocol: EvalProtocol,
                    grid: dict[str, Any]) -> tuple[dict[str, Any], list[dict]]:
    """The adaptation overrides of ``grid`` with the lowest mean query MSE over ``worlds`` (validation worlds).

    For each grid point, every world's buffer (``world.buffer(protocol.examples)``) adapts the model and the
    query MSE is ``metrics.accuracy(...)["mse"]`` (T_pred = ``protocol.horizon``). A point whose adaptation
    diverges or whose MSE is not finite scores inf; ties go to the earlier point. Returns the chosen overrides
    (fixed and swept values; feed them to :func:`tuned_adaptation`) and one row per point: ``overrides``, ``mse``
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
                    mse.setdefault(w.name, []).append(math.inf)
                    continue
                secs.append(time.perf_counter() - t0)
                steps.append(pred.adapt_steps)
                run.append(getattr(pred, "steps_run", pred.adapt_steps))
                value = accuracy(pred, w.queries.head(protocol.horizon), protocol.horizon, model.delta_scale)["mse"]
                mse.setdefault(w.name, []).append(value if math.isfinite(value) else math.inf)
            mse = {name: float(np.mean(values)) for name, values in mse.items()}  # a world: its problems' mean
            table.append({"overrides": point, "mse": float(np.mean(list(mse.values()))), "mse_worlds": mse,
                          "adapt_steps": float(np.mean(steps)) if steps else math.nan,
                          "steps_run": float(np.mean(run)) if run else math.nan,
                          "adapt_s": float(np.mean(secs)) if secs else math.nan})
    finally:
        model.train(was_training)
    best = min(range(len(table)), key=lambda i: table[i]["mse"])
    return dict(table[best]["overrides"]), table
