"""CLI: ``vertiadaptor dataset info|split|verify|show|import-rosbag``."""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from .. import validate
from ..commandline import Command, OutputOptions, comma_separated
from ..control import DT_S
from ..errors import ConfigError, InputError
from ..files import FIGURE_SUFFIXES, check_output_path
from ..sim.robots import parse_robot, robot_record
from ..worlds.world import World, resolve_world
from .patches import plot_episode
from .rosbag import CLIPPED_WARN_SHARE, RESUME_ATTRS, RosbagImportConfig, bag_name, bag_paths, episodes_of, read_bag
from .splits import TRAIN, class_coverage, draw_splits, resolve_worlds
from .store import NO_POLICY, DatasetStore, episode_policy


@dataclass
class InfoCommand(OutputOptions):
    """Worlds, episodes, samples, hours, outcome counts, levels and classes of a dataset."""

    dataset: Annotated[Path, tyro.conf.Positional]
    """dataset store directory"""
    episodes: bool = False
    """also list every episode (episode_list: id, world, steps, outcome, source)"""


def run_info(cmd: InfoCommand) -> dict:
    store = DatasetStore(cmd.dataset)
    info = store.info()
    if cmd.episodes:
        names = {key: store.world_meta(key)["name"] for key in store.world_hashes()}
        info["episode_list"] = [{"id": eid, "world": names[a["world"]], "steps": a["arrays"]["control"][0],
                                 "outcome": a["outcome"], "source": a.get("source", "collect"),
                                 "policy": episode_policy(a) or NO_POLICY}
                                for eid, a in store.episode_attrs().items()]
    return info


@dataclass
class VerifyCommand(OutputOptions):
    """Read every world, episode and cached embedding of a dataset in full (chunk checksums, missing
    chunks, incomplete folders; an episode's world and an embedding's episode present and sound) and list
    what is damaged, exiting 2 if anything is; --repair drops it so that `collect` (worlds, episodes) and
    `embed encode` (embeddings) write it again."""

    dataset: Annotated[Path, tyro.conf.Positional]
    """dataset store directory"""
    repair: bool = False
    """drop the damaged worlds, episodes and embeddings (needs the store's writer lock)"""


def run_verify(cmd: VerifyCommand) -> dict:
    store = DatasetStore(cmd.dataset)
    damaged = store.verify()
    if cmd.repair:
        store.repair(damaged)
    count = sum(len(v) for v in damaged.values())
    return {"path": str(store.path), "ok": count == 0, "damaged": count, "repaired": cmd.repair and count > 0,
            **{f"damaged_{kind}": items for kind, items in damaged.items()}}


def verify_failure(result: dict) -> str | None:
    """What a verify result reports damaged (the command then exits 2, also after --repair), None if nothing."""
    if result["ok"]:
        return None
    counts = {kind: len(result[f"damaged_{kind}"]) for kind in ("worlds", "episodes", "embeddings")}
    damaged = ", ".join(f"{n} {kind if n > 1 else kind[:-1]}" for kind, n in counts.items() if n)
    then = ("--repair dropped them: `vertiadaptor collect` and `vertiadaptor embed encode` write them again"
            if result["repaired"] else "`vertiadaptor dataset verify --repair` drops them")
    return f"{result['path']}: damaged: {damaged}; {then}"


@dataclass(kw_only=True)
class SplitConfig:
    """Which worlds go to test and val: named ones, else a seeded random fraction; the rest train."""

    test_worlds: Annotated[tuple[str, ...], comma_separated(str),
                           tyro.conf.arg(help_behavior_hint="(default: a random --test-fraction)")] = ()
    """comma-separated test worlds (names or content hashes)"""
    val_worlds: Annotated[tuple[str, ...], comma_separated(str),
                          tyro.conf.arg(help_behavior_hint="(default: a random --val-fraction)")] = ()
    """comma-separated validation worlds (names or content hashes)"""
    test_fraction: float = 0.2
    """share of the worlds held out for test when --test-worlds is not given"""
    val_fraction: float = 0.1
    """share of the worlds held out for validation when --val-worlds is not given"""
    seed: int = 0
    """seed of the random world order the fractions are taken from"""
    allow_missing_classes: bool = False
    """accept test worlds with surface classes that no training world has (refused by default)"""

    def __post_init__(self):
        for flag, value in (("--test-fraction", self.test_fraction), ("--val-fraction", self.val_fraction)):
            if not 0 <= value <= 1:
                raise ConfigError(f"{flag} must be in [0, 1], got {value}")
        validate.seed(self.seed, "--seed")


@dataclass
class SplitCommand(OutputOptions):
    """World-level train/val/test split, stored in the dataset."""

    dataset: Annotated[Path, tyro.conf.Positional]
    """dataset store directory"""
    split: Annotated[SplitConfig, tyro.conf.arg(name="")] = field(default_factory=SplitConfig)


def run_split(cmd: SplitCommand) -> dict:
    cfg = cmd.split
    store = DatasetStore(cmd.dataset)
    keys = store.world_hashes()
    if not keys:
        raise InputError("dataset has no worlds", store.path)
    splits = draw_splits(keys, resolve_worlds(store, cfg.test_worlds), resolve_worlds(store, cfg.val_worlds),
                         cfg.test_fraction, cfg.val_fraction, cfg.seed)
    if not splits[TRAIN]:
        raise InputError("split leaves no training worlds", store.path)
    names = {k: store.world_meta(k)["name"] for k in keys}
    coverage = class_coverage(store, splits)
    if coverage["test_classes_not_in_train"] and not cfg.allow_missing_classes:
        missing = coverage["test_classes_not_in_train"]
        raise InputError(f"the test worlds hold surface classes no training world has: "
                         f"{', '.join(f'{c} ({w})' for c, w in missing.items())}; move such a world to training, "
                         "or pass --allow-missing-classes", store.path)
    store.set_splits(splits)
    return {**{s: len(v) for s, v in splits.items()}, "worlds": {s: [names[k] for k in v] for s, v in splits.items()},
            **coverage}


