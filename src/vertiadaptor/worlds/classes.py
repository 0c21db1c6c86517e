"""The ten terrain classes (ids fixed, Verti-Bench's label order).

Rigid classes carry a per-patch friction ~ N(mean, sd) clipped to [0.1, 1];
deformable classes carry a per-patch hardness (hard / medium / soft) and a
fixed friction. Colours are the RGB semantic palette used for semantic
patches and figures.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

FRICTION_RANGE = (0.1, 1.0)
RESTITUTION = 0.01


class Hardness(IntEnum):
    """Deformability of a deformable patch; RIGID for rigid classes."""

    RIGID = -1
    HARD = 0
    MEDIUM = 1
    SOFT = 2


@dataclass(frozen=True)
class TerrainClass:
    id: int
    name: str
    deformable: bool
    friction_mean: float
    friction_sd: float
    rgb: tuple[int, int, int]


CLASSES: tuple[TerrainClass, ...] = (
    TerrainClass(0, "clay", False, 0.60, 0.05, (176, 104, 72)),
    TerrainClass(1, "concrete", False, 0.85, 0.08, (168, 168, 168)),
    TerrainClass(2, "dirt", False, 0.60, 0.10, (120, 84, 50)),
    TerrainClass(3, "grass", False, 0.36, 0.07, (76, 150, 60)),
    TerrainClass(4, "gravel", False, 0.55, 0.10, (140, 128, 110)),
    TerrainClass(5, "rock", False, 0.65, 0.08, (92, 88, 96)),
    TerrainClass(6, "wood", False, 0.45, 0.06, (150, 110, 40)),
    TerrainClass(7, "mud", True, 0.45, 0.0, (82, 60, 36)),
    TerrainClass(8, "sand", True, 0.55, 0.0, (222, 196, 130)),
    TerrainClass(9, "snow", True, 0.35, 0.0, (238, 242, 250)),
)
NUM_CLASSES = len(CLASSES)
CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES)
RIGID_IDS: tuple[int, ...] = tuple(c.id for c in CLASSES if not c.deformable)
DEFORMABLE_IDS: tuple[int, ...] = tuple(c.id for c in CLASSES if c.deformable)
PALETTE = np.array([c.rgb for c in CLASSES], dtype=np.uint8)  # (10, 3)
IS_DEFORMABLE = np.array([c.deformable for c in CLASSES])  # (10,)
FRICTION_MEAN = np.array([c.friction_mean for c in CLASSES], dtype=np.float32)  # (10,)


def class_id(name: str) -> int:
    """Class id of a class name (case-insensitive); ValueError if unknown."""
    try:
        return CLASS_NAMES.index(name.strip().lower())
    except ValueError:
        raise ValueError(f"unknown terrain class {name!r}; known: {', '.join(CLASS_NAMES)}") from None


def sample_friction(class_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-patch friction for class ids (any shape) ~ N(mean, sd) clipped to
    FRICTION_RANGE; deformable classes have sd 0, so they get their mean."""
    mean = np.array([c.friction_mean for c in CLASSES])[class_ids]
    sd = np.array([c.friction_sd for c in CLASSES])[class_ids]
    return np.clip(rng.normal(mean, sd), *FRICTION_RANGE).astype(np.float32)
