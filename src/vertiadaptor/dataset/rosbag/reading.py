"""Reading a bag: its pose, command and elevation-grid messages as time series (docs/data.md).

Bags are read with the pure-Python ``rosbags`` package (no ROS install): ROS 1 ``.bag`` files, ROS 2 bag
folders (``metadata.yaml``) and, where ``rosbags`` reads them, single ``.mcap`` / ``.db3`` files.

- Poses (``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/PoseStamped``): position and quaternion moved into the
  world's frame by ``odom_origin`` or by the bag's transforms from ``odom_origin_from_tf`` to the poses'
  ``header.frame_id`` (``transforms``), then ``[x, y, z, roll, pitch, yaw]`` (ZYX, ``frames.quat_to_euler_zyx``);
  Odometry's forward speed ``twist.twist.linear.x`` (the child, i.e. body, frame) beside them.
- Commands (``geometry_msgs/msg/Twist``, ``TwistStamped``, ``ackermann_msgs/msg/AckermannDriveStamped``): the raw
  ``[angular.z | steering_angle, linear.x | speed]``.
- Time: a message's header stamp; a topic without headers (Twist) or whose stamps are all zero uses the bag's
  record time. Stamps must increase strictly on each topic.
- Elevation (``grid_map_msgs/msg/GridMap`` layer ``elevation``, or a ``nav_msgs/msg/OccupancyGrid`` whose values
  are heights in units of ``grid_height_scale`` metres): the last grid of the bag, on the World convention.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import ConfigError, InputError
from ...files import check_name, read_yaml
from ...frames import quat_to_euler_zyx
from ...worlds.world import MAX_CELL_M
from .config import RosbagImportConfig
from .transforms import TF, TF_STATIC, TF_TYPES, frame_name, odom_placement, place, tf_edges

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
NS_PER_S = 1_000_000_000
"""a bag's stamps are integer nanoseconds"""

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
    commands (M, 2) ``[angular.z | steering_angle, linear.x | speed]``, the last elevation grid (or None), the
    record of the transform taken from the bag's /tf_static and /tf (``transforms.odom_placement``, or None)."""

    path: Path
    pose: Stream
    command: Stream
    grid: Grid | None
    transform: dict | None = None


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
    return int(header.stamp.sec) * NS_PER_S + int(header.stamp.nanosec)


def _pose_row(msg, type_: str) -> list[float]:
    """``[x, y, z, qw, qx, qy, qz, forward speed | NaN]`` of a pose message."""
    pose = msg.pose.pose if type_ == ODOMETRY else msg.pose
    p, q = pose.position, pose.orientation
    speed = msg.twist.twist.linear.x if type_ == ODOMETRY else math.nan
    return [p.x, p.y, p.z, q.w, q.x, q.y, q.z, speed]


def _transform_row(tf, is_static: bool, bag_ns: int) -> tuple:
    """``(parent, child, static, header stamp ns, bag time ns, x, y, z, qw, qx, qy, qz)`` of a TransformStamped."""
    t, r = tf.transform.translation, tf.transform.rotation
    return (tf.header.frame_id, tf.child_frame_id, is_static, _stamp_ns(tf, bag_ns), bag_ns, t.x, t.y, t.z, r.w,
            r.x, r.y, r.z)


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


def read_bag(path: Path, cfg: RosbagImportConfig) -> BagDrive:
    """Every pose, command and (the last) elevation grid of the bag at ``path``, the poses in the world's frame;
    InputError naming the bag on a missing topic, a message type the topic may not carry, stamps that do not
    increase, or (``odom_origin_from_tf``) no chain of transforms to the poses' frame."""
    from rosbags.highlevel import AnyReader
    wanted = {cfg.odom_topic: ("poses", POSE_TYPES), cfg.cmd_topic: ("commands", COMMAND_TYPES)}
    if cfg.elevation_topic:
        wanted[cfg.elevation_topic] = ("elevation grids", GRID_TYPES)
    if len(wanted) < 2 + bool(cfg.elevation_topic):
        raise ConfigError("odom_topic, cmd_topic and elevation_topic must be different topics",
                          field=("odom_topic", "cmd_topic", "elevation_topic"))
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
            tf_topics = [t for t in (TF_STATIC, TF) if cfg.odom_origin_from_tf and t in topics and t not in wanted]
            for topic in tf_topics:
                if topics[topic].msgtype not in TF_TYPES:
                    raise InputError(f"topic {topic} carries {topics[topic].msgtype}, not transforms "
                                     f"({', '.join(TF_TYPES)})", path)
            missing = {k: v for k, v in typestore().fielddefs.items() if k not in reader.typestore.fielddefs}
            reader.typestore.register(missing)  # types the bag defines for none of its topics
            rows: dict[str, list] = {t: [] for t in wanted}
            stamps: dict[str, list] = {t: [] for t in wanted}
            transforms: list[tuple] = []
            read = [c for c in reader.connections if c.topic in wanted or c.topic in tf_topics]
            for connection, bag_ns, raw in reader.messages(read):
                msg = reader.deserialize(raw, connection.msgtype)
                if connection.topic in tf_topics:
                    transforms += [_transform_row(tf, connection.topic == TF_STATIC, bag_ns) for tf in msg.transforms]
                    continue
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
            raise InputError(f"topic {topic}: time stamps do not increase at message {i} ({t[i] / NS_PER_S:.9f} s "
                             f"after {t[i - 1] / NS_PER_S:.9f} s)", path)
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
    record = None
    if cfg.odom_origin_from_tf:
        frames = sorted({frame_name(m.header.frame_id) for m, _ in rows[cfg.odom_topic]})
        if len(frames) > 1 or not frames[0]:
            raise InputError(f"topic {cfg.odom_topic}: odom_origin_from_tf needs the poses in one named frame "
                             f"(header.frame_id), they are in {', '.join(map(repr, frames))}", path,
                             field="odom_origin_from_tf")
        placement = odom_placement(tf_edges(transforms, path), cfg.odom_origin_from_tf, frames[0], pose.t_ns, path)
        translation, rotation, record = placement.translation, placement.rotation, placement.record
    else:
        translation, rotation = cfg.origin_transform()
    placed = place(pose.values[:, :3], q / norm, translation, rotation)
    pose = Stream(pose.t_ns, np.concatenate([placed, pose.values[:, 7:]], 1), pose.type)
    return BagDrive(path, pose, streams[cfg.cmd_topic], grid, record)
