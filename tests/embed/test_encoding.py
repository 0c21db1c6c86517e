import json
import shutil

import numpy as np
import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.dataset.sampler import DatasetSampler
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.embed.encoding import TerrainEncoder, encode_dataset
from vertiadaptor.embed.swae import load_swae, save_swae
from vertiadaptor.embed.training import train_swae


@pytest.fixture
def store_copy(dataset, tmp_path):
    shutil.copytree(dataset, tmp_path / "copy.zarr")
    return tmp_path / "copy.zarr"


def test_trained_checkpoints_record_config(checkpoints):
    for m in ("elevation", "semantic"):
        meta = json.loads((checkpoints[m] / "model.json").read_text())
        assert meta["modality"] == m and meta["latent_dim"] == 64 and meta["step"] == 12
        assert meta["patch"]["size"] == 32 and meta["training"]["steps"] == 12
        assert meta["validation"] == "one train world held out" and len(meta["val_worlds"]) == 1
        assert [p.name for p in checkpoints[m].glob("trainer-*")] == ["trainer-00000012.safetensors"]
    assert json.loads((checkpoints["elevation"] / "model.json").read_text())["normalization"]["scale_m"] > 0


def test_encode_poses_shape_nan_rows_and_batches(checkpoints, dataset):
    store = DatasetStore(dataset)
    enc = TerrainEncoder(checkpoints["elevation"], checkpoints["semantic"], batch_size=7)
    world = store.world(store.world_hashes()[0])
    poses = store.episodes(store.world_hashes()[0])[0].pose[:20].copy()
    poses[3] = np.nan
    codes = enc.encode_poses(world, poses)
    assert codes.shape == (20, 128) and codes.dtype == torch.float32
    assert torch.isnan(codes[3]).all() and torch.isfinite(codes[np.arange(20) != 3]).all()
    one_batch = TerrainEncoder(checkpoints["elevation"], checkpoints["semantic"], batch_size=256)
    assert torch.allclose(one_batch.encode_poses(world, poses)[4:], codes[4:], atol=1e-5, equal_nan=True)
    # the elevation half ignores z, the semantic half too (patches are z-free)
    shifted = poses.copy()
    shifted[:, 2] += 3.0
    assert torch.allclose(enc.encode_poses(world, shifted)[4:], codes[4:], atol=1e-4)
    with pytest.raises(ValueError):
        enc.encode_poses(world, poses[:, :3])


def test_encoder_rejects_swapped_checkpoints(checkpoints):
    from vertiadaptor.errors import InputError

    with pytest.raises(InputError, match="semantic model"):
        TerrainEncoder(checkpoints["semantic"], checkpoints["elevation"])


def test_cache_is_keyed_by_checkpoint_and_resumable(checkpoints, store_copy, tmp_path):
    store = DatasetStore(store_copy)
    enc = TerrainEncoder(checkpoints["elevation"], checkpoints["semantic"])
    first = list(encode_dataset(store, enc))
    n = len(store.episode_ids())
    assert first[-1]["written"] == n and first[-1]["skipped"] == 0
    assert store.embedding_keys() == [enc.key]
    attrs = dict(store.embedding_group(enc.key).attrs)
    assert attrs["elevation"]["sha256"] == enc.hashes["elevation"] and attrs["semantic"]["path"].endswith("semantic")
    for eid in store.episode_ids():
        codes = store.read_embeddings(enc.key, eid)
        assert codes.shape == (len(store.episode(eid).pose), 128) and codes.dtype == np.float32
    mtimes = {p: p.stat().st_mtime_ns for p in (store_copy / "embeddings").rglob("*") if p.is_file()}
    again = list(encode_dataset(DatasetStore(store_copy), TerrainEncoder(checkpoints["elevation"],
                                                                         checkpoints["semantic"])))
    assert again[-1]["written"] == 0 and again[-1]["skipped"] == n
    assert {p: p.stat().st_mtime_ns for p in (store_copy / "embeddings").rglob("*") if p.is_file()} == mtimes
    # an interrupted encode resumes: drop one episode's cache and rerun
    victim = store.episode_ids()[1]
    shutil.rmtree(store_copy / "embeddings" / enc.key / victim)
    resumed = list(encode_dataset(DatasetStore(store_copy), enc))
    assert resumed[-1]["written"] == 1 and resumed[-1]["episode"] == victim
    # a different checkpoint (one more training step) gives a new key; the old cache is untouched
    other = tmp_path / "elev2"
    m = load_swae(checkpoints["elevation"])
    with torch.no_grad():
        m.encoder[0].bias.add_(0.01)
    save_swae(m, other, step=13)
    enc2 = TerrainEncoder(other, checkpoints["semantic"])
    assert enc2.key != enc.key
    list(encode_dataset(DatasetStore(store_copy), enc2))
    assert sorted(DatasetStore(store_copy).embedding_keys()) == sorted([enc.key, enc2.key])
    eid = store.episode_ids()[0]
    a, b = store.read_embeddings(enc.key, eid), store.read_embeddings(enc2.key, eid)
    assert not np.array_equal(a[:, :64], b[:, :64]) and np.array_equal(a[:, 64:], b[:, 64:])
    # bf16 is its own key
    assert TerrainEncoder(checkpoints["elevation"], checkpoints["semantic"], precision="bf16").key != enc.key
    # the cache feeds the models' sampler
    sampler = DatasetSampler(DatasetStore(store_copy), "train", embeddings=enc.key)
    batch = sampler.sample(1, 2, 5, torch.Generator().manual_seed(0))
    assert batch.embedding.shape == (1, 2, 5, 128) and torch.isfinite(batch.embedding).all()


