"""CLI: ``vertiadaptor routes certify`` (certified, graded routes of a worlds folder for one robot; docs/navigation.md,
"Certified routes")."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from ..commandline import Command, OutputOptions
from ..files import check_output_path, write_json
from ..progress import Progress
from ..sim.robots import NOMINAL, RobotChoice
from ..worlds.world import load_worlds
from .certify import CertifyConfig
from .route_set import GradeConfig, build_route_set


@dataclasses.dataclass(kw_only=True)
class CertifyCommand(OutputOptions):
    """Drive seeded exploration candidates from rest on every world with the robot, keep those that reach a goal
    --length-m away without a failure (replayed to check), grade each by its terrain with thresholds from the
    calibration (training) worlds, and write the route set (one JSON file) that `navigate --route-set` drives."""

    worlds: Path
    """directory of *.world.npz worlds whose routes are certified"""
    out: Path
    """the route-set file to write (.json)"""
    robot: RobotChoice = NOMINAL
    """the robot that drives: a name (nominal, target), a .json / .toml robot file, or random[:RANGES] (one draw
    per world, as navigate draws it)"""
    routes_per_world: int = 5
    """certified routes kept per world (candidates are tried in order until this many pass)"""
    calibrate_on: Path | None = None
    """directory of training worlds: the grade thresholds are the terciles of the scores of the routes certified
    there (give this or --thresholds)"""
    thresholds: Path | None = None
    """a route-set file whose grade thresholds (and calibration) are reused (give this or --calibrate-on)"""
    progress: Annotated[bool, tyro.conf.FlagCreatePairsOff,
                        tyro.conf.arg(help_behavior_hint="(default: a progress bar)")] = True
    """no progress bar on stderr; without it one is drawn, also under --json"""
    certify: Annotated[CertifyConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=CertifyConfig)
    grade: GradeConfig = dataclasses.field(default_factory=GradeConfig)


def run_certify(cmd: CertifyCommand) -> dict:
    out = check_output_path(cmd.out, (".json",), "--out")
    worlds = load_worlds(cmd.worlds)
    calibrate_on = None if cmd.calibrate_on is None else load_worlds(cmd.calibrate_on)
    route_set = build_route_set(worlds, cmd.robot, cmd.routes_per_world, cmd.certify, cmd.grade, calibrate_on,
                                cmd.thresholds, Progress("routes certify", "world", cmd.progress))
    write_json(out, route_set)
    return {"route_set": str(out), "hash": route_set["hash"], "thresholds": route_set["grading"]["thresholds"],
            "worlds": {w["name"]: {"candidates": w["candidates"], "certified": w["certified"],
                                   "certified_share": w["certified"] / w["candidates"], "rejected": w["rejected"],
                                   "levels": [r["grade"]["level"] for r in w["routes"]]}
                       for w in route_set["worlds"]}}


COMMANDS = {"certify": Command(CertifyCommand, run_certify,
                               "certified, graded routes of a worlds folder for one robot: a route-set file")}
