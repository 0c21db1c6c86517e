"""Two `embed encode` processes on one store at once: neither fails, every episode's codes are written once
(one key) or by each encoder (two keys), and the store ends valid."""

from __future__ import annotations

import multiprocessing as mp
import shutil
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from vertiadaptor.dataset.patches import PatchConfig
from vertiadaptor.dataset.store import STAGING, DatasetStore
from vertiadaptor.embed.encoding import TerrainEncoder, encode_dataset
from vertiadaptor.embed.swae import SWAE, SWAEConfig, save_swae
from vertiadaptor.parallel import single_torch_thread

ROUNDS = 3


@pytest.fixture(scope="module")
def swaes(tmp_path_factory) -> dict[str, Path]:
    """Untrained tiny SWAEs (S = 32): two elevation ones (two cache keys) and a semantic one."""
    folder = tmp_path_factory.mktemp("swaes")
    out = {}
    for name, modality, seed in (("elevation", "elevation", 0), ("elevation2", "elevation", 1),
                                 ("semantic", "semantic", 0)):
        model = SWAE(SWAEConfig(modality=modality, patch=PatchConfig(size=32), channels=(8, 16)), seed=seed)
        out[name] = save_swae(model, folder / name)
    return out


def _encode(job: tuple[Path, Path, Path, object]) -> dict:
    """One encoder of the store at ``path``, started once both wait at ``barrier``: its last progress state."""
    path, elevation, semantic, barrier = job
    store, encoder = DatasetStore(path), TerrainEncoder(elevation, semantic)
    barrier.wait(timeout=120)
    return list(encode_dataset(store, encoder))[-1]


@pytest.mark.parametrize("keys", ["one key", "two keys"])
def test_two_encoders_at_once_on_one_store(recorded_dataset, swaes, tmp_path, keys):
    elevations = [swaes["elevation"], swaes["elevation" if keys == "one key" else "elevation2"]]
    encoders = [TerrainEncoder(e, swaes["semantic"]) for e in elevations]
    ids = recorded_dataset.episode_ids()
    context = mp.get_context("spawn")
    with context.Manager() as manager, ProcessPoolExecutor(2, context, single_torch_thread) as pool:
        for round_ in range(ROUNDS):
            path = shutil.copytree(recorded_dataset.path, tmp_path / f"round-{round_}.zarr")
            barrier = manager.Barrier(2)
            futures = [pool.submit(_encode, (path, e, swaes["semantic"], barrier)) for e in elevations]
            results = [f.result(timeout=300) for f in futures]  # an encoder that failed raises here
            store = DatasetStore(path)
            assert sorted(store.embedding_keys()) == sorted({e.key for e in encoders})
            if keys == "one key":
                assert sum(r["written"] for r in results) == len(ids), results  # each episode written once
                assert all(r["written"] + r["skipped"] == len(ids) for r in results), results
            else:
                assert all(r["written"] == len(ids) for r in results), results
            damaged = store.verify()
            assert not any(damaged.values()), damaged
            assert not (path / STAGING).exists() or not any((path / STAGING).iterdir())
    for encoder in encoders:  # the codes are those of one encoder alone
        for eid in ids:
            episode = store.episode(eid)
            expected = encoder.encode_poses(store.world(episode.world), episode.pose).numpy()
            np.testing.assert_allclose(store.read_embeddings(encoder.key, eid), expected, atol=1e-5, rtol=1e-5)
