"""A global path for the local planner: the shortest way to the goal through terrain flatter than a limit.

The route's region (the box its embedding field covers, ``terrain.route_region``) is cut into ``cell_m``
cells, each rated by the ``percentile`` of the 0.1 m slopes inside it (``World.slope_deg``). For the first
limit of ``slope_limits_deg`` under which the start cell and the goal cell are connected by 8-neighbour steps
between cells below the limit (the start and goal cells count as passable whatever their slope: the car is
there, or must get there), the path is the shortest such way (``scipy.sparse.csgraph.dijkstra``): the start,
the centres of the cells between, the goal. When no limit connects them there is no path, and the planner
steers for the goal as it does without guidance (the paper's setting).

While driving, the planner's goal is the point ``lookahead_m`` of path length beyond the progress made along
the path (``PathFollower``): the progress is the nearest path point to the vehicle among the path within two
lookaheads ahead of the progress so far, and never goes back. A geometric guide: slope only, no soil, no
vehicle; the same for every method.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from ..errors import ConfigError
from ..worlds.world import World

NEIGHBOURS = ((0, 1), (1, 0), (1, 1), (1, -1))
"""half of the 8-neighbour steps (the graph is undirected)"""


@dataclasses.dataclass(frozen=True)
class GuidanceConfig:
    """How the global path is made and followed (module docstring)."""

    slope_limits_deg: tuple[float, ...] = ()
    """slope limits (deg) tried in order until one connects start and goal (empty: no global path, the planner
    steers straight for the goal)"""
    cell_m: float = 0.5
    """edge of a path cell"""
    percentile: float = 90.0
    """percentile of the 0.1 m slopes inside a cell that rates it"""
    lookahead_m: float = 3.0
    """path length between the progress made and the point the planner steers for"""

    def __post_init__(self) -> None:
        if not all(0 < limit < 90 for limit in self.slope_limits_deg):
            raise ConfigError(f"slope limits must lie in (0, 90) deg, got {self.slope_limits_deg}")
        if not (self.cell_m > 0 and 0 <= self.percentile <= 100 and self.lookahead_m > 0):
            raise ConfigError(f"guidance needs cell_m > 0, percentile in [0, 100], lookahead_m > 0; got {self}")


@dataclasses.dataclass(frozen=True)
class CellGrid:
    """Slope ratings of the cells of a region: ``slopes`` ``(rows, cols)`` in degrees, row = y, col = x; cell
    (0, 0) starts at world sample (``row0``, ``col0``) and spans ``per_cell`` samples each way."""

    slopes: np.ndarray
    row0: int
    col0: int
    per_cell: int
    world_cell_m: float
    half_m: float

    @property
    def step_m(self) -> float:
        return self.per_cell * self.world_cell_m

    def cell_of(self, xy) -> tuple[int, int]:
        """(row, col) of the cell holding world point ``xy`` (clamped to the grid)."""
        col = int((xy[0] + self.half_m) / self.world_cell_m - self.col0) // self.per_cell
        row = int((xy[1] + self.half_m) / self.world_cell_m - self.row0) // self.per_cell
        return min(max(row, 0), self.slopes.shape[0] - 1), min(max(col, 0), self.slopes.shape[1] - 1)

    def centre(self, row: int, col: int) -> tuple[float, float]:
        """World xy of a cell's centre."""
        off = (self.per_cell - 1) / 2
        return (-self.half_m + (self.col0 + col * self.per_cell + off) * self.world_cell_m,
                -self.half_m + (self.row0 + row * self.per_cell + off) * self.world_cell_m)


