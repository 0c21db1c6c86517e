"""The dataset store: one Zarr v3 directory a dataset.

Layout::

    DATASET.zarr/
      zarr.json                  attrs: schema, dt_s, collection config, splits
      worlds/<hash>/             the worlds driven, by content hash (self-contained store)
        heights (n, n) f4, patch_class (P, P) u1, patch_friction (P, P) f4,
        patch_hardness (P, P) i1, start_goal (G, 2, 3) f4; attrs: world meta
      episodes/<episode id>/     one group an episode, written completely or not at all
        time_s (T+1,) f8, pose (T+1, 6) f8 world [x y z roll pitch yaw],
        control (T, 2) f4 [steer, speed], speed_cmd_mps (T,) f4, speed_mps (T+1,) f4
        attrs: world (hash), world_name, level, kind, outcome, seed, start, policy
      embeddings/<key>/<episode id>  (T+1, 128) f4 terrain codes (the embed stage)
      .staging/                  episodes being written (removed on open)

An episode is written into ``.staging/`` and then renamed into ``episodes/``
(an atomic directory rename on a local filesystem), so a store killed at any
moment holds whole episodes only. Nothing time-dependent is stored: the same
collection config gives byte-identical episode files.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from ..errors import InputError
from ..worlds.classes import CLASS_NAMES, NUM_CLASSES
from ..worlds.world import SCHEMA as WORLD_SCHEMA
from ..worlds.world import World

SCHEMA = "vertiadaptor.dataset/1"
DT_S = 0.1
EPISODE_ARRAYS = ("time_s", "pose", "control", "speed_cmd_mps", "speed_mps")
_WORLD_ARRAYS = ("heights", "patch_class", "patch_friction", "patch_hardness", "start_goal")


@dataclass
class Episode:
    """One logged episode at 10 Hz. Shapes: time_s (T+1,), pose (T+1, 6),
    control (T, 2), speed_cmd_mps (T,), speed_mps (T+1,)."""

    id: str
    world: str  # world content hash
    time_s: np.ndarray
    pose: np.ndarray
    control: np.ndarray
    speed_cmd_mps: np.ndarray
    speed_mps: np.ndarray
    attrs: dict

    @property
    def num_transitions(self) -> int:
        return len(self.control)

    @property
    def outcome(self) -> str:
        return self.attrs["outcome"]


class DatasetStore:
    """Read/append access to a dataset directory (see the module docstring)."""

    def __init__(self, path: str | Path, create: bool = False, attrs: dict | None = None):
        self.path = Path(path)
        if create and not (self.path / "zarr.json").exists():
            self._create(attrs or {})
        elif not (self.path / "zarr.json").exists():
            raise InputError("not a dataset (no zarr.json); create one with `vertiadaptor collect`", self.path)
        try:
            self.root = zarr.open_group(self.path, mode="a")
        except Exception as e:  # zarr raises several types on corrupt metadata
            raise InputError(f"cannot open the dataset store: {e}", self.path) from None
        schema = self.root.attrs.get("schema")
        if schema != SCHEMA:
            raise InputError(f"unsupported dataset schema {schema!r} (expected {SCHEMA})", self.path)
        shutil.rmtree(self.path / ".staging", ignore_errors=True)
        for name in ("worlds", "episodes"):  # stores made before creation was atomic may lack these
            if not (self.path / name / "zarr.json").exists():
                self.root.require_group(name)
        self._world_cache: dict[str, World] = {}

    def _create(self, attrs: dict) -> None:
        """Write the empty store beside ``path`` and rename it into place, so a store
        killed while being created is either absent or whole."""
        if self.path.exists() and any(self.path.iterdir()):
            raise InputError("exists and is not a dataset store (no zarr.json); choose another path", self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.creating-{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        root = zarr.open_group(tmp, mode="w", attributes={"schema": SCHEMA, "dt_s": DT_S, **attrs})
        root.require_group("worlds")
        root.require_group("episodes")
        if self.path.exists():
            self.path.rmdir()  # an empty directory the user made
        os.replace(tmp, self.path)

    # ---- attributes -----------------------------------------------------
    @property
    def attrs(self) -> dict:
        return dict(self.root.attrs)

    def update_attrs(self, **values) -> None:
        self.root.attrs.update(values)

    # ---- worlds ---------------------------------------------------------
    def world_hashes(self) -> list[str]:
        return sorted(self.root["worlds"].group_keys())

    def add_world(self, world: World) -> str:
        """Store ``world`` under its content hash (no-op if present); returns the hash."""
        key = world.content_hash()
        if key in self.world_hashes():
            return key
        staging = self.path / ".staging" / f"world-{key}"
        shutil.rmtree(staging, ignore_errors=True)
        meta = {"schema": WORLD_SCHEMA, "name": world.name, "level": world.level, "seed": int(world.seed),
                "kind": world.kind, "cell_m": float(world.cell_m), "patch_m": float(world.patch_m),
                "source": world.source, "metadata": world.metadata}
        g = zarr.open_group(staging, mode="w", attributes=meta)
        for name in _WORLD_ARRAYS:
            data = getattr(world, name)
            chunks = (512, 512) if name == "heights" else data.shape
            g.create_array(name, data=data, chunks=tuple(min(c, s) for c, s in zip(chunks, data.shape)))
        os.replace(staging, self.path / "worlds" / key)
        return key

    def world(self, key: str) -> World:
        if key not in self._world_cache:
            try:
                g = self.root["worlds"][key]
            except KeyError:
                raise InputError(f"world {key} not in the store", self.path) from None
            m = dict(g.attrs)
            self._world_cache[key] = World(**{n: g[n][...] for n in _WORLD_ARRAYS}, level=m["level"], seed=m["seed"],
                                           name=m["name"], kind=m["kind"], cell_m=m["cell_m"],
                                           patch_m=m["patch_m"], source=m["source"], metadata=m["metadata"])
        return self._world_cache[key]

    def world_meta(self, key: str) -> dict:
        return dict(self.root["worlds"][key].attrs)

    # ---- episodes -------------------------------------------------------
    def episode_ids(self) -> list[str]:
        directory = self.path / "episodes"
        return sorted(p.name for p in directory.iterdir() if (p / "zarr.json").exists())

    def write_episode(self, episode: Episode) -> None:
        """Write ``episode`` atomically; an existing episode of that id is left as is."""
        final = self.path / "episodes" / episode.id
        if final.exists():
            return
        staging = self.path / ".staging" / episode.id
        shutil.rmtree(staging, ignore_errors=True)
        g = zarr.open_group(staging, mode="w", attributes={"world": episode.world, **episode.attrs})
        for name in EPISODE_ARRAYS:
            data = np.ascontiguousarray(getattr(episode, name))
            g.create_array(name, data=data, chunks=data.shape if data.size else None)
        os.replace(staging, final)

    def episode(self, episode_id: str) -> Episode:
        try:
            g = self.root["episodes"][episode_id]
        except KeyError:
            raise InputError(f"episode {episode_id} not in the store", self.path) from None
        attrs = dict(g.attrs)
        return Episode(id=episode_id, world=attrs["world"], attrs=attrs, **{n: g[n][...] for n in EPISODE_ARRAYS})

    def episode_attrs(self) -> dict[str, dict]:
        """Episode id -> attributes, read from each episode's metadata only."""
        out = {}
        for eid in self.episode_ids():
            with open(self.path / "episodes" / eid / "zarr.json") as f:
                out[eid] = json.load(f).get("attributes", {})
        return out

    def episodes(self, world: str | None = None) -> list[Episode]:
        attrs = self.episode_attrs()
        return [self.episode(e) for e, a in attrs.items() if world is None or a["world"] == world]

    # ---- embedding caches -----------------------------------------------
    def embedding_keys(self) -> list[str]:
        return sorted(self.root["embeddings"].group_keys()) if "embeddings" in self.root else []

    def embedding_group(self, key: str, attrs: dict | None = None):
        """The cache group ``embeddings/<key>`` (created with ``attrs`` if missing)."""
        emb = self.root.require_group("embeddings")
        if key not in emb:
            return emb.create_group(key, attributes=attrs or {})
        return emb[key]

    def resolve_embedding_key(self, embeddings: str) -> str | None:
        """The embedding cache to read: a key, ``auto`` (the only cache) or ``none`` (None: zeros,
        for models trained without terrain input)."""
        if embeddings == "none":
            return None
        keys = self.embedding_keys()
        if embeddings == "auto":
            if len(keys) == 1:
                return keys[0]
            raise InputError(
                "no embedding cache; run `vertiadaptor embed encode` (or pass --embeddings none)" if not keys
                else f"several embedding caches ({', '.join(keys)}); choose one with --embeddings", self.path)
        if embeddings not in keys:
            raise InputError(f"no embedding cache {embeddings!r}; have {', '.join(keys) or 'none'}", self.path)
        return embeddings

    def has_embeddings(self, key: str, episode_id: str) -> bool:
        return (self.path / "embeddings" / key / episode_id / "zarr.json").exists()

    def write_embeddings(self, key: str, episode_id: str, codes: np.ndarray) -> None:
        """Cache ``codes`` (T+1, E) float32 for an episode, atomically."""
        self.embedding_group(key)
        staging = self.path / ".staging" / f"emb-{key}-{episode_id}"
        shutil.rmtree(staging, ignore_errors=True)
        codes = np.ascontiguousarray(codes, dtype=np.float32)
        zarr.create_array(staging, data=codes, chunks=codes.shape)
        os.replace(staging, self.path / "embeddings" / key / episode_id)

    def read_embeddings(self, key: str, episode_id: str) -> np.ndarray:
        if not self.has_embeddings(key, episode_id):
            raise InputError(f"no cached embeddings {key} for episode {episode_id}; run `vertiadaptor embed "
                             f"encode`", self.path)
        return zarr.open_array(self.path / "embeddings" / key / episode_id, mode="r")[...]

    # ---- splits ---------------------------------------------------------
    def splits(self) -> dict[str, list[str]]:
        """Split name -> world hashes; every world is 'train' until split."""
        splits = self.root.attrs.get("splits")
        return splits if splits else {"train": self.world_hashes(), "val": [], "test": []}

    def set_splits(self, splits: dict[str, list[str]]) -> None:
        known = set(self.world_hashes())
        seen: set[str] = set()
        for name, keys in splits.items():
            unknown = set(keys) - known
            if unknown:
                raise InputError(f"split {name!r} names worlds not in the store: {sorted(unknown)}", self.path)
            if seen & set(keys):
                raise InputError(f"split {name!r} overlaps another split", self.path)
            seen |= set(keys)
        self.update_attrs(splits=splits)

    # ---- summary --------------------------------------------------------
    def info(self) -> dict:
        """Worlds, episodes, samples, hours, outcomes, levels, classes of the worlds
        (``classes_seen``) and logged samples per class under the vehicle."""
        attrs = self.episode_attrs()
        samples = sum(int(a.get("steps", 0)) for a in attrs.values())
        outcomes: dict[str, int] = {}
        for a in attrs.values():
            outcomes[a["outcome"]] = outcomes.get(a["outcome"], 0) + 1
        worlds = self.world_hashes()
        levels: dict[str, int] = {}
        classes: set[int] = set()
        for key in worlds:
            meta = self.world_meta(key)
            levels[meta["level"]] = levels.get(meta["level"], 0) + 1
            classes |= set(np.unique(self.root["worlds"][key]["patch_class"][...]).tolist())
        driven = np.zeros(NUM_CLASSES, np.int64)
        for eid in attrs:
            ep = self.episode(eid)
            pose = ep.pose[:-1][np.isfinite(ep.pose[:-1]).all(-1)]
            if len(pose):
                driven += np.bincount(self.world(ep.world).surface_at(pose[:, :2])[0], minlength=NUM_CLASSES)
        return {"path": str(self.path), "worlds": len(worlds), "episodes": len(attrs), "samples": samples,
                "hours": samples * DT_S / 3600.0, "outcomes": dict(sorted(outcomes.items())),
                "levels": levels, "classes_seen": sorted(classes),
                "samples_per_class": {CLASS_NAMES[c]: int(n) for c, n in enumerate(driven) if n},
                "splits": {k: len(v) for k, v in self.splits().items()}}
