"""Small ROS 2 bags for the reliability tests: a straight drive (Odometry on /odom, Twist on /cmd) and any extra
topics, every message built from the project's own type store."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Writer

from vertiadaptor.dataset.rosbag import typestore

STORE = typestore()


def message(type_: str, **values):
    """A message of ``type_`` with ``values`` (a nested message as a dict) and zeros / empty elsewhere."""
    fields = {}
    for name, (node, desc) in STORE.fielddefs[type_][1]:
        value = values.get(name)
        if node == 2 and (value is None or isinstance(value, dict)):  # a nested message
            fields[name] = message(desc, **(value or {}))
        elif value is not None:
            fields[name] = value
        elif node == 1:
            fields[name] = "" if desc[0] == "string" else 0.0 if desc[0].startswith("float") else 0
        elif node == 3:
            fields[name] = np.zeros(desc[1], np.float64)
        else:
            fields[name] = np.zeros(0, desc[0][1][0]) if desc[0][0] == 1 and desc[0][1][0] != "string" else []
    return STORE.types[type_](**fields)


def _header(t_s: float) -> dict:
    ns = int(round(t_s * 1e9))
    return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "odom"}


def drive_bag(path: Path, stamps_s, extra: dict | None = None, commands: dict | None = None,
              speeds: dict | None = None) -> Path:
    """A ROS 2 bag folder: at each of ``stamps_s`` (s) a pose at x = 0.1 t (facing +x, 0.1 m/s) and a 0.1 m/s
    command, plus ``extra`` topics (name -> (type, [(stamp s, message)])); ``commands`` (index -> (steer, speed))
    and ``speeds`` (index -> twist speed) replace those of the messages they index."""
    commands, speeds = commands or {}, speeds or {}
    odom = [(t, message("nav_msgs/msg/Odometry", header=_header(t), child_frame_id="base",
                        pose={"pose": {"position": {"x": 0.1 * t}, "orientation": {"w": 1.0}}},
                        twist={"twist": {"linear": {"x": speeds.get(k, 0.1)}}})) for k, t in enumerate(stamps_s)]
    cmd = [(t, message("geometry_msgs/msg/Twist", angular={"z": commands.get(k, (0.0, 0.1))[0]},
                       linear={"x": commands.get(k, (0.0, 0.1))[1]})) for k, t in enumerate(stamps_s)]
    topics = {"/odom": ("nav_msgs/msg/Odometry", odom), "/cmd": ("geometry_msgs/msg/Twist", cmd), **(extra or {})}
    with Writer(path, version=8) as writer:
        for topic, (type_, messages) in topics.items():
            connection = writer.add_connection(topic, type_, typestore=STORE)
            for t, msg in messages:
                writer.write(connection, int(round(t * 1e9)), STORE.serialize_cdr(msg, type_))
    return path