def cell_slopes(world: World, cell_m: float, percentile: float,
                region: tuple[float, float, float, float] | None = None) -> CellGrid:
    """The ``percentile`` of the 0.1 m slopes in each ``cell_m`` cell of ``region`` (x_min, x_max, y_min, y_max;
    default the whole world)."""
    f = max(1, int(round(cell_m / world.cell_m)))
    x_min, x_max, y_min, y_max = region or (-world.half_m, world.half_m, -world.half_m, world.half_m)
    first = lambda v: max(0, int(math.floor((v + world.half_m) / world.cell_m)))  # noqa: E731
    last = lambda v: min(world.n, int(math.ceil((v + world.half_m) / world.cell_m)) + 1)  # noqa: E731
    r0, c0 = first(y_min), first(x_min)
    rows, cols = max(1, (last(y_max) - r0) // f), max(1, (last(x_max) - c0) // f)
    rows, cols = min(rows, (world.n - r0) // f), min(cols, (world.n - c0) // f)
    block = world.slope_deg()[r0:r0 + rows * f, c0:c0 + cols * f]
    blocks = block.reshape(rows, f, cols, f).transpose(0, 2, 1, 3).reshape(rows, cols, f * f)
    return CellGrid(np.percentile(blocks, percentile, axis=-1), r0, c0, f, world.cell_m, world.half_m)


def passable_graph(ok: np.ndarray, step_m: float) -> tuple[sp.csr_matrix, np.ndarray]:
    """The 8-neighbour graph of the passable cells ``ok`` ``(rows, cols)`` with edge lengths in m, and each
    cell's node index (-1: not passable)."""
    rows, cols = ok.shape
    ids = np.full(ok.shape, -1)
    ids[ok] = np.arange(int(ok.sum()))
    a_all, b_all, lengths = [], [], []
    for di, dj in NEIGHBOURS:
        i = np.arange(rows - di)[:, None]
        j = np.arange(max(0, -dj), cols - max(0, dj))[None, :]
        a, b = ids[i, j], ids[i + di, j + dj]
        both = (a >= 0) & (b >= 0)
        a_all.append(a[both])
        b_all.append(b[both])
        lengths.append(np.full(int(both.sum()), math.hypot(di, dj) * step_m))
    size = int(ok.sum())
    graph = sp.coo_matrix((np.concatenate(lengths), (np.concatenate(a_all), np.concatenate(b_all))), (size, size))
    return graph.tocsr(), ids


def shortest_cells(ok: np.ndarray, start: tuple[int, int], goal: tuple[int, int],
                   step_m: float) -> list[tuple[int, int]] | None:
    """The cells (row, col) of the shortest 8-neighbour way from ``start`` to ``goal`` through passable cells
    ``ok`` (both ends included), or None when they are not connected or an end is not passable."""
    graph, ids = passable_graph(ok, step_m)
    a, b = int(ids[start]), int(ids[goal])
    if a < 0 or b < 0:
        return None
    _, before = dijkstra(graph, directed=False, indices=a, return_predecessors=True)
    if b != a and before[b] < 0:
        return None
    cell_at = np.argwhere(ok)
    way, node = [], b
    while node != a:
        way.append(node)
        node = int(before[node])
    return [tuple(int(v) for v in cell_at[n]) for n in [a] + way[::-1]]


@dataclasses.dataclass(frozen=True)
class GlobalPath:
    """A path ``points`` ``(N, 2)`` world xy from the start to the goal, found under ``limit_deg`` (None: not a
    slope path, a certified route's driven one)."""

    points: np.ndarray
    limit_deg: float | None

    @property
    def length_m(self) -> float:
        return float(np.hypot(*np.diff(self.points, axis=0).T).sum())

    def describe(self) -> dict:
        return {"limit_deg": self.limit_deg, "length_m": round(self.length_m, 3),
                "straight_m": round(float(np.hypot(*(self.points[-1] - self.points[0]))), 3),
                "points": np.round(self.points, 3).tolist()}


def plan_path(world: World, start, goal, config: GuidanceConfig,
              region: tuple[float, float, float, float] | None = None) -> GlobalPath | None:
    """The global path from ``start`` to ``goal`` (xy) inside ``region`` (module docstring), or None when no limit
    connects them (or the config has none)."""
    if not config.slope_limits_deg:
        return None
    grid = cell_slopes(world, config.cell_m, config.percentile, region)
    a, b = grid.cell_of(start), grid.cell_of(goal)
    for limit in config.slope_limits_deg:
        ok = grid.slopes < limit
        ok[a] = ok[b] = True
        cells = shortest_cells(ok, a, b, grid.step_m)
        if cells is not None:
            middle = [grid.centre(*c) for c in cells[1:-1]]
            return GlobalPath(np.array([tuple(start), *middle, tuple(goal)], dtype=np.float64), float(limit))
    return None


class PathFollower:
    """The point the planner steers for along a ``GlobalPath`` (module docstring); one per trial."""

    def __init__(self, path: GlobalPath, lookahead_m: float):
        self.points = path.points
        self.lengths = np.hypot(*np.diff(self.points, axis=0).T)
        self.at = np.concatenate([[0.0], np.cumsum(self.lengths)])
        self.lookahead_m = lookahead_m
        self.progress_m = 0.0

    def point_at(self, s: float) -> np.ndarray:
        """The path point ``s`` m along it (clamped to its ends)."""
        s = min(max(s, 0.0), float(self.at[-1]))
        i = min(int(np.searchsorted(self.at, s, side="right")) - 1, len(self.lengths) - 1)
        t = (s - self.at[i]) / self.lengths[i] if self.lengths[i] > 0 else 0.0
        return self.points[i] + t * (self.points[i + 1] - self.points[i])

    def target(self, xy) -> np.ndarray:
        """The point (2,) to steer for from vehicle position ``xy``; advances the progress."""
        if len(self.lengths) == 0:
            return self.points[-1].copy()
        a, d = self.points[:-1], np.diff(self.points, axis=0)
        squared = np.maximum(self.lengths ** 2, 1e-12)
        t = np.clip(((np.asarray(xy[:2]) - a) * d).sum(-1) / squared, 0.0, 1.0)
        along = self.at[:-1] + t * self.lengths
        gap = np.hypot(*(a + t[:, None] * d - np.asarray(xy[:2])).T)
        window = (self.at[1:] >= self.progress_m) & (self.at[:-1] <= self.progress_m + 2 * self.lookahead_m)
        nearest = int(np.argmin(np.where(window, gap, np.inf)))
        self.progress_m = max(self.progress_m, float(along[nearest]))
        return self.point_at(self.progress_m + self.lookahead_m)
