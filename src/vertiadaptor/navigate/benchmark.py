"""The benchmark loop: every method on every route of every world, trial by trial, resumable.

Per world (of the chosen levels) and trial k: route k (``routes.world_routes``, or a certified route set's,
``route_set``), one exploration
drive shared by every method (``trial.explore``, seed ``[world seed, k]``), then one trial per method.
Each finished trial is written at once, atomically, to ``OUT/trials/<world>/<method>/trial-<k>.json``
(with the replayable MuJoCo state beside it, ``trial-<k>.qpos.npy``) and never redone: a rerun
reads it back, after checking that it was run with the same settings (``vertiadaptor.resume``: a trial
of other settings is refused naming the differing fields; ``resume=False`` deletes ``OUT/trials`` and
drives every trial again). ``navigation.json`` holds the
table (``table.py``) and every trial's summary (the driven path stays in the trial's file), including
the trials of other methods an earlier invocation left in OUT under the same settings (so methods can be
driven by separate invocations into one table). With a planning budget (``TrialConfig.budget_ms``) every
method's MPPI sample count is sized once per output folder before its trials (:func:`size_budgets`) and kept
in ``OUT/trials/budget-<method>.json``; each trial records it (``budget``), navigation.json lists it per method.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..errors import ConfigError, InputError
from ..files import atomic_write, read_json, write_json
from ..models.predictor import Predictor
from ..progress import Progress
from ..resume import check_same
from ..sim.robots import NOMINAL, RobotChoice
from ..sim.simulator import SimConfig, Simulator, Trajectory
from ..worlds.world import LEVELS, World
from .budget import size_samples
from .guidance import GlobalPath, GuidanceConfig, PathFollower, plan_path
from .methods import NavMethod
from .route_set import RouteSet
from .routes import Route, RouteConfig, world_routes
from .table import navigation_summary
from .terrain import FieldSettings, RouteTerrain, route_region
from .trial import Exploration, Planner, Terrain, TrialConfig, TrialResult, explore, run_trial, zero_terrain

SCHEMA = "vertiadaptor.navigation/1"
DETAIL_KEYS = ("path", "control", "speed_mps", "plan_ms_per_step", "latency_periods", "adapt_ms", "guidance")
"""per-step lists kept in the trial files only"""

PlannerFactory = Callable[..., Planner]
"""(predictor, terrain codes or None, map bounds (x_min, x_max, y_min, y_max)) -> a fresh planner at the configured
MPPI sample count; under a planning budget called with ``samples=K`` too (the sized count)"""


@dataclasses.dataclass(frozen=True)
class BenchmarkConfig:
    """Which worlds and how many trials, and the rules of routes, trials and terrain fields."""

    levels: tuple[str, ...] = LEVELS
    trials: int = 5
    trial: TrialConfig = dataclasses.field(default_factory=TrialConfig)
    routes: RouteConfig = dataclasses.field(default_factory=RouteConfig)
    field: FieldSettings = dataclasses.field(default_factory=FieldSettings)
    sim: SimConfig = dataclasses.field(default_factory=SimConfig)
    """the simulator (its stuck, rollover and edge rules end a trial)"""
    robot: RobotChoice = NOMINAL
    """the robot that drives (``sim.robots.parse_robot``: a name, a file or random[:RANGES], one draw per world)"""
    guidance: GuidanceConfig = dataclasses.field(default_factory=GuidanceConfig)
    """the global path the planner follows (none by default: straight for the goal)"""
    route_set: RouteSet | None = None
    """certified routes (``route_set.load_route_set``) to drive instead of ``routes.world_routes``, certified for
    ``robot``; its hash joins every trial's settings"""

    def __post_init__(self) -> None:
        if not isinstance(self.robot, RobotChoice):
            raise TypeError(f"robot must be a sim.robots.RobotChoice (parse_robot), got {self.robot!r}")
        if self.trials < 1:
            raise ConfigError(f"trials must be >= 1, got {self.trials}", field="trials")
        unknown = [lv for lv in self.levels if lv not in LEVELS]
        if unknown or not self.levels:
            raise ConfigError(f"levels: unknown or no level {unknown} (choose from {', '.join(LEVELS)})",
                              field="levels")
        robot = self.robot.describe()
        if self.route_set is not None and json.loads(json.dumps(robot)) != self.route_set.robot:
            raise InputError(f"robot {self.robot.spec} drives {_robot_label(robot)}, and the route set was certified "
                             f"for robot {_robot_label(self.route_set.robot)}", self.route_set.path, field="robot")

    def routes_of(self, world: World) -> list[Route]:
        """The ``trials`` routes of ``world``: the route set's (checked against the world's content hash) when one is
        given, else ``routes.world_routes``."""
        if self.route_set is not None:
            return self.route_set.routes_for(world, self.trials)
        return world_routes(world, self.trials, self.routes)

    def sim_for(self, world: World) -> SimConfig:
        """The simulator settings with the robot that drives ``world``."""
        return dataclasses.replace(self.sim, vehicle=self.robot.for_world(world, world.seed))


