"""Navigation benchmark: MPPI over the adapted models drives routes of unseen worlds in the simulator.

Public surface::

    world_routes(world, count, RouteConfig())      start/goal routes (Verti-Bench pairs or across the hardest region)
    build_route_set(worlds, robot, count, CertifyConfig(), GradeConfig(), calibrate_on=TRAIN_WORLDS)
                                                   certified routes (drives from rest, replayed), graded -> a route set
    load_route_set(path)                           a route-set file, checked (BenchmarkConfig(route_set=...) drives it)
    explore(sim, route, seconds, seed, encode)     the exploration drive and its adaptation examples
    run_trial(sim, route, planner, predictor, TrialConfig(), online, terrain, clock=...)
                                                   one trial (realtime or wait) -> record
    NavMethod, AdaptMode, bicycle_method           a model plus when it adapts (once, every:Ns, none, rls)
    run_benchmark(worlds, methods, make_planner, terrain, out, BenchmarkConfig(), settings)
                                                   every trial, resumable -> navigation.json
    run_route(world, k, methods, make_planner, terrain, out, BenchmarkConfig(), settings)
                                                   one route's trials (a worker's share) -> trials driven
    size_budgets(worlds, methods, make_planner, terrain, out, BenchmarkConfig(), settings)
                                                   each method's K under --budget-ms, once per OUT
    navigation_table(records)                      the paper's table per level
    size_samples(planner_at, K, budget_ms, pose, goal)
                                                   MPPI's K sized to a planning budget

CLI: ``vertiadaptor navigate`` (``vertiadaptor.navigate.commands``), ``vertiadaptor routes certify``
(``vertiadaptor.navigate.routes_command``); rules in docs/navigation.md.
"""

from .benchmark import BenchmarkConfig, run_benchmark, run_route, size_budgets
from .budget import size_samples
from .certify import CertifyConfig
from .methods import AdaptMode, NavMethod, bicycle_method
from .route_set import GradeConfig, build_route_set, load_route_set
from .routes import Route, RouteConfig, world_routes
from .table import navigation_table
from .trial import TrialConfig, explore, run_trial

__all__ = ["BenchmarkConfig", "run_benchmark", "run_route", "size_budgets", "size_samples", "CertifyConfig",
           "GradeConfig", "build_route_set", "load_route_set", "AdaptMode", "NavMethod", "bicycle_method", "Route",
           "RouteConfig", "world_routes", "navigation_table", "TrialConfig", "explore", "run_trial"]
