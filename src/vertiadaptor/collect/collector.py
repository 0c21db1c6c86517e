"""Random exploration (the paper's sinusoid, or a broad-band identification drive) over many worlds into one
dataset store.

The plan (which episodes exist, with which seeds and start poses) is a pure
function of the worlds and the config, so a re-run of the same command skips
the episodes already in the store: a killed collection resumes without
losing or duplicating episodes. Workers simulate; the parent process is the
only writer.

Start rule (:data:`START_RULE`, see :func:`plan_start`): a start is drawn
uniformly at least ``start_margin_m`` inside the out-of-bounds line (the
simulator's ``edge_margin_m`` inside the world edge) and kept if its footprint
slope (the steepest ``World.slope_deg`` cell within :data:`START_FOOTPRINT_M`
of it) is below ``max_start_slope_deg``; after :data:`START_TRIES` rejected
draws the flattest of them is taken. The heading is drawn uniformly within
``start_heading_cone_deg`` of the direction to the world centre.

Policies (:func:`recorded_plans`): a store holds drives of several
exploration policies, each collected by its own ``collect --policy`` run with
its own plan (recorded and resume-checked per policy). The drives of the
store's first policy (its ``collect`` plan's; ``sinusoid`` for a store that
records none) have ids ``WORLD-KEY8-kkkk`` and seeds of the collection seed,
the world and the index; every other policy's have ids
``WORLD-KEY8-POLICY-kkkk`` and seeds that also derive from its name.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal

import numpy as np

from ..dataset.store import LEGACY_POLICY, DatasetStore, Episode
from ..errors import ConfigError
from ..files import check_name
from ..frames import wrap_angle
from ..sim import SimConfig, Simulator, drive
from ..sim.exploration import EXPLORATIONS
from ..sim.robots import NOMINAL, RobotChoice, robot_from_mapping, robot_record
from ..worlds.world import World

START_RULE = 2
"""version of the start rule of :func:`plan_start`, recorded in a store's collect attributes: 1 (stores that
record none) drew the start uniformly at least ``start_margin_m`` inside the world edge with any heading; 2 adds
the footprint slope limit, the inward heading and measures the margin from the out-of-bounds line"""
START_FOOTPRINT_M = 0.5
"""radius (m) around a start whose cells must all be flatter than ``max_start_slope_deg``: it covers the
0.42 x 0.25 m vehicle and its first few tenths of a metre of travel"""
START_TRIES = 256
"""start positions drawn an episode before the flattest of them is taken"""
OTHER_PLANS = "collect_policies"
"""store attribute: policy name -> collect plan of each policy collected after the store's first (whose plan is
the store's ``collect`` attribute)"""


@dataclass(frozen=True)
class CollectConfig:
    """The collection plan: how many episodes a world, how long, from which seed, from which starts, which policy.

    Starts (rule :data:`START_RULE`): uniform at least ``start_margin_m`` inside the out-of-bounds line, on a
    footprint flatter than ``max_start_slope_deg`` (else the flattest of :data:`START_TRIES` draws), heading
    within ``start_heading_cone_deg`` of the direction to the world centre.
    """

    episodes_per_world: int = 4
    """episodes driven on each world"""
    seconds: float = 60.0
    """simulated seconds per episode (episodes end early on flip / stuck / out of bounds)"""
    seed: int = 0
    """collection seed; each episode's policy and start derive from it, the world and the episode index"""
    start_margin_m: float = 8.0
    """starts lie at least this far (m) inside the out-of-bounds line (the simulator's edge_margin_m inside the
    world edge); on small worlds at most 40 % of the distance from the centre to that line"""
    episodes_per_task: int = 4
    """episodes of one world a worker runs per task (the simulator is built once a task)"""
    max_start_slope_deg: float = 20.0
    """starts lie where every cell within 0.5 m is flatter than this (deg): soft snow, the weakest surface,
    stalls on a 20 deg ramp, and steeper starts more often flip or stall in their first seconds"""
    start_heading_cone_deg: float = 90.0
    """the start heading lies within this angle (deg) of the direction to the world centre (180: any heading),
    so that a drive leaves the map less often"""
    robot: RobotChoice = NOMINAL
    """the robot that drives: a name (nominal, target), a .json / .toml robot file, or random[:RANGES] (one
    draw per world, seeded by --seed and the world); recorded with every episode, never a model input"""
    policy: Literal["sinusoid", "identification"] = "sinusoid"
    """the exploration: sinusoid (the paper's, one frequency a channel) or identification (chirps, steps and sums
    of sines over 0.1-2.5 Hz in every drive; docs/data.md); recorded with every episode's drawn parameters"""

    def __post_init__(self):
        if not isinstance(self.robot, RobotChoice):
            raise TypeError(f"robot must be a sim.robots.RobotChoice (parse_robot), got {self.robot!r}")
        if self.policy not in EXPLORATIONS:
            raise ConfigError(f"policy must be one of {', '.join(EXPLORATIONS)}, got {self.policy!r}", field="policy")
        if self.episodes_per_world < 1:
            raise ConfigError(f"episodes_per_world must be >= 1, got {self.episodes_per_world}",
                              field="episodes_per_world")
        if not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ConfigError(f"seconds must be a positive number, got {self.seconds}", field="seconds")
        if not (math.isfinite(self.start_margin_m) and self.start_margin_m >= 0):
            raise ConfigError(f"start_margin_m must be >= 0, got {self.start_margin_m}", field="start_margin_m")
        if self.episodes_per_task < 1:
            raise ConfigError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}",
                              field="episodes_per_task")
        if not (math.isfinite(self.max_start_slope_deg) and 0 < self.max_start_slope_deg <= 90):
            raise ConfigError(f"max_start_slope_deg must lie in (0, 90], got {self.max_start_slope_deg}",
                              field="max_start_slope_deg")
        if not (math.isfinite(self.start_heading_cone_deg) and 0 <= self.start_heading_cone_deg <= 180):
            raise ConfigError(f"start_heading_cone_deg must lie in [0, 180], got {self.start_heading_cone_deg}",
                              field="start_heading_cone_deg")