def _robot_label(described: dict) -> str:
    """A robot's name (``RobotChoice.describe``), or its family."""
    robot = described.get("robot")
    return robot.get("name", "?") if isinstance(robot, dict) else f"random:{described.get('family', '')}"


def method_slug(name: str) -> str:
    """A file-name form of a method name: ``va*`` -> ``va-star``."""
    return name.replace("*", "-star")


def trial_path(out: Path, world: str, method: str, k: int) -> Path:
    return Path(out) / "trials" / world / method_slug(method) / f"trial-{k:02d}.json"


def _save_qpos(path: Path, qpos: np.ndarray) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:  # a file object: np.save would append ".npy" to a path
            np.save(f, qpos)

    atomic_write(path, write)


def load_trajectory(trial_file: Path) -> tuple[dict, Trajectory]:
    """A finished trial's record and its driven run (with MuJoCo's qpos, for rendering)."""
    record = read_json(trial_file)
    qpos_file = trial_file.with_suffix(".qpos.npy")
    qpos = np.load(qpos_file, allow_pickle=False) if qpos_file.exists() else None
    pose, control = np.array(record["path"]), np.array(record["control"]).reshape(-1, 2)
    dt = record["sim_s"] / max(len(control), 1)
    traj = Trajectory(np.arange(len(pose)) * dt, pose, control, control[:, 1].copy(), np.array(record["speed_mps"]),
                      record["failure"] or "ok", record["detail"], world_name=record["world"], qpos=qpos)
    return record, traj


def _finished(path: Path, settings: dict) -> dict | None:
    if not path.exists():
        return None
    record = read_json(path)
    check_same(record.get("settings") or {}, settings, path)
    return record


def _summary(record: dict, path: Path, out: Path) -> dict:
    """A trial's record for navigation.json: without the per-step lists and the settings (but its robot), with its
    file."""
    summary = {k: v for k, v in record.items() if k not in DETAIL_KEYS and k != "settings"}
    robot = (record.get("settings") or {}).get("robot")
    return {**summary, **({"robot": robot} if robot is not None else {}), "file": str(path.relative_to(out))}


def _earlier_trials(out: Path, worlds: list[dict], current: set[str], trials: int, settings: dict) -> list[dict]:
    """Summaries of trials of *other* methods already in ``out`` (an earlier invocation's), for the chosen
    worlds and trial numbers, that ran under the same ``settings`` (their own method aside); each with
    ``method_settings``."""
    found = []
    for world in worlds:
        folder = out / "trials" / world["name"]
        others = sorted(d for d in folder.iterdir() if d.is_dir() and d.name not in current) if folder.is_dir() else []
        for method_dir in others:
            for k in range(trials):
                path = method_dir / f"trial-{k:02d}.json"
                if not path.exists():
                    continue
                record = read_json(path)
                own = dict(record.get("settings") or {})
                method_settings = own.pop("method", None)
                if own == settings:
                    found.append({**_summary(record, path, out), "method_settings": method_settings})
    return found


