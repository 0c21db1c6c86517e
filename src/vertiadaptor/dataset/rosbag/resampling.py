"""Resampling a bag's drive to the store's step (docs/data.md).

The uniform grid ``t_k = a + k dt`` of the store's ``dt_s`` over each time span where both streams run without a
gap longer than ``gap_s``; positions interpolated linearly, roll, pitch and yaw each unwrapped over the stream,
interpolated linearly and wrapped. Commands: ``steer = clip(steer_scale * (angular.z | steering_angle), -1, 1)``,
or for a Twist with ``wheelbase_m`` the Ackermann relation :func:`ackermann_steer`; ``speed = speed_scale *
(linear.x | speed)``, each held until the next one (zero-order hold). Forward speed: Odometry's twist,
interpolated; for PoseStamped the finite differences of the resampled positions (central inside, one-sided at
the ends) projected on the body x axis. Pieces shorter than :data:`MIN_STEPS` steps are dropped and reported; a
bag whose pieces add up to more than :data:`MAX_BAG_STEPS` steps is refused before any grid is made.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ... import validate
from ...errors import InputError
from ...frames import wrap_angle
from .config import RosbagImportConfig
from .reading import ACKERMANN, NS_PER_S, ODOMETRY, BagDrive

MIN_STEPS = 2
"""the fewest transitions an imported episode has; shorter pieces are dropped"""
MAX_BAG_STEPS = 1_000_000
"""the most resampled steps one bag may give (27.8 h of driving at 0.1 s): a few poses hours apart joined by a
large ``gap_s`` would otherwise ask for a grid of billions of steps"""
MIN_STEER_SPEED_MPS = 0.05
"""below this commanded speed a Twist's yaw rate says nothing about the steering angle (atan(L omega / v) is
undefined at v = 0): ``--wheelbase-m`` holds the previous command's steer"""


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
    t, g = (t_ns - t_ns[0]) / NS_PER_S, (grid_ns - t_ns[0]) / NS_PER_S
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


def resample(drive: BagDrive, cfg: RosbagImportConfig, dt_s: float) -> tuple[list[Piece], list[dict]]:
    """The drive on the ``dt_s`` grid, one piece a span where both streams run without a gap longer than
    ``gap_s``; returns the pieces of at least :data:`MIN_STEPS` steps and, for the others, ``{start_s, end_s,
    steps}`` (with the bag and the piece index). InputError naming the bag if poses and commands never overlap."""
    p, c = drive.pose, drive.command
    if cfg.wheelbase_m is not None and c.type == ACKERMANN:
        raise InputError(f"wheelbase_m turns a Twist's yaw rate into a steering angle; {c.type} carries the angle "
                         "itself: give steer_scale (1 / the steering limit in rad) instead", drive.path,
                         field=("wheelbase_m", "steer_scale"))
    gap_ns, dt_ns = int(round(cfg.gap_s * NS_PER_S)), int(round(dt_s * NS_PER_S))
    overlap = intersect(spans(p.t_ns, gap_ns), spans(c.t_ns, gap_ns))
    if not len(overlap):
        raise InputError(f"poses ({p.t_ns[0] / NS_PER_S:.3f} .. {p.t_ns[-1] / NS_PER_S:.3f} s) and commands "
                         f"({c.t_ns[0] / NS_PER_S:.3f} .. {c.t_ns[-1] / NS_PER_S:.3f} s) never run at the same time "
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
            dropped.append({"bag": str(drive.path), "piece": index, "start_s": lo / NS_PER_S, "end_s": hi / NS_PER_S,
                            "steps": steps})
            continue
        pose = interpolate_poses(p.t_ns, p.values[:, :6], grid)
        speed = (np.interp((grid - p.t_ns[0]) / NS_PER_S, (p.t_ns - p.t_ns[0]) / NS_PER_S, p.values[:, 6])
                 if p.type == ODOMETRY else forward_speed(pose, dt_s))
        pieces.append(Piece(index, int(lo), pose, hold(c.t_ns, control, grid[:-1]), speed))
    return pieces, dropped
