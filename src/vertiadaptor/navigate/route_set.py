"""Route sets: a worlds folder's certified routes for one robot, graded, in one schema-versioned file
(docs/navigation.md, "Certified routes").

**Grade.** A certified route's certified path (``certify``) is resampled every ``GradeConfig.step_m`` along
its xy polyline; at those points: ``slope_mean_deg`` / ``slope_max_deg`` (``World.slope_deg`` at the nearest
cell), ``roughness_cm`` (the mean of the local root-mean-square of the height residual from its box mean,
both boxes ``window_m`` rounded to an odd number of cells), ``deformable_share`` (points over a non-rigid
patch) and ``softness`` (mean softness step: rigid 0, hard 1, medium 2, soft 3, as ``routes.difficulty_map``).
The difficulty score is
``slope_mean_deg + roughness_deg_per_cm * roughness_cm + softness_deg * softness``, and the level ``low``
below the first threshold, ``medium`` below the second, else ``high``.

**Thresholds** are the score terciles (``numpy.quantile`` at 1/3 and 2/3, linear) of the routes certified on
*calibration* worlds (training worlds), recorded in the set with the calibration worlds' names and hashes;
grading other worlds with them never changes them.

**File** (``SCHEMA``): ``robot`` (``RobotChoice.describe``), ``certify`` and ``grading`` (its config,
``thresholds``, ``calibration``), ``worlds`` (per world: ``name``, ``content_hash``, ``level``, the
``candidates`` driven, their ``rejected`` causes counted, ``routes``: each ``index``, ``start``,
``start_yaw``, ``goal``, ``grade`` and ``certificate``), and ``hash``, the sha256 of the rest
(:func:`content_hash`), which identifies the set (recorded in each trial's settings).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
from scipy.ndimage import uniform_filter

from .. import validate
from ..errors import ConfigError, InputError
from ..files import read_json
from ..progress import Progress
from ..sim.robots import RobotChoice
from ..worlds.classes import Hardness
from ..worlds.world import LEVELS, World
from .certify import CertifyConfig, certified_route, certify_world
from .routes import Route

SCHEMA = "vertiadaptor.routes/1"
TERCILES = (1 / 3, 2 / 3)


@dataclasses.dataclass(frozen=True)
class GradeConfig:
    """How a certified path is graded (module docstring)."""

    step_m: float = 0.25
    """spacing of the grading points along the path"""
    window_m: float = 1.0
    """edge of the box of the roughness's height residual"""
    roughness_deg_per_cm: float = 1.0
    """score of 1 cm of roughness, in degrees of slope"""
    softness_deg: float = 5.0
    """score of one softness step, in degrees of slope (as routes' ``softness_deg``)"""

    def __post_init__(self) -> None:
        if not (self.step_m > 0 and self.window_m > 0 and self.roughness_deg_per_cm >= 0 and self.softness_deg >= 0):
            raise ConfigError(f"grading needs step_m, window_m > 0 and non-negative weights; got {self}")


def path_points(path_xy: np.ndarray, step_m: float) -> np.ndarray:
    """Points (M, 2) every ``step_m`` along the polyline ``path_xy`` (N, 2), both ends included."""
    seg = np.hypot(*np.diff(path_xy, axis=0).T)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    at = np.append(np.arange(0.0, along[-1], step_m), along[-1])
    return np.stack([np.interp(at, along, path_xy[:, 0]), np.interp(at, along, path_xy[:, 1])], -1)


class TerrainMaps:
    """A world's slope (deg) and roughness (m) maps, computed once for every route graded on it."""

    def __init__(self, world: World, config: GradeConfig):
        self.world, self.config = world, config
        self.slope = world.slope_deg()
        size = 2 * int(round(config.window_m / world.cell_m / 2)) + 1  # odd: centred on its cell
        h = world.heights.astype(np.float64)
        residual = h - uniform_filter(h, size=size, mode="nearest")
        self.roughness = np.sqrt(np.maximum(uniform_filter(residual ** 2, size=size, mode="nearest"), 0.0))

    def _cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = self.world
        ij = np.clip(np.rint((xy + w.half_m) / w.cell_m).astype(np.int64), 0, w.n - 1)
        return ij[:, 1], ij[:, 0]

    def grade(self, path_xy: np.ndarray) -> dict:
        """The features and score of a path (N, 2) (module docstring)."""
        cfg = self.config
        xy = path_points(np.asarray(path_xy, np.float64), cfg.step_m)
        i, j = self._cells(xy)
        slope, rough = self.slope[i, j], self.roughness[i, j]
        _, _, hardness = self.world.surface_at(xy)
        softness = np.where(hardness == Hardness.RIGID, 0, hardness.astype(np.int64) + 1)
        features = {"slope_mean_deg": float(slope.mean()), "slope_max_deg": float(slope.max()),
                    "roughness_cm": float(100 * rough.mean()),
                    "deformable_share": float((hardness != Hardness.RIGID).mean()), "softness": float(softness.mean())}
        score = (features["slope_mean_deg"] + cfg.roughness_deg_per_cm * features["roughness_cm"]
                 + cfg.softness_deg * features["softness"])
        return {**features, "score": float(score)}