def _method_trial(sim: Simulator, route: Route, method: NavMethod, exploration: Exploration,
                  field: Terrain | None, make_planner: PlannerFactory, config: BenchmarkConfig,
                  path: GlobalPath | None = None, sizing: dict | None = None) -> tuple[TrialResult, dict]:
    """One trial of ``method`` (along ``path`` when there is one; with the budget's K of ``sizing`` when there is
    one); also returns the record's extra keys: ``adapt_once_ms``, ``guidance`` (the path, or None), ``budget``
    (``sizing``) and, for mode rls, ``rls`` (updates, their mean wall time, detected surface changes, skipped
    transitions)."""
    t0 = time.perf_counter()
    predictor, online = method.start(exploration.examples, config.sim.control_dt_s)
    adapt_once_ms = 1e3 * (time.perf_counter() - t0)
    terrain = field if method.uses_terrain else None
    h = sim.world.half_m
    planner = make_planner(predictor, terrain, (-h, h, -h, h), **({} if sizing is None else
                                                                   {"samples": sizing["samples"]}))
    guide = None if path is None else PathFollower(path, config.guidance.lookahead_m)
    result = run_trial(sim, route, planner, predictor, config.trial, online, terrain or zero_terrain, guide)
    extra = {"adapt_once_ms": adapt_once_ms if method.mode.kind != "none" else 0.0,
             "guidance": None if path is None else path.describe(), "budget": sizing}
    if method.mode.kind == "rls":
        update_ms = result.record["adapt_ms"]
        extra["rls"] = {"updates": len(update_ms), "update_ms_mean": float(np.mean(update_ms)) if update_ms else None,
                        "changes": online.changes, "skipped": online.skipped}
    return result, extra


def guide_path(method: NavMethod, route: Route, global_path: GlobalPath | None) -> GlobalPath | None:
    """The path ``method``'s planner follows on ``route``: the route's certified path for guide ``certificate``,
    else the benchmark's ``global_path`` (None: straight for the goal); InputError for a route without one."""
    if method.guide == "global":
        return global_path
    if route.certified_path is None:
        raise InputError(f"{method.name} steers along a certified route's path; route {route.index} of world "
                         f"{route.world} is {route.source}, not certified")
    return GlobalPath(np.array(route.certified_path, dtype=np.float64), None)


def chosen_worlds(worlds: list[World], config: BenchmarkConfig) -> list[World]:
    """The worlds of the configured levels, in the given order, but those the route set certified no route on
    (:func:`uncertified`); InputError when there is none."""
    left_out = set(uncertified(worlds, config))
    chosen = [w for w in worlds if w.level in config.levels and w.name not in left_out]
    if not chosen:
        raise InputError(f"no world of levels {', '.join(config.levels)} with a route among the {len(worlds)} given")
    return chosen


def uncertified(worlds: list[World], config: BenchmarkConfig) -> list[str]:
    """The names of the worlds of the configured levels that the route set holds with no certified route (none was
    drivable for its robot): the benchmark drives the others and lists these in navigation.json."""
    if config.route_set is None:
        return []
    return [w.name for w in worlds if w.level in config.levels and config.route_set.certified_none_on(w)]


def _checked(methods: list[NavMethod], settings: dict, config: BenchmarkConfig) -> dict:
    """``settings`` as a trial file holds it (tuples become lists), with the route set's hash (``route_set``) when
    one is driven; InputError when there is no method or two methods share a name."""
    if not methods:
        raise InputError("no method to drive: give run (trained run folders) or reference=True (the bicycle)",
                         field=("run", "reference"))
    names = [m.name for m in methods]
    if len(set(names)) != len(names):
        raise InputError(f"two methods share a name: {names} (give each run once)")
    if config.route_set is None and any(m.guide == "certificate" for m in methods):
        raise ConfigError(f"{', '.join(m.name for m in methods if m.guide == 'certificate')} steers along the "
                          "certified routes' paths: give route_set (a route-set file)", field="route_set")
    if config.route_set is not None:
        settings = {**settings, "route_set": config.route_set.hash}
    return json.loads(json.dumps(settings))


def _budget_path(out: Path, method: str) -> Path:
    return Path(out) / "trials" / f"budget-{method_slug(method)}.json"


