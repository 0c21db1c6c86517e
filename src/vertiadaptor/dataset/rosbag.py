"""A real robot's drive from ROS 1 / ROS 2 bags, resampled into the store's episode format (docs/data.md).

Bags are read with the pure-Python ``rosbags`` package (no ROS install): ROS 1 ``.bag`` files, ROS 2 bag
folders (``metadata.yaml``) and, where ``rosbags`` reads them, single ``.mcap`` / ``.db3`` files.

- Poses (``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped``): position and quaternion ->
  ``[x, y, z, roll, pitch, yaw]`` (ZYX, ``frames.quat_to_euler_zyx``), moved into the world's frame by
  ``odom_origin`` (``frames.compose_body_delta``). Forward speed: Odometry's
  ``twist.twist.linear.x`` (the child, i.e. body, frame); for PoseStamped the finite differences of the
  resampled positions (central inside, one-sided at the ends) projected on the body x axis.
- Commands (``geometry_msgs/msg/Twist``, ``TwistStamped``, ``ackermann_msgs/msg/AckermannDriveStamped``):
  ``steer = clip(steer_scale * (angular.z | steering_angle), -1, 1)``, or for a Twist with ``wheelbase_m`` the
  Ackermann relation :func:`ackermann_steer`; ``speed = speed_scale * (linear.x | speed)``, each held until the
  next one (zero-order hold).
- Time: a message's header stamp; a topic without headers (Twist) or whose stamps are all zero uses the bag's
  record time. Stamps must increase strictly on each topic.
- Resampling: the uniform grid ``t_k = a + k dt`` of the store's ``dt_s`` over each time span where both
  streams run without a gap longer than ``gap_s``; positions interpolated linearly, roll, pitch and yaw each
  unwrapped over the stream, interpolated linearly and wrapped. Pieces shorter than :data:`MIN_STEPS` steps are
  dropped and reported; a bag whose pieces add up to more than :data:`MAX_BAG_STEPS` steps is refused before any
  grid is made.
- Terrain from an elevation topic (``grid_map_msgs/msg/GridMap`` layer ``elevation``, or a
  ``nav_msgs/msg/OccupancyGrid`` whose values are heights in units of ``grid_height_scale`` metres): the last
  grid of the bag becomes a World centred on the grid (poses shifted by the grid centre, recorded as
  ``origin_m``), unknown cells filled with the nearest known height, every patch :data:`NEUTRAL_CLASS` with its
  default friction, the level from the mean slope (:func:`level_from_slope`).
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro
from scipy import ndimage

from .. import validate
from ..errors import ConfigError, InputError
from ..files import check_name, read_yaml
from ..frames import compose_body_delta, quat_to_euler_zyx, wrap_angle
from ..resume import differences
from ..worlds.classes import CLASSES, Hardness
from ..worlds.world import MAX_CELL_M, MIN_SIZE_M, World, check_grid
from .store import MAX_POSITION_M, DatasetStore, Episode, check_episode_arrays

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ACKERMANN = "ackermann_msgs/msg/AckermannDriveStamped"
GRID_MAP = "grid_map_msgs/msg/GridMap"
OCCUPANCY = "nav_msgs/msg/OccupancyGrid"
POSE_TYPES = (ODOMETRY, POSE_STAMPED)
COMMAND_TYPES = (TWIST, TWIST_STAMPED, ACKERMANN)
GRID_TYPES = (GRID_MAP, OCCUPANCY)
MIN_STEPS = 2
"""the fewest transitions an imported episode has; shorter pieces are dropped"""
NEUTRAL_CLASS = 2
"""the class of every patch of a world built from an elevation grid: dirt (rigid, friction 0.6), the middle of
the rigid classes' frictions; its semantic patches show one uniform dirt colour"""
LEVEL_SLOPE_DEG = (5.5, 13.0)
"""mean-slope limits (deg) between low / medium / high: midway between the procedural levels' targets (3, 8, 18)"""
MAX_BAG_STEPS = 1_000_000
"""the most resampled steps one bag may give (27.8 h of driving at 0.1 s): a few poses hours apart joined by a
large ``gap_s`` would otherwise ask for a grid of billions of steps"""
GRID_PATCH_M = 8.0
MIN_STEER_SPEED_MPS = 0.05
"""below this commanded speed a Twist's yaw rate says nothing about the steering angle (atan(L omega / v) is
undefined at v = 0): ``--wheelbase-m`` holds the previous command's steer"""
CLIPPED_WARN_SHARE = 0.05
"""an episode with more of its steering commands at the +-1 limit than this share is reported (``steer_clipped``)"""
_NS = 1_000_000_000

