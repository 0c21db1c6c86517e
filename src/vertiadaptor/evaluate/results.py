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
and saves each run's result as it finishes, so an interrupted evaluation
resumes where it stopped (a saved result counts only for the same run, data,
flags and code).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import json
import math
import time
from pathlib import Path
from typing import Annotated, Callable

import numpy as np
import scipy.stats
import torch
import tyro

from ..checkpoints import MODEL_META, MODEL_WEIGHTS
from ..dataset.store import DT_S, DatasetStore
from ..errors import ConfigError, InputError
from ..files import write_json
from ..models import Run, load_run
from ..models.holdout import holdout_loss, split_holdout
from ..models.bicycle import KinematicBicycle
from ..parallel import LocalExecutor, single_torch_thread
from ..worlds.world import World
from ..models.metrics import accuracy
from .protocol import EvalProtocol, EvalWorld, load_eval_worlds
from ..models.tuning_grids import TUNED_GRIDS
from .tuning import tune_adaptation, tuned_config

SCHEMA = "vertiadaptor.results/1"
LEVELS = ("low", "medium", "high")
REFERENCE = "bicycle"
"""label of the calibrated kinematic bicycle (no learning; gains fitted on each buffer)"""
TERRAIN_MAX_CELLS = 160
"""the trajectories' height-map crop is thinned to at most this many cells a side"""
TERRAIN_MIN_SIDE_M = 6.0
"""the crop is at least this wide, centred on the shown query's ground truth"""


@dataclasses.dataclass
class EvaluateConfig:
    """Which worlds, which protocol, which extras."""

    split: str = "test"
    """dataset split whose worlds are evaluated (never seen in training)"""
    embeddings: str = "auto"
    """embedding cache key, auto or none (must match what the runs were trained with)"""
    protocol: Annotated[EvalProtocol, tyro.conf.arg(name="")] = dataclasses.field(default_factory=EvalProtocol)
    examples_sweep: tuple[int, ...] = ()
    """also adapt on the first M transitions of the buffer episode for each M given (0: the whole episode)"""
    reference: bool = True
    """include the calibrated kinematic bicycle"""
    tuned: bool = True
    """also evaluate every baseline in its tuned adaptation configuration (tuning.py), chosen on the
    worlds of --tuning-split"""
    tuning_split: str = "val"
    """the split whose worlds choose the tuned settings (never the evaluated split)"""

    def __post_init__(self) -> None:
        if any(m < 0 for m in self.examples_sweep):
            raise ConfigError(f"--examples-sweep values must be >= 0 (0: the whole episode), got {self.examples_sweep}")
        if self.tuned and self.tuning_split == self.split:
            raise ConfigError(f"--tuning-split must differ from --split ({self.split!r}): settings are never "
                              "chosen on the evaluated worlds")


def label_of(run: Run) -> str:
    """The method plus its ablation flags: ``va``, ``va-fixed`` (adaptive=False), ``-noelev``, ``-nosem``,
    ``-normreg`` (basis-norm regulariser), ``-unweighted`` (the paper's loss), ``-clip`` (gradient clipping)."""
    c, t = run.model.config, run.training
    parts = [run.method] + (["fixed"] if getattr(c, "adaptive", True) is False else [])
    parts += [] if getattr(c, "use_elevation", True) else ["noelev"]
    parts += [] if getattr(c, "use_semantic", True) else ["nosem"]
    parts += ["normreg"] if getattr(c, "basis_norm_reg", 0.0) else []
    if t is not None:
        parts += ["unweighted"] if t.loss_weighting == "unweighted" else []
        parts += ["clip"] if t.grad_clip else []
    return "-".join(parts)


def seed_of(run: Run) -> str:
    """The run's training seed (0 for a run without a training config), as results.json keys it."""
    return str(run.training.seed if run.training is not None else 0)


def gets_tuned(run: Run) -> bool:
    """A run has a tuned configuration too when its method has a grid and its label is the bare method (not
    an ablation such as ``va-nosem`` or ``va-fixed``)."""
    return run.method in TUNED_GRIDS and label_of(run) == run.method


