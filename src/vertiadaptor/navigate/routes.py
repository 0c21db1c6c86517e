"""Start/goal routes of the navigation benchmark (docs/navigation.md).

* **Verti-Bench worlds** (``world.source == "verti-bench"``): the world's own
  start/goal pairs (``World.start_goal``, already multiplied by the importer's
  ``terrain_scale``). Verti-Bench sizes them for a full-size vehicle (120 m
  across the centre of a 129 m world); a pair longer than
  ``RouteConfig.separation_m`` is shrunk about its midpoint to that length,
  keeping its line (for our 1/10-scale car: 120 m -> 40 m, centred on the
  world's centre as in Verti-Bench). Pairs with an endpoint closer than
  ``margin_m`` to the world edge are dropped.
* **Procedural worlds**: routes whose straight line crosses the world's
  hardest region. The difficulty of a 1 m cell is its mean slope in degrees
  plus ``softness_deg`` per softness step of its surface (rigid 0, hard 1,
  medium 2, soft 3); the hardest region is the ``region_m`` x ``region_m``
  box of the highest mean difficulty whose centre ``H`` lies at least
  ``margin_m`` inside the edge. Route k is a segment of length ``d =
  min(separation_m, 0.75 * inner side)`` (inner side = world size - 2
  margin_m) through ``H``, at the k-th of the feasible headings (0 to 180
  degrees in 2.5 degree steps whose chord through ``H`` inside the margin
  holds the segment), evenly spread; the segment is centred on ``H`` where it
  fits and slid along its line until it does otherwise; odd routes run the
  other way.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.ndimage import uniform_filter

from ..errors import ConfigError, InputError
from ..worlds.classes import Hardness
from ..worlds.world import World

HEADINGS = 72
"""candidate headings of procedural routes in [0, pi) (2.5 degree steps)"""


@dataclasses.dataclass(frozen=True)
class RouteConfig:
    """How routes are made (module docstring)."""

    separation_m: float = 40.0
    """start-goal distance (Verti-Bench pairs longer than this are shrunk to it)"""
    margin_m: float = 4.0
    """closest an endpoint may be to the world edge (the simulator ends a run 1 m from it)"""
    region_m: float = 5.0
    """edge of the box whose mean difficulty picks a procedural world's hardest region"""
    softness_deg: float = 5.0
    """difficulty of one softness step, in degrees of slope"""

    def __post_init__(self) -> None:
        if not (self.separation_m > 0 and self.margin_m >= 0 and self.region_m > 0 and self.softness_deg >= 0):
            raise ConfigError(f"route settings must be positive (separation, region) and non-negative "
                              f"(margin, softness); got {self}")


@dataclasses.dataclass(frozen=True)
class Route:
    """One start/goal pair of a world and the yaw the vehicle starts with."""

    world: str
    index: int
    start: tuple[float, float]
    goal: tuple[float, float]
    source: str
    """"verti-bench" (the world's own pair), "hardest-region" (generated) or "certified" (a route set's,
    ``navigate.certify``)"""
    crosses: tuple[float, float] | None = None
    """centre of the hardest region the route crosses (generated routes)"""
    start_yaw: float | None = None
    """start yaw (rad); None (given or left out) becomes the yaw facing the goal"""
    level: str | None = None
    """the route's own difficulty level (a certified route's grade); None: the world's level counts"""
    certified_path: tuple[tuple[float, float], ...] | None = None
    """a certified route's known drivable way: the xy of its certificate's path, then the goal (the privileged
    method's guide, ``methods.privileged_method``); None for other routes"""

    def __post_init__(self) -> None:
        if self.start_yaw is None:
            yaw = math.atan2(self.goal[1] - self.start[1], self.goal[0] - self.start[0])
            object.__setattr__(self, "start_yaw", yaw)

    @property
    def length_m(self) -> float:
        return math.hypot(self.goal[0] - self.start[0], self.goal[1] - self.start[1])

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def difficulty_map(world: World, config: RouteConfig) -> tuple[np.ndarray, np.ndarray]:
    """Difficulty (m, m) of 1 m cells (mean slope in degrees + softness term) and the cell-centre
    coordinates (m,) (the same along x and y)."""
    per = max(1, int(round(1.0 / world.cell_m)))
    slope = world.slope_deg()
    m = (world.n - 1) // per
    block = slope[:m * per, :m * per].reshape(m, per, m, per).mean((1, 3))
    centres = -world.half_m + (np.arange(m) + 0.5) * per * world.cell_m
    yy, xx = np.meshgrid(centres, centres, indexing="ij")
    _, _, hardness = world.surface_at(np.stack([xx, yy], -1))
    softness = np.where(hardness == Hardness.RIGID, 0, hardness.astype(np.int64) + 1)
    return block + config.softness_deg * softness, centres


