"""``vertiadaptor ceiling``: where VA's adaptation loses accuracy on unseen worlds, up to the best one coefficient
vector per world (a single-command group; the study is ``ceiling.py``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from ..commandline import Command, LongOptions
from ..errors import ConfigError
from ..files import recorded_path, write_json
from ..models.va.ceiling import DEFAULT_STARTS
from ..progress import Progress
from .ceiling import CEILING_FILE, SAVED_ROWS, ceiling_study
from .commands import claim_saved, runs_embeddings
from .protocol import EvalProtocol


@dataclasses.dataclass(kw_only=True)
class CeilingCommand(LongOptions):
    """Score VA-type runs on the unseen worlds of a dataset with coefficients from the prior, the protocol's
    buffer, the last N transitions before each query, RLS along the drive, a one-step fit on the queries, the
    L-BFGS ceiling on the scored MSE itself and the path ceiling (the best coefficient path at RLS's rate of
    change); write OUT/ceiling.json (docs/evaluation.md). Each run and world's rows are saved in
    OUT/ceiling_rows as they finish: a rerun resumes."""

    runs: list[Path]
    """VA-type run directories (va, va-vel; seeds of one label)"""
    data: Path
    """dataset store"""
    out: Path
    """directory for ceiling.json (an evaluation folder: the report shows it beside results.json)"""
    split: str = "test"
    """dataset split whose worlds are scored (``all``: every world of a store without a split)"""
    embeddings: str = "auto"
    """embedding cache key (auto: the runs')"""
    protocol: Annotated[EvalProtocol, tyro.conf.arg(name="")] = dataclasses.field(default_factory=EvalProtocol)
    recent: tuple[int, ...] = (20, 50, 281)
    """N of the recent-N sources (the N transitions before each query window)"""
    ceiling_iters: int = 100
    """L-BFGS iterations of the ceiling at most (per start)"""
    ceiling_starts: int = DEFAULT_STARTS
    """L-BFGS runs of the ceiling, the best kept: from the best of prior, buffer and queries-one-step, a perturbation
    of it, then the others"""
    path_ceiling: bool = False
    """also the path ceiling: one coefficient vector per query window, changing along the drive at most as fast as
    RLS's, by L-BFGS (at most ``ceiling_iters`` iterations) from RLS's path and from the ceiling (about doubles
    the study's time)"""
    workers: int = 1
    """(run, world) tasks computed at once, each in its own process with one torch thread (1: in this process)"""


def run_ceiling(cmd: CeilingCommand) -> dict:
    if cmd.ceiling_starts < 1:
        raise ConfigError(f"ceiling_starts must be at least 1 (L-BFGS runs of the ceiling), got {cmd.ceiling_starts}")
    embeddings = runs_embeddings(cmd.runs, cmd.embeddings)
    saved = cmd.out / SAVED_ROWS
    claim_saved(saved, {"data": str(cmd.data), "split": cmd.split, "embeddings": embeddings,
                        "protocol": dataclasses.asdict(cmd.protocol), "recent": cmd.recent,
                        "ceiling_iters": cmd.ceiling_iters, "ceiling_starts": cmd.ceiling_starts,
                        "path_ceiling": cmd.path_ceiling}, cmd.resume)
    study = ceiling_study(cmd.runs, cmd.data, cmd.protocol, cmd.split, embeddings, cmd.recent, cmd.ceiling_iters,
                          cmd.workers, saved, Progress("ceiling", "world", cmd.progress), cmd.ceiling_starts,
                          cmd.path_ceiling)
    write_json(cmd.out / CEILING_FILE, {**study, "runs": [recorded_path(r, cmd.out) for r in study["runs"]],
                                        "data": recorded_path(study["data"], cmd.out)})
    return {"ceiling": str(cmd.out / CEILING_FILE), "units": study["units"]["all"],
            "mse": {s: round(v, 6) for s, v in study["mse"]["all"].items()},
            "buffer_gap_closed": study["buffer_gap_closed"]["all"],
            **({"rls_gap_closed": study["rls_gap_closed"]["all"]} if cmd.path_ceiling else {}),
            "wall_s": study["wall_s"]}


COMMANDS = {"ceiling": Command(CeilingCommand, run_ceiling,
                               "VA's MSE per coefficient source on unseen worlds, up to the L-BFGS ceiling")}
