"""CLI: ``vertiadaptor navigate`` (drive unseen worlds with MPPI and the adapted models; docs/navigation.md)."""

from __future__ import annotations

import dataclasses
import functools
import shutil
from pathlib import Path
from typing import Annotated, Literal

import tyro

from ..commandline import Command, LongOptions, comma_separated
from ..dataset.store import DatasetStore
from ..devices import resolve_precision, select_device
from ..embed.encoding import TerrainEncoder
from ..errors import ConfigError, InputError
from ..evaluate.inputs import earlier_adaptation, tuned_forgetting, tuned_settings
from ..evaluate.labels import label_of, seed_of
from ..models.checkpoint import load_run
from ..models.va.rls import RLSConfig
from ..parallel import make_executor, single_torch_thread
from ..plan import MPPI, MPPIConfig, RecoveringPlanner, RecoveryConfig
from ..progress import Progress
from ..sim.robots import NOMINAL, RobotChoice
from ..worlds.world import LEVELS, Level, World, load_worlds
from .benchmark import (BenchmarkConfig, PlannerFactory, chosen_worlds, run_benchmark, run_route, size_budgets,
                        trial_path)
from .guidance import GuidanceConfig
from .methods import AdaptMode, NavMethod, bicycle_method, privileged_method
from .record import record_trials
from .route_set import load_route_set
from .routes import RouteConfig
from .table import by_world_markdown, pairs_markdown, table_markdown
from .terrain import FieldSettings, RouteTerrain, check_run_codes
from .trial import TrialConfig


@dataclasses.dataclass(kw_only=True)
class NavigateCommand(LongOptions):
    """Drive the routes of every world of the chosen levels with MPPI over each run (adapted per --adapt)
    and the calibrated kinematic bicycle; write OUT/navigation.json (the table per level and every trial),
    the trials' files and figures. Resumable: finished trials of the same settings are never redone
    (--no-resume drives them all again)."""

    run: list[Path] = dataclasses.field(default_factory=list)
    """run directories of `vertiadaptor train` (each one is a method per --adapt mode)"""
    worlds: Path
    """directory of *.world.npz worlds (procedural or imported from Verti-Bench)"""
    out: Path
    """output directory (navigation.json, trials/, fields/, figures/)"""
    levels: Annotated[tuple[Level, ...], comma_separated(Level)] = LEVELS
    """comma-separated levels among low, medium, high"""
    trials: int = 5
    """trials (routes) per world"""
    adapt: tuple[AdaptMode, ...] = (AdaptMode("once"),)
    """adaptation modes, each run once per mode: once (VA*, MAML*), every:5s (VA-dagger), none (the prior);
    rls (VA-double-dagger: recursive least squares after every step; adaptive va, va-vel, va-hist runs)"""
    reference: bool = True
    """also drive the calibrated kinematic bicycle (no learning, fitted on the exploration drive)"""
    privileged: bool = False
    """also drive the privileged method: the calibrated bicycle steering along each route's certified path (with
    --route-set only)"""
    elevation: Path | None = None
    """elevation SWAE checkpoint (the one the runs were trained with)"""
    semantic: Path | None = None
    """semantic SWAE checkpoint (the one the runs were trained with)"""
    tuned_from: Path | None = None
    """an evaluation's results.json: every run adapts with the settings that evaluation chose for it on its
    validation worlds (its NAME-tuned label, e.g. maml-tuned*) instead of the run's own"""
    workers: int = 1
    """processes driving routes at once, one torch thread each (a route's trials of every method are one task),
    or the CPUs of a Ray started here (ray without --ray-address)"""
    executor: Literal["local", "ray"] = "local"
    """local: spawned processes on this machine; ray: a Ray cluster (its workers read the inputs and write the
    trials into OUT by the paths given: absolute paths of a filesystem every node sees)"""
    ray_address: Annotated[str | None, tyro.conf.arg(help_behavior_hint="(default: a local Ray)")] = None
    """Ray cluster address (executor ray)"""
    device: str = "cpu"
    """device of the models and the planner: auto, cpu, cuda, cuda:N"""
    robot: RobotChoice = NOMINAL
    """the robot that drives: a name (nominal, target), a .json / .toml robot file, or random[:RANGES] (one
    draw per world); see docs/simulator.md"""
    route_set: Path | None = None
    """a route-set file of `vertiadaptor routes certify` for these worlds and --robot: drive its certified routes
    (a route's level is its grade) instead of the worlds' own or generated ones"""
    fields: Annotated[Path | None, tyro.conf.arg(help_behavior_hint="(default: OUT/fields)")] = None
    """cache of the routes' embedding fields (benchmarks of the same worlds, routes and SWAEs can share one)"""
    figures: bool = True
    """draw the driven paths per world and a frame strip of one trial (OUT/figures/)"""
    trial: Annotated[TrialConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=TrialConfig)
    routes: Annotated[RouteConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=RouteConfig)
    field: FieldSettings = dataclasses.field(default_factory=FieldSettings)
    mppi: MPPIConfig = dataclasses.field(default_factory=MPPIConfig)
    recovery: bool = True
    """wrap the planner in `plan.RecoveringPlanner` (its default `RecoveryConfig`): when the car stops advancing
    while commanded forward, turn away at full lock and full speed, then replan from scratch (docs/planning.md)"""
    guidance: GuidanceConfig = dataclasses.field(default_factory=GuidanceConfig)
    """a global path through terrain flatter than a slope limit for the planner to follow (off by default;
    docs/navigation.md)"""
    rls: RLSConfig = dataclasses.field(default_factory=RLSConfig)
    """recursive least squares of --adapt rls (forgetting 0.99, change detection off; docs/models.md); with
    --tuned-from, a tuned label runs with the forgetting factor that evaluation chose for it, if it chose one"""
    record: Path | None = None
    """a dataset store (made if missing) to write every trial into as a drive of policy planner, beside the
    store's exploration drives (embed encode then evaluate --query-policy planner scores models on them)"""

    def __post_init__(self) -> None:
        if not self.run and not self.reference and not self.privileged:
            raise ConfigError("nothing to drive: give --run RUN or keep the bicycle reference")
        if self.privileged and self.route_set is None:
            raise ConfigError("--privileged steers along the certified routes' paths: give --route-set ROUTES.json")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        self.benchmark  # noqa: B018 -- validates --levels and --trials at parse time

    @functools.cached_property
    def benchmark(self) -> BenchmarkConfig:
        """The benchmark's settings, built (and the route set read) once per command."""
        route_set = None if self.route_set is None else load_route_set(self.route_set)
        return BenchmarkConfig(self.levels, self.trials, self.trial, self.routes, self.field, robot=self.robot,
                               guidance=self.guidance, route_set=route_set)


