"""CLI: ``vertiadaptor collect`` (exploration data into a dataset store)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ..commandline import Command, LongOptions
from ..dataset.store import DatasetStore, episode_policy
from ..errors import InputError
from ..files import check_output_path
from ..parallel import make_executor
from ..progress import Progress
from ..resume import check_same
from ..worlds.world import SUFFIX, World
from .collector import OTHER_PLANS, START_RULE, CollectConfig, collect, first_policy, recorded_plans

RESUME_KEYS = ("seconds", "seed", "start_margin_m", "max_start_slope_deg", "start_heading_cone_deg", "policy")
"""config fields that shape a policy's episodes already in a store: a resume of that policy must repeat them (and
the robot, by what ``--robot`` resolved to: the robot's fields, or the family's ranges)"""


@dataclass
class CollectCommand(LongOptions):
    """Drive every world with random exploration (--policy); log 10 Hz data into a Zarr store. A store holds the
    drives of several policies, each added by its own run. Re-running the same command resumes a killed
    collection (--no-resume drops the store's episodes of that policy first)."""

    worlds: Path
    """directory of *.world.npz files"""
    out: Path
    """dataset store directory (created if missing)"""
    collect: Annotated[CollectConfig, tyro.conf.arg(name="")] = field(default_factory=CollectConfig)
    workers: int = 1
    """worker processes (local), or the CPUs of a Ray started here (ray without --ray-address)"""
    executor: Literal["local", "ray"] = "local"
    """local: spawned processes on this machine; ray: a Ray cluster"""
    ray_address: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: a local Ray)")] = None
    """Ray cluster address (executor ray)"""


def check_start_rule(recorded: object, path: Path) -> None:
    """InputError unless a store's collect plan used this version's start rule (a plan that records none used
    rule 1): resuming would mix episodes of two start rules in one plan."""
    if recorded != START_RULE:
        raise InputError(f"was collected with start rule {recorded}, and this version plans starts by rule "
                         f"{START_RULE} (flat footprint, heading inward; docs/data.md), so resuming would mix the "
                         "two; collect again with --no-resume, or give another --out", path)


def record_plan(store: DatasetStore, plan: dict) -> None:
    """Record ``plan`` as its policy's collect plan: the store's ``collect`` attribute when that is the store's
    first policy (or the store records no plan yet), else its entry in :data:`~.collector.OTHER_PLANS`."""
    attrs = store.attrs
    if not attrs.get("collect") or plan["policy"] == first_policy(attrs):
        store.update_attrs(collect=plan)
    else:
        store.update_attrs(**{OTHER_PLANS: {**attrs.get(OTHER_PLANS, {}), plan["policy"]: plan}})


def run_collect(cmd: CollectCommand) -> dict:
    check_output_path(cmd.out)
    if cmd.out.is_symlink() and not (cmd.out / "zarr.json").exists():
        raise InputError(f"is a symlink to {os.readlink(cmd.out)}, not a dataset store: a new store is not created "
                         f"through a link; pass {cmd.out.resolve()} itself", cmd.out)
    if not cmd.worlds.is_dir():
        raise InputError("no such world directory", cmd.worlds)
    files = sorted(cmd.worlds.glob("*" + SUFFIX))
    if not files:
        raise InputError(f"no *{SUFFIX} files", cmd.worlds)
    worlds = [(f, World.load(f)) for f in files]
    cfg = cmd.collect
    executor = make_executor(cmd.executor, cmd.workers, cmd.ray_address)
    plan = {"start_rule": START_RULE, **{k: getattr(cfg, k) for k in RESUME_KEYS},
            "robot": cfg.robot.describe()}
    store = DatasetStore(cmd.out, create=True, attrs={"collect": plan})
    if store.episode_ids() and not store.attrs.get("collect"):
        raise InputError("holds episodes that `vertiadaptor collect` did not drive (an imported log?): simulated "
                         "episodes are not added to it; give another --out", cmd.out)
    recorded = recorded_plans(store.attrs).get(cfg.policy)
    if cmd.resume and recorded is not None:
        check_start_rule(recorded.get("start_rule", 1), cmd.out)
        check_same({k: recorded[k] for k in plan if k in recorded}, plan, cmd.out)
    else:  # a policy the store does not hold yet, or --no-resume: (re)start this policy's drives
        with store.writing():
            for episode_id, attrs in store.episode_attrs().items():
                if episode_policy(attrs) == cfg.policy:
                    store.remove_episode(episode_id)
            record_plan(store, plan)
    have = sum(episode_policy(a) == cfg.policy for a in store.episode_attrs().values())
    last = {"done": have, "replaced": 0, "sim_s": 0.0, "wall_s": 0.0, "outcomes": {}}
    total = len(worlds) * cfg.episodes_per_world
    with Progress("collect", "ep", cmd.progress).start(total, min(last["done"], total)) as bar:
        for last in collect(store, worlds, cfg, executor):
            rate = last["sim_s"] / max(last["wall_s"], 1e-9)
            bar.advance(1, sim_s_per_s=round(rate), **last["outcomes"])
    info = store.info()
    return {**info, "replaced_incomplete": last["replaced"], "new_sim_s": last["sim_s"], "wall_s": last["wall_s"],
            "sim_s_per_wall_s": last["sim_s"] / last["wall_s"] if last["wall_s"] else 0.0}


COMMANDS = {"collect": Command(CollectCommand, run_collect, "collect exploration data into a dataset store")}