def size_budgets(worlds: list[World], methods: list[NavMethod], make_planner: PlannerFactory, terrain: RouteTerrain,
                 out: Path, config: BenchmarkConfig, settings: dict,
                 clock: Callable[[], float] = time.perf_counter) -> dict[str, dict]:
    """Under a planning budget (``config.trial.budget_ms``; {} without one): every method's MPPI sample count
    sized to it (``budget.size_samples``, the configured count ``settings["mppi"]["samples"]``), timed from the
    start of route 0 of the first chosen world with the predictor the method starts that route with (after its
    exploration drive). Each sizing is kept in ``OUT/trials/budget-<method>.json`` with the method's settings
    and read back from there (checked like a trial's), so a rerun and the worker processes drive with the K
    chosen first. Returns {method: sizing}."""
    if config.trial.budget_ms is None:
        return {}
    settings = _checked(methods, settings, config)
    configured = (settings.get("mppi") or {}).get("samples")
    if not isinstance(configured, int):
        raise ConfigError("budget_ms sizes MPPI's sample count, but the settings hold no mppi.samples",
                          field="budget_ms")
    sizing, todo = {}, []
    for m in methods:
        own = json.loads(json.dumps({**settings, "method": m.describe()}))
        found = _finished(_budget_path(out, m.name), own)
        if found is None:
            todo.append((m, own))
        else:
            sizing[m.name] = found["sizing"]
    if todo:
        world = chosen_worlds(worlds, config)[0]
        route = config.routes_of(world)[0]
        sim = Simulator(world, config.sim_for(world))
        exploration = explore(sim, route, config.trial.explore_s, [int(world.seed), 0], terrain.exact(world))
        field = terrain.field(world, route) if any(m.uses_terrain for m, _ in todo) else None
        pose = torch.as_tensor(sim.reset(*route.start, route.start_yaw), dtype=torch.float32)
        goal = torch.tensor(route.goal, dtype=torch.float32)
        h = world.half_m
        for m, own in todo:
            predictor = m.start(exploration.examples, config.sim.control_dt_s)[0]
            codes = field if m.uses_terrain else None
            sizing[m.name] = size_samples(lambda k: make_planner(predictor, codes, (-h, h, -h, h), samples=k),
                                          configured, config.trial.budget_ms, pose, goal, clock=clock)
            write_json(_budget_path(out, m.name), {"settings": own, "sizing": sizing[m.name]})
    return sizing


def _route_trials(world: World, k: int, route: Route, methods: list[NavMethod], make_planner: PlannerFactory,
                  terrain: RouteTerrain, out: Path, config: BenchmarkConfig, settings: dict,
                  progress: Progress, sizing: dict[str, dict]) -> tuple[list[dict], int]:
    """Every method's trial on route ``k`` of ``world`` (with its budget's K of ``sizing`` when it has one):
    read back when it finished under the same settings, else driven (after one exploration drive shared by the
    methods) and written at once. Returns the trials' summaries for navigation.json and how many were driven."""
    paths = {m.name: trial_path(out, world.name, m.name, k) for m in methods}
    own = {m.name: json.loads(json.dumps({**settings, "method": m.describe()})) for m in methods}
    done = {m.name: _finished(paths[m.name], own[m.name]) for m in methods}
    todo = [m for m in methods if done[m.name] is None]
    if todo:
        sim = Simulator(world, config.sim_for(world))
        exploration = explore(sim, route, config.trial.explore_s, [int(world.seed), k], terrain.exact(world))
        field = terrain.field(world, route) if any(m.uses_terrain for m in todo) else None
        path = plan_path(world, route.start, route.goal, config.guidance,
                         route_region(world, route, config.field.margin_m))
        for m in todo:
            result, extra = _method_trial(sim, route, m, exploration, field, make_planner, config,
                                          guide_path(m, route, path), sizing.get(m.name))
            record = {"method": m.name, "trial": k, **result.record, "level": route.level or world.level,
                      "world_level": world.level, **extra,
                      "exploration": exploration.summary(), "settings": own[m.name]}
            _save_qpos(paths[m.name].with_suffix(".qpos.npy"), result.trajectory.qpos)
            write_json(paths[m.name], record)
            done[m.name] = record
            status = "reached" if record["success"] else record["failure"]
            time_s = f" in {record['time_s']:.1f} s" if record["time_s"] is not None else ""
            progress.note(f"{world.name} trial {k} {m.name}: {status}{time_s}, "
                          f"{record['plan_ms']['mean']:.0f} ms/plan")
    progress.advance(len(methods))
    return [_summary(done[m.name], paths[m.name], out) for m in methods], len(todo)


def run_route(world: World, k: int, methods: list[NavMethod], make_planner: PlannerFactory, terrain: RouteTerrain,
              out: Path, config: BenchmarkConfig, settings: dict) -> int:
    """One worker's share of a benchmark spread over processes: every method's trial on route ``k`` of
    ``world`` that is not finished in ``out`` under ``settings`` (as :func:`run_benchmark` drives it), without
    navigation.json. Under a planning budget the methods' sizings are read from ``out`` (sized on ``world``
    where there is none yet: call :func:`size_budgets` once before spreading routes over processes). Returns
    how many trials were driven."""
    settings = _checked(methods, settings, config)
    route = config.routes_of(world)[k]
    progress = Progress("navigate", "trial", enabled=False)
    sizing = size_budgets([world], methods, make_planner, terrain, Path(out), config, settings)
    return _route_trials(world, k, route, methods, make_planner, terrain, Path(out), config, settings, progress,
                         sizing)[1]