def thresholds(scores: list[float]) -> list[float]:
    """The score terciles of the calibration routes; InputError without any."""
    if not scores:
        raise InputError("no route was certified on the calibration worlds: nothing to take the grade thresholds "
                         "from (more candidates, a shorter length_m, or other worlds)",
                         field=("candidates", "length_m"))
    return [float(q) for q in np.quantile(np.asarray(scores, np.float64), TERCILES)]


def level_of(score: float, cuts: list[float]) -> str:
    """``low`` below ``cuts[0]``, ``medium`` below ``cuts[1]``, else ``high``."""
    return LEVELS[int(np.searchsorted(np.asarray(cuts), score, side="right"))]


def content_hash(route_set: dict) -> str:
    """sha256 (hex, 16 chars) of a route set's content without its ``hash``."""
    body = {k: v for k, v in route_set.items() if k != "hash"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class RouteSet:
    """A route-set file, read and checked: its ``hash``, ``robot`` and each world's (content hash, routes)."""

    path: Path
    hash: str
    robot: dict
    worlds: dict[str, tuple[str, list[Route]]]

    def certified_none_on(self, world: World) -> bool:
        """Whether the set holds this very ``world`` (its content hash) with no certified route: the certification
        found none this robot could drive, so the benchmark leaves the world out (``benchmark.uncertified``)."""
        recorded = self.worlds.get(world.name)
        return recorded is not None and recorded[0] == world.content_hash() and not recorded[1]

    def routes_for(self, world: World, count: int) -> list[Route]:
        """``count`` routes of ``world`` (its certified ones repeated in order when it has fewer); InputError when
        the set lacks the world, holds another version of it or has no route on it."""
        if world.name not in self.worlds:
            raise InputError(f"has no routes for world {world.name}", self.path)
        recorded, routes = self.worlds[world.name]
        if recorded != world.content_hash():
            raise InputError(f"its routes of world {world.name} were certified on content hash {recorded}, the "
                             f"world given has {world.content_hash()}", self.path)
        if not routes:
            raise InputError(f"has no certified route on world {world.name}", self.path)
        return [routes[k % len(routes)] for k in range(count)]


def _check_route(entry: object, field: str, world: str, path: Path) -> Route:
    validate.mapping(entry, field, path)
    validate.has_keys(entry, ("index", "start", "start_yaw", "goal", "grade", "certificate"), field, path)
    index = validate.integer(entry["index"], f"{field}.index", path, at_least=0)
    start = validate.vector(entry["start"], f"{field}.start", path, length=2)
    goal = validate.vector(entry["goal"], f"{field}.goal", path, length=2)
    yaw = validate.number(entry["start_yaw"], f"{field}.start_yaw", path)
    grade = validate.mapping(entry["grade"], f"{field}.grade", path)
    validate.number(grade.get("score"), f"{field}.grade.score", path)
    if grade.get("level") not in LEVELS:
        raise InputError(f"{field}.grade.level must be one of {', '.join(LEVELS)}, got {grade.get('level')!r}", path)
    cert = validate.mapping(entry["certificate"], f"{field}.certificate", path)
    validate.has_keys(cert, ("robot", "world", "world_hash", "policy", "noise_seed", "start", "goal",
                             "steps_to_arrival", "path"), f"{field}.certificate", path)
    at = validate.vector(cert["start"], f"{field}.certificate.start", path, length=3)
    if cert["world"] != world or at != [*start, yaw] or validate.vector(
            cert["goal"], f"{field}.certificate.goal", path, length=2) != goal:
        raise InputError(f"{field}: the route's world, start, start_yaw or goal differ from its certificate's", path)
    validate.integer(cert["steps_to_arrival"], f"{field}.certificate.steps_to_arrival", path, at_least=0)
    if not isinstance(cert["path"], list) or not cert["path"]:
        raise InputError(f"{field}.certificate.path must be a non-empty list of poses", path)
    for i, pose in enumerate(cert["path"]):
        validate.vector(pose, f"{field}.certificate.path[{i}]", path, length=6)
    return certified_route(cert, index, grade["level"])


def read_route_set(path: str | Path) -> tuple[dict, RouteSet]:
    """A route-set file's content and its checked :class:`RouteSet`; InputError naming the file and the field
    on a wrong schema, a missing or malformed field, or a hash that does not match the content."""
    path = Path(path)
    data = validate.mapping(read_json(path), "route set", path)
    if data.get("schema") != SCHEMA:
        raise InputError(f"schema must be {SCHEMA!r}, got {data.get('schema')!r}", path)
    validate.has_keys(data, ("hash", "robot", "certify", "grading", "worlds"), "route set", path)
    validate.config(CertifyConfig, data["certify"], "certify", path)
    grading = validate.mapping(data["grading"], "grading", path)
    validate.vector(grading.get("thresholds"), "grading.thresholds", path, length=2)
    worlds = {}
    validate.config(GradeConfig, grading.get("config"), "grading.config", path)
    if not isinstance(data["worlds"], list):
        raise InputError(f"worlds must be a list, got {type(data['worlds']).__name__}", path)
    for w, entry in enumerate(data["worlds"]):
        field = f"worlds[{w}]"
        validate.has_keys(validate.mapping(entry, field, path), ("name", "content_hash", "routes"), field, path)
        name = validate.text(entry["name"], f"{field}.name", path)
        if not isinstance(entry["routes"], list):
            raise InputError(f"{field}.routes must be a list, got {type(entry['routes']).__name__}", path)
        routes = [_check_route(r, f"{field}.routes[{k}]", name, path) for k, r in enumerate(entry["routes"])]
        worlds[name] = (validate.text(entry["content_hash"], f"{field}.content_hash", path), routes)
    if data["hash"] != content_hash(data):
        raise InputError(f"hash: {data['hash']!r} does not match the file's content ({content_hash(data)}); the file "
                         "was changed after it was written", path)
    return data, RouteSet(path, data["hash"], validate.mapping(data["robot"], "robot", path), worlds)


def load_route_set(path: str | Path) -> RouteSet:
    """The checked route set of a file (:func:`read_route_set`)."""
    return read_route_set(path)[1]


def _graded_entry(world: World, robot: RobotChoice, certify: CertifyConfig, grade: GradeConfig, count: int) -> dict:
    """``certify.certify_world`` of ``world`` (the robot ``robot`` gives it) with each certificate's grade features
    and score (no level yet)."""
    entry = certify_world(world, robot.for_world(world, world.seed), certify, count)
    maps = TerrainMaps(world, grade)
    entry["graded"] = [maps.grade(np.array(c["path"])[:, :2]) for c in entry["certificates"]]
    return entry


def _calibration_from(path: Path, grade: GradeConfig) -> tuple[list[float], dict]:
    """The thresholds and calibration record of the route-set file ``path``; InputError when it graded with other
    settings."""
    data, _ = read_route_set(path)
    if data["grading"]["config"] != dataclasses.asdict(grade):
        raise InputError(f"grading.config: graded with {data['grading']['config']}, here "
                         f"{dataclasses.asdict(grade)}; its thresholds mean another score", path)
    return list(data["grading"]["thresholds"]), {**data["grading"]["calibration"], "route_set": data["hash"]}


def build_route_set(worlds: list[World], robot: RobotChoice, count: int, certify: CertifyConfig, grade: GradeConfig,
                    calibrate_on: list[World] | None = None, thresholds_from: Path | None = None,
                    progress: Progress | None = None) -> dict:
    """The route-set content (module docstring) of ``worlds`` for ``robot`` (``sim.robots.parse_robot``: a name,
    file or random[:RANGES], one draw a world as the benchmark draws it): up to ``count`` certified routes a world,
    graded with the terciles of the routes certified on ``calibrate_on`` (a world also among ``worlds`` is
    certified once) or the thresholds of the route-set file ``thresholds_from``."""
    if (calibrate_on is None) == (thresholds_from is None):
        raise ConfigError("give the grade thresholds' source: calibrate_on (training worlds) or thresholds (a "
                          "route-set file)", field=("calibrate_on", "thresholds"))
    if count < 1:
        raise ConfigError(f"routes_per_world must be >= 1, got {count}", field="routes_per_world")
    progress = progress or Progress("routes", "world", enabled=False)
    progress.start(len(worlds) + len(calibrate_on or []))
    done: dict[str, dict] = {}

    def entry_of(world: World) -> dict:
        key = world.content_hash()
        if key not in done:
            done[key] = _graded_entry(world, robot, certify, grade, count)
            progress.note(f"{world.name}: {done[key]['certified']} of {done[key]['candidates']} candidates certified")
        progress.advance(1)
        return done[key]

    if calibrate_on is not None:
        calibration_entries = [entry_of(w) for w in calibrate_on]
        cuts = thresholds([g["score"] for e in calibration_entries for g in e["graded"]])
        calibration = {"worlds": [{"name": e["name"], "content_hash": e["content_hash"], "routes": e["certified"]}
                                  for e in calibration_entries],
                       "routes": sum(e["certified"] for e in calibration_entries), "quantiles": list(TERCILES)}
    else:
        cuts, calibration = _calibration_from(Path(thresholds_from), grade)
    listed = []
    for world in worlds:
        entry = entry_of(world)
        routes = [{"index": k, "start": c["start"][:2], "start_yaw": c["start"][2], "goal": c["goal"],
                   "grade": {**g, "level": level_of(g["score"], cuts)}, "certificate": c}
                  for k, (c, g) in enumerate(zip(entry["certificates"], entry["graded"]))]
        listed.append({**{k: entry[k] for k in ("name", "content_hash", "level", "candidates", "certified",
                                                "rejected")}, "routes": routes})
    progress.close()
    body = {"schema": SCHEMA, "robot": robot.describe(), "certify": dataclasses.asdict(certify),
            "grading": {"config": dataclasses.asdict(grade), "thresholds": cuts, "calibration": calibration},
            "worlds": listed}
    return {**body, "hash": content_hash(body)}
