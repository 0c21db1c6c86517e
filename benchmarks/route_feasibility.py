"""Can any planner drive the navigation routes? Connectivity of each route through terrain flatter than a limit.

For every world given (``.world.npz`` files, e.g. ``OUT/worlds_navigation`` of the navigation preset) and each
of its navigation routes (``navigate.routes.world_routes``: Verti-Bench's own pairs shrunk to
``--separation-m``), the terrain is cut into ``--cell-m`` cells, each rated by a high percentile
(``--percentile``) of the 0.1 m slopes inside it (``World.slope_deg``); a cell is passable below a limit. Per
limit (``--limits``, degrees): the shortest 8-connected path from the start cell to the goal cell through
passable cells (``scipy.sparse.csgraph.dijkstra``), its length over the straight line, or why there is none
(``start`` / ``goal``: that cell itself is too steep; ``cut``: no connected way). Also the share of the
straight line's 0.1 m samples steeper than each limit. A geometric bound only: slope alone, no soil, no
rocks' height against the wheel, no vehicle. Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import dijkstra

from vertiadaptor.navigate.guidance import cell_slopes, passable_graph
from vertiadaptor.navigate.routes import RouteConfig, world_routes
from vertiadaptor.worlds.world import World


def straight_line_share(world: World, start, goal, limits) -> dict[str, float]:
    """Per limit, the share of the straight line's samples (every 0.1 m) steeper than it."""
    length = math.dist(start, goal)
    t = np.linspace(0, 1, max(2, int(length / world.cell_m) + 1))[:, None]
    xy = np.asarray(start) + t * (np.asarray(goal) - np.asarray(start))
    g = np.clip(np.round((xy + world.half_m) / world.cell_m).astype(int), 0, world.n - 1)
    slopes = world.slope_deg()[g[:, 1], g[:, 0]]
    return {str(limit): float((slopes > limit).mean()) for limit in limits}


def world_feasibility(world: World, routes: int, separation_m: float, cell_m: float, percentile: float,
                      limits) -> list[dict]:
    """One row per route of ``world`` (module docstring)."""
    grid = cell_slopes(world, cell_m, percentile)
    rows = [{"world": world.name, "level": world.level, "route": r.index, "start": r.start, "goal": r.goal,
             "straight_m": math.dist(r.start, r.goal), "steeper_on_line": straight_line_share(world, r.start,
                                                                                             r.goal, limits),
             "path": {}} for r in world_routes(world, routes, RouteConfig(separation_m=separation_m))]
    for limit in limits:
        graph, ids = passable_graph(grid.slopes < limit, grid.step_m)
        for row in rows:
            a, b = grid.cell_of(row["start"]), grid.cell_of(row["goal"])
            if ids[a] < 0 or ids[b] < 0:
                row["path"][str(limit)] = "start" if ids[a] < 0 else "goal"
                continue
            d = float(dijkstra(graph, directed=False, indices=int(ids[a]))[ids[b]])
            row["path"][str(limit)] = d / row["straight_m"] if math.isfinite(d) else "cut"
    return rows


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("worlds", nargs="+", type=Path, help=".world.npz files")
    ap.add_argument("--routes", type=int, default=5)
    ap.add_argument("--separation-m", type=float, default=24.0)
    ap.add_argument("--cell-m", type=float, default=0.5)
    ap.add_argument("--percentile", type=float, default=90.0)
    ap.add_argument("--limits", type=float, nargs="+", default=[20.0, 25.0, 30.0, 35.0])
    args = ap.parse_args()
    rows = [row for path in args.worlds
            for row in world_feasibility(World.load(path), args.routes, args.separation_m, args.cell_m,
                                         args.percentile, args.limits)]
    connected = {str(lim): {w: sum(isinstance(r["path"][str(lim)], float) for r in rows if r["world"] == w)
                            for w in dict.fromkeys(r["world"] for r in rows)} for lim in args.limits}
    return {"benchmark": "route_feasibility", "cell_m": args.cell_m, "percentile": args.percentile,
            "separation_m": args.separation_m, "limits": args.limits, "connected_routes": connected,
            "routes": rows}


if __name__ == "__main__":
    print(json.dumps(main()))