_MSG_DEFINITIONS = {
    "ackermann_msgs/msg/AckermannDrive": "float32 steering_angle\nfloat32 steering_angle_velocity\nfloat32 speed\n"
                                         "float32 acceleration\nfloat32 jerk\n",
    ACKERMANN: "std_msgs/Header header\nackermann_msgs/AckermannDrive drive\n",
    "grid_map_msgs/msg/GridMapInfo": "float64 resolution\nfloat64 length_x\nfloat64 length_y\n"
                                     "geometry_msgs/Pose pose\n",
    GRID_MAP: "std_msgs/Header header\ngrid_map_msgs/GridMapInfo info\nstring[] layers\nstring[] basic_layers\n"
              "std_msgs/Float32MultiArray[] data\nuint16 outer_start_index\nuint16 inner_start_index\n",
}
"""the ROS 2 definitions of the message types that ``rosbags`` does not ship"""


@dataclass(frozen=True)
class ImportConfig:
    """Which topics carry the drive and how commands map to the store's ``[steer, speed]``."""

    odom_topic: str
    """topic of the poses (nav_msgs/msg/Odometry or geometry_msgs/msg/PoseStamped)"""
    cmd_topic: str
    """topic of the commands (geometry_msgs/msg/Twist, TwistStamped or ackermann_msgs/msg/AckermannDriveStamped)"""
    elevation_topic: str = ""
    """topic of elevation grids (grid_map_msgs/msg/GridMap layer elevation, nav_msgs/msg/OccupancyGrid): the
    last grid of each bag becomes its world (instead of --world)"""
    steer_scale: float = 1.0
    """steer = clip(S * (angular.z | steering_angle), -1, 1) (without --wheelbase-m)"""
    wheelbase_m: Annotated[float | None, tyro.conf.arg(help_behavior_hint="(default: the linear --steer-scale)")] = None
    """a Twist's yaw rate omega to the steering angle of a car of this wheelbase (m): steer = clip(atan(L omega / v)
    / max steer, -1, 1), v the commanded speed; below 0.05 m/s the previous steer is held"""
    max_steer_deg: Annotated[float | None, tyro.conf.arg(help_behavior_hint="(default: the --robot's)")] = None
    """the robot's steering limit (deg) that --wheelbase-m divides by"""
    speed_scale: float = 1.0
    """speed = V * (linear.x | speed) (m/s)"""
    odom_origin: Annotated[tuple[float, float, float], tyro.conf.arg(metavar="X Y YAW_DEG")] = (0.0, 0.0, 0.0)
    """the pose of the odometry frame in the world's frame (the map -> odom transform): x, y (m) and yaw (deg);
    every pose is moved by it before it is matched to the world"""
    gap_s: float = 0.5
    """a pause longer than this (s) in either stream splits the drive into episodes"""
    grid_height_scale: float = 0.01
    """metres per unit of an OccupancyGrid's values (unknown, -1, is filled from the nearest known cell)"""

    def __post_init__(self):
        for flag, value in (("--steer-scale", self.steer_scale), ("--speed-scale", self.speed_scale),
                            ("--gap-s", self.gap_s), ("--grid-height-scale", self.grid_height_scale),
                            ("--wheelbase-m", self.wheelbase_m)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{flag} must be a positive number, got {value}")
        x, y, yaw = self.odom_origin
        if not (all(map(math.isfinite, self.odom_origin)) and max(abs(x), abs(y)) <= MAX_POSITION_M
                and abs(yaw) <= 180):
            raise ConfigError(f"--odom-origin takes x and y within {MAX_POSITION_M:g} m and a yaw within 180 deg, "
                              f"got {x:g} {y:g} {yaw:g}")
        if self.max_steer_deg is not None and not 0 < self.max_steer_deg < 90:
            raise ConfigError(f"--max-steer-deg must be in (0, 90) deg, got {self.max_steer_deg}")
        if self.wheelbase_m is None and self.max_steer_deg is not None:
            raise ConfigError("--max-steer-deg is the steering limit --wheelbase-m divides by; give both")
        if self.wheelbase_m is not None and self.steer_scale != 1.0:
            raise ConfigError("give one of --wheelbase-m (the Ackermann relation) and --steer-scale (linear)")
        if not self.odom_topic or not self.cmd_topic:
            raise ConfigError("--odom-topic and --cmd-topic are required")

    def with_robot_limit(self, max_steer_rad: float | None) -> ImportConfig:
        """This config with --max-steer-deg set from the robot's steering limit ``max_steer_rad`` (None: no robot
        given) where --wheelbase-m needs it and --max-steer-deg was not given."""
        if self.wheelbase_m is None or self.max_steer_deg is not None or max_steer_rad is None:
            return self
        return replace(self, max_steer_deg=math.degrees(max_steer_rad))

    def steering_limit_rad(self) -> float:
        """The steering limit (rad) --wheelbase-m divides by; ConfigError if neither it nor a robot gave one."""
        if self.max_steer_deg is None:
            raise ConfigError("--wheelbase-m needs the robot's steering limit: give --max-steer-deg or --robot")
        return math.radians(self.max_steer_deg)

    def record(self) -> dict:
        """JSON-able settings an episode records (a re-import must repeat them); the Ackermann relation's settings
        and the odometry origin only when given, so that episodes imported before they existed still resume."""
        steering = ({} if self.wheelbase_m is None else
                    {"wheelbase_m": self.wheelbase_m, "max_steer_deg": self.max_steer_deg})
        origin = {"odom_origin": list(self.odom_origin)} if any(self.odom_origin) else {}
        return {"odom_topic": self.odom_topic, "cmd_topic": self.cmd_topic, "elevation_topic": self.elevation_topic,
                "steer_scale": self.steer_scale, "speed_scale": self.speed_scale, "gap_s": self.gap_s,
                "grid_height_scale": self.grid_height_scale, **steering, **origin}

    def origin_pose(self) -> np.ndarray:
        """(6,) the odometry frame's pose in the world's frame ``[x, y, 0, 0, 0, yaw]`` (rad)."""
        x, y, yaw_deg = self.odom_origin
        return np.array([x, y, 0.0, 0.0, 0.0, math.radians(yaw_deg)])


@dataclass
class Stream:
    """Messages of one topic: stamps ``t_ns`` (N,) int64, ``values`` (N, D) float64, message ``type``."""

    t_ns: np.ndarray
    values: np.ndarray
    type: str


@dataclass
class Grid:
    """An elevation grid on the World convention: ``heights`` (rows = y ascending, cols = x ascending) with
    NaN for unknown cells, ``res_m`` the cell size, ``centre_m`` (2,) the bag-frame xy of the middle cell."""

    heights: np.ndarray
    res_m: float
    centre_m: np.ndarray


@dataclass
class BagDrive:
    """A bag's drive: poses (N, 7) ``[x, y, z, roll, pitch, yaw, speed]`` (speed NaN without a twist), raw
    commands (M, 2) ``[angular.z | steering_angle, linear.x | speed]``, the last elevation grid (or None)."""

    path: Path
    pose: Stream
    command: Stream
    grid: Grid | None


@functools.cache
def typestore():
    """ROS 2's latest types plus :data:`_MSG_DEFINITIONS`: what bags without definitions are read with."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    store = get_typestore(Stores.LATEST)
    for name, text in _MSG_DEFINITIONS.items():
        store.register(get_types_from_msg(text, name))
    return store


def bag_paths(inputs: list[Path]) -> list[Path]:
    """The bags named by ``inputs``: ``.bag``, ``.mcap``, ``.db3`` files, ROS 2 bag folders (``metadata.yaml``)
    and folders of ROS 1 bags (each ``*.bag`` in it, sorted)."""
    out = []
    for p in inputs:
        if p.is_dir() and not (p / "metadata.yaml").exists():
            found = sorted(p.glob("*.bag"))
            if not found:
                raise InputError("neither a ROS 2 bag (no metadata.yaml) nor a folder of ROS 1 .bag files", p)
            out += found
        elif p.is_dir() or (p.is_file() and p.suffix in (".bag", ".mcap", ".db3")):
            out.append(p)
        else:
            raise InputError("no such bag (a .bag / .mcap / .db3 file or a ROS 2 bag folder)", p)
    return out


def bag_name(path: Path) -> str:
    """A store-safe name of the bag (its file or folder name without the suffix, other characters as ``_``)."""
    stem = path.name[:-len(path.suffix)] if path.is_file() and path.suffix else path.name
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", stem).lstrip("._-")[:100]
    return check_name(safe or "bag", "bag name", path)


def _stamp_ns(msg, bag_ns: int) -> int:
    header = getattr(msg, "header", None)
    if header is None:
        return bag_ns
    return int(header.stamp.sec) * _NS + int(header.stamp.nanosec)


def _pose_row(msg, type_: str) -> list[float]:
    """``[x, y, z, qw, qx, qy, qz, forward speed | NaN]`` of a pose message."""
    pose = msg.pose.pose if type_ == ODOMETRY else msg.pose
    p, q = pose.position, pose.orientation
    speed = msg.twist.twist.linear.x if type_ == ODOMETRY else math.nan
    return [p.x, p.y, p.z, q.w, q.x, q.y, q.z, speed]


def _command_row(msg, type_: str) -> list[float]:
    """``[angular.z | steering_angle, linear.x | speed]`` of a command message."""
    if type_ == ACKERMANN:
        return [msg.drive.steering_angle, msg.drive.speed]
    twist = msg.twist if type_ == TWIST_STAMPED else msg
    return [twist.angular.z, twist.linear.x]


def _grid(msg, type_: str, scale: float, path: Path) -> Grid:
    """The elevation grid of a GridMap (layer ``elevation``) or OccupancyGrid message."""
    if type_ == OCCUPANCY:
        info = msg.info
        if len(msg.data) != info.width * info.height:
            raise InputError(f"the occupancy grid holds {len(msg.data)} values, not its {info.height} x {info.width} "
                             "cells", path)
        h = np.asarray(msg.data, np.float64).reshape(info.height, info.width)
        h = np.where(h < 0, np.nan, h * scale)
        res, o = float(info.resolution), info.origin
        yaw = float(quat_to_euler_zyx(np.array([o.orientation.w, o.orientation.x, o.orientation.y,
                                                o.orientation.z]))[2])
        centre = np.array([o.position.x + info.width * res / 2, o.position.y + info.height * res / 2])
    else:
        if "elevation" not in msg.layers:
            raise InputError(f"the grid map has no layer 'elevation' (layers: {', '.join(msg.layers)})", path)
        if len(msg.data) != len(msg.layers):
            raise InputError(f"the grid map has {len(msg.layers)} layers but data for {len(msg.data)}", path)
        array = msg.data[list(msg.layers).index("elevation")]
        dims = {d.label: int(d.size) for d in array.layout.dim}
        if sorted(dims) != ["column_index", "row_index"]:
            raise InputError(f"the elevation layer's dimensions are {sorted(dims)}, not column_index and row_index",
                             path)
        rows, cols = dims["row_index"], dims["column_index"]
        data = np.asarray(array.data, np.float64)
        if rows * cols != data.size:
            raise InputError(f"the elevation layer holds {data.size} values, not {rows} x {cols}", path)
        column_major = array.layout.dim[0].label == "column_index"
        m = data.reshape(cols, rows).T if column_major else data.reshape(rows, cols)  # (x index, y index)
        m = np.roll(m, (-int(msg.outer_start_index), -int(msg.inner_start_index)), axis=(0, 1))
        h = m[::-1, ::-1].T  # grid_map's index grows towards -x (rows) and -y (columns)
        info = msg.info
        res, o = float(info.resolution), info.pose
        yaw = float(quat_to_euler_zyx(np.array([o.orientation.w, o.orientation.x, o.orientation.y,
                                                o.orientation.z]))[2])
        centre = np.array([o.position.x, o.position.y])
        if abs(info.length_x - rows * res) > res / 2 or abs(info.length_y - cols * res) > res / 2:
            raise InputError(f"the grid map's lengths ({info.length_x:g} x {info.length_y:g} m) are not its "
                             f"{rows} x {cols} cells of {res:g} m", path)
    if abs(yaw) > 1e-6:
        raise InputError(f"the elevation grid is rotated ({math.degrees(yaw):.3g} deg yaw); only grids aligned "
                         "with their frame's axes are read", path)
    if not 0 < res <= MAX_CELL_M:
        raise InputError(f"the elevation grid's cells are {res:g} m; they must be in (0, {MAX_CELL_M:g}] m", path)
    if not np.isfinite(h).any():
        raise InputError("the elevation grid has no known cell", path)
    return Grid(h, res, centre)


def read_bag(path: Path, cfg: ImportConfig) -> BagDrive:
    """Every pose, command and (the last) elevation grid of the bag at ``path``; InputError naming the bag on a
    missing topic, a message type the topic may not carry, or stamps that do not increase."""
    from rosbags.highlevel import AnyReader
    wanted = {cfg.odom_topic: ("poses", POSE_TYPES), cfg.cmd_topic: ("commands", COMMAND_TYPES)}
    if cfg.elevation_topic:
        wanted[cfg.elevation_topic] = ("elevation grids", GRID_TYPES)
    if len(wanted) < 2 + bool(cfg.elevation_topic):
        raise ConfigError("--odom-topic, --cmd-topic and --elevation-topic must be different topics")
    if path.is_dir():
        read_yaml(path / "metadata.yaml")  # what rosbags reads, with this project's bounds and one-line errors
    try:
        with AnyReader([path], default_typestore=typestore()) as reader:
            topics = reader.topics
            for topic, (what, types) in wanted.items():
                if topic not in topics:
                    have = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(topics.items())) or "none"
                    raise InputError(f"no topic {topic} (the bag's topics: {have})", path)
                msgtype = topics[topic].msgtype
                if msgtype not in types:
                    raise InputError(f"topic {topic} carries {msgtype}, not {what} ({', '.join(types)})", path)
            missing = {k: v for k, v in typestore().fielddefs.items() if k not in reader.typestore.fielddefs}
            reader.typestore.register(missing)  # types the bag defines for none of its topics
            rows: dict[str, list] = {t: [] for t in wanted}
            stamps: dict[str, list] = {t: [] for t in wanted}
            for connection, bag_ns, raw in reader.messages([c for c in reader.connections if c.topic in wanted]):
                msg = reader.deserialize(raw, connection.msgtype)
                stamps[connection.topic].append((_stamp_ns(msg, bag_ns), bag_ns))
                rows[connection.topic].append((msg, connection.msgtype))
    except InputError:
        raise
    except Exception as e:  # rosbags' reader errors, and what its parsers raise on damaged bytes (KeyError, ...)
        raise InputError(f"unreadable bag ({type(e).__name__}: {e})", path) from None
    streams = {}
    for topic in (cfg.odom_topic, cfg.cmd_topic):
        if not rows[topic]:
            raise InputError(f"topic {topic} holds no messages", path)
        type_ = rows[topic][0][1]
        t = np.array(stamps[topic], np.int64)
        t = t[:, 1] if (t[:, 0] == 0).all() else t[:, 0]
        back = np.flatnonzero(np.diff(t) <= 0)
        if len(back):
            i = int(back[0]) + 1
            raise InputError(f"topic {topic}: time stamps do not increase at message {i} ({t[i] / _NS:.9f} s after "
                             f"{t[i - 1] / _NS:.9f} s)", path)
        to_row = _pose_row if topic == cfg.odom_topic else _command_row
        streams[topic] = Stream(t, np.array([to_row(m, ty) for m, ty in rows[topic]], np.float64), type_)
    grid = None
    if cfg.elevation_topic:
        if not rows[cfg.elevation_topic]:
            raise InputError(f"topic {cfg.elevation_topic} holds no grid", path)
        grid = _grid(*rows[cfg.elevation_topic][-1], cfg.grid_height_scale, path)
    pose = streams[cfg.odom_topic]
    q = pose.values[:, 3:7]
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if not (np.isfinite(pose.values[:, :7]).all() and (norm > 0).all()):
        raise InputError(f"topic {cfg.odom_topic}: poses with non-finite values or a zero quaternion", path)
    odom = np.concatenate([pose.values[:, :3], quat_to_euler_zyx(q / norm)], 1)
    placed = compose_body_delta(cfg.origin_pose(), odom)  # a rotation about z: roll and pitch are unchanged
    pose = Stream(pose.t_ns, np.concatenate([placed, pose.values[:, 7:]], 1), pose.type)
    return BagDrive(path, pose, streams[cfg.cmd_topic], grid)


def spans(t_ns: np.ndarray, gap_ns: int) -> np.ndarray:
    """(K, 2) int64 ``[start, end]`` of the runs of stamps ``t_ns`` (N,) with no step longer than ``gap_ns``
    (a lone message is a span of length 0)."""
    cut = np.flatnonzero(np.diff(t_ns) > gap_ns)
    return np.stack([t_ns[np.r_[0, cut + 1]], t_ns[np.r_[cut, len(t_ns) - 1]]], 1)


def intersect(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 2) overlaps of two sorted lists of disjoint spans (Ka, 2), (Kb, 2)."""
    out = []
    for lo_a, hi_a in a:
        for lo_b, hi_b in b:
            lo, hi = max(lo_a, lo_b), min(hi_a, hi_b)
            if lo <= hi:
                out.append((lo, hi))
    return np.array(out, np.int64).reshape(-1, 2)


def interpolate_poses(t_ns: np.ndarray, pose: np.ndarray, grid_ns: np.ndarray) -> np.ndarray:
    """Poses (N, 6) at stamps (N,) -> (G, 6) at ``grid_ns`` (G,) within them: positions linear, each angle
    unwrapped over the stream, linear, wrapped to (-pi, pi]."""
    t, g = (t_ns - t_ns[0]) / _NS, (grid_ns - t_ns[0]) / _NS
    angles = np.unwrap(pose[:, 3:6], axis=0)
    out = np.stack([np.interp(g, t, col) for col in (*pose[:, :3].T, *angles.T)], 1)
    out[:, 3:] = wrap_angle(out[:, 3:])
    return out


def hold(t_ns: np.ndarray, values: np.ndarray, grid_ns: np.ndarray) -> np.ndarray:
    """Zero-order hold: (N, D) values at stamps (N,) -> (G, D), the last value stamped at or before each of
    ``grid_ns`` (G,) (none before the first stamp may be asked for)."""
    return values[np.searchsorted(t_ns, grid_ns, side="right") - 1]


def ackermann_steer(yaw_rate: np.ndarray, speed: np.ndarray, wheelbase_m: float, max_steer_rad: float) -> np.ndarray:
    """(M,) steer fractions (not clipped) of (M,) Twist yaw rates (rad/s) at (M,) commanded speeds (m/s):
    ``atan(L omega / v) / max_steer_rad``, the steering angle of a car of wheelbase ``L`` (bicycle model, reversing
    included) over its limit. Where ``|v| < MIN_STEER_SPEED_MPS`` the previous command's steer is held (0 before
    the first moving command)."""
    moving = np.abs(speed) >= MIN_STEER_SPEED_MPS
    steer = np.arctan(wheelbase_m * yaw_rate / np.where(moving, speed, 1.0)) / max_steer_rad
    last = np.maximum.accumulate(np.where(moving, np.arange(len(speed)), -1))
    return np.where(last >= 0, steer[np.maximum(last, 0)], 0.0)


def forward_speed(pose: np.ndarray, dt_s: float) -> np.ndarray:
    """(T+1, 6) poses -> (T+1,) speed along the body x axis from finite differences of the positions
    (central inside, one-sided at the ends)."""
    v = np.gradient(pose[:, :3], dt_s, axis=0)
    pitch, yaw = pose[:, 4], pose[:, 5]
    axis = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), -np.sin(pitch)], 1)
    return (v * axis).sum(1)


