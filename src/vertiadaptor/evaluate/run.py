"""One unit of evaluation: a trained run (or the bicycle) adapted and rolled out on every test world.

Per world (:func:`evaluate_model`, the mean over its problems): the adapted and
the prior accuracy on the queries (codes at the logged or at the predicted
poses), adaptation wall time and steps, the held-out check of a baseline
adapted with a holdout, the buffer size sweep; a run whose label is its bare
method is also evaluated in its tuned configuration (:func:`evaluate_run`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..dataset.store import DatasetStore
from ..errors import InputError
from ..models import RLSConfig, api
from ..models.adaptation.holdout import holdout_loss, split_holdout
from ..models.adaptation.settings import VAAdaptation
from ..models.baselines.bicycle import REFERENCE, KinematicBicycle
from ..models.metrics import Terrain, accuracy, lookup_rollout
from ..models.tuning_grids import RLS_FORGETTING, TUNED_GRIDS
from .config import EvaluateConfig
from .inputs import EvalInputs, earlier_adaptation
from .labels import gets_tuned, label_of, seed_of
from .protocol import EvalWorld
from .streaming import STREAM_MODES, WindowPredictors, stream_predictors, streams, tune_forgetting, update_times
from .tuning import tune_adaptation, tuned_adaptation


def evaluate_model(model, worlds: list[EvalWorld], cfg: EvaluateConfig, shown: tuple[str, int],
                   sweep: bool = True, priors: dict | None = None,
                   terrain: dict[str, Terrain] | None = None, tick: Callable[[], None] | None = None
                   ) -> tuple[dict, list]:
    """Per world: adapted and prior accuracy, adaptation wall time (after one warm-up adaptation) and steps,
    and (``sweep``) the sweep's MSE per buffer size, on the queries' first ``horizon`` steps (the same
    number as on the whole windows, rollouts being causal, at a fraction of the cost), each the mean over the
    world's problems (same-drive: its episodes); and the adapted rollout ``(H+1, 6)`` of the ``shown`` (world
    name, query index of its first problem) query. ``priors`` (world name -> row): rows whose ``prior`` is this
    model's (the same trained weights adapted otherwise), not computed again. ``terrain`` (world name -> lookup):
    rollouts read the codes at the predicted poses (``--terrain-at predicted``). ``tick()`` is called after each
    world problem (the progress bar)."""
    p = cfg.protocol
    model.eval()
    device = model.delta_scale.device
    model.adapt(worlds[0].buffer(p.examples))  # warm-up, untimed
    problems: dict[str, list[dict]] = {}
    poses = None
    for w in worlds:
        lookup = None if terrain is None else terrain[w.name]
        t0 = time.perf_counter()
        adapted = model.adapt(w.buffer(p.examples))
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        adapt_s = time.perf_counter() - t0
        row = {**accuracy(adapted, w.queries, p.horizon, model.delta_scale, lookup), "adapt_s": adapt_s,
               "adapt_steps": adapted.adapt_steps,
               "adapt_steps_run": getattr(adapted, "steps_run", adapted.adapt_steps),
               "prior": priors[w.name]["prior"] if priors is not None else
               accuracy(model.prior(), w.queries, p.horizon, model.delta_scale, lookup)}
        if p.protocol == "streaming":
            row["stream"] = _stream_rows(model, adapted, w, p, lookup)
        holdout = getattr(getattr(getattr(model, "config", None), "adaptation", None), "holdout", 0.0)
        if holdout > 0:
            row["holdout"] = _holdout_check(model, adapted, w.buffer(p.examples), holdout)
        if sweep and cfg.examples_sweep:
            head = w.queries.head(p.horizon)
            row["sweep"] = {str(m): accuracy(model.adapt(w.buffer(m or None)), head, p.horizon,
                                             model.delta_scale, lookup)["mse"] for m in cfg.examples_sweep}
        problems.setdefault(w.name, []).append(row)
        if tick is not None:
            tick()
        if w.name == shown[0] and poses is None:
            q = slice(shown[1], shown[1] + 1)
            previous, commands = (None if h is None else h[q] for h in (w.queries.previous_pose,
                                                                        w.queries.previous_controls))
            with torch.no_grad():
                poses = adapted.rollout(w.queries.pose[q, 0], w.queries.control[q], w.queries.embedding[q],
                                        previous_pose=previous, previous_controls=commands)[0] if lookup is None \
                    else lookup_rollout(adapted, w.queries.pose[q, 0], w.queries.control[q], lookup, previous,
                                        commands)[0]
    return {name: _mean_rows(rows) for name, rows in problems.items()}, poses.tolist()


def _stream_rows(model, once, world: EvalWorld, p, lookup: Terrain | None) -> dict:
    """Per streaming mode after ``once`` (``streaming.py``): the accuracy of every window rolled out by the
    predictor in effect when it starts, and the update times; ``prior`` is the unadapted model's."""
    ep = world.buffer_episode
    drive = world.stretch(ep, 0, len(world.episodes[ep].control))
    predictors, seconds = stream_predictors(model, drive, p.examples, world.queries.source[:, 1], p.stream_period,
                                            RLSConfig(forgetting=p.stream_forgetting))
    predictors["once"] = [once] * len(world.queries)
    H = world.queries.control.shape[1]
    rows = {}
    for mode in streams(model)[1:]:
        windows = WindowPredictors(predictors[mode], H)
        times = update_times(seconds[mode])
        steps = float(np.mean([getattr(q, "adapt_steps", 0) for q, _ in windows.groups]))
        rows[mode] = {**accuracy(windows, world.queries, p.horizon, model.delta_scale, lookup),
                      "adapt_s": times["update_s"], "adapt_steps": steps, "adapt_steps_run": steps, **times}
    return rows