BF16_CODE_TOLERANCE = 0.03
"""bound on ||codes_bf16 - codes_fp32|| / ||codes_fp32||: bfloat16 keeps 8 significant bits (relative rounding
0.4 %), and a few layers of such roundings stay well inside 3 %"""


def test_auto_precision_encodes_as_the_device_decides_and_bf16_codes_follow_fp32(checkpoints, dataset, cpu_bf16):
    """The oracle is the fp32 encoder: auto is it on a CPU without bf16 hardware; where the CPU has bf16 units
    auto is the bf16 encoder (its key, its codes), whose codes stay within the tolerance of the fp32 ones."""
    store = DatasetStore(dataset)
    world = store.world(store.world_hashes()[0])
    poses = store.episodes(store.world_hashes()[0])[0].pose[:24]
    paths = checkpoints["elevation"], checkpoints["semantic"]
    fp32, bf16 = TerrainEncoder(*paths), TerrainEncoder(*paths, precision="bf16")
    want = fp32.encode_poses(world, poses)
    cpu_bf16(False)
    slow = TerrainEncoder(*paths, precision="auto")
    assert (slow.precision, slow.key) == ("fp32", fp32.key) and torch.equal(slow.encode_poses(world, poses), want)
    cpu_bf16(True)
    fast = TerrainEncoder(*paths, precision="auto")
    assert (fast.precision, fast.key) == ("bf16", bf16.key) and fast.key != fp32.key
    assert fast.attrs(dataset)["precision"] == "bf16" and fp32.attrs(dataset)["precision"] == "fp32"
    codes = fast.encode_poses(world, poses)
    assert torch.equal(codes, bf16.encode_poses(world, poses)) and codes.dtype == torch.float32
    rel = float((codes - want).norm() / want.norm())
    assert 0 < rel < BF16_CODE_TOLERANCE, rel


def test_embed_encode_precision_auto_records_the_resolved_precision(checkpoints, store_copy, cpu_bf16, capsys):
    args = ["embed", "encode", "--data", str(store_copy), "--elevation", str(checkpoints["elevation"]),
            "--semantic", str(checkpoints["semantic"]), "--precision", "auto", "--no-progress", "--json"]
    for fast, precision in ((False, "fp32"), (True, "bf16")):
        cpu_bf16(fast)
        assert cli.main(args) == 0
        res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        key = TerrainEncoder(checkpoints["elevation"], checkpoints["semantic"], precision=precision).key
        assert (res["precision"], res["key"]) == (precision, key)
        assert DatasetStore(store_copy).embedding_group(key).attrs["precision"] == precision


