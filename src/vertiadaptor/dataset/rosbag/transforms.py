"""The bag's transform tree (``/tf_static``, ``/tf``): the odometry frame's pose in a world frame at each pose
stamp, and poses moved by a transform (docs/data.md).

Quaternions are ``[w, x, y, z]`` (``frames``' order; ROS messages store ``x, y, z, w``). A ``TransformStamped``
from ``header.frame_id`` (parent) to ``child_frame_id`` is the child frame's pose in the parent's. Frame names
lose a leading ``/`` (ROS 1's ``/map`` is ``map``), as tf2 reads them. The chain from the world frame to the
odometry's frame may pass any frames of the tree, each edge walked either way (an inverse against the
parent -> child direction). An edge on ``/tf_static`` is constant (its last message); one on ``/tf`` only is
interpolated at each pose's stamp as tf2 looks a transform up (translation linear, rotation slerp between the
neighbouring messages), and a pose before its first or after its last message holds that message's transform
(counted in the record's ``held_poses``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ...errors import InputError
from ...frames import quat_to_euler_zyx

TF_STATIC, TF = "/tf_static", "/tf"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
"""the message types of the transform topics (ROS 2 and ROS 1's tf2, ROS 1's older tf)"""


@dataclass
class Edge:
    """One parent -> child transform: stamps ``t_ns`` (K,) int64 increasing, ``translation`` (K, 3) and
    ``rotation`` (K, 4) unit quaternions; ``static``: K = 1, constant."""

    parent: str
    child: str
    static: bool
    t_ns: np.ndarray
    translation: np.ndarray
    rotation: np.ndarray


@dataclass
class Placement:
    """The odometry frame's pose in the world frame at each of N pose stamps: ``translation`` (N, 3),
    ``rotation`` (N, 4), and its ``record`` (JSON-able: frames, chain, static or dynamic, the transform)."""

    translation: np.ndarray
    rotation: np.ndarray
    record: dict


def frame_name(name: str) -> str:
    """A frame id as tf2 compares it: without a leading ``/``."""
    return name.lstrip("/")


def _rotations(q: np.ndarray) -> Rotation:
    """scipy rotations of unit quaternions ``q`` (N, 4) ``[w, x, y, z]``, the project's order (``frames``)."""
    return Rotation.from_quat(np.roll(q, -1, -1))


def _quaternions(r: Rotation) -> np.ndarray:
    """The quaternions (N, 4) ``[w, x, y, z]`` of scipy rotations ``r``."""
    return np.roll(r.as_quat(), 1, -1)


def place(position: np.ndarray, orientation: np.ndarray, translation: np.ndarray,
          rotation: np.ndarray) -> np.ndarray:
    """Poses given in the odometry frame, ``position`` (N, 3) and unit quaternions ``orientation`` (N, 4), in the
    world frame whose pose of the odometry frame is ``translation`` (N | 1, 3), ``rotation`` (N | 1, 4): (N, 6)
    ``[x, y, z, roll, pitch, yaw]`` (ZYX)."""
    frame = _rotations(np.broadcast_to(rotation, orientation.shape))
    q = _quaternions(frame * _rotations(orientation))
    return np.concatenate([translation + frame.apply(position), quat_to_euler_zyx(q)], 1)


def tf_edges(rows: list[tuple], path: Path) -> dict[tuple[str, str], Edge]:
    """The edges of transforms ``(parent, child, from /tf_static, header stamp ns, bag time ns, x, y, z, qw, qx,
    qy, qz)`` in bag order: a static edge its last transform (what ``/tf`` says of it is dropped), a dynamic one
    (on ``/tf`` only) every transform sorted by stamp (the last of equal stamps; the bag's record times where the
    edge's stamps are all zero). InputError naming the bag on a non-finite value or a zero quaternion."""
    samples: dict[tuple[str, str], list] = {}
    static: set[tuple[str, str]] = set()
    for parent, child, is_static, *row in rows:
        key = (frame_name(parent), frame_name(child))
        if is_static and key not in static:
            static.add(key)
            samples[key] = []
        elif key in static and not is_static:
            continue
        samples.setdefault(key, []).append(row)
    edges = {}
    for key, edge_rows in samples.items():
        kept = edge_rows[-1:] if key in static else edge_rows
        stamps = np.array([r[:2] for r in kept], np.int64)
        stamps = stamps[:, 1] if (stamps[:, 0] == 0).all() else stamps[:, 0]
        values = np.array([r[2:] for r in kept], np.float64)
        norm = np.linalg.norm(values[:, 3:], axis=1, keepdims=True)
        if not (np.isfinite(values).all() and (norm > 0).all()):
            raise InputError(f"the transform {key[0]} -> {key[1]} has non-finite values or a zero quaternion", path)
        order = np.argsort(stamps, kind="stable")
        keep = order[np.r_[np.diff(stamps[order]) > 0, True]]  # the last message of each stamp
        edges[key] = Edge(key[0], key[1], key in static, stamps[keep], values[keep, :3],
                          values[keep, 3:] / norm[keep])
    return edges


