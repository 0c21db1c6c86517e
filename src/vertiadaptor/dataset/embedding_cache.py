"""The embedding cache of a dataset store: ``embeddings/<key>/<episode id>`` (T+1, E) float32 terrain codes,
one array a logged pose, written by the embed stage (docs/embeddings.md) and read by training, evaluation and
the API. A part of :class:`~vertiadaptor.dataset.store.DatasetStore` (its layout and rules: ``store.py``)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import zarr

from ..errors import InputError
from ..files import check_name, resolve_recorded
from .zarr_files import ALL_CHUNKS, CODECS, read_whole


class EmbeddingCache:
    """The cache methods of ``DatasetStore``, on its ``path``, ``root``, writer lock (``writing``) and staging
    (``_stage``)."""

    def embedding_keys(self) -> list[str]:
        return sorted(self.root["embeddings"].group_keys()) if "embeddings" in self.root else []

    def embedding_group(self, key: str, attrs: dict | None = None):
        """The cache group ``embeddings/<key>`` (created with ``attrs`` if missing)."""
        check_name(key, "embedding key", self.path)
        if key in self.embedding_keys():
            return self.root["embeddings"][key]
        with self.writing():
            return self.root.require_group("embeddings").create_group(key, attributes=attrs or {})

    def embedding_checkpoints(self, key: str) -> tuple[Path, Path] | None:
        """The (elevation, semantic) SWAE checkpoints the cache ``key`` was encoded with, as its attributes record
        them (``files.resolve_recorded`` against the store); None when the store has no such cache or it records
        no paths."""
        if key not in self.embedding_keys():
            return None
        attrs = dict(self.root["embeddings"][key].attrs)
        paths = [(attrs.get(m) or {}).get("path") if isinstance(attrs.get(m), dict) else None
                 for m in ("elevation", "semantic")]
        if not all(isinstance(p, str) for p in paths):
            return None
        return resolve_recorded(paths[0], self.path), resolve_recorded(paths[1], self.path)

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
                "no embedding cache; run `vertiadaptor embed encode` (or pass embeddings=none)" if not keys
                else f"several embedding caches ({', '.join(keys)}); choose one with embeddings", self.path,
                field="embeddings")
        if embeddings not in keys:
            raise InputError(f"no embedding cache {embeddings!r}; have {', '.join(keys) or 'none'}", self.path)
        return embeddings

    def has_embeddings(self, key: str, episode_id: str) -> bool:
        check_name(key, "embedding key", self.path)
        check_name(episode_id, "episode id", self.path)
        return (self.path / "embeddings" / key / episode_id / "zarr.json").exists()

    def write_embeddings(self, key: str, episode_id: str, codes: np.ndarray) -> None:
        """Cache ``codes`` (T+1, E) float32 for an episode, atomically (replacing a cached one)."""
        check_name(episode_id, "episode id", self.path)
        with self.writing():
            self.embedding_group(key)
            staging = self._stage(f"emb-{key}-{episode_id}")
            codes = np.ascontiguousarray(codes, dtype=np.float32)
            zarr.create_array(staging, data=codes, chunks=tuple(max(1, n) for n in codes.shape),
                              compressors=CODECS, config=ALL_CHUNKS)
            target = self.path / "embeddings" / key / episode_id
            if target.exists():
                os.replace(target, self._stage(f"replaced-emb-{key}-{episode_id}"))
            os.replace(staging, target)

    def read_embeddings(self, key: str, episode_id: str) -> np.ndarray:
        if not self.has_embeddings(key, episode_id):
            raise InputError(f"no cached embeddings {key} for episode {episode_id}; run `vertiadaptor embed "
                             f"encode`", self.path)
        folder = self.path / "embeddings" / key / episode_id
        return read_whole(zarr.open_array(folder, mode="r"), f"embeddings {key} of episode {episode_id}", folder)