def test_training_resumes_exactly(dataset, tmp_path, tiny_config, kill_checkpoint, monkeypatch):
    from vertiadaptor.errors import InputError

    store = DatasetStore(dataset)
    cfg = tiny_config("elevation", steps=8, checkpoint_every=4)
    full = train_swae(store, cfg, tmp_path / "full")
    kill_checkpoint(8, 0)  # killed right after the step-4 checkpoint, before any file of step 8's
    with pytest.raises(KeyboardInterrupt):
        train_swae(store, cfg, tmp_path / "part")
    monkeypatch.undo()
    assert load_swae(tmp_path / "part").step == 4
    resumed = train_swae(store, cfg, tmp_path / "part")
    assert resumed["resumed_from"] == 4 and full["resumed_from"] is None
    a, b = load_swae(tmp_path / "full"), load_swae(tmp_path / "part")
    assert b.step == 8
    for (k, v), (_, w) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(v, w), k  # the same computation in the same process: bit-identical
    with pytest.raises(InputError, match="batch_size: 16 there, 8 here"):
        train_swae(store, tiny_config("elevation", steps=9, batch_size=8), tmp_path / "part")
    again = train_swae(store, tiny_config("elevation", steps=4, batch_size=8), tmp_path / "part", resume=False)
    assert again["resumed_from"] is None and load_swae(tmp_path / "part").step == 4


@pytest.mark.parametrize("crash_after", [1, 2])
def test_training_resumes_after_a_crash_between_checkpoint_writes(dataset, tmp_path, tiny_config, monkeypatch,
                                                                   kill_checkpoint, crash_after):
    """A kill after the trainer state (1) or after the weights (2) of step 4: re-running resumes exactly."""
    store = DatasetStore(dataset)
    cfg = tiny_config("elevation", steps=6, checkpoint_every=2)
    train_swae(store, cfg, tmp_path / "full")
    kill_checkpoint(4, crash_after)
    with pytest.raises(KeyboardInterrupt):
        train_swae(store, cfg, tmp_path / "part")
    monkeypatch.undo()
    assert json.loads((tmp_path / "part" / "model.json").read_text())["step"] == 2  # step 4's never written
    resumed = train_swae(store, cfg, tmp_path / "part")
    assert resumed["resumed_from"] == (2 if crash_after == 1 else 4)
    assert [p.name for p in (tmp_path / "part").glob("trainer-*")] == ["trainer-00000006.safetensors"]
    a, b = load_swae(tmp_path / "full"), load_swae(tmp_path / "part")
    assert b.step == 6
    for (k, v), (_, w) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(v, w), k


def test_cli_train_encode_show(dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(cli.GROUPS, "embed", ("vertiadaptor.embed.commands", "terrain embeddings"))
    data = tmp_path / "d.zarr"
    shutil.copytree(dataset, data)
    for m in ("elevation", "semantic"):
        rc = cli.main(["embed", "train", "--data", str(data), "--modality", m, "--out", str(tmp_path / m),
                       "--steps", "4", "--batch-size", "8", "--patch.size", "32", "--validate-every", "2",
                       "--val-samples", "16", "--no-progress", "--json"])
        assert rc == 0
        res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert res["steps"] == 4 and "recon" in res["val"]
    assert list((tmp_path / "elevation" / "tensorboard").iterdir())  # TensorBoard event file
    args = ["--data", str(data), "--elevation", str(tmp_path / "elevation"), "--semantic", str(tmp_path / "semantic")]
    assert cli.main(["embed", "encode", *args, "--no-progress", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["written"] == len(DatasetStore(data).episode_ids()) and len(res["key"]) == 16
    assert cli.main(["embed", "encode", *args, "--no-progress", "--json"]) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again["written"] == 0 and again["key"] == res["key"]
    assert cli.main(["embed", "encode", *args, "--no-resume", "--no-progress", "--json"]) == 0
    redone = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert redone["written"] == res["written"] and redone["skipped"] == 0 and redone["key"] == res["key"]
    out = tmp_path / "fig" / "emb.png"
    assert cli.main(["embed", "show", *args, "--out", str(out), "--samples", "60", "--examples", "3", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out.stat().st_size > 10_000 and (tmp_path / "fig" / "emb_codes.png").stat().st_size > 10_000
    # input errors become one line and exit code 2
    assert cli.main(["embed", "encode", "--data", str(data), "--elevation", str(tmp_path / "nope"),
                     "--semantic", str(tmp_path / "semantic"), "--no-progress"]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert cli.main(["embed", "train", "--data", str(data), "--modality", "elevation", "--out",
                     str(tmp_path / "x"), "--patch.size", "48", "--no-progress"]) == 2
