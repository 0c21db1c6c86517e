"""Evaluate trained runs (and the no-learning reference) on unseen worlds; aggregate into ``results.json``.

Every run is adapted on each test world's buffer and rolled out on its queries
(``protocol.py``, ``metrics.py``), beside its own unadapted prior; every
baseline also in its tuned adaptation configuration (label ``<label>-tuned``,
settings chosen on the validation worlds, ``tuning.py``). Runs are
grouped by *label* (the method plus its ablation flags, e.g. ``va``,
``va-nosem``, ``va-fixed``); runs of one label are seeds. Per label and
level: mean, spread (std) and count over seeds x worlds; paired differences
against ``va`` per world (seed-averaged) with a 95% t interval. The results
file records the protocol, the versions, the seeds and every per-world
number, and is the only input of the report.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import math
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import scipy.stats
import torch
import tyro

from ..dataset.store import DatasetStore
from ..errors import ConfigError, InputError
from ..models import Run, load_run
from ..models.bicycle import KinematicBicycle
from .metrics import accuracy
from .protocol import EvalProtocol, EvalWorld, load_eval_worlds
from .tuning import TUNED_GRIDS, tune_adaptation, tuned_config

SCHEMA = "vertiadaptor.results/1"
LEVELS = ("low", "medium", "high")
REFERENCE = "bicycle"
"""label of the calibrated kinematic bicycle (no learning; gains fitted on each buffer)"""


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


def _versions() -> dict:
    out = {}
    for name in ("vertiadaptor", "torch", "numpy", "mujoco"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def _evaluate_model(model, worlds: list[EvalWorld], cfg: EvaluateConfig) -> dict:
    """Per world: adapted and prior accuracy, adaptation wall time (after one warm-up adaptation) and steps,
    and the sweep's MSE per buffer size."""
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
               "prior": accuracy(model.prior(), w.queries, p.horizon, model.delta_scale)}
        row["sweep"] = {str(m): accuracy(model.adapt(w.buffer(m or None)), w.queries, p.horizon,
                                         model.delta_scale)["mse"] for m in cfg.examples_sweep}
        out[w.name] = row
    return out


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
        out["examples_sweep"][label] = {lv: {str(m): float(np.mean(units(names, lambda r: r["sweep"][str(m)])))
                                             for m in sweep} for lv, names in levels.items()}
    if "va" in per_world:
        def world_mean(label, name):
            return float(np.mean([per_world[label][s][name]["mse"] for s in per_world[label]]))
        for label in per_world:
            if label != "va":
                out["paired_vs_va"][label] = {lv: _paired([world_mean(label, n) - world_mean("va", n) for n in names])
                                              for lv, names in levels.items()}
    out["ablation"] = {label: out["mse"][label] for label in per_world if label.startswith("va")}
    return out


def evaluate_runs(runs: list[Path], data: str | Path, cfg: EvaluateConfig | None = None) -> dict:
    """The results (module docstring) of ``runs`` on the ``cfg.split`` worlds of ``data``."""
    cfg = cfg or EvaluateConfig()
    if not runs:
        raise InputError("no runs given (--runs RUN [RUN ...])")
    trained = [(Path(r), load_run(r)) for r in runs]
    store = DatasetStore(data)
    key = store.resolve_embedding_key(cfg.embeddings)
    splits = store.splits()
    if cfg.split not in splits or not splits[cfg.split]:
        raise InputError(f"split {cfg.split!r} has no worlds; run `vertiadaptor dataset split`", store.path)
    worlds, skipped = load_eval_worlds(store, splits[cfg.split], key, cfg.protocol)
    if not worlds:
        raise InputError(f"no world of split {cfg.split!r} fits the protocol: {skipped}", store.path)
    tuning_worlds = []
    if cfg.tuned and any(run.method in TUNED_GRIDS for _, run in trained):
        tuning_worlds, _ = load_eval_worlds(store, splits.get(cfg.tuning_split, []), key, cfg.protocol)
        if not tuning_worlds:
            raise InputError(f"no world of split {cfg.tuning_split!r} fits the protocol to tune the baselines on "
                             "(or pass --no-tuned)", store.path)
    tuning: dict[str, dict] = {}
    methods: dict[str, dict] = {}
    per_world: dict[str, dict] = {}
    for path, run in trained:
        label = label_of(run)
        seed = str(run.training.seed if run.training is not None else 0)
        entry = methods.setdefault(label, {"method": run.method, "runs": [], "seeds": []})
        if seed in entry["seeds"]:
            raise InputError(f"two runs of {label!r} with seed {seed} ({entry['runs'][entry['seeds'].index(seed)]} "
                             f"and {path}); give each seed once", path)
        entry["runs"].append(str(path))
        entry["seeds"].append(seed)
        per_world.setdefault(label, {})[seed] = _evaluate_model(run.model, worlds, cfg)
        if tuning_worlds and run.method in TUNED_GRIDS:
            overrides, table = tune_adaptation(run.model, tuning_worlds, cfg.protocol, TUNED_GRIDS[run.method])
            tuned_label = f"{label}-tuned"
            methods.setdefault(tuned_label, {"method": run.method, "runs": [], "seeds": []})
            methods[tuned_label]["runs"].append(str(path))
            methods[tuned_label]["seeds"].append(seed)
            tuning.setdefault(tuned_label, {})[seed] = {"overrides": overrides, "table": table}
            tuned = run.model.with_adaptation(tuned_config(run.model.config, overrides))
            per_world.setdefault(tuned_label, {})[seed] = _evaluate_model(tuned, worlds, cfg)
    if cfg.reference:
        methods[REFERENCE] = {"method": REFERENCE, "runs": [], "seeds": ["0"]}
        per_world[REFERENCE] = {"0": _evaluate_model(KinematicBicycle(), worlds, cfg)}
    return {
        "schema": SCHEMA, "protocol": dataclasses.asdict(cfg.protocol), "versions": _versions(), "data": str(data), "split": cfg.split, "embeddings": key,
        "worlds": [{"name": w.name, "level": w.level, "kind": w.kind, "buffer_episode": w.buffer_episode,
                    "episodes": len(w.episodes), "queries": len(w.queries)} for w in worlds],
        "skipped_worlds": skipped, "methods": methods, "tuning": tuning,
        "seeds": {label: m["seeds"] for label, m in methods.items()},
        **_aggregate(per_world, worlds, cfg.examples_sweep), "per_world": per_world,
    }
