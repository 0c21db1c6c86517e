"""Tiny trained runs on terrain codes, built once a session: a collected store (4 worlds of 20 m, 2 episodes of
4 s each, split 2 / 1 / 1), two tiny SWAEs and their cached codes, and 2-step runs of several methods."""

from __future__ import annotations

from pathlib import Path

from vertiadaptor import cli
from vertiadaptor.collect.collector import CollectConfig, collect
from vertiadaptor.dataset.patches import PatchConfig
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.embed.swae import SWAEConfig
from vertiadaptor.embed.training import SWAETrainConfig, train_swae
from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.worlds import generate_world

METHODS = ("va", "mlp", "node", "maml", "va-vel")
_BUILT: dict[str, Path] = {}


def collect_store(root: Path, levels: tuple[str, ...], seed: int) -> Path:
    """A store of one 20 m world per level (world seeds from ``seed``), 2 episodes of 4 s each."""
    worlds = []
    for k, level in enumerate(levels):
        w = generate_world(level, "mixed", seed + k, size_m=20.0)
        worlds.append((w.save(root / "worlds" / w.name), w))
    store = DatasetStore(root / "data.zarr", create=True)
    list(collect(store, worlds, CollectConfig(2, 4.0, seed=seed, start_margin_m=4.0), LocalExecutor(1)))
    return root / "data.zarr"


def encode(data: Path, swaes: Path) -> None:
    assert cli.main(["embed", "encode", "--data", str(data), "--elevation", str(swaes / "elevation"),
                     "--semantic", str(swaes / "semantic"), "--no-progress", "--json"]) == 0


def build(root: Path) -> Path:
    """``root`` holding data.zarr, elevation/, semantic/ and one run folder per method of :data:`METHODS`."""
    if "root" in _BUILT:
        return _BUILT["root"]
    data = collect_store(root, ("low", "medium", "high", "low"), 0)
    loop = dict(steps=4, batch_size=16, validate_every=4, val_samples=16, checkpoint_every=4, scale_samples=32,
                num_projections=16, tensorboard=False)
    for modality in ("elevation", "semantic"):
        train_swae(DatasetStore(data), SWAETrainConfig(swae=SWAEConfig(modality, PatchConfig(size=32), channels=(8, 16, 32)), **loop), root / modality)
    encode(data, root)
    assert cli.main(["dataset", "split", str(data), "--test-fraction", "0.25", "--val-fraction", "0.25",
                     "--allow-missing-classes", "--json"]) == 0
    for method in METHODS:
        extra = [] if method.startswith("va") else ["--adaptation.steps", "3"]
        assert cli.main(["train", "--method", method, "--data", str(data), "--out", str(root / method),
                         "--preset", "tiny", "--steps", "2", "--num-trajectories", "5", "--num-examples", "2",
                         "--no-progress", "--json", *extra]) == 0
    _BUILT["root"] = root
    return root