@dataclass
class ShowCommand(OutputOptions):
    """Draw a logged episode: its path on the world's map (zoomed to the path), its commands, speeds, roll and
    pitch over time, and the elevation and RGB patches at a few poses."""

    dataset: Annotated[Path, tyro.conf.Positional]
    """dataset store directory"""
    out: Path
    """PNG to write"""
    episode: Annotated[str, tyro.conf.arg(help_behavior_hint="(default: the first episode of the store)")] = ""
    """episode id (`dataset info --episodes` lists them)"""
    patches: int = 3
    """number of poses whose patches are shown"""

    def __post_init__(self):
        check_output_path(self.out, FIGURE_SUFFIXES, "--out")


def run_show(cmd: ShowCommand) -> dict:
    store = DatasetStore(cmd.dataset)
    ids = store.episode_ids()
    if not ids:
        raise InputError("dataset has no episodes", store.path)
    episode = store.episode(cmd.episode or ids[0])
    world = store.world(episode.world)
    path = plot_episode(world, episode, cmd.out, num_show=cmd.patches,
                        title=f"{episode.id} on {world.name} ({world.level}, {episode.outcome})")
    return {"figure": str(path), "episode": episode.id, "world": world.name, "steps": episode.num_transitions,
            "outcome": episode.outcome}


@dataclass
class ImportRosbagCommand(OutputOptions):
    """Import a real robot's drive from ROS 1 / ROS 2 bags (one episode a bag, split at gaps) into a dataset
    store, resampled to its 10 Hz step; re-running skips the episodes already stored (docs/data.md)."""

    bags: Annotated[list[Path], tyro.conf.Positional, tyro.conf.arg(help_behavior_hint="(one at least)")]
    """.bag / .mcap / .db3 files, ROS 2 bag folders, folders of ROS 1 bags"""
    out: Path
    """dataset store directory (created if missing)"""
    rosbag: Annotated[RosbagImportConfig, tyro.conf.arg(name="")]
    world: Path | None = None
    """the site's world file (.world.npz, suffix optional), in the frame of the poses (instead of
    --elevation-topic)"""
    robot: str = ""
    """the robot that drove (a named robot or a .json / .toml robot file), recorded in the episodes"""


def run_import_rosbag(cmd: ImportRosbagCommand) -> dict:
    cfg = cmd.rosbag
    if not cmd.bags:
        raise ConfigError("give at least one bag")
    if (cmd.world is None) == (not cfg.elevation_topic):
        raise ConfigError("give exactly one of --world and --elevation-topic")
    check_output_path(cmd.out)
    paths = bag_paths(cmd.bags)
    names = [bag_name(p) for p in paths]
    for p, name in zip(paths, names):
        if names.count(name) > 1:
            raise InputError(f"two bags are named {name}: their episode ids would collide; rename one", p)
    robot = None
    if cmd.robot:
        choice = parse_robot(cmd.robot)
        if choice.fixed is None:
            raise ConfigError("--robot: a drive was made by one robot: give its name or file, not a random family")
        robot = robot_record(choice.fixed)
        cfg = cfg.with_robot_limit(choice.fixed.max_steer_rad)
    if cfg.wheelbase_m is not None:
        cfg.steering_limit_rad()  # refused before any bag is read when neither flag gives the limit
    world = World.load(resolve_world(cmd.world)) if cmd.world is not None else None
    imported, dropped, transforms = [], [], []
    for path in paths:  # every bag read and checked before anything is written
        drive = read_bag(path, cfg)
        bag_world, episodes, short = episodes_of(drive, cfg, DT_S, world, robot)
        imported.append((bag_world, episodes))
        dropped += short
        if drive.transform is not None:
            transforms.append({"bag": str(path), **drive.transform})
    store = DatasetStore(cmd.out, create=True)
    new, skipped = store.write_missing(imported, RESUME_ATTRS, "another bag")
    steps = sum(e.num_transitions for _, episodes in imported for e in episodes if e.id in new)
    clipped = {e.id: e.attrs["steer_clipped"] for _, episodes in imported for e in episodes
               if e.attrs["steer_clipped"] > CLIPPED_WARN_SHARE}
    if clipped:
        worst = max(clipped, key=clipped.get)
        print(f"warning: {len(clipped)} episode(s) hold more than {CLIPPED_WARN_SHARE:.0%} of their steering "
              f"commands at the +-1 limit (up to {clipped[worst]:.0%}, {worst}): the steering scale "
              "(--steer-scale, --max-steer-deg) may not match the robot", file=sys.stderr)
    return {"path": str(store.path), "bags": len(paths), "new_episodes": len(new), "skipped_episodes": len(skipped),
            "new_steps": steps, "dropped_pieces": len(dropped), "episodes": new, "skipped": skipped,
            "dropped": dropped, "steer_clipped": clipped, "worlds": sorted({w.name for w, _ in imported}),
            "odom_transforms": transforms}


COMMANDS = {
    "info": Command(InfoCommand, run_info, "summarise a dataset store"),
    "split": Command(SplitCommand, run_split, "world-level train/val/test split"),
    "verify": Command(VerifyCommand, run_verify, "check every chunk of a dataset; --repair drops the damaged",
                      failure=verify_failure),
    "show": Command(ShowCommand, run_show, "draw an episode: its path, time series and terrain patches"),
    "import-rosbag": Command(ImportRosbagCommand, run_import_rosbag,
                             "a real robot's drive from ROS 1 / ROS 2 bags into a dataset store"),
}