def _versions() -> dict:
    out = {}
    for name in ("vertiadaptor", "torch", "numpy", "mujoco"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _evaluate_model(model, worlds: list[EvalWorld], cfg: EvaluateConfig, shown: tuple[str, int],
                    sweep: bool = True, priors: dict | None = None) -> tuple[dict, list]:
    """Per world: adapted and prior accuracy, adaptation wall time (after one warm-up adaptation) and steps,
    and (``sweep``) the sweep's MSE per buffer size, on the queries' first ``horizon`` steps (the same
    number as on the whole windows, rollouts being causal, at a fraction of the cost); and the adapted
    rollout ``(H+1, 6)`` of the ``shown`` (world name, query index) query. ``priors`` (world name -> row):
    rows whose ``prior`` is this model's (the same trained weights adapted otherwise), not computed again."""
    p = cfg.protocol
    model.eval()
    device = model.delta_scale.device
    model.adapt(worlds[0].buffer(p.examples))  # warm-up, untimed
    out = {}
    for w in worlds:
        t0 = time.perf_counter()
        adapted = model.adapt(w.buffer(p.examples))
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        adapt_s = time.perf_counter() - t0
        row = {**accuracy(adapted, w.queries, p.horizon, model.delta_scale), "adapt_s": adapt_s,
               "adapt_steps": adapted.adapt_steps, "adapt_steps_run": getattr(adapted, "steps_run", adapted.adapt_steps),
               "prior": priors[w.name]["prior"] if priors is not None else
               accuracy(model.prior(), w.queries, p.horizon, model.delta_scale)}
        holdout = getattr(getattr(model, "config", None), "adapt_holdout", 0.0)
        if holdout > 0:
            row["holdout"] = _holdout_check(model, adapted, w.buffer(p.examples), holdout)
        if sweep and cfg.examples_sweep:
            head = w.queries.head(p.horizon)
            row["sweep"] = {str(m): accuracy(model.adapt(w.buffer(m or None)), head, p.horizon,
                                             model.delta_scale)["mse"] for m in cfg.examples_sweep}
        out[w.name] = row
        if w.name == shown[0]:
            q, previous = slice(shown[1], shown[1] + 1), w.queries.previous_pose
            with torch.no_grad():
                poses = adapted.rollout(w.queries.pose[q, 0], w.queries.control[q], w.queries.embedding[q],
                                        previous_pose=None if previous is None else previous[q])[0]
    return out, poses.tolist()


def _holdout_check(model, adapted, buffer, fraction: float) -> dict:
    """The sigma-weighted held-out rollout loss (on the part of the buffer the adaptation held out) of the
    weights adaptation returned and of the trained weights: adaptation with a holdout must never be worse."""
    _, held = split_holdout(buffer, fraction)
    horizon = model.config.adapt_holdout_horizon
    return {"adapted": holdout_loss(adapted.model, held, horizon), "prior": holdout_loss(model, held, horizon)}


def _shown_query(worlds: list[EvalWorld]) -> tuple[str, int]:
    """(world name, query index) of the trajectory figure's query: on the highest level present, the query
    whose ground truth drives the longest path."""
    level = max((w.level for w in worlds), key=LEVELS.index)

    def path_m(candidate: tuple[EvalWorld, int]) -> float:
        w, i = candidate
        xy = w.queries.pose[i, :, :2]
        return float((xy[1:] - xy[:-1]).norm(dim=-1).sum())

    world, index = max(((w, i) for w in worlds if w.level == level for i in range(len(w.queries))), key=path_m)
    return world.name, index


def _terrain_crop(world: World, xy: np.ndarray) -> dict:
    """The height map around the points ``xy`` ``(N, 2)``: a square of at least ``TERRAIN_MIN_SIDE_M`` with
    a 50% margin, clipped to the world, thinned to at most ``TERRAIN_MAX_CELLS`` a side; ``heights[i][j]``
    lies at ``x = x_min + j * cell_m``, ``y = y_min + i * cell_m``."""
    centre = (xy.min(0) + xy.max(0)) / 2
    half = max(TERRAIN_MIN_SIDE_M, 1.5 * float((xy.max(0) - xy.min(0)).max())) / 2
    lo = np.clip(np.floor((centre - half + world.half_m) / world.cell_m).astype(int), 0, world.n - 1)
    hi = np.clip(np.ceil((centre + half + world.half_m) / world.cell_m).astype(int), 0, world.n - 1)
    step = max(1, -(-int((hi - lo).max() + 1) // TERRAIN_MAX_CELLS))
    heights = world.heights[lo[1]:hi[1] + 1:step, lo[0]:hi[0] + 1:step]
    return {"x_min": float(lo[0] * world.cell_m - world.half_m), "y_min": float(lo[1] * world.cell_m - world.half_m),
            "cell_m": float(world.cell_m * step), "heights": heights.astype(float).round(3).tolist()}


def _trajectories(store: DatasetStore, worlds: list[EvalWorld], shown: tuple[str, int], predicted: dict) -> dict:
    """The ``trajectories`` section: the shown query's ground truth, each label's first seed's prediction
    (world poses ``(H+1, 6)``) and the terrain crop under them."""
    world = next(w for w in worlds if w.name == shown[0])
    episode, start = (int(v) for v in world.queries.source[shown[1]])
    truth = world.queries.pose[shown[1]]
    return {"world": world.name, "world_key": world.key, "level": world.level, "kind": world.kind,
            "episode": episode, "start": start, "dt_s": DT_S, "ground_truth": truth.tolist(),
            "predicted": {label: poses for label, (_, poses) in predicted.items()},
            "seed": {label: seed for label, (seed, _) in predicted.items()},
            "terrain": _terrain_crop(store.world(world.key), truth[:, :2].numpy())}


def _summary(values: list[float]) -> dict:
    a = np.asarray(values, float)
    return {"mean": float(a.mean()), "std": float(a.std(ddof=1)) if len(a) > 1 else 0.0, "n": len(a)}


def _paired(diffs: list[float]) -> dict:
    """Mean of per-world differences with a 95% t interval."""
    d = np.asarray(diffs, float)
    half = float(scipy.stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else math.nan
    return {"mean": float(d.mean()), "ci95": [float(d.mean()) - half, float(d.mean()) + half], "n": len(d)}


def _aggregate(per_world: dict, worlds: list[EvalWorld], sweep: tuple[int, ...]) -> dict:
    levels = {lv: [w.name for w in worlds if w.level == lv] for lv in LEVELS}
    levels = {lv: names for lv, names in levels.items() if names} | {"all": [w.name for w in worlds]}
    out = {k: {} for k in ("mse", "mse_prior", "loss", "mse_per_dof_one_step", "error_vs_step", "adapt_s",
                           "adapt_steps", "adapt_steps_run", "paired_vs_va", "examples_sweep")}
    for label, seeds in per_world.items():
        def units(names, get):
            return [get(seeds[s][n]) for s in seeds for n in names]
        for key, get in (("mse", lambda r: r["mse"]), ("mse_prior", lambda r: r["prior"]["mse"]),
                         ("loss", lambda r: r["loss"])):
            out[key][label] = {lv: _summary(units(names, get)) for lv, names in levels.items()}
        out["mse_per_dof_one_step"][label] = {
            lv: np.mean(units(names, lambda r: r["one_step_rmse"]), 0).tolist() for lv, names in levels.items()}
        out["error_vs_step"][label] = {lv: {
            q: {"mean": np.mean(units(names, lambda r: r[q]), 0).tolist(),
                "std": np.std(units(names, lambda r: r[q]), 0).tolist()} for q in ("pos_err_m", "ang_err_rad")}
            for lv, names in levels.items()}
        out["adapt_s"][label] = _summary(units(levels["all"], lambda r: r["adapt_s"]))
        out["adapt_steps"][label] = _summary(units(levels["all"], lambda r: r["adapt_steps"]))
        out["adapt_steps_run"][label] = _summary(units(levels["all"], lambda r: r["adapt_steps_run"]))
        if sweep and all("sweep" in row for rows in seeds.values() for row in rows.values()):
            out["examples_sweep"][label] = {
                lv: {str(m): float(np.mean(units(names, lambda r: r["sweep"][str(m)]))) for m in sweep}
                for lv, names in levels.items()}
    if "va" in per_world:
        def world_mean(label, name, seeds):
            return float(np.mean([per_world[label][s][name]["mse"] for s in seeds]))
        for label in per_world:
            if label == "va":
                continue
            common = [s for s in per_world["va"] if s in per_world[label]]
            ours, theirs = (common, common) if common and label != REFERENCE else (per_world[label], per_world["va"])
            out["paired_vs_va"][label] = {
                lv: _paired([world_mean(label, n, ours) - world_mean("va", n, theirs) for n in names])
                for lv, names in levels.items()}
    variants = [label for label in per_world if label.startswith("va")]
    seeds = [s for s in per_world[variants[0]] if all(s in per_world[v] for v in variants)] if variants else []
    out["ablation_seeds"] = seeds
    out["ablation"] = {label: {lv: _summary([per_world[label][s][n]["mse"] for s in seeds for n in names])
                               for lv, names in levels.items()} for label in variants} if seeds else {}
    return out


@dataclasses.dataclass
class EvalInputs:
    """What every run is evaluated on: the test worlds, the validation worlds that choose the tuned settings
    (empty when nothing is tuned), the skipped test worlds (name -> reason) and the trajectory figure's query."""

    worlds: list[EvalWorld]
    tuning_worlds: list[EvalWorld]
    skipped: dict[str, str]
    shown: tuple[str, int]

    def fingerprint(self) -> str:
        """A digest of every world's key, episode lengths, buffer episode and query poses and embeddings."""
        h = hashlib.sha256()
        for w in self.worlds + [None] + self.tuning_worlds:
            if w is not None:
                h.update(json.dumps([w.key, [len(e.control) for e in w.episodes], w.buffer_episode]).encode())
                h.update(w.queries.pose.numpy().tobytes())
                h.update(w.queries.embedding.numpy().tobytes())
        return h.hexdigest()


def load_inputs(store: DatasetStore, cfg: EvaluateConfig, key: str | None, tuning: bool) -> EvalInputs:
    """The :class:`EvalInputs` of ``cfg`` (``tuning``: load the validation worlds too)."""
    splits = store.splits()
    if cfg.split not in splits or not splits[cfg.split]:
        raise InputError(f"split {cfg.split!r} has no worlds; run `vertiadaptor dataset split`", store.path)
    worlds, skipped = load_eval_worlds(store, splits[cfg.split], key, cfg.protocol)
    if not worlds:
        raise InputError(f"no world of split {cfg.split!r} fits the protocol: {skipped}", store.path)
    tuning_worlds = []
    if tuning:
        tuning_worlds, _ = load_eval_worlds(store, splits.get(cfg.tuning_split, []), key, cfg.protocol)
        if not tuning_worlds:
            raise InputError(f"no world of split {cfg.tuning_split!r} fits the protocol to tune the baselines on "
                             "(or pass --no-tuned)", store.path)
    return EvalInputs(worlds, tuning_worlds, skipped, _shown_query(worlds))


@dataclasses.dataclass(frozen=True)
class RunTask:
    """One unit of evaluation: a trained run (``path``; None: the calibrated bicycle) on ``inputs``."""

    path: Path | None
    inputs: EvalInputs
    cfg: EvaluateConfig


def evaluate_run(task: RunTask) -> list[dict]:
    """Every label one run gives: its own (paper) configuration and, when it :func:`gets_tuned`, the tuned
    one; each entry holds ``label``, ``method``, ``seed``, ``rows`` (per-world rows of :func:`_evaluate_model`),
    ``poses`` (the shown query's rollout), ``tuning`` (the tuned label's choice and table, else None) and
    ``run_wall_s`` (seconds for the whole run)."""
    started = time.perf_counter()
    inputs, cfg = task.inputs, task.cfg
    if task.path is None:
        method, label, seed, model, tuned_too = REFERENCE, REFERENCE, "0", KinematicBicycle(), False
    else:
        run = load_run(task.path)
        method, label, model = run.method, label_of(run), run.model
        seed = seed_of(run)
        tuned_too = bool(inputs.tuning_worlds) and gets_tuned(run)
    rows, poses = _evaluate_model(model, inputs.worlds, cfg, inputs.shown, sweep=not tuned_too)
    entries = [{"label": label, "method": method, "seed": seed, "rows": rows, "poses": poses, "tuning": None}]
    if tuned_too:
        overrides, table = tune_adaptation(model, inputs.tuning_worlds, cfg.protocol, TUNED_GRIDS[method])
        tuned = model.with_adaptation(tuned_config(model.config, overrides))
        rows, poses = _evaluate_model(tuned, inputs.worlds, cfg, inputs.shown, priors=rows)
        entries.append({"label": f"{label}-tuned", "method": method, "seed": seed, "rows": rows, "poses": poses,
                        "tuning": {"overrides": overrides, "table": table}})
    for entry in entries:
        entry["run_wall_s"] = time.perf_counter() - started
    return entries


def _code_digest() -> str:
    """A digest of this package's source: a saved result is reused only if the same code computed it."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).resolve().parents[1].rglob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()


def _saved_path(folder: Path, task: RunTask, inputs_digest: str, code: str) -> Path:
    """``folder/NAME-DIGEST.json``: the digest of the run's weights and config, the evaluation config, the
    worlds and the code, so that a saved result is reused only for exactly this evaluation."""
    h = hashlib.sha256((code + inputs_digest).encode())
    h.update(json.dumps(dataclasses.asdict(task.cfg), sort_keys=True, default=str).encode())
    if task.path is not None:
        for name in (MODEL_META, MODEL_WEIGHTS):
            h.update((task.path / name).read_bytes())
    return folder / f"{REFERENCE if task.path is None else task.path.name}-{h.hexdigest()[:16]}.json"


def _read_saved(path: Path) -> list[dict] | None:
    try:
        return json.loads(path.read_text())["entries"]
    except (OSError, ValueError, KeyError, TypeError):
        return None  # absent or unreadable: evaluated again


def evaluate_runs(runs: list[Path], data: str | Path, cfg: EvaluateConfig | None = None, workers: int = 1,
                  saved: Path | None = None, progress: Callable[[str], None] | None = None) -> dict:
    """The results (module docstring) of ``runs`` on the ``cfg.split`` worlds of ``data``.

    ``workers`` processes (one torch thread each) evaluate the runs at once; ``saved`` is a folder where each
    run's result is written as it finishes and read back instead of recomputed when the run, the data, the
    config and the code are unchanged (an interrupted evaluation resumes); ``progress`` gets a line a run.
    """
    cfg = cfg or EvaluateConfig()
    started = time.perf_counter()
    if not runs:
        raise InputError("no runs given (--runs RUN [RUN ...])")
    trained = [(Path(r), load_run(r)) for r in runs]
    labels: dict[tuple[str, str], Path] = {}
    for path, run in trained:
        label, seed = label_of(run), seed_of(run)
        if (label, seed) in labels:
            raise InputError(f"two runs of {label!r} with seed {seed} ({labels[label, seed]} and {path}); "
                             "give each seed once", path)
        labels[label, seed] = path
    store = DatasetStore(data)
    key = store.resolve_embedding_key(cfg.embeddings)
    inputs = load_inputs(store, cfg, key, cfg.tuned and any(gets_tuned(run) for _, run in trained))
    tasks = [RunTask(path, inputs, cfg) for path, _ in trained]
    tasks += [RunTask(None, inputs, cfg)] if cfg.reference else []
    done: dict[int, list[dict]] = {}
    files = {}
    if saved is not None:
        inputs_digest, code = inputs.fingerprint(), _code_digest()
        files = {i: _saved_path(saved, task, inputs_digest, code) for i, task in enumerate(tasks)}
        done = {i: entries for i, f in files.items() if (entries := _read_saved(f)) is not None}
    reused = len(done)
    pending = [i for i in range(len(tasks)) if i not in done]
    executor = LocalExecutor(workers, initializer=single_torch_thread)
    for i, entries in executor.imap_unordered(_indexed_evaluate_run, [(i, tasks[i]) for i in pending]):
        done[i] = entries
        if i in files:
            write_json(files[i], {"run": str(tasks[i].path), "entries": entries})
        if progress is not None:
            progress(f"evaluate [{len(done)}/{len(tasks)}] {', '.join(e['label'] for e in entries)} "
                     f"(seed {entries[0]['seed']}): {entries[0]['run_wall_s']:.0f} s")
    methods: dict[str, dict] = {}
    tuning: dict[str, dict] = {}
    per_world: dict[str, dict] = {}
    predicted: dict[str, tuple[str, list]] = {}  # label -> (seed, rollout of the shown query)
    for i, task in enumerate(tasks):
        for e in done[i]:
            entry = methods.setdefault(e["label"], {"method": e["method"], "runs": [], "seeds": []})
            if task.path is not None:
                entry["runs"].append(str(task.path))
            entry["seeds"].append(e["seed"])
            per_world.setdefault(e["label"], {})[e["seed"]] = e["rows"]
            predicted.setdefault(e["label"], (e["seed"], e["poses"]))
            if e["tuning"] is not None:
                tuning.setdefault(e["label"], {})[e["seed"]] = e["tuning"]
    worlds = inputs.worlds
    return {
        "schema": SCHEMA, "protocol": dataclasses.asdict(cfg.protocol), "versions": _versions(), "data": str(data),
        "split": cfg.split, "embeddings": key,
        "worlds": [{"name": w.name, "level": w.level, "kind": w.kind, "buffer_episode": w.buffer_episode,
                    "episodes": len(w.episodes), "queries": len(w.queries)} for w in worlds],
        "skipped_worlds": inputs.skipped, "methods": methods, "tuning": tuning,
        "seeds": {label: m["seeds"] for label, m in methods.items()},
        **_aggregate(per_world, worlds, cfg.examples_sweep), "per_world": per_world,
        "trajectories": _trajectories(store, worlds, inputs.shown, predicted),
        "execution": {"workers": workers, "torch_threads": 1 if workers > 1 else torch.get_num_threads(),
                      "runs_reused": reused, "runs_evaluated": len(pending),
                      "run_wall_s": {str(task.path or REFERENCE): done[i][0]["run_wall_s"]
                                     for i, task in enumerate(tasks)}},
        "wall_s": time.perf_counter() - started,
    }


def _indexed_evaluate_run(job: tuple[int, RunTask]) -> tuple[int, list[dict]]:
    return job[0], evaluate_run(job[1])