def _methods(cmd: NavigateCommand, encoder: TerrainEncoder | None, device) -> list[NavMethod]:
    tuned = None if cmd.tuned_from is None else tuned_settings(cmd.tuned_from)
    forgetting = {} if cmd.tuned_from is None else tuned_forgetting(cmd.tuned_from)
    methods = []
    for path in cmd.run:
        run = load_run(path, device)
        check_run_codes(run.meta, encoder, path)
        run.model.eval()
        label, model = label_of(run), run.model
        source = {"path": str(path), "label": label, "method": run.method, "step": run.step,
                  "sha256": run.meta.get("sha256")}
        rls = cmd.rls
        if tuned is not None:
            label = f"{label}-tuned"
            overrides, adaptation = earlier_adaptation(tuned, label, seed_of(run), cmd.tuned_from, model.config)
            model = model.with_adaptation(adaptation)
            source = {**source, "label": label, "tuned": {"from": str(cmd.tuned_from), "overrides": overrides}}
            chosen = forgetting.get(label, {}).get(seed_of(run))
            if chosen is not None:  # the factor that evaluation chose on its validation drives
                rls = dataclasses.replace(rls, forgetting=chosen)
                source["tuned"]["stream_forgetting"] = chosen
        methods += [NavMethod(label + mode.suffix, model, mode, run=source, rls=rls) for mode in cmd.adapt]
    if cmd.reference:
        methods.append(bicycle_method())
    if cmd.privileged:
        methods.append(privileged_method())
    return methods


def _figures(cmd: NavigateCommand, worlds, result: dict) -> dict:
    from .figures import frame_strip, plot_paths

    out, by_world = {"paths": []}, {}
    for t in result["trials"]:
        by_world.setdefault(t["world"], []).append(t)
    for world in worlds:
        if world.name in by_world:
            out["paths"].append(str(plot_paths(world, by_world[world.name], cmd.out,
                                               cmd.out / "figures" / f"paths-{world.name}.png")))
    first = result["trials"][0]
    world = next(w for w in worlds if w.name == first["world"])
    strip = cmd.out / "figures" / f"frames-{first['world']}-{first['method'].replace('*', '-star')}.png"
    try:
        out["frames"] = str(frame_strip(world, trial_path(cmd.out, first["world"], first["method"], first["trial"]),
                                        strip))
    except InputError as e:  # no OpenGL backend: the table and the paths are still written
        out["frames_error"] = str(e)
    return out


def _drive_route(task: tuple[NavigateCommand, str, int]) -> tuple[str, int, int]:
    """A worker's task: every method's trial on one route; (world, trial number, trials driven)."""
    cmd, name, k = task
    worlds, methods, make_planner, terrain, settings = _benchmark_inputs(cmd)
    world = next(w for w in worlds if w.name == name)
    return name, k, run_route(world, k, methods, make_planner, terrain, cmd.out, cmd.benchmark, settings)


