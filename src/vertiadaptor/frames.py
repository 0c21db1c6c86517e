"""Pose conventions shared by every stage (docs/design.md section 2).

Pose ``[x, y, z, roll, pitch, yaw]`` in the world frame (x east, y north, z up),
ZYX Euler angles in radians, yaw wrapped to (-pi, pi]. The model works in the
gravity-aligned body frame: world deltas rotated by ``-yaw`` only; roll and
pitch keep their world values. Angle deltas (roll, pitch, yaw) are wrapped to
(-pi, pi] and composed angles are wrapped back, so a roll going from +3.1 to
-3.1 rad is a +0.083 rad step, not -6.2. Works on numpy arrays and torch
tensors alike.
"""

from __future__ import annotations

import math

import numpy as np
import torch

Array = np.ndarray | torch.Tensor


def _lib(a: Array):
    return torch if isinstance(a, torch.Tensor) else np


def wrap_angle(a: Array) -> Array:
    """Wrap radians to (-pi, pi]."""
    lib = _lib(a)
    return math.pi - lib.remainder(math.pi - a, 2 * math.pi)


def world_to_body_delta(pose_t: Array, pose_next: Array) -> Array:
    """Body-frame delta between consecutive world poses.

    pose_t, pose_next: (..., 6). Returns (..., 6) ``[dx, dy, dz, droll, dpitch,
    dyaw]`` with (dx, dy) the world translation rotated by ``-yaw_t`` and the
    three angle differences wrapped to (-pi, pi].
    """
    lib = _lib(pose_t)
    d = pose_next - pose_t
    c, s = lib.cos(pose_t[..., 5]), lib.sin(pose_t[..., 5])
    dx = c * d[..., 0] + s * d[..., 1]
    dy = -s * d[..., 0] + c * d[..., 1]
    return lib.stack([dx, dy, d[..., 2], wrap_angle(d[..., 3]), wrap_angle(d[..., 4]), wrap_angle(d[..., 5])], -1)


def compose_body_delta(pose_t: Array, delta: Array) -> Array:
    """Next world pose from the current pose and a body-frame delta (inverse of
    :func:`world_to_body_delta`). pose_t, delta: (..., 6) -> (..., 6).

    Roll, pitch and yaw of the result are wrapped to (-pi, pi] (for a valid
    ZYX pose the pitch is in [-pi/2, pi/2] and its wrap is the identity; it is
    wrapped anyway so that the wrapped pitch delta of two such poses composes
    back exactly)."""
    lib = _lib(pose_t)
    c, s = lib.cos(pose_t[..., 5]), lib.sin(pose_t[..., 5])
    x = pose_t[..., 0] + c * delta[..., 0] - s * delta[..., 1]
    y = pose_t[..., 1] + s * delta[..., 0] + c * delta[..., 1]
    return lib.stack(
        [x, y, pose_t[..., 2] + delta[..., 2], wrap_angle(pose_t[..., 3] + delta[..., 3]),
         wrap_angle(pose_t[..., 4] + delta[..., 4]), wrap_angle(pose_t[..., 5] + delta[..., 5])], -1)


def quat_to_euler_zyx(q: Array) -> Array:
    """MuJoCo quaternion ``[w, x, y, z]`` (..., 4) -> ``[roll, pitch, yaw]`` (..., 3)."""
    lib = _lib(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = lib.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = lib.arcsin(lib.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = lib.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return lib.stack([roll, pitch, yaw], -1)


def euler_zyx_to_quat(rpy: Array) -> Array:
    """``[roll, pitch, yaw]`` (..., 3) -> MuJoCo quaternion ``[w, x, y, z]`` (..., 4)."""
    lib = _lib(rpy)
    cr, sr = lib.cos(rpy[..., 0] / 2), lib.sin(rpy[..., 0] / 2)
    cp, sp = lib.cos(rpy[..., 1] / 2), lib.sin(rpy[..., 1] / 2)
    cy, sy = lib.cos(rpy[..., 2] / 2), lib.sin(rpy[..., 2] / 2)
    return lib.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], -1)
