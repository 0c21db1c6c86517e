"""Run integrity: the weights' sha256 is recomputed on every load of a run or an SWAE checkpoint and must be the
one model.json records (an altered weight or a model.json of another run is refused in one line naming the weights
file), an adapted folder
loads only against the run it was adapted from, and identical weights give identical file bytes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vertiadaptor.checkpoints import MODEL_META, MODEL_WEIGHTS
from vertiadaptor.dataset.patches import PatchConfig
from vertiadaptor.embed.swae import SWAE, SWAEConfig, load_swae, save_swae
from vertiadaptor.errors import InputError
from vertiadaptor.models import api, save_model
from vertiadaptor.models.va.model import VA, VAConfig

SRC = Path(api.__file__).resolve().parents[2]


def _run(folder: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    save_model(VA(VAConfig(k=3, hidden=12, embed_hidden=8)), folder)
    return folder


def _flip_last_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01  # inside the last tensor's data, not the header
    path.write_bytes(bytes(data))


def _replace_sha256(path: Path) -> None:
    meta = json.loads(path.read_text())
    path.write_text(json.dumps({**meta, "sha256": "0" * 64}))


@pytest.mark.parametrize("damage", [lambda run: _flip_last_byte(run / MODEL_WEIGHTS),
                                    lambda run: _replace_sha256(run / MODEL_META)],
                         ids=["a flipped weight byte", "a replaced sha256"])
def test_an_altered_run_is_refused_in_one_line_naming_the_weights(damage, tmp_path, refused):
    run = _run(tmp_path / "run")
    api.load(run)
    damage(run)
    with pytest.raises(InputError, match="sha256") as e:
        api.load(run)
    assert e.value.path == run / MODEL_WEIGHTS
    line = refused(["evaluate", "--runs", str(run), "--data", str(tmp_path / "data.zarr"), "--out",
                    str(tmp_path / "ev")], f"{run / MODEL_WEIGHTS}: the weights' sha256 is ")
    assert "model.json records" in line


@pytest.mark.parametrize("damage", [_flip_last_byte, None], ids=["a flipped weight byte", "a replaced sha256"])
def test_an_altered_swae_checkpoint_is_refused_naming_the_weights(damage, tmp_path):
    folder = save_swae(SWAE(SWAEConfig(patch=PatchConfig(size=32))), tmp_path / "elevation")
    load_swae(folder)
    if damage is None:
        _replace_sha256(folder / MODEL_META)
    else:
        damage(folder / MODEL_WEIGHTS)
    with pytest.raises(InputError, match="the weights' sha256 is .* but model.json records") as e:
        load_swae(folder)
    assert e.value.path == folder / MODEL_WEIGHTS


def _adapted(run_dir: Path, out: Path) -> Path:
    run = api.load(run_dir)
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal(0, 0.05, (21, 6)), axis=0)
    controls = np.stack([rng.uniform(-1, 1, 20), rng.uniform(0, 2, 20)], 1)
    api.save_adapted(out, run, api.adapt(run, api.examples_from_arrays(poses, controls)))
    return out


def test_an_adapted_folder_loads_only_against_the_weights_it_was_adapted_from(tmp_path):
    first, second = _run(tmp_path / "first", 0), _run(tmp_path / "second", 1)
    adapted = _adapted(first, tmp_path / "adapted")
    api.load_adapted(adapted, run_dir=first)
    (second / MODEL_META).write_text((first / MODEL_META).read_text())  # the first run's model.json, other weights
    with pytest.raises(InputError, match="the weights' sha256 is .* but model.json records") as e:
        api.load_adapted(adapted, run_dir=second)
    assert e.value.path == second / MODEL_WEIGHTS
    with pytest.raises(InputError, match="not from"):
        api.load_adapted(adapted, run_dir=_run(tmp_path / "third", 2))


def test_identical_weights_give_identical_bytes(tmp_path):
    files = {(_run(tmp_path / f"run{k}") / MODEL_WEIGHTS).read_bytes() for k in range(6)}  # metadata: random order
    assert len(files) == 1
    assert api.load(tmp_path / "run0").meta["sha256"] == api.load(tmp_path / "run5").meta["sha256"]


@pytest.mark.slow
def test_identical_weights_give_identical_bytes_in_other_processes(tmp_path):
    code = ("import sys, torch; from vertiadaptor.models import save_model; "
            "from vertiadaptor.models.va.model import VA, VAConfig; torch.manual_seed(0); "
            "save_model(VA(VAConfig(k=3, hidden=12, embed_hidden=8)), sys.argv[1])")
    for k in range(2):
        env = {**os.environ, "PYTHONPATH": str(SRC), "PYTHONHASHSEED": str(k)}
        subprocess.run([sys.executable, "-c", code, str(tmp_path / f"run{k}")], env=env, check=True, timeout=300)
    here = _run(tmp_path / "here") / MODEL_WEIGHTS
    assert {(tmp_path / f"run{k}" / MODEL_WEIGHTS).read_bytes() for k in range(2)} == {here.read_bytes()}
