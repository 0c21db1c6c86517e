"""The ``trajectories`` section of results.json: one query of one test world for the report's figure.

The shown query lies on the highest level present and drives the longest
path; the section holds its ground truth, every label's predicted poses and
a crop of the world's height map under them.
"""

from __future__ import annotations

import numpy as np

from ..control import DT_S
from ..dataset.store import DatasetStore
from ..worlds.world import LEVELS, World
from .protocol import EvalWorld

TERRAIN_MAX_CELLS = 160
"""the trajectories' height-map crop is thinned to at most this many cells a side"""
TERRAIN_MIN_SIDE_M = 6.0
"""the crop is at least this wide, centred on the shown query's ground truth"""


def shown_query(worlds: list[EvalWorld]) -> tuple[str, int]:
    """(world name, query index of its first problem) of the trajectory figure's query: on the highest level
    present, the query whose ground truth drives the longest path."""
    level = max((w.level for w in worlds), key=LEVELS.index)
    worlds = list({w.name: w for w in reversed(worlds)}.values())  # each world's first problem

    def path_m(candidate: tuple[EvalWorld, int]) -> float:
        w, i = candidate
        xy = w.queries.pose[i, :, :2]
        return float((xy[1:] - xy[:-1]).norm(dim=-1).sum())

    world, index = max(((w, i) for w in worlds if w.level == level for i in range(len(w.queries))), key=path_m)
    return world.name, index


def terrain_crop(world: World, xy: np.ndarray, max_cells: int = TERRAIN_MAX_CELLS) -> dict:
    """The height map around the points ``xy`` ``(N, 2)``: a square of at least ``TERRAIN_MIN_SIDE_M`` with
    a 50% margin, clipped to the world, thinned to at most ``max_cells`` a side; ``heights[i][j]``
    lies at ``x = x_min + j * cell_m``, ``y = y_min + i * cell_m``."""
    centre = (xy.min(0) + xy.max(0)) / 2
    half = max(TERRAIN_MIN_SIDE_M, 1.5 * float((xy.max(0) - xy.min(0)).max())) / 2
    lo = np.clip(np.floor((centre - half + world.half_m) / world.cell_m).astype(int), 0, world.n - 1)
    hi = np.clip(np.ceil((centre + half + world.half_m) / world.cell_m).astype(int), 0, world.n - 1)
    step = max(1, -(-int((hi - lo).max() + 1) // max_cells))
    heights = world.heights[lo[1]:hi[1] + 1:step, lo[0]:hi[0] + 1:step]
    return {"x_min": float(lo[0] * world.cell_m - world.half_m), "y_min": float(lo[1] * world.cell_m - world.half_m),
            "cell_m": float(world.cell_m * step), "heights": heights.astype(float).round(3).tolist()}


def trajectories(store: DatasetStore, worlds: list[EvalWorld], shown: tuple[str, int], predicted: dict) -> dict:
    """The ``trajectories`` section: the shown query's ground truth, each label's first seed's prediction
    (world poses ``(H+1, 6)``) and the terrain crop under them."""
    world = next(w for w in worlds if w.name == shown[0])
    episode, start = (int(v) for v in world.queries.source[shown[1]])
    truth = world.queries.pose[shown[1]]
    return {"world": world.name, "world_key": world.key, "level": world.level, "kind": world.kind,
            "episode": episode, "start": start, "dt_s": DT_S, "ground_truth": truth.tolist(),
            "predicted": {label: poses for label, (_, poses) in predicted.items()},
            "seed": {label: seed for label, (seed, _) in predicted.items()},
            "terrain": terrain_crop(store.world(world.key), truth[:, :2].numpy())}
