"""Writing an import: a bag's elevation grid as a World, its resampled pieces as episodes, for the store's
``write_missing`` (docs/data.md).

The last grid of the bag becomes a World centred on the grid (poses shifted by the grid centre, recorded as
``origin_m``), unknown cells filled with the nearest known height, every patch :data:`NEUTRAL_CLASS` with its
default friction, the level from the mean slope (:func:`level_from_slope`). Every episode passes the store's
check before anything is written; a re-import skips what the store holds from the same bag and settings.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy import ndimage

from ...errors import InputError
from ...files import check_name
from ...worlds.classes import CLASSES, Hardness
from ...worlds.world import MIN_SIZE_M, World, check_grid
from ..store import Episode, check_episode_arrays
from .config import RosbagImportConfig
from .reading import NS_PER_S, ODOMETRY, BagDrive, Grid, bag_name
from .resampling import resample

NEUTRAL_CLASS = 2
"""the class of every patch of a world built from an elevation grid: dirt (rigid, friction 0.6), the middle of
the rigid classes' frictions; its semantic patches show one uniform dirt colour"""
LEVEL_SLOPE_DEG = (5.5, 13.0)
"""mean-slope limits (deg) between low / medium / high: midway between the procedural levels' targets (3, 8, 18)"""
GRID_PATCH_M = 8.0
CLIPPED_WARN_SHARE = 0.05
"""an episode with more of its steering commands at the +-1 limit than this share is reported (``steer_clipped``)"""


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
                         "the frame of the poses, or place the odometry frame on it with odom_origin or "
                         "odom_origin_from_tf", path, field=("odom_origin", "odom_origin_from_tf"))


def episodes_of(drive: BagDrive, cfg: RosbagImportConfig, dt_s: float, world: World | None,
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
                 "piece_start_s": (piece.start_ns - bag_start_ns) / NS_PER_S, "pose_type": drive.pose.type,
                 "command_type": drive.command.type, "speed_from": "twist" if drive.pose.type == ODOMETRY
                 else "poses", "origin_m": origin.tolist(), "import": cfg.record(),
                 "steer_clipped": float(np.mean(np.abs(piece.control[:, 0]) >= 1.0))}
        if drive.transform is not None:
            attrs["odom_transform"] = drive.transform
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
