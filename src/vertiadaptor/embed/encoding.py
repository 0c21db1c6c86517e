"""Terrain codes at poses: ``TerrainEncoder`` and the dataset's embedding cache.

``TerrainEncoder(elevation_ckpt, semantic_ckpt).encode_poses(world, poses)``
cuts both patches at poses (B, 6) and returns codes (B, 128) float32: the 64
elevation floats, then the 64 semantic floats (``dataset.contract.RAW_EMBED_DIM``).
Non-finite poses give NaN rows. The elevation code does not depend on the
pose z (swae.py: the patch is centred on its own centre height).

``encode_dataset`` writes the codes of every logged pose (all T+1 of each
episode) to ``embeddings/<key>/<episode id>`` of the store. ``key`` is a
short hash of both checkpoints' bytes, their patch configs and the precision,
so a different checkpoint gives a new key and never overwrites (the key is
the configuration: output of another configuration is never in the way);
episodes already cached under the key are skipped (resumable; ``resume=False``
encodes them again), also those another encoder of the store caches while
this one runs. The key group's attributes record the checkpoint paths and
hashes.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Iterator

import numpy as np
import torch

from ..dataset.patches import PatchCutter
from ..dataset.store import DatasetStore
from ..devices import Precision, ResolvedPrecision, resolve_precision
from ..errors import InputError
from ..files import recorded_path
from ..worlds.world import World
from .swae import SWAE, checkpoint_hash, load_swae

SCHEMA = "vertiadaptor.embed/1"
CODE_DIM = 128
LOCK_WAIT_S = 30.0
"""how long an encoder waits for the store's writer lock: another encoder or `dataset split` holds it a
moment; a writer that still holds it then (a running `collect`) is named in the error"""


def cache_key(elevation_hash: str, semantic_hash: str, patches: tuple[dict, dict],
              precision: ResolvedPrecision) -> str:
    """16 hex chars of sha256 over both checkpoint hashes, patch configs and the resolved precision."""
    blob = json.dumps({"schema": SCHEMA, "elevation": elevation_hash, "semantic": semantic_hash,
                       "patch": list(patches), "precision": precision}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class TerrainEncoder:
    """Both SWAE encoders plus per-world patch cutters (the planner's and the cache's API).

    ``precision`` (``devices.Precision``, resolved once on ``device`` into
    the attribute ``precision``, fp32 or bf16): bf16 runs the networks under
    bfloat16 autocast (about 2x faster on AMX CPUs; codes differ slightly, see
    docs/embeddings.md, and get their own cache key). ``batch_size`` bounds
    the memory of one forward pass.
    """

    def __init__(self, elevation_ckpt: str | Path, semantic_ckpt: str | Path, device: str | torch.device = "cpu",
                 precision: Precision = "fp32", batch_size: int = 256, max_cutters: int = 2):
        self.device = torch.device(device)
        self.elevation_ckpt, self.semantic_ckpt = Path(elevation_ckpt), Path(semantic_ckpt)
        self.elevation: SWAE = load_swae(self.elevation_ckpt, self.device)
        self.semantic: SWAE = load_swae(self.semantic_ckpt, self.device)
        for name, m, want in (("elevation", self.elevation, "elevation"), ("semantic", self.semantic, "semantic")):
            if m.config.modality != want:
                raise InputError(f"the {name} checkpoint is a {m.config.modality} model",
                                 getattr(self, f"{name}_ckpt"))
        self.precision = resolve_precision(precision, self.device)
        self.batch_size = int(batch_size)
        self.max_cutters = max(1, int(max_cutters))
        self.hashes = {"elevation": checkpoint_hash(self.elevation_ckpt),
                       "semantic": checkpoint_hash(self.semantic_ckpt)}
        self.key = cache_key(self.hashes["elevation"], self.hashes["semantic"],
                             (self.elevation.config.patch.to_dict(), self.semantic.config.patch.to_dict()),
                             self.precision)
        self._cutters: dict[int, tuple[World, PatchCutter, PatchCutter | None]] = {}

    @property
    def dim(self) -> int:
        return self.elevation.config.latent_dim + self.semantic.config.latent_dim

    def attrs(self, store_path: Path) -> dict:
        """What the cache key stands for (stored as the key group's attributes of the store at ``store_path``,
        the checkpoints' paths relative to it: ``files.recorded_path``)."""
        return {"schema": SCHEMA, "layout": "elevation code then semantic code",
                "dims": [self.elevation.config.latent_dim, self.semantic.config.latent_dim],
                "precision": self.precision,
                "elevation": {"path": recorded_path(self.elevation_ckpt, store_path),
                              "sha256": self.hashes["elevation"],
                              "step": self.elevation.step, "patch": self.elevation.config.patch.to_dict()},
                "semantic": {"path": recorded_path(self.semantic_ckpt, store_path), "sha256": self.hashes["semantic"],
                             "step": self.semantic.step, "patch": self.semantic.config.patch.to_dict()}}

    def cutters(self, world: World) -> tuple[PatchCutter, PatchCutter | None]:
        """(elevation cutter, semantic cutter or None when both share one patch config)."""
        entry = self._cutters.get(id(world))
        if entry is None or entry[0] is not world:
            while len(self._cutters) >= self.max_cutters:
                self._cutters.pop(next(iter(self._cutters)))
            pe, ps = self.elevation.config.patch, self.semantic.config.patch
            ce = PatchCutter(world, pe, self.device, max_batch=self.batch_size)
            cs = None if ps == pe else PatchCutter(world, ps, self.device, max_batch=self.batch_size)
            entry = self._cutters[id(world)] = (world, ce, cs)
        return entry[1], entry[2]

    def patches(self, world: World, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw (elevation (B, S, S) float32, RGB (B, S', S', 3) uint8) at finite poses (B, 6)."""
        ce, cs = self.cutters(world)
        if cs is None:
            return ce.both(poses)
        return ce.elevation(poses), cs.semantic(poses)

    @torch.no_grad()
    def encode_patches(self, elevation: torch.Tensor, rgb: torch.Tensor) -> torch.Tensor:
        """Raw patches -> codes (B, 128) float32 [elevation 64 | semantic 64]."""
        return torch.cat([self.elevation.encode_patches(elevation.to(self.device), self.precision),
                          self.semantic.encode_patches(rgb.to(self.device), self.precision)], -1)

    @torch.no_grad()
    def encode_poses(self, world: World, poses) -> torch.Tensor:
        """Poses (B, 6) [x, y, z, roll, pitch, yaw] (numpy or torch) -> codes (B, 128)
        float32 on ``device``; rows of non-finite poses are NaN."""
        poses = torch.as_tensor(poses, dtype=torch.float64)
        if poses.ndim != 2 or poses.shape[1] != 6:
            raise ValueError(f"poses must be (B, 6), got {tuple(poses.shape)}")
        ok = torch.isfinite(poses).all(-1)
        safe = torch.where(ok[:, None], poses, torch.zeros_like(poses))
        out = torch.empty(len(poses), self.dim, device=self.device)
        for start in range(0, len(poses), self.batch_size):
            part = safe[start:start + self.batch_size]
            out[start:start + len(part)] = self.encode_patches(*self.patches(world, part))
        out[~ok.to(self.device)] = float("nan")
        return out


def encode_dataset(store: DatasetStore, encoder: TerrainEncoder, resume: bool = True) -> Iterator[dict]:
    """Encode every episode not yet cached under ``encoder.key`` (``resume=False``: every episode, replacing
    the cached codes); yields progress ``{"episode", "written", "skipped", "total", "poses"}`` after each
    episode (and once at the start, so callers learn the totals).

    Safe beside another encoder of the same store: each write holds the writer lock a moment (waiting up to
    :data:`LOCK_WAIT_S` for it), and an episode the other encoder cached meanwhile is skipped, so that every
    episode is written once (two encoders that reach an episode together both compute its codes)."""
    with store.writing(LOCK_WAIT_S):  # check and create the key group as one step
        store.embedding_group(encoder.key, encoder.attrs(store.path))
    attrs = store.episode_attrs()
    todo = [e for e in attrs if not (resume and store.has_embeddings(encoder.key, e))]
    state = {"episode": None, "key": encoder.key, "written": 0, "skipped": len(attrs) - len(todo),
             "total": len(attrs), "poses": 0}
    yield dict(state)
    by_world: dict[str, list[str]] = {}
    for e in todo:
        by_world.setdefault(attrs[e]["world"], []).append(e)
    for world_key in sorted(by_world):
        world = store.world(world_key)
        for eid in by_world[world_key]:
            poses = _encode_episode(store, encoder, world, eid, resume)
            if poses is None:
                state.update(episode=eid, skipped=state["skipped"] + 1)
            else:
                state.update(episode=eid, written=state["written"] + 1, poses=state["poses"] + poses)
            yield dict(state)
        encoder._cutters.clear()  # one world's maps in memory at a time


def _encode_episode(store: DatasetStore, encoder: TerrainEncoder, world: World, episode_id: str,
                    resume: bool) -> int | None:
    """Cache the codes of one episode of ``world``: its number of poses, or None if (``resume``) another
    encoder cached them since the work list was made, seen before encoding or, under the lock, before
    writing."""
    if resume and store.has_embeddings(encoder.key, episode_id):
        return None
    pose = store.episode(episode_id).pose
    codes = encoder.encode_poses(world, pose).cpu().numpy().astype(np.float32)
    if codes.shape != (len(pose), encoder.dim):
        raise AssertionError(f"codes {codes.shape} for {len(pose)} poses")
    with store.writing(LOCK_WAIT_S):
        if resume and store.has_embeddings(encoder.key, episode_id):
            return None
        store.write_embeddings(encoder.key, episode_id, codes)
    return len(pose)