def run_benchmark(worlds: list[World], methods: list[NavMethod], make_planner: PlannerFactory,
                  terrain: RouteTerrain, out: Path, config: BenchmarkConfig, settings: dict,
                  progress: Progress | None = None, resume: bool = True, driven_elsewhere: int = 0) -> dict:
    """Run (or read back) every trial; write and return ``OUT/navigation.json``'s content (``trials_run``: those
    driven here plus ``driven_elsewhere``, the ones worker processes just wrote; ``trials_reused``: the rest,
    read back from earlier runs). ``settings``
    (JSON-able) describes what shapes every trial besides its method (rules, planner, encoder); with
    the method's own description it is stored in each trial file, and a finished trial is reused only
    under the same settings (so methods can be added to an output directory later; ``resume=False``:
    every trial in OUT is deleted first). ``progress`` counts trials and notes each one driven."""
    out = Path(out)
    progress = progress or Progress("navigate", "trial", enabled=False)
    settings = _checked(methods, settings, config)
    chosen = chosen_worlds(worlds, config)
    if not resume:
        shutil.rmtree(out / "trials", ignore_errors=True)
    sizing = size_budgets(chosen, methods, make_planner, terrain, out, config, settings)
    records, described, ran = [], [], driven_elsewhere
    progress.start(len(chosen) * config.trials * len(methods))
    for world in chosen:
        routes = config.routes_of(world)
        described.append({"name": world.name, "level": world.level, "source": world.source, "kind": world.kind,
                          "routes": [r.to_dict() for r in routes]})
        for k, route in enumerate(routes):
            summaries, driven = _route_trials(world, k, route, methods, make_planner, terrain, out, config,
                                              settings, progress, sizing)
            records += summaries
            ran += driven
    progress.close()
    kept = {w.name for w in chosen}  # the configured levels' worlds but the uncertified ones
    earlier = _earlier_trials(out, described, {method_slug(m.name) for m in methods}, config.trials, settings)
    records += earlier
    described_methods = {m.name: m.describe() for m in methods}
    described_methods.update({r["method"]: r.pop("method_settings") for r in earlier})
    budgets = {r["method"]: r["budget"] for r in records if r.get("budget")}
    result = {"schema": SCHEMA, "settings": settings, "methods": described_methods,
              "worlds": described, "uncertified_worlds": [w.name for w in worlds if w.level in config.levels
                                                          and w.name not in kept],
              **navigation_summary(records), **({"budget": budgets} if budgets else {}),
              "trials_run": ran,
              "trials_reused": len(records) - ran, "trials": records}
    write_json(out / "navigation.json", result)
    return result


def merge_navigation(files: list[Path], out: Path) -> dict:
    """One navigation.json (written to ``out``) from the navigation.json of several benchmark runs, e.g. one per
    robot: their trials together (each ``file`` relative to ``out``'s folder), the tables of
    ``navigation_summary`` over them (per robot too), the settings they share and each part's own."""
    out = Path(out)
    parts = [(Path(f), read_json(Path(f))) for f in files]
    if not parts:
        raise InputError("no navigation.json to merge")
    for path, part in parts:
        if part.get("schema") != SCHEMA or not isinstance(part.get("trials"), list):
            raise InputError(f"not a navigation result of schema {SCHEMA}", path)
    first = parts[0][1]["settings"]
    shared = {k: v for k, v in first.items() if all(p["settings"].get(k) == v for _, p in parts)}
    trials, methods, worlds = [], {}, []
    for path, part in parts:
        for t in part["trials"]:
            trials.append({**t, "file": os.path.relpath(path.parent / t["file"], out.parent)})
        methods.update(part["methods"])
        worlds += [w for w in part["worlds"] if w not in worlds]
    result = {"schema": SCHEMA, "settings": shared, "methods": methods, "worlds": worlds,
              **navigation_summary(trials), "trials_run": sum(p["trials_run"] for _, p in parts),
              "trials_reused": sum(p["trials_reused"] for _, p in parts), "trials": trials,
              "parts": [{"navigation": os.path.relpath(path, out.parent),
                         "settings": {k: v for k, v in part["settings"].items() if k not in shared}}
                        for path, part in parts]}
    write_json(out, result)
    return result
