"""Analytic test worlds (planes, ramps, side slopes) with one surface class.

Used by physics tests, patch tests and quick experiments: their geometry has
closed-form answers (height, slope) that generated worlds do not.
"""

from __future__ import annotations

import math

import numpy as np

from .classes import CLASSES, Hardness, class_id
from .world import World


def plane_world(
    size_m: float = 20.0,
    cell_m: float = 0.1,
    slope_deg: float = 0.0,
    slope_dir_rad: float = 0.0,
    surface: str = "concrete",
    friction: float | None = None,
    hardness: Hardness | None = None,
    flat_margin_m: float = 0.0,
    name: str | None = None,
) -> World:
    """A square world whose height rises at ``slope_deg`` along direction
    ``slope_dir_rad`` (0 = +x), flat within ``flat_margin_m`` of that axis'
    low end so a vehicle can start on level ground before the ramp.

    The whole world carries one class; ``friction`` defaults to the class mean,
    ``hardness`` to MEDIUM for deformable classes.
    """
    n = int(round(size_m / cell_m)) + 1
    coords = (np.arange(n) - (n - 1) / 2) * cell_m
    x, y = np.meshgrid(coords, coords)  # (n, n), rows are y
    s = x * math.cos(slope_dir_rad) + y * math.sin(slope_dir_rad)
    start = s.min() + flat_margin_m
    heights = np.maximum(s - start, 0.0) * math.tan(math.radians(slope_deg))
    cls = CLASSES[class_id(surface)]
    if hardness is None:
        hardness = Hardness.MEDIUM if cls.deformable else Hardness.RIGID
    patch = (1, 1)
    return World(
        heights=heights.astype(np.float32),
        patch_class=np.full(patch, cls.id),
        patch_friction=np.full(patch, cls.friction_mean if friction is None else friction),
        patch_hardness=np.full(patch, int(hardness)),
        level="low", seed=0, kind="deformable" if cls.deformable else "rigid",
        cell_m=cell_m, patch_m=size_m + cell_m, source="synthetic",
        name=name or f"plane-{surface}-{slope_deg:g}deg",
        metadata={"slope_deg": slope_deg, "slope_dir_rad": slope_dir_rad, "flat_margin_m": flat_margin_m},
    )
