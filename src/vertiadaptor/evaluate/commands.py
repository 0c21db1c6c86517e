"""CLI: ``vertiadaptor evaluate`` (trained runs on unseen worlds -> ``results.json``)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Annotated

import tyro

from ..checkpoints import MODEL_META
from ..commandline import Command, LongOptions, to_jsonable
from ..errors import InputError
from ..files import read_json, write_json
from ..models.checkpoint import read_model_json
from ..progress import Progress
from ..resume import check_same
from .config import EvaluateConfig
from .results import evaluate_runs, recorded_results

SAVED_RUNS = "per_run"
"""folder (in DIR) of the per-run results a rerun reuses (and of ``config.json``, the evaluation they belong to)"""


@dataclasses.dataclass(kw_only=True)
class EvaluateCommand(LongOptions):
    """Adapt every run (and the calibrated kinematic bicycle) on each unseen world's buffer, roll out the
    queries of its other episodes, and write DIR/results.json (protocol in docs/evaluation.md)."""

    runs: list[Path]
    """run directories of `vertiadaptor train` (runs of one method and flags with different seeds are seeds;
    pretrained: the prior shipped with the package)"""
    data: Path
    """dataset store"""
    out: Path
    """directory for results.json"""
    evaluate: Annotated[EvaluateConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=EvaluateConfig)
    workers: int = 1
    """runs evaluated at once, each in its own process with one torch thread (1: in this process)"""


def runs_embeddings(runs: list[Path], requested: str) -> str:
    """The embedding cache to evaluate ``runs`` with: the key their model.json records (``data.embeddings``,
    ``none`` for runs trained without terrain input) when ``requested`` is ``auto``, else ``requested``.
    InputError naming the model.json if the runs disagree or one was trained with another cache."""
    recorded: dict[Path, str] = {}
    for run in runs:
        data = read_model_json(run).get("data")
        if isinstance(data, dict) and "embeddings" in data:
            recorded[Path(run) / MODEL_META] = data["embeddings"] or "none"
    keys = sorted(set(recorded.values()))
    if len(keys) > 1:
        first = {key: next(p for p, k in recorded.items() if k == key) for key in keys}
        raise InputError("the runs were trained with different embedding caches ("
                         + ", ".join(f"{p}: {k}" for k, p in first.items()) + "); evaluate them separately")
    if requested == "auto":
        return keys[0] if keys else requested
    for path, key in recorded.items():
        if key != requested:
            raise InputError(f"the run was trained with embeddings {key!r}, not --embeddings {requested!r}: its "
                             "numbers would be meaningless (leave --embeddings out to use the run's)", path)
    return requested


def claim_saved(saved: Path, record: dict, resume: bool) -> None:
    """Make ``saved`` the folder of the saved results of the computation ``record`` (evaluate's per run,
    ceiling's per run and world): those of the same computation are kept (a rerun reuses those of unchanged runs
    and code), of another one refused naming the differing fields, and deleted for ``resume=False``."""
    stamp = saved / "config.json"
    if not resume:
        shutil.rmtree(saved, ignore_errors=True)
    elif stamp.exists():
        check_same(read_json(stamp), record, saved.parent)
    write_json(stamp, record)


def run_evaluate(cmd: EvaluateCommand) -> dict:
    embeddings = runs_embeddings(cmd.runs, cmd.evaluate.embeddings)
    cfg = dataclasses.replace(cmd.evaluate, embeddings=embeddings)
    claim_saved(cmd.out / SAVED_RUNS, {"data": str(cmd.data), **to_jsonable(dataclasses.asdict(cfg))}, cmd.resume)
    results = evaluate_runs(cmd.runs, cmd.data, cfg, workers=cmd.workers, saved=cmd.out / SAVED_RUNS,
                            progress=Progress("evaluate", "world", cmd.progress))
    write_json(cmd.out / "results.json", recorded_results(results, cmd.out))
    mse = {label: {lv: round(v["mean"], 6) for lv, v in levels.items()} for label, levels in results["mse"].items()}
    return {"results": str(cmd.out / "results.json"), "split": results["split"],
            "tuning_source": results["tuning_source"], "worlds": len(results["worlds"]),
            "skipped_worlds": len(results["skipped_worlds"]), "mse": mse,
            "adapt_s": {label: round(v["mean"], 4) for label, v in results["adapt_s"].items()}}


COMMANDS = {"evaluate": Command(EvaluateCommand, run_evaluate, "trained runs on unseen worlds: results.json")}