@dataclass
class Piece:
    """Span ``index`` of a drive resampled: ``start_ns`` its first grid stamp, ``pose`` (T+1, 6), ``control``
    (T, 2), ``speed_mps`` (T+1,)."""

    index: int
    start_ns: int
    pose: np.ndarray
    control: np.ndarray
    speed_mps: np.ndarray


def resample(drive: BagDrive, cfg: ImportConfig, dt_s: float) -> tuple[list[Piece], list[dict]]:
    """The drive on the ``dt_s`` grid, one piece a span where both streams run without a gap longer than
    ``gap_s``; returns the pieces of at least :data:`MIN_STEPS` steps and, for the others, ``{start_s, end_s,
    steps}`` (with the bag and the piece index). InputError naming the bag if poses and commands never overlap."""
    p, c = drive.pose, drive.command
    if cfg.wheelbase_m is not None and c.type == ACKERMANN:
        raise InputError(f"--wheelbase-m turns a Twist's yaw rate into a steering angle; {c.type} carries the angle "
                         "itself: give --steer-scale (1 / the steering limit in rad) instead", drive.path)
    gap_ns, dt_ns = int(round(cfg.gap_s * _NS)), int(round(dt_s * _NS))
    overlap = intersect(spans(p.t_ns, gap_ns), spans(c.t_ns, gap_ns))
    if not len(overlap):
        raise InputError(f"poses ({p.t_ns[0] / _NS:.3f} .. {p.t_ns[-1] / _NS:.3f} s) and commands "
                         f"({c.t_ns[0] / _NS:.3f} .. {c.t_ns[-1] / _NS:.3f} s) never run at the same time "
                         f"(without a gap over {cfg.gap_s:g} s)", drive.path)
    validate.size((int(((overlap[:, 1] - overlap[:, 0]) // dt_ns + 1).sum()),),
                  f"the drive resampled every {dt_s:g} s (pauses up to gap_s {cfg.gap_s:g} s bridged)", drive.path,
                  at_most=MAX_BAG_STEPS, item_bytes=80, what="steps")  # a stamp, pose, control and speed: 10 float64
    pieces, dropped = [], []
    speed = cfg.speed_scale * c.values[:, 1]
    steer = (cfg.steer_scale * c.values[:, 0] if cfg.wheelbase_m is None else
             ackermann_steer(c.values[:, 0], speed, cfg.wheelbase_m, cfg.steering_limit_rad()))
    control = np.stack([np.clip(steer, -1.0, 1.0), speed], 1)
    for index, (lo, hi) in enumerate(overlap):
        grid = lo + dt_ns * np.arange((hi - lo) // dt_ns + 1, dtype=np.int64)
        steps = len(grid) - 1
        if steps < MIN_STEPS:
            dropped.append({"bag": str(drive.path), "piece": index, "start_s": lo / _NS, "end_s": hi / _NS,
                            "steps": steps})
            continue
        pose = interpolate_poses(p.t_ns, p.values[:, :6], grid)
        speed = (np.interp((grid - p.t_ns[0]) / _NS, (p.t_ns - p.t_ns[0]) / _NS, p.values[:, 6])
                 if p.type == ODOMETRY else forward_speed(pose, dt_s))
        pieces.append(Piece(index, int(lo), pose, hold(c.t_ns, control, grid[:-1]), speed))
    return pieces, dropped


def level_from_slope(world: World) -> str:
    """low / medium / high by the world's mean slope against :data:`LEVEL_SLOPE_DEG`."""
    mean = world.slope_stats()["slope_mean_deg"]
    return "low" if mean < LEVEL_SLOPE_DEG[0] else "medium" if mean < LEVEL_SLOPE_DEG[1] else "high"


def grid_world(grid: Grid, name: str, metadata: dict, path: Path) -> tuple[World, np.ndarray]:
    """A World of the elevation grid (padded square with edge heights, unknown cells from the nearest known one,
    every patch :data:`NEUTRAL_CLASS`) and the bag-frame xy (2,) of its origin."""
    h = grid.heights
    missing = ~np.isfinite(h)
    if missing.any():
        nearest = ndimage.distance_transform_edt(missing, return_distances=False, return_indices=True)
        h = h[tuple(nearest)]
    n = check_grid(max(h.shape), "the elevation grid", path)
    lo = ((n - h.shape[0]) // 2, (n - h.shape[1]) // 2)
    h = np.pad(h, ((lo[0], n - h.shape[0] - lo[0]), (lo[1], n - h.shape[1] - lo[1])), mode="edge")
    size = (n - 1) * grid.res_m
    if size < MIN_SIZE_M:
        raise InputError(f"the elevation grid is {size:g} m across, smaller than the {MIN_SIZE_M:g} m of a world",
                         path)
    rows, cols = grid.heights.shape
    # cell (i, j) of the grid lies at centre + ((j - (cols-1)/2) res, (i - (rows-1)/2) res); node (n-1)/2 is the origin
    origin = grid.centre_m + grid.res_m * np.array([(n - 1) / 2 - lo[1] - (cols - 1) / 2,
                                                    (n - 1) / 2 - lo[0] - (rows - 1) / 2])
    p = max(1, math.ceil(size / GRID_PATCH_M))
    cls = CLASSES[NEUTRAL_CLASS]
    world = World(heights=h.astype(np.float32), patch_class=np.full((p, p), cls.id, np.uint8),
                  patch_friction=np.full((p, p), cls.friction_mean, np.float32),
                  patch_hardness=np.full((p, p), Hardness.RIGID, np.int8), level="low", seed=0, name=name,
                  kind="rigid", cell_m=grid.res_m, patch_m=GRID_PATCH_M, source="rosbag",
                  metadata={**metadata, "origin_m": origin.tolist()})
    world.level = level_from_slope(world)
    return world, origin


def check_inside(world: World, pose: np.ndarray, path: Path) -> None:
    """InputError naming the bag unless every pose (T+1, 6) lies on ``world`` (|x|, |y| <= its half size)."""
    x, y = pose[:, 0], pose[:, 1]
    if (np.abs(pose[:, :2]) > world.half_m).any():
        raise InputError(f"the drive (x {x.min():.2f} .. {x.max():.2f} m, y {y.min():.2f} .. {y.max():.2f} m) leaves "
                         f"the world {world.name} (|x|, |y| <= {world.half_m:g} m); give the world of the site, in "
                         "the frame of the poses, or place the odometry frame on it with --odom-origin", path)


def episodes_of(drive: BagDrive, cfg: ImportConfig, dt_s: float, world: World | None,
                robot: dict | None) -> tuple[World, list[Episode], list[dict]]:
    """The bag's world (``world``, or the one of its elevation grid), its episodes (id ``BAGNAME-PPPP``, P the
    piece index) and the dropped pieces; InputError naming the bag if a pose lies off the world or an episode
    fails the store's check of its values (``store.check_episode_arrays``: a non-finite or absurd command or
    speed)."""
    pieces, dropped = resample(drive, cfg, dt_s)
    name = bag_name(drive.path)
    origin = np.zeros(2)
    if world is None:
        world, origin = grid_world(drive.grid, name, {"bag": str(drive.path), "topic": cfg.elevation_topic},
                                   drive.path)
    episodes = []
    bag_start_ns = int(min(drive.pose.t_ns[0], drive.command.t_ns[0]))
    for piece in pieces:
        pose = piece.pose.copy()
        pose[:, :2] -= origin
        check_inside(world, pose, drive.path)
        steps = len(piece.control)
        attrs = {"world_name": world.name, "level": world.level, "kind": world.kind, "outcome": "ok", "detail": "",
                 "seed": 0, "start": [float(pose[0, 0]), float(pose[0, 1]), float(pose[0, 5])], "steps": steps,
                 "source": "rosbag", "bag": str(drive.path), "bag_start_ns": bag_start_ns,
                 "piece_start_s": (piece.start_ns - bag_start_ns) / _NS, "pose_type": drive.pose.type,
                 "command_type": drive.command.type, "speed_from": "twist" if drive.pose.type == ODOMETRY
                 else "poses", "origin_m": origin.tolist(), "import": cfg.record(),
                 "steer_clipped": float(np.mean(np.abs(piece.control[:, 0]) >= 1.0))}
        if robot is not None:
            attrs["robot"] = robot
        episode_id = check_name(f"{name}-{piece.index:04d}", "episode id", drive.path)
        arrays = {"time_s": np.arange(steps + 1) * dt_s, "pose": pose, "control": piece.control,
                  "speed_cmd_mps": piece.control[:, 1], "speed_mps": piece.speed_mps}
        check_episode_arrays(episode_id, arrays, drive.path)  # before the float32 casts, which overflow to inf
        episodes.append(Episode(id=episode_id, world=world.content_hash(), attrs=attrs, **{
            k: v.astype(np.float32) if k in ("control", "speed_cmd_mps", "speed_mps") else v
            for k, v in arrays.items()}))
    return world, episodes, dropped


RESUME_ATTRS = ("bag_start_ns", "import", "robot")
"""what an episode already in the store must share with the re-import that would write it"""


def write_imported(store: DatasetStore, imported: list[tuple[World, list[Episode]]]) -> tuple[list[str], list[str]]:
    """Write the worlds and the episodes the store lacks (holding its writer lock); ``(new ids, skipped ids)``.
    InputError, before anything is written, if a stored episode of the same id came from another bag or with
    other settings (:data:`RESUME_ATTRS`) or the store holds another world of a bag world's name."""
    with store.writing():
        have = store.episode_attrs()
        for world, episodes in imported:
            if any(e.id not in have for e in episodes):
                store.check_world(world)
            for episode in episodes:
                if episode.id in have:
                    differ = differences({k: have[episode.id].get(k) for k in RESUME_ATTRS},
                                         {k: episode.attrs.get(k) for k in RESUME_ATTRS})
                    if differ:
                        raise InputError(f"episode {episode.id} was imported from another bag or with other "
                                         f"settings ({differ}); give the same values or another --out", store.path)
        new = [(world, e) for world, episodes in imported for e in episodes if e.id not in have]
        for world, episode in new:
            store.add_world(world)
            store.write_episode(episode)
    return [e.id for _, e in new], [e.id for _, episodes in imported for e in episodes if e.id in have]
