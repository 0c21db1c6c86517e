"""Sinusoidal random exploration over many worlds into one dataset store.

The plan (which episodes exist, with which seeds and start poses) is a pure
function of the worlds and the config, so a re-run of the same command skips
the episodes already in the store: a killed collection resumes without
losing or duplicating episodes. Workers simulate; the parent process is the
only writer.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..dataset.store import DatasetStore, Episode
from ..errors import ConfigError
from ..files import check_name
from ..sim import SimConfig, Simulator, drive
from ..sim.exploration import SinusoidExploration
from ..worlds.world import World


@dataclass(frozen=True)
class CollectConfig:
    """The collection plan: how many episodes a world, how long, from which seed."""

    episodes_per_world: int = 4
    """episodes driven on each world"""
    seconds: float = 60.0
    """simulated seconds per episode (episodes end early on flip / stuck / out of bounds)"""
    seed: int = 0
    """collection seed; each episode's policy and start derive from it, the world and the episode index"""
    start_margin_m: float = 8.0
    """start positions are drawn at least this far inside the world edge"""
    episodes_per_task: int = 4
    """episodes of one world a worker runs per task (the simulator is built once a task)"""

    def __post_init__(self):
        if self.episodes_per_world < 1:
            raise ConfigError(f"--episodes-per-world must be >= 1, got {self.episodes_per_world}")
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ConfigError(f"--seconds must be a positive number, got {self.seconds}")
        if not (math.isfinite(self.start_margin_m) and self.start_margin_m >= 0):
            raise ConfigError(f"--start-margin-m must be >= 0, got {self.start_margin_m}")
        if self.episodes_per_task < 1:
            raise ConfigError(f"--episodes-per-task must be >= 1, got {self.episodes_per_task}")


@dataclass(frozen=True)
class EpisodeTask:
    episode_id: str
    world_path: str
    world_hash: str
    seed: int
    seconds: float
    start: tuple[float, float, float]


def episode_seed(base_seed: int, world_hash: str, index: int) -> int:
    """A 63-bit seed per (collection seed, world, episode index)."""
    digest = hashlib.sha256(f"{base_seed}/{world_hash}/{index}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def plan_episodes(worlds: list[tuple[Path, World]], cfg: CollectConfig) -> list[EpisodeTask]:
    """Every episode of the collection, in world order (deterministic)."""
    tasks = []
    for path, world in worlds:
        key = world.content_hash()
        margin = min(cfg.start_margin_m, 0.4 * world.half_m)
        for k in range(cfg.episodes_per_world):
            seed = episode_seed(cfg.seed, key, k)
            rng = np.random.default_rng([seed, 1])
            x, y = rng.uniform(-world.half_m + margin, world.half_m - margin, 2)
            episode_id = check_name(f"{world.name}-{key[:8]}-{k:04d}", "episode id", path)
            tasks.append(EpisodeTask(episode_id, str(path), key, seed, cfg.seconds,
                                     (float(x), float(y), float(rng.uniform(-np.pi, np.pi)))))
    return tasks


def chunk_tasks(tasks: list[EpisodeTask], per_task: int) -> list[tuple[EpisodeTask, ...]]:
    """Consecutive episodes of the same world, at most ``per_task`` a chunk."""
    chunks: list[list[EpisodeTask]] = []
    for t in tasks:
        if chunks and chunks[-1][0].world_path == t.world_path and len(chunks[-1]) < per_task:
            chunks[-1].append(t)
        else:
            chunks.append([t])
    return [tuple(c) for c in chunks]


def run_chunk(chunk: tuple[EpisodeTask, ...]) -> list[Episode]:
    """Simulate a chunk of one world's episodes (in a worker), building the simulator once."""
    sim = Simulator(World.load(chunk[0].world_path), SimConfig())
    return [run_episode(task, sim) for task in chunk]


def run_episode(task: EpisodeTask, sim: Simulator) -> Episode:
    """Simulate one episode on ``sim`` (built for the task's world).
    Never raises on a bad episode: failures become its outcome."""
    policy = SinusoidExploration.sample(np.random.default_rng([task.seed, 0]))
    try:
        traj = drive(sim.world, policy, task.seconds, start=task.start, sim=sim)
        outcome, detail = traj.outcome, traj.detail
    except Exception as e:  # a simulator failure must not end the collection
        traj, outcome, detail = None, "diverged", f"{type(e).__name__}: {e}"
    if traj is None:
        empty = np.zeros((0,))
        arrays = dict(time_s=np.zeros(1), pose=np.full((1, 6), np.nan), control=np.zeros((0, 2), np.float32),
                      speed_cmd_mps=empty.astype(np.float32), speed_mps=np.zeros(1, np.float32))
    else:
        arrays = dict(time_s=traj.time_s.astype(np.float64), pose=traj.pose.astype(np.float64),
                      control=traj.control.astype(np.float32), speed_cmd_mps=traj.speed_cmd_mps.astype(np.float32),
                      speed_mps=traj.speed_mps.astype(np.float32))
    world = sim.world
    attrs = {"world_name": world.name, "level": world.level, "kind": world.kind, "outcome": outcome,
             "detail": detail, "seed": task.seed, "start": list(task.start),
             "steps": int(len(arrays["control"])), "policy": dataclasses.asdict(policy)}
    return Episode(id=task.episode_id, world=task.world_hash, attrs=attrs, **arrays)


def collect(store: DatasetStore, worlds: list[tuple[Path, World]], cfg: CollectConfig, executor,
            progress: bool = True) -> Iterator[dict]:
    """Run the missing episodes of the plan, writing each as it finishes, holding the store's writer
    lock throughout. Incomplete episode folders (a writer killed mid-rename, a damaged copy) are
    written again.

    Yields a progress dict after each episode: done, total, new, replaced (incomplete folders
    written again so far), sim_s, wall_s, outcomes.
    """
    with store.writing():
        for _, world in worlds:
            store.add_world(world)
        plan = plan_episodes(worlds, cfg)
        have = set(store.episode_ids())
        incomplete = set(store.incomplete_episodes())
        todo = [t for t in plan if t.episode_id not in have]
        outcomes: dict[str, int] = {}
        for a in store.episode_attrs().values():
            outcomes[a["outcome"]] = outcomes.get(a["outcome"], 0) + 1
        done, replaced, sim_s, t0 = len(plan) - len(todo), 0, 0.0, time.perf_counter()
        dt_s = store.attrs["dt_s"]
        for episodes in executor.imap_unordered(run_chunk, chunk_tasks(todo, cfg.episodes_per_task)):
            for episode in episodes:
                store.write_episode(episode)
                done += 1
                replaced += episode.id in incomplete
                sim_s += episode.num_transitions * dt_s
                outcomes[episode.outcome] = outcomes.get(episode.outcome, 0) + 1
                yield {"done": done, "total": len(plan), "new": done - (len(plan) - len(todo)),
                       "replaced": replaced, "sim_s": sim_s, "wall_s": time.perf_counter() - t0,
                       "outcomes": dict(outcomes)}