def _chain(edges: dict[tuple[str, str], Edge], world: str, frame: str, path: Path) -> list[tuple[Edge, bool]]:
    """The edges from ``world`` to ``frame``, each with True where walked parent -> child (breadth first: the
    shortest chain); InputError naming the bag, the frame asked for and the frames present if none joins them."""
    steps: dict[str, list[tuple[str, Edge, bool]]] = {}
    for edge in edges.values():
        steps.setdefault(edge.parent, []).append((edge.child, edge, True))
        steps.setdefault(edge.child, []).append((edge.parent, edge, False))
    frames = ", ".join(sorted(steps)) or "none"
    where = f"the bag's /tf_static and /tf (frames: {frames})"
    if world not in steps and world != frame:
        raise InputError(f"odom_origin_from_tf: no frame {world} in {where}", path, field="odom_origin_from_tf")
    if frame not in steps and world != frame:
        raise InputError(f"odom_origin_from_tf: the poses' frame {frame} (their header.frame_id) is not in {where}",
                         path, field="odom_origin_from_tf")
    came: dict[str, tuple[str, Edge, bool] | None] = {world: None}
    queue = deque([world])
    while queue and frame not in came:
        at = queue.popleft()
        for to, edge, forward in steps.get(at, []):
            if to not in came:
                came[to] = (at, edge, forward)
                queue.append(to)
    if frame not in came:
        raise InputError(f"odom_origin_from_tf: no chain of transforms joins {world} and the poses' frame {frame} "
                         f"in {where}", path, field="odom_origin_from_tf")
    chain, at = [], frame
    while came[at] is not None:
        at, edge, forward = came[at]
        chain.append((edge, forward))
    return chain[::-1]


def _edge_at(edge: Edge, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The edge's translation (N, 3) and rotation (N, 4) at stamps ``t_ns`` (N,) and which stamps lie outside its
    messages (N,) bool (there it holds the nearest one)."""
    k = len(edge.t_ns)
    outside = (t_ns < edge.t_ns[0]) | (t_ns > edge.t_ns[-1])
    if k == 1:
        n = len(t_ns)
        return np.repeat(edge.translation, n, 0), np.repeat(edge.rotation, n, 0), outside & (not edge.static)
    i = np.clip(np.searchsorted(edge.t_ns, t_ns, side="right") - 1, 0, k - 2)
    f = np.clip((t_ns - edge.t_ns[i]) / (edge.t_ns[i + 1] - edge.t_ns[i]), 0.0, 1.0)
    translation = edge.translation[i] + f[:, None] * (edge.translation[i + 1] - edge.translation[i])
    rotation = Slerp(edge.t_ns, _rotations(edge.rotation))(np.clip(t_ns, edge.t_ns[0], edge.t_ns[-1]))
    return translation, _quaternions(rotation), outside


def _describe(translation: np.ndarray, rotation: np.ndarray) -> dict:
    roll, pitch, yaw = quat_to_euler_zyx(rotation)
    return {"translation_m": [float(v) for v in translation], "roll_deg": math.degrees(roll),
            "pitch_deg": math.degrees(pitch), "yaw_deg": math.degrees(yaw)}


def odom_placement(edges: dict[tuple[str, str], Edge], world: str, frame: str, t_ns: np.ndarray,
                   path: Path) -> Placement:
    """The pose of the odometry frame ``frame`` in ``world`` at the pose stamps ``t_ns`` (N,): the chain's
    transforms composed. Its record: ``world_frame``, ``odom_frame``, ``chain`` (the frames passed), ``kind``
    (``static``; ``dynamic`` where an edge comes from ``/tf``) and the transform (``translation_m``,
    ``roll_deg``, ``pitch_deg``, ``yaw_deg``) at the first pose; a dynamic one adds ``last`` (the same at the
    last pose), ``tf_messages`` (of its dynamic edges) and ``held_poses`` (stamps outside their messages)."""
    world, frame = frame_name(world), frame_name(frame)
    chain = _chain(edges, world, frame, path)
    n = len(t_ns)
    translation, rotation = np.zeros((n, 3)), Rotation.identity(n)
    held = np.zeros(n, bool)
    for edge, forward in chain:
        t, q, outside = _edge_at(edge, t_ns)
        q = _rotations(q)
        if not forward:
            q = q.inv()
            t = -q.apply(t)
        translation = translation + rotation.apply(t)
        rotation = rotation * q
        held |= outside
    rotation = _quaternions(rotation)
    frames = [world] + [e.child if forward else e.parent for e, forward in chain]
    dynamic = [e for e, _ in chain if not e.static]
    record = {"world_frame": world, "odom_frame": frame, "chain": frames,
              "kind": "dynamic" if dynamic else "static", **_describe(translation[0], rotation[0])}
    if dynamic:
        record |= {"last": _describe(translation[-1], rotation[-1]),
                   "tf_messages": sum(len(e.t_ns) for e in dynamic), "held_poses": int(held.sum())}
    return Placement(translation, rotation, record)