@dataclass(frozen=True)
class EpisodeTask:
    episode_id: str
    world_path: str
    world_hash: str
    seed: int
    seconds: float
    start: tuple[float, float, float]
    robot: dict
    """``sim.robots.robot_record`` of the robot that drives the episode's world"""
    policy: str
    """the exploration's name in ``sim.exploration.EXPLORATIONS``"""


def episode_seed(base_seed: int, world_hash: str, index: int, policy: str | None = None) -> int:
    """A 63-bit seed per (collection seed, world, episode index) and, but for a store's first policy (None),
    per policy name."""
    base = f"{base_seed}" if policy is None else f"{base_seed}/{policy}"
    digest = hashlib.sha256(f"{base}/{world_hash}/{index}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def start_half_width(world: World, cfg: CollectConfig) -> float:
    """Half width (m) of the centred square starts are drawn in: ``start_margin_m`` inside the out-of-bounds
    line, the margin capped at 40 % of the distance from the centre to that line."""
    inner = world.half_m - SimConfig().edge_margin_m
    return inner - min(cfg.start_margin_m, 0.4 * inner)


def footprint_slope_deg(world: World, x: float, y: float, radius_m: float = START_FOOTPRINT_M) -> float:
    """The steepest cell slope (``World.slope_deg``) within ``radius_m`` of ``(x, y)``, its nearest cell always
    counted; computed on a window of the height map one cell wider than those cells, so it equals the whole
    map's values."""
    g = (np.array([x, y], np.float64) + world.half_m) / world.cell_m  # (column, row) grid coordinates
    r, near = radius_m / world.cell_m, np.round(g).astype(np.int64)
    lo = np.clip(np.minimum(np.ceil(g - r).astype(np.int64), near) - 1, 0, world.n - 1)
    hi = np.clip(np.maximum(np.floor(g + r).astype(np.int64), near) + 1, 0, world.n - 1)
    gy, gx = np.gradient(world.heights[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1].astype(np.float64), world.cell_m)
    i, j = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
    counted = (np.hypot(j - g[0], i - g[1]) <= r) | ((i == near[1]) & (j == near[0]))
    return float(np.degrees(np.arctan(np.hypot(gx, gy)))[counted].max())


def plan_start(world: World, cfg: CollectConfig, rng: np.random.Generator) -> tuple[float, float, float]:
    """One episode's start ``(x, y, yaw)`` by rule :data:`START_RULE`, drawn from ``rng``: the first of up to
    :data:`START_TRIES` uniform positions whose footprint slope is below ``max_start_slope_deg``, else the
    flattest of them; the heading within ``start_heading_cone_deg`` of the direction to the centre."""
    half = start_half_width(world, cfg)
    best = (math.inf, 0.0, 0.0)
    for _ in range(START_TRIES):
        x, y = rng.uniform(-half, half, 2)
        slope = footprint_slope_deg(world, x, y)
        if slope < best[0]:
            best = (slope, float(x), float(y))
        if slope < cfg.max_start_slope_deg:
            break
    _, x, y = best
    cone = math.radians(cfg.start_heading_cone_deg)
    return x, y, float(wrap_angle(math.atan2(-y, -x) + rng.uniform(-cone, cone)))


def first_policy(attrs: dict) -> str:
    """The policy of a store's first collect plan (store attributes ``attrs``), whose drives keep the plain ids;
    :data:`LEGACY_POLICY` when it records none."""
    return (attrs.get("collect") or {}).get("policy", LEGACY_POLICY)


def recorded_plans(attrs: dict) -> dict[str, dict]:
    """Policy name -> the collect plan recorded for it in a store's attributes ``attrs`` (the first plan's
    policy :data:`LEGACY_POLICY` when it records none); empty for a store no collect plan was recorded in."""
    if not attrs.get("collect"):
        return {}
    return {first_policy(attrs): {"policy": LEGACY_POLICY, **attrs["collect"]}, **attrs.get(OTHER_PLANS, {})}


def plan_episodes(worlds: list[tuple[Path, World]], cfg: CollectConfig,
                  first: str = LEGACY_POLICY) -> list[EpisodeTask]:
    """Every episode of the collection, in world order (deterministic: a pure function of the worlds, ``cfg``
    and the store's first policy ``first``, whose drives have the plain ids and seeds; starts by
    :func:`plan_start`)."""
    tasks = []
    named = None if cfg.policy == first else cfg.policy
    for path, world in worlds:
        key = world.content_hash()
        robot = robot_record(cfg.robot.for_world(world, cfg.seed))
        for k in range(cfg.episodes_per_world):
            seed = episode_seed(cfg.seed, key, k, named)
            start = plan_start(world, cfg, np.random.default_rng([seed, 1]))
            middle = f"{key[:8]}" if named is None else f"{key[:8]}-{named}"
            episode_id = check_name(f"{world.name}-{middle}-{k:04d}", "episode id", path)
            tasks.append(EpisodeTask(episode_id, str(path), key, seed, cfg.seconds, start, robot, cfg.policy))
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
    sim = Simulator(World.load(chunk[0].world_path), SimConfig(vehicle=robot_from_mapping(chunk[0].robot)))
    return [run_episode(task, sim) for task in chunk]


def run_episode(task: EpisodeTask, sim: Simulator) -> Episode:
    """Simulate one episode on ``sim`` (built for the task's world).
    Never raises on a bad episode: failures become its outcome."""
    policy = EXPLORATIONS[task.policy].sample(np.random.default_rng([task.seed, 0]))
    try:
        traj = drive(sim.world, policy, task.seconds, start=task.start, sim=sim, noise_seed=task.seed)
        outcome, detail = traj.outcome, traj.detail
    except Exception as e:  # a simulator failure must not end the collection
        traj, outcome, detail = None, "diverged", f"{type(e).__name__}: {e}"
    if traj is None:  # no transition: the one pose is where the car was to start, on the ground
        empty = np.zeros((0,))
        x, y, yaw = task.start
        start = [x, y, float(sim.world.height_at(np.array([[x, y]]))[0]), 0.0, 0.0, yaw]
        arrays = dict(time_s=np.zeros(1), pose=np.array([start]), control=np.zeros((0, 2), np.float32),
                      speed_cmd_mps=empty.astype(np.float32), speed_mps=np.zeros(1, np.float32))
    else:
        arrays = dict(time_s=traj.time_s.astype(np.float64), pose=traj.pose.astype(np.float64),
                      control=traj.control.astype(np.float32), speed_cmd_mps=traj.speed_cmd_mps.astype(np.float32),
                      speed_mps=traj.speed_mps.astype(np.float32))
    world = sim.world
    attrs = {"world_name": world.name, "level": world.level, "kind": world.kind, "outcome": outcome,
             "detail": detail, "seed": task.seed, "start": list(task.start),
             "steps": int(len(arrays["control"])), "policy": policy.to_dict(), "robot": task.robot}
    return Episode(id=task.episode_id, world=task.world_hash, attrs=attrs, **arrays)


def collect(store: DatasetStore, worlds: list[tuple[Path, World]], cfg: CollectConfig, executor,
            progress: bool = True) -> Iterator[dict]:
    """Run the missing episodes of ``cfg``'s plan (:func:`plan_episodes` for the store's :func:`first_policy`),
    writing each as it finishes, holding the store's writer lock throughout. Incomplete episode folders (a writer
    killed mid-rename, a damaged copy) are written again.

    Yields a progress dict after each episode: done, total, new, replaced (incomplete folders
    written again so far), sim_s, wall_s, outcomes.
    """
    with store.writing():
        for _, world in worlds:
            store.add_world(world)
        plan = plan_episodes(worlds, cfg, first_policy(store.attrs))
        have = set(store.episode_ids())
        incomplete = set(store.incomplete_episodes())
        todo = [t for t in plan if t.episode_id not in have]
        planned = {t.episode_id for t in plan}
        outcomes: dict[str, int] = {}
        for eid, a in store.episode_attrs().items():
            if eid in planned:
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