def _mean_rows(rows: list):
    """The element-wise mean of rows of equal structure (dicts, lists of numbers, numbers); one row as it is."""
    if len(rows) == 1:
        return rows[0]
    if isinstance(rows[0], dict):
        return {k: _mean_rows([r[k] for r in rows]) for k in rows[0]}
    if isinstance(rows[0], list):
        return np.mean(rows, 0).tolist()
    return float(np.mean(rows))


def world_lookups(run, inputs: EvalInputs) -> dict[str, Terrain]:
    """World name -> the run's terrain lookup (``models.api.terrain_codes``: its SWAEs, as its training store
    records them) on each evaluated world, built in the process that evaluates the run."""
    store = DatasetStore(inputs.data)
    return {w.name: api.terrain_codes(run, store.world(w.key)) for w in {w.name: w for w in inputs.worlds}.values()}


def _holdout_check(model, adapted, buffer, fraction: float) -> dict:
    """The sigma-weighted held-out rollout loss (on the part of the buffer the adaptation held out) of the
    weights adaptation returned and of the trained weights: adaptation with a holdout must never be worse."""
    _, held = split_holdout(buffer, fraction)
    horizon = model.config.adaptation.holdout_horizon
    return {"adapted": holdout_loss(adapted.model, held, horizon), "prior": holdout_loss(model, held, horizon)}


@dataclasses.dataclass(frozen=True)
class RunTask:
    """One unit of evaluation: a trained run (``path``; None: the calibrated bicycle) on ``inputs``."""

    path: Path | None
    inputs: EvalInputs
    cfg: EvaluateConfig


def tunes_too(run, inputs: EvalInputs) -> bool:
    """Whether :func:`evaluate_run` also evaluates ``run`` in its tuned configuration."""
    return (bool(inputs.tuning_worlds) or inputs.tuned_from is not None) and gets_tuned(run)


def world_evaluations(runs: list, inputs: EvalInputs, cfg: EvaluateConfig) -> list[int]:
    """How many times :func:`evaluate_run` calls its ``tick`` for each of ``runs`` (loaded) and the bicycle
    (``cfg.reference``): once a world problem, again in the tuned configuration (once, ``cfg.paper`` off)."""
    passes = [1 + tunes_too(run, inputs) if cfg.paper else 1 for run in runs] + [1] * cfg.reference
    return [len(inputs.worlds) * n for n in passes]


