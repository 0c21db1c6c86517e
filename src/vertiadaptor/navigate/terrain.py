"""Terrain codes for a trial: an embedding field around the route (the planner's lookups) and exact
encodings (the exploration drive's adaptation examples).

The field (``embed.EmbeddingField``) covers the route's bounding box grown by ``margin_m`` (clipped to
the world) on a lattice of ``spacing_m`` x ``yaw_bins``; outside it the lookup clamps to its border.
A whole 129 m world would take ~17 min to encode on 2 CPU cores (docs/embeddings.md), a 40 m route's
box at the defaults about 15 s. Fields are cached in ``cache_dir``, keyed by world, route, encoder
and lattice, so every method and a resumed run reuse them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import torch

from ..embed.encoding import TerrainEncoder
from ..embed.field import EmbeddingField, FieldConfig
from ..errors import ConfigError, InputError
from ..worlds.world import World
from .routes import Route
from .trial import Terrain, zero_terrain


@dataclasses.dataclass(frozen=True)
class FieldSettings:
    """Lattice of the route fields."""

    spacing_m: float = 1.0
    """xy spacing of the embedding field around each route"""
    yaw_bins: int = 16
    """heading bins of the embedding field"""
    margin_m: float = 6.0
    """the field covers the route's bounding box grown by this much"""

    def __post_init__(self) -> None:
        if not (self.spacing_m > 0 and self.yaw_bins >= 1 and self.margin_m >= 0):
            raise ConfigError(f"field settings need spacing_m > 0, yaw_bins >= 1, margin_m >= 0; got {self}")


def route_region(world: World, route: Route, margin_m: float) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the route's endpoints grown by ``margin_m``, inside the world."""
    h = world.half_m
    xs, ys = (route.start[0], route.goal[0]), (route.start[1], route.goal[1])
    return (max(-h, min(xs) - margin_m), min(h, max(xs) + margin_m),
            max(-h, min(ys) - margin_m), min(h, max(ys) + margin_m))


class RouteTerrain:
    """Codes of both SWAEs (``encoder``), or zeros without one (models that ignore terrain)."""

    def __init__(self, encoder: TerrainEncoder | None, settings: FieldSettings, cache_dir: Path | None = None,
                 device: str | torch.device = "cpu"):
        self.encoder, self.settings, self.cache_dir, self.device = encoder, settings, cache_dir, torch.device(device)

    def exact(self, world: World) -> Terrain:
        """Poses (N, 6) -> codes (N, 128) encoded from their patches."""
        if self.encoder is None:
            return zero_terrain
        return lambda poses: self.encoder.encode_poses(world, poses)

    def field(self, world: World, route: Route) -> Terrain:
        """The route's embedding field (built, or read from the cache), or zeros without an encoder."""
        if self.encoder is None:
            return zero_terrain
        config = FieldConfig(self.settings.spacing_m, self.settings.yaw_bins,
                             route_region(world, route, self.settings.margin_m))
        if self.cache_dir is None:
            return EmbeddingField.build(self.encoder, world, config).to(self.device)
        key = hashlib.sha256(json.dumps([world.content_hash(), self.encoder.key, config.spacing_m, config.yaw_bins,
                                         list(config.region)]).encode()).hexdigest()[:12]
        path = self.cache_dir / f"{world.name}-route{route.index}-{key}.field.safetensors"
        if path.exists():
            field = EmbeddingField.load(path)
            if field.meta.get("world") != world.content_hash() or field.meta.get("cache_key") != self.encoder.key:
                raise InputError("cached embedding field belongs to another world or encoder; delete it", path)
            return field.to(self.device)
        field = EmbeddingField.build(self.encoder, world, config)
        field.save(path)
        return field.to(self.device)


def check_run_codes(run_meta: dict, encoder: TerrainEncoder | None, run_dir: Path) -> None:
    """InputError unless the run was trained on codes of ``encoder``'s checkpoints (its model.json's
    ``data.embeddings`` cache key), when the run records one."""
    key = (run_meta.get("data") or {}).get("embeddings")
    if key is None:
        return
    if encoder is None:
        raise InputError("this run uses terrain codes: give elevation and semantic (the SWAE checkpoints "
                         "it was trained with)", run_dir, field=("elevation", "semantic"))
    if key != encoder.key:
        raise InputError(f"trained on codes of other SWAE checkpoints (cache key {key}, elevation/semantic "
                         f"give {encoder.key})", run_dir, field=("elevation", "semantic"))

