"""CLI: ``vertiadaptor export mcap`` (a drive, an evaluation's rollouts or navigation trials -> MCAP for Foxglove)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from ..commandline import Command, OutputOptions
from ..errors import ConfigError
from ..files import check_output_path
from .mcap_export import export_mcap


@dataclasses.dataclass(kw_only=True)
class McapCommand(OutputOptions):
    """Write one MCAP file for Foxglove Studio from one source: a dataset episode (--data, --episode), the
    rollouts of an evaluation (--evaluation) or the trials of one world of a navigation run (--navigation); poses,
    transforms, paths, terrain, commands and speeds at the drive's times (docs/report.md)."""

    out: Path
    """the .mcap file to write"""
    data: Path | None = None
    """a dataset store: export its episode --episode"""
    episode: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(required with --data)")] = None
    """the episode id (`vertiadaptor dataset info DATA --episodes` lists them)"""
    evaluation: Path | None = None
    """a folder holding results.json (vertiadaptor evaluate --out): export its trajectories section"""
    navigation: Path | None = None
    """navigation.json or the folder holding it (vertiadaptor navigate --out): export one world's trials"""
    world: Annotated[str | None, tyro.conf.arg(
        help_behavior_hint="(default: the only world of --navigation)")] = None
    """the world whose trials --navigation exports"""
    trial: Annotated[int | None, tyro.conf.arg(help_behavior_hint="(default: every trial)")] = None
    """only this trial number of --navigation"""
    worlds: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: no terrain)")] = None
    """the world folder --navigation drove (vertiadaptor navigate --worlds), for the terrain"""

    def __post_init__(self):
        given = [flag for flag, value in (("--data", self.data), ("--evaluation", self.evaluation),
                                          ("--navigation", self.navigation)) if value is not None]
        if len(given) != 1:
            raise ConfigError("give exactly one of --data, --evaluation, --navigation "
                              f"(got {', '.join(given) or 'none'})")
        if (self.data is None) != (self.episode is None):
            raise ConfigError("--episode goes with --data, and --data needs it")
        stray = [flag for flag, value in (("--world", self.world), ("--trial", self.trial), ("--worlds", self.worlds))
                 if value is not None]
        if stray and self.navigation is None:
            raise ConfigError(f"{', '.join(stray)} go with --navigation")
        check_output_path(self.out, (".mcap",), "--out")


def run_mcap(cmd: McapCommand) -> dict:
    return export_mcap(cmd.out, data=cmd.data, episode=cmd.episode, evaluation=cmd.evaluation,
                       navigation=cmd.navigation, world=cmd.world, trial=cmd.trial, worlds=cmd.worlds)


COMMANDS = {"mcap": Command(McapCommand, run_mcap,
                            "a drive, an evaluation's rollouts or navigation trials as MCAP for Foxglove Studio")}