def run_navigate(cmd: NavigateCommand) -> dict:
    """The benchmark; with ``--workers N`` or ``--executor ray`` the routes are tasks of that executor first
    (each worker writes its trials into OUT), then this process reads every trial back into navigation.json
    (and draws the figures)."""
    driven_by_workers = 0
    if cmd.workers > 1 or cmd.executor == "ray":
        executor = make_executor(cmd.executor, cmd.workers, cmd.ray_address, single_torch_thread)
        if not cmd.resume:
            shutil.rmtree(cmd.out / "trials", ignore_errors=True)
        routes = [(w.name, k) for w in chosen_worlds(load_worlds(cmd.worlds), cmd.benchmark)
                  for k in range(cmd.trials)]
        if cmd.trial.budget_ms is not None:  # one K per method, sized here, read by every worker
            worlds, methods, make_planner, terrain, settings = _benchmark_inputs(cmd)
            size_budgets(worlds, methods, make_planner, terrain, cmd.out, cmd.benchmark, settings)
        share = dataclasses.replace(cmd, workers=1, resume=True, progress=False)
        progress = Progress("navigate", "route", cmd.progress)
        progress.start(len(routes))
        for world, k, driven in executor.imap_unordered(_drive_route, [(share, w, k) for w, k in routes]):
            progress.note(f"{world} route {k}: {driven} trials driven")
            progress.advance(1)
            driven_by_workers += driven
        progress.close()
        cmd = dataclasses.replace(cmd, resume=True)
    return _navigate(cmd, driven_by_workers)


def _benchmark_inputs(cmd: NavigateCommand) -> tuple[list[World], list[NavMethod], PlannerFactory, RouteTerrain,
                                                     dict]:
    """What every trial of ``cmd`` needs: the worlds, the methods, the planner factory, the terrain codes and
    the settings the trial files record."""
    device = select_device(cmd.device)
    worlds = load_worlds(cmd.worlds)
    encoder = None
    if (cmd.elevation is None) != (cmd.semantic is None):
        raise ConfigError("give both --elevation and --semantic, or neither")
    if cmd.elevation is not None:
        encoder = TerrainEncoder(cmd.elevation, cmd.semantic, device)
    methods = _methods(cmd, encoder, device)
    mppi = dataclasses.replace(cmd.mppi, precision=resolve_precision(cmd.mppi.precision, device))
    settings = {"trial": dataclasses.asdict(cmd.trial), "routes": dataclasses.asdict(cmd.routes),
                "field": dataclasses.asdict(cmd.field), "mppi": dataclasses.asdict(mppi),
                "guidance": dataclasses.asdict(cmd.guidance),
                "recovery": dataclasses.asdict(RecoveryConfig()) if cmd.recovery else None,
                "encoder": None if encoder is None else encoder.key, "robot": cmd.robot.describe()}
    terrain = RouteTerrain(encoder, cmd.field, cmd.fields or cmd.out / "fields", device)

    def make_planner(predictor, codes, bounds, samples: int | None = None):
        config = mppi if samples is None else dataclasses.replace(mppi, samples=samples)
        planner = MPPI(predictor, codes, bounds, config, device)
        return RecoveringPlanner(planner) if cmd.recovery else planner

    return worlds, methods, make_planner, terrain, settings


def _navigate(cmd: NavigateCommand, driven_by_workers: int = 0) -> dict:
    """The benchmark in this process (every trial the workers drove is read back: ``driven_by_workers`` of them
    count as run, not reused)."""
    worlds, methods, make_planner, terrain, settings = _benchmark_inputs(cmd)
    result = run_benchmark(worlds, methods, make_planner, terrain, cmd.out, cmd.benchmark, settings,
                           Progress("navigate", "trial", cmd.progress), cmd.resume, driven_by_workers)
    summary = {"navigation": str(cmd.out / "navigation.json"), "trials_run": result["trials_run"],
               "trials_reused": result["trials_reused"],
               "table": {lv: {m: {"success": r["success_of"], "time_s": r["time_s"] and round(r["time_s"]["mean"], 2),
                                  "plan_ms": r["plan_ms"] and round(r["plan_ms"], 1)} for m, r in rows.items()}
                         for lv, rows in result["table"].items()}}
    if not cmd.json:
        print(table_markdown(result["table"]))
        for key, markdown in (("pairs", pairs_markdown), ("by_world", by_world_markdown)):
            if key in result:
                print("\n" + markdown(result[key]))
    if cmd.record is not None:
        summary["record"] = record_trials(DatasetStore(cmd.record, create=True), cmd.out, result["trials"], worlds,
                                          cmd.benchmark)
    if cmd.figures:
        summary["figures"] = _figures(cmd, worlds, result)
    return summary


COMMANDS = {"navigate": Command(NavigateCommand, run_navigate,
                                "drive unseen worlds with MPPI over the adapted models: navigation.json")}
