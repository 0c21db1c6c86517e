"""Every navigation method, with models trained here, reaches the goal of a route on an unseen flat world: the
trial loop, the adaptation modes and MPPI with real learned dynamics (the other tests drive a stand-in
planner or the bicycle). Models of 2 training steps on the same data time out on that route (measured: 4 of
the 6 learned methods), so the test fails when the learned dynamics cannot plan."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.collect.collector import CollectConfig, collect
from vertiadaptor.dataset.patches import PatchConfig
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.embed.swae import SWAEConfig
from vertiadaptor.embed.training import SWAETrainConfig, train_swae
from vertiadaptor.parallel import LocalExecutor

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_thread")]

METHODS = ("va", "va-vel", "maml")
TIMEOUT_S = 10.0
"""trained models drive the ~8 m route in about 3-4 s (at up to 3 m/s); 2-step models took 14 s or timed out"""


@pytest.fixture(scope="module")
def trained(flat_world, tmp_path_factory) -> Path:
    """Three flat training worlds and a flat validation one (frictions 0.75-0.9), 3 drives of 20 s each, tiny
    SWAEs, and VA, VA-vel and MAML trained with the tiny preset (150 steps)."""
    root = tmp_path_factory.mktemp("trained")
    worlds = []
    for k in range(4):
        w = flat_world(24.0, name=f"flat-{k}")
        w.patch_friction[:] = 0.75 + 0.05 * k
        worlds.append((w.save(root / "worlds" / w.name), w))
    store = DatasetStore(root / "data.zarr", create=True)
    list(collect(store, worlds, CollectConfig(3, 20.0, seed=0, start_margin_m=5.0), LocalExecutor(1), progress=False))
    loop = dict(steps=4, batch_size=16, validate_every=4, val_samples=16, checkpoint_every=4, scale_samples=32,
                num_projections=16, tensorboard=False)
    for modality in ("elevation", "semantic"):
        train_swae(DatasetStore(root / "data.zarr"), SWAETrainConfig(swae=SWAEConfig(modality, PatchConfig(size=32), channels=(8, 16, 32)), **loop), root / modality)
    data = str(root / "data.zarr")
    assert cli.main(["embed", "encode", "--data", data, "--elevation", str(root / "elevation"), "--semantic",
                     str(root / "semantic"), "--no-progress", "--json"]) == 0
    assert cli.main(["dataset", "split", data, "--test-fraction", "0.25", "--val-fraction", "0.25",
                     "--allow-missing-classes", "--json"]) == 0
    for method in METHODS:
        assert cli.main(["train", "--method", method, "--data", data, "--out", str(root / method), "--preset",
                         "tiny", "--no-progress", "--json"]) == 0
    return root


def test_every_method_reaches_the_goal_on_an_unseen_flat_world(trained, flat_world, tmp_path, capsys):
    test_world = flat_world(20.0, name="flat-test")
    test_world.patch_friction[:] = 0.7  # a friction no training world has
    test_world.save(tmp_path / "worlds" / test_world.name)
    common = ["--worlds", str(tmp_path / "worlds"), "--levels", "low", "--trials", "1", "--explore-s", "3",
              "--timeout-s", str(TIMEOUT_S), "--timing", "wait", "--mppi.samples", "32", "--mppi.horizon", "10",
              "--no-figures", "--json", "--elevation", str(trained / "elevation"), "--semantic",
              str(trained / "semantic")]
    assert cli.main(["navigate", "--run", str(trained / "va"), "--adapt", "once", "every:5s", "rls", "none",
                     "--out", str(tmp_path / "va"), *common]) == 0
    assert cli.main(["navigate", "--run", str(trained / "va-vel"), str(trained / "maml"), "--adapt", "once",
                     "--no-reference", "--out", str(tmp_path / "others"), *common]) == 0
    capsys.readouterr()
    driven = {}
    for out in (tmp_path / "va", tmp_path / "others"):
        for t in json.loads((out / "navigation.json").read_text())["trials"]:
            driven[t["method"]] = (t, json.loads((out / t["file"]).read_text()))
    assert sorted(driven) == sorted(["va*", "va-dagger", "va-ddagger", "va-prior", "bicycle", "va-vel*", "maml*"])
    for method, (t, record) in driven.items():
        distance = math.dist(record["route"]["start"], record["route"]["goal"])
        assert t["success"], (method, t["failure"])
        assert distance >= 5.0 and t["time_s"] >= (distance - 1.5) / 3.0  # no faster than the speed limit allows


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_on_cuda_every_va_mode_reaches_the_goal_too(trained, flat_world, tmp_path, capsys):
    """``navigate --device cuda``: models, terrain field and planner on the GPU, the same route reached."""
    test_world = flat_world(20.0, name="flat-test")
    test_world.patch_friction[:] = 0.7
    test_world.save(tmp_path / "worlds" / test_world.name)
    assert cli.main(["navigate", "--run", str(trained / "va"), "--adapt", "once", "every:5s", "rls", "--device",
                     "cuda", "--worlds", str(tmp_path / "worlds"), "--levels", "low", "--trials", "1", "--explore-s",
                     "3", "--timeout-s", str(TIMEOUT_S), "--timing", "wait", "--mppi.samples", "32",
                     "--mppi.horizon", "10", "--no-figures", "--json", "--elevation", str(trained / "elevation"),
                     "--semantic", str(trained / "semantic"), "--out", str(tmp_path / "cuda")]) == 0
    capsys.readouterr()
    trials = json.loads((tmp_path / "cuda" / "navigation.json").read_text())["trials"]
    assert sorted(t["method"] for t in trials) == ["bicycle", "va*", "va-dagger", "va-ddagger"]
    assert all(t["success"] for t in trials), [(t["method"], t["failure"]) for t in trials]
