"""The settings of a ROS-bag import (``vertiadaptor dataset import-rosbag``'s flags): which topics carry the drive
and how commands map to the store's ``[steer, speed]`` (docs/data.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Annotated

import numpy as np
import tyro

from ...errors import ConfigError
from ...frames import euler_zyx_to_quat
from ..store import MAX_POSITION_M


@dataclass(frozen=True)
class RosbagImportConfig:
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
    odom_origin_from_tf: Annotated[str, tyro.conf.arg(metavar="WORLD_FRAME",
                                                      help_behavior_hint="(default: none, --odom-origin applies)")] = ""
    """the map -> odom transform from the bag's /tf_static and /tf: the chain of transforms from this world frame
    (e.g. map) to the poses' header.frame_id, in 3-D, a dynamic one interpolated at each pose's stamp"""
    gap_s: float = 0.5
    """a pause longer than this (s) in either stream splits the drive into episodes"""
    grid_height_scale: float = 0.01
    """metres per unit of an OccupancyGrid's values (unknown, -1, is filled from the nearest known cell)"""

    def __post_init__(self):
        for name in ("steer_scale", "speed_scale", "gap_s", "grid_height_scale", "wheelbase_m"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number, got {value}", field=name)
        x, y, yaw = self.odom_origin
        if not (all(map(math.isfinite, self.odom_origin)) and max(abs(x), abs(y)) <= MAX_POSITION_M
                and abs(yaw) <= 180):
            raise ConfigError(f"odom_origin takes x and y within {MAX_POSITION_M:g} m and a yaw within 180 deg, "
                              f"got {x:g} {y:g} {yaw:g}", field="odom_origin")
        if self.odom_origin_from_tf and any(self.odom_origin):
            raise ConfigError("give one of odom_origin (the transform by hand) and odom_origin_from_tf (from the "
                              "bag's /tf_static and /tf)", field=("odom_origin", "odom_origin_from_tf"))
        if self.odom_origin_from_tf and not self.odom_origin_from_tf.strip("/ "):
            raise ConfigError(f"odom_origin_from_tf takes a frame name (e.g. map), got {self.odom_origin_from_tf!r}",
                              field="odom_origin_from_tf")
        if self.max_steer_deg is not None and not 0 < self.max_steer_deg < 90:
            raise ConfigError(f"max_steer_deg must be in (0, 90) deg, got {self.max_steer_deg}", field="max_steer_deg")
        if self.wheelbase_m is None and self.max_steer_deg is not None:
            raise ConfigError("max_steer_deg is the steering limit wheelbase_m divides by; give both",
                              field=("max_steer_deg", "wheelbase_m"))
        if self.wheelbase_m is not None and self.steer_scale != 1.0:
            raise ConfigError("give one of wheelbase_m (the Ackermann relation) and steer_scale (linear)",
                              field=("wheelbase_m", "steer_scale"))
        if not self.odom_topic or not self.cmd_topic:
            raise ConfigError("odom_topic and cmd_topic are required", field=("odom_topic", "cmd_topic"))

    def with_robot_limit(self, max_steer_rad: float | None) -> RosbagImportConfig:
        """This config with --max-steer-deg set from the robot's steering limit ``max_steer_rad`` (None: no robot
        given) where --wheelbase-m needs it and --max-steer-deg was not given."""
        if self.wheelbase_m is None or self.max_steer_deg is not None or max_steer_rad is None:
            return self
        return replace(self, max_steer_deg=math.degrees(max_steer_rad))

    def steering_limit_rad(self) -> float:
        """The steering limit (rad) --wheelbase-m divides by; ConfigError if neither it nor a robot gave one."""
        if self.max_steer_deg is None:
            raise ConfigError("wheelbase_m needs the robot's steering limit: give max_steer_deg or robot",
                              field=("wheelbase_m", "max_steer_deg", "robot"))
        return math.radians(self.max_steer_deg)

    def record(self) -> dict:
        """JSON-able settings an episode records (a re-import must repeat them); the Ackermann relation's settings
        and the odometry origin (or its world frame) only when given, so that episodes imported before they existed
        still resume."""
        steering = ({} if self.wheelbase_m is None else
                    {"wheelbase_m": self.wheelbase_m, "max_steer_deg": self.max_steer_deg})
        origin = ({"odom_origin": list(self.odom_origin)} if any(self.odom_origin) else
                  {"odom_origin_from_tf": self.odom_origin_from_tf} if self.odom_origin_from_tf else {})
        return {"odom_topic": self.odom_topic, "cmd_topic": self.cmd_topic, "elevation_topic": self.elevation_topic,
                "steer_scale": self.steer_scale, "speed_scale": self.speed_scale, "gap_s": self.gap_s,
                "grid_height_scale": self.grid_height_scale, **steering, **origin}

    def origin_transform(self) -> tuple[np.ndarray, np.ndarray]:
        """--odom-origin as the odometry frame's pose in the world's frame: translation (1, 3) ``[x, y, 0]`` and
        rotation (1, 4), the quaternion ``[w, x, y, z]`` of the yaw."""
        x, y, yaw_deg = self.odom_origin
        return np.array([[x, y, 0.0]]), euler_zyx_to_quat(np.array([[0.0, 0.0, math.radians(yaw_deg)]]))
