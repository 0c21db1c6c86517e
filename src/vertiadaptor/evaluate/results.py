"""Evaluate trained runs (and the no-learning reference) on unseen worlds; aggregate into ``results.json``.

Every run is adapted on each test world's buffer and rolled out on its queries
(``protocol.py``, ``metrics.py``), beside its own unadapted prior; every
baseline also in its tuned adaptation configuration (label ``<label>-tuned``,
settings chosen on the validation worlds, ``tuning.py``). Runs are
grouped by *label* (the method plus its ablation flags, e.g. ``va``,
``va-nosem``, ``va-fixed``); runs of one label are seeds. Per label and
level: mean, spread (std) and count over seeds x worlds; paired differences
against ``va`` per world (averaged over the seeds both have) with a 95% t interval. The results
file records the protocol, the versions, the seeds and every per-world
number, and is the only input of the report. ``trajectories`` holds one
query of one high-level test world (ground truth and every label's predicted
poses, with a crop of the world's height map) for the report's trajectory
figure.

Runs are independent: ``evaluate_runs`` spreads them over worker processes
(``vertiadaptor.parallel``) and saves each run's result as it finishes, so an
interrupted evaluation resumes where it stopped (a saved result counts only
for the same run, data, flags and code).

Modules: ``config.py`` (the settings), ``labels.py`` (label and seed of a
run), ``inputs.py`` (the worlds), ``run.py`` (one run on every world),
``aggregate.py`` and ``statistics.py`` (the tables and their t intervals),
``trajectories.py`` (the figure's query and terrain crop), ``saved.py`` (the
per-run results an evaluation resumes from).
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import json
import time
from pathlib import Path
from typing import Callable

import torch

from ..checkpoints import MODEL_META
from ..dataset.store import DatasetStore
from ..errors import InputError
from ..files import recorded_path, write_json
from ..models import load_run
from ..models.baselines.bicycle import REFERENCE
from ..models.checkpoint import run_folder, training_store
from ..parallel import LocalExecutor, single_torch_thread
from ..progress import Progress
from .aggregate import aggregate
from .config import EvaluateConfig
from .inputs import ALL, EvalInputs, earlier_adaptation, load_inputs
from .labels import gets_tuned, label_of, seed_of
from .protocol import EvalWorld
from .run import RunTask, evaluate_run, world_evaluations
from .saved import code_digest, inputs_digest, read_saved, saved_path
from .trajectories import trajectories

SCHEMA = "vertiadaptor.results/1"


def _versions() -> dict:
    out = {}
    for name in ("vertiadaptor", "torch", "numpy", "mujoco"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _check_one_run_a_seed(runs: list[Path]) -> list:
    """The loaded runs; InputError when two runs share a label and a seed."""
    trained = [load_run(r) for r in runs]
    labels: dict[tuple[str, str], Path] = {}
    for path, run in zip(runs, trained):
        label, seed = label_of(run), seed_of(run)
        if (label, seed) in labels:
            raise InputError(f"two runs of {label!r} with seed {seed} ({labels[label, seed]} and {path}); "
                             "give each seed once", path)
        labels[label, seed] = path
    return trained


def _training_store(paths: list[Path], trained: list) -> DatasetStore:
    """The one dataset store the tuned runs were trained on (model.json ``data.path``, against the run directory:
    ``models.checkpoint.training_store``), whose validation worlds choose their tuned settings under ``--split
    all``; InputError naming a model.json when a run records none or the runs disagree."""
    stores: dict[Path, tuple[Path, Path]] = {}  # resolved store -> (the store as found, the model.json naming it)
    for path, run in zip(paths, trained):
        if gets_tuned(run):
            store = training_store(run.meta, path)
            if store is None:
                raise InputError("the run records no training dataset whose validation worlds could tune it; "
                                 "pass tuned_from (an earlier results.json)", path / MODEL_META, field="tuned_from")
            stores.setdefault(store.resolve(), (store, path / MODEL_META))
    if len(stores) > 1:
        raise InputError("the runs were trained on different stores (" + ", ".join(
            f"{meta}: {store}" for store, meta in stores.values()) + "); pass tuned_from (an earlier results.json) "
            "or evaluate them separately", field="tuned_from")
    return DatasetStore(next(iter(stores.values()))[0])


def _run_all(tasks: list[RunTask], inputs: EvalInputs, workers: int, saved: Path | None,
             progress: Progress, units: list[int]) -> tuple[dict[int, list[dict]], int]:
    """Every task's entries (task index -> entries), read back from ``saved`` where a result of the same
    evaluation is there, the others computed in ``workers`` processes and saved as they finish; and how
    many were reused. ``progress`` counts world evaluations (``units``: each task's), advanced from the
    workers as each world is done, so that a slow run moves the bar too."""
    done: dict[int, list[dict]] = {}
    files = {}
    if saved is not None:
        digest, code = inputs_digest(inputs), code_digest()
        files = {i: saved_path(saved, REFERENCE if task.path is None else task.path.name, task.path, code, digest,
                                json.dumps(dataclasses.asdict(task.cfg), sort_keys=True, default=str))
                 for i, task in enumerate(tasks)}
        done = {i: entries for i, f in files.items() if (entries := read_saved(f)) is not None}
    reused = len(done)
    progress.start(sum(units), sum(units[i] for i in done))
    executor = LocalExecutor(workers, initializer=single_torch_thread)
    with progress.ticks(processes=workers > 1 and reused < len(tasks)) as tick:  # the pool runs in processes
        pending = [(i, tasks[i], tick) for i in range(len(tasks)) if i not in done]
        for i, entries in executor.imap_unordered(_indexed_evaluate_run, pending):
            done[i] = entries
            if i in files:
                write_json(files[i], {"run": str(tasks[i].path), "entries": entries})
            progress.note(f"{', '.join(e['label'] for e in entries)} (seed {entries[0]['seed']}): "
                          f"{entries[0]['run_wall_s']:.0f} s")
    progress.close()
    return done, reused


def _by_label(tasks: list[RunTask], done: dict[int, list[dict]]) -> tuple[dict, dict, dict, dict]:
    """``methods`` (label -> method, runs, seeds), ``tuning`` (label -> seed -> choice), ``per_world``
    (label -> seed -> world rows) and ``predicted`` (label -> (first seed, rollout of the shown query))."""
    methods: dict[str, dict] = {}
    tuning: dict[str, dict] = {}
    per_world: dict[str, dict] = {}
    predicted: dict[str, tuple[str, list]] = {}
    for i, task in enumerate(tasks):
        for e in done[i]:
            entry = methods.setdefault(e["label"], {"method": e["method"], "runs": [], "seeds": []})
            if task.path is not None:
                entry["runs"].append(str(task.path))
            entry["seeds"].append(e["seed"])
            per_world.setdefault(e["label"], {})[e["seed"]] = e["rows"]
            if e["poses"] is not None:  # a streaming mode's windows have no one shown rollout
                predicted.setdefault(e["label"], (e["seed"], e["poses"]))
            if e["tuning"] is not None:
                tuning.setdefault(e["label"], {})[e["seed"]] = e["tuning"]
    return methods, tuning, per_world, predicted


def evaluate_runs(runs: list[Path], data: str | Path, cfg: EvaluateConfig | None = None, workers: int = 1,
                  saved: Path | None = None, progress: Progress | None = None) -> dict:
    """The results (module docstring) of ``runs`` on the ``cfg.split`` worlds of ``data``.

    ``workers`` processes (one torch thread each) evaluate the runs at once; ``saved`` is a folder where each
    run's result is written as it finishes and read back instead of recomputed when the run, the data, the
    config and the code are unchanged (an interrupted evaluation resumes); ``progress`` counts the world
    evaluations (each run on each world, again in its tuned configuration) and notes each run evaluated.
    """
    cfg = cfg or EvaluateConfig()
    started = time.perf_counter()
    if not runs:
        raise InputError("no runs given", field="runs")
    paths = [run_folder(r) for r in runs]  # the name pretrained: the shipped prior
    trained = _check_one_run_a_seed(paths)
    store = DatasetStore(data)
    key = store.resolve_embedding_key(cfg.embeddings)
    tuning = cfg.tuned and any(gets_tuned(run) for run in trained)
    tuning_store = _training_store(paths, trained) if tuning and cfg.split == ALL and cfg.tuned_from is None \
        else None
    inputs = load_inputs(store, cfg, key, tuning, tuning_store)
    if inputs.tuned_from is not None:  # every run's tuned settings checked before any work
        for run in trained:
            if gets_tuned(run):
                earlier_adaptation(inputs.tuned_from, f"{label_of(run)}-tuned", seed_of(run), cfg.tuned_from,
                                   run.model.config)
    tasks = [RunTask(path, inputs, cfg) for path in paths] + ([RunTask(None, inputs, cfg)] if cfg.reference else [])
    done, reused = _run_all(tasks, inputs, workers, saved, progress or Progress("evaluate", enabled=False),
                            world_evaluations(trained, inputs, cfg))
    methods, tuning, per_world, predicted = _by_label(tasks, done)
    worlds = inputs.worlds
    return {
        "schema": SCHEMA, "protocol": dataclasses.asdict(cfg.protocol), "versions": _versions(), "data": str(data),
        "split": cfg.split, "embeddings": key, "tuning_source": inputs.tuning_source,
        "worlds": _world_entries(worlds), "problems": len(worlds),
        "skipped_worlds": inputs.skipped, "methods": methods, "tuning": tuning,
        "seeds": {label: m["seeds"] for label, m in methods.items()},
        **aggregate(per_world, worlds, cfg.examples_sweep), "per_world": per_world,
        "trajectories": trajectories(store, worlds, inputs.shown, predicted),
        "execution": {"workers": workers, "torch_threads": 1 if workers > 1 else torch.get_num_threads(),
                      "runs_reused": reused, "runs_evaluated": len(tasks) - reused,
                      "run_wall_s": {str(task.path or REFERENCE): done[i][0]["run_wall_s"]
                                     for i, task in enumerate(tasks)}},
        "wall_s": time.perf_counter() - started,
    }


def recorded_results(results: dict, folder: Path) -> dict:
    """``results`` as ``folder``/results.json records them: the store, the runs and the tuned settings' source
    relative to ``folder`` unless absolute (``files.recorded_path``)."""
    source = dict(results.get("tuning_source") or {})
    for key in ("path", "data"):
        if key in source:
            source[key] = recorded_path(source[key], folder)
    methods = {label: {**m, "runs": [recorded_path(r, folder) for r in m["runs"]]}
               for label, m in results["methods"].items()}
    return {**results, "data": recorded_path(results["data"], folder), "methods": methods,
            "tuning_source": source or results.get("tuning_source")}


def _world_entries(worlds: list[EvalWorld]) -> list[dict]:
    """One entry per world: ``buffer_episode`` its first problem's, ``buffer_episodes`` every problem's (same-drive:
    each episode adapted on) and ``buffer_policies`` their exploration policies, ``query_policies`` the policies
    of the drives its queries come from, ``queries`` the sum over its problems."""
    out: dict[str, dict] = {}
    for w in worlds:
        entry = out.setdefault(w.name, {"name": w.name, "level": w.level, "kind": w.kind,
                                        "buffer_episode": w.buffer_episode, "buffer_episodes": [],
                                        "buffer_policies": [], "query_policies": [],
                                        "episodes": len(w.episodes), "queries": 0})
        entry["buffer_episodes"].append(w.buffer_episode)
        entry["buffer_policies"].append(w.episodes[w.buffer_episode].policy)
        entry["query_policies"] = sorted({*entry["query_policies"], *w.query_policies()})
        entry["queries"] += len(w.queries)
    return list(out.values())


def _indexed_evaluate_run(job: tuple[int, RunTask, Callable[[], None]]) -> tuple[int, list[dict]]:
    return job[0], evaluate_run(job[1], job[2])