def evaluate_run(task: RunTask, tick: Callable[[], None] | None = None) -> list[dict]:
    """Every label one run gives: its own (paper) configuration (unless ``cfg.paper`` is off and it has a tuned
    one) and, when it :func:`gets_tuned`, the tuned one; each entry holds ``label``, ``method``, ``seed``,
    ``rows`` (per-world rows of :func:`evaluate_model`), ``poses`` (the shown query's rollout), ``tuning`` (the
    tuned label's choice and table, else None) and ``run_wall_s`` (seconds for the whole run). ``tick()`` after
    each world problem evaluated (:func:`world_evaluations` counts them)."""
    started = time.perf_counter()
    inputs, cfg = task.inputs, task.cfg
    terrain = None  # the bicycle reads no terrain
    if task.path is None:
        method, label, seed, model, tuned_too = REFERENCE, REFERENCE, "0", KinematicBicycle(), False
    else:
        run = api.load(task.path)
        method, label, model = run.method, label_of(run), adapting_in(run.model, cfg.adaptation_precision)
        seed = seed_of(run)
        tuned_too = tunes_too(run, inputs)
        if cfg.protocol.terrain_at == "predicted":
            terrain = world_lookups(run, inputs)
    entries, rows = [], None
    if cfg.paper or not tuned_too:
        rows, poses = evaluate_model(model, inputs.worlds, cfg, inputs.shown, sweep=not tuned_too, terrain=terrain,
                                     tick=tick)
        entries.append({"label": label, "method": method, "seed": seed, "rows": rows, "poses": poses,
                        "tuning": None})
    if tuned_too:
        if inputs.tuned_from is not None:
            (overrides, adaptation), table = earlier_adaptation(inputs.tuned_from, f"{label}-tuned", seed,
                                                                cfg.tuned_from, model.config), []
        else:
            overrides, table = tune_adaptation(model, inputs.tuning_worlds, cfg.protocol, TUNED_GRIDS[method])
            adaptation = tuned_adaptation(model.config, overrides)
        tuned = model.with_adaptation(adaptation)
        tuning = {"overrides": overrides, "table": table}
        tuned_cfg = cfg
        if cfg.protocol.protocol == "streaming" and "rls" in streams(tuned):
            forgetting = _tuned_forgetting(tuned, inputs, cfg, f"{label}-tuned", seed)
            if forgetting is not None:
                tuning["stream_forgetting"] = forgetting
                tuned_cfg = dataclasses.replace(cfg, protocol=dataclasses.replace(
                    cfg.protocol, stream_forgetting=forgetting["choice"]))
        rows, poses = evaluate_model(tuned, inputs.worlds, tuned_cfg, inputs.shown, priors=rows, terrain=terrain,
                                     tick=tick)
        entries.append({"label": f"{label}-tuned", "method": method, "seed": seed, "rows": rows, "poses": poses,
                        "tuning": tuning})
    if cfg.protocol.protocol == "streaming":
        entries = [split for entry in entries for split in _stream_entries(entry)]
    for entry in entries:
        entry["run_wall_s"] = time.perf_counter() - started
    return entries


def adapting_in(model, precision: str):
    """``model`` adapting in ``precision`` where it has a precision of adaptation (the VA family's
    ``VAAdaptation.precision``); other models as they are."""
    adaptation = getattr(getattr(model, "config", None), "adaptation", None)
    if not isinstance(adaptation, VAAdaptation) or adaptation.precision == precision:
        return model
    return model.with_adaptation(dataclasses.replace(adaptation, precision=precision))


def _tuned_forgetting(tuned, inputs: EvalInputs, cfg: EvaluateConfig, label: str, seed: str) -> dict | None:
    """The tuned label's streaming rls forgetting factor and where it comes from: chosen here on the validation
    drives (``{choice, table}``), or the one the ``--tuned-from`` evaluation chose for it (``{choice, from}``);
    None (the protocol's factor) when that evaluation recorded none."""
    if inputs.tuning_worlds:
        choice, table = tune_forgetting(tuned, inputs.tuning_worlds, cfg.protocol, RLS_FORGETTING)
        return {"choice": choice, "table": table}
    earlier = (inputs.forgetting_from or {}).get(label, {}).get(seed)
    return None if earlier is None else {"choice": earlier, "from": str(cfg.tuned_from)}


def _stream_entries(entry: dict) -> list[dict]:
    """An entry of the streaming protocol as one entry a mode: the label itself (``once``) and
    ``<label>-dagger`` / ``<label>-rls`` (:data:`~.streaming.STREAM_MODES`), whose rows keep the prior."""
    modes = sorted({m for row in entry["rows"].values() for m in row.get("stream", {})}, key=STREAM_MODES.index)
    out = [{**entry, "rows": {w: {k: v for k, v in row.items() if k != "stream"} for w, row in entry["rows"].items()}}]
    for mode in modes:
        rows = {w: {**row["stream"][mode], "prior": row["prior"]} for w, row in entry["rows"].items()}
        out.append({**entry, "label": f"{entry['label']}-{mode}", "rows": rows, "poses": None, "tuning": None})
    return out