def hardest_region(world: World, config: RouteConfig) -> tuple[float, float]:
    """Centre (x, y) of the hardest ``region_m`` box at least ``margin_m`` inside the edge."""
    diff, centres = difficulty_map(world, config)
    cell = centres[1] - centres[0] if len(centres) > 1 else 1.0
    box = uniform_filter(diff, size=max(1, int(round(config.region_m / cell))), mode="nearest")
    inner = np.abs(centres) <= world.half_m - config.margin_m
    if not inner.any():
        raise InputError(f"world {world.name} ({world.size_m:.1f} m) has no room inside a {config.margin_m} m margin")
    box = np.where(inner[:, None] & inner[None, :], box, -np.inf)
    i, j = np.unravel_index(int(np.argmax(box)), box.shape)
    return float(centres[j]), float(centres[i])


def _chord(point: np.ndarray, direction: np.ndarray, half: float) -> tuple[float, float]:
    """Parameters (t_min, t_max) of the line point + t direction inside the square |x|, |y| <= half."""
    lo, hi = -math.inf, math.inf
    for p, d in zip(point, direction):
        if abs(d) < 1e-12:
            if abs(p) > half:
                return 0.0, -1.0
            continue
        a, b = (-half - p) / d, (half - p) / d
        lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    return lo, hi


def generated_routes(world: World, count: int, config: RouteConfig) -> list[Route]:
    """``count`` routes crossing the hardest region (module docstring)."""
    half = world.half_m - config.margin_m
    length = min(config.separation_m, 0.75 * 2 * half)
    centre = np.array(hardest_region(world, config))
    feasible = []
    for k in range(HEADINGS):
        theta = math.pi * k / HEADINGS
        direction = np.array([math.cos(theta), math.sin(theta)])
        lo, hi = _chord(centre, direction, half)
        if hi - lo >= length - 1e-9:
            feasible.append((direction, lo, hi))
    picks = np.linspace(0, len(feasible) - 1, count).round().astype(int) if count > 1 else [0]
    routes = []
    for index, pick in enumerate(picks):
        direction, lo, hi = feasible[pick]
        mid = min(max(0.0, lo + length / 2), hi - length / 2)
        a, b = centre + (mid - length / 2) * direction, centre + (mid + length / 2) * direction
        start, goal = (a, b) if index % 2 == 0 else (b, a)
        routes.append(Route(world.name, index, (float(start[0]), float(start[1])), (float(goal[0]), float(goal[1])),
                            "hardest-region", (float(centre[0]), float(centre[1]))))
    return routes


def verti_bench_routes(world: World, count: int, config: RouteConfig) -> list[Route]:
    """The world's own pairs, shrunk about their midpoints to ``separation_m``; the first ``count``
    that keep ``margin_m`` from the edge."""
    routes = []
    limit = world.half_m - config.margin_m
    for pair in world.start_goal[:, :, :2].astype(np.float64):
        mid, span = pair.mean(0), pair[1] - pair[0]
        scale = min(1.0, config.separation_m / max(float(np.hypot(*span)), 1e-12))
        start, goal = mid - scale * span / 2, mid + scale * span / 2
        if max(np.abs(start).max(), np.abs(goal).max()) > limit:
            continue
        routes.append(Route(world.name, len(routes), (float(start[0]), float(start[1])),
                            (float(goal[0]), float(goal[1])), "verti-bench"))
        if len(routes) == count:
            break
    return routes


def world_routes(world: World, count: int, config: RouteConfig | None = None) -> list[Route]:
    """``count`` routes of ``world``: Verti-Bench pairs for imported worlds, else generated ones.
    Raises InputError when an imported world has no usable pair."""
    config = config or RouteConfig()
    if count < 1:
        raise ConfigError(f"need at least one route per world, got {count}")
    if world.source == "verti-bench":
        routes = verti_bench_routes(world, count, config)
        if not routes:
            raise InputError(f"world {world.name} has no start/goal pair {config.margin_m} m inside its edge")
        return [routes[k % len(routes)] for k in range(count)] if len(routes) < count else routes
    return generated_routes(world, count, config)
