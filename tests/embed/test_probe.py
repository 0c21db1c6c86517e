"""The embedding quality check: the linear probe, per-class reconstruction error, the command."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.dataset.patches import PatchConfig
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.embed.encoding import TerrainEncoder
from vertiadaptor.embed.linear_probe import fit_linear_probe, probe_report
from vertiadaptor.embed.probe import ProbeConfig, centre_xy, probe_embeddings, reconstruction_by_class, sample_poses
from vertiadaptor.embed.swae import SWAE, SWAEConfig, centre_height
from vertiadaptor.errors import ConfigError
from vertiadaptor.worlds.classes import CLASS_NAMES


def _separable(n: int, d: int, k: int, rng: np.random.Generator):
    """Codes in k clusters (random centres, spread 0.3 per dimension): linearly separable classes."""
    centres = rng.standard_normal((k, d))
    y = rng.integers(0, k, n)
    return centres[y] + 0.3 * rng.standard_normal((n, d)), y


def test_probe_reaches_100_percent_on_linearly_separable_codes():
    rng = np.random.default_rng(0)
    x, y = _separable(3000, 64, 6, rng)
    rep = probe_report(x[:1500], y[:1500], x[1500:], y[1500:])
    assert rep["train_accuracy"] > 0.995 and rep["accuracy"] > 0.98, rep["accuracy"]
    assert rep["chance"] == pytest.approx(1 / 6) and rep["ceiling"] == 1.0
    assert np.array(rep["confusion"]["matrix"]).sum() == 1500


def test_probe_is_at_chance_on_random_labels():
    rng = np.random.default_rng(1)
    k = 5
    x = rng.standard_normal((6000, 64))
    y = rng.integers(0, k, 6000)
    rep = probe_report(x[:3000], y[:3000], x[3000:], y[3000:])
    assert abs(rep["accuracy"] - 1 / k) < 0.04, rep["accuracy"]
    assert rep["train_accuracy"] > rep["accuracy"] + 0.05  # it fits the noise, and that does not transfer


def test_probe_counts_unseen_labels_as_errors_and_is_deterministic():
    rng = np.random.default_rng(2)
    x, y = _separable(1200, 8, 3, rng)
    train = y != 2  # label 2 never appears in training
    rep = probe_report(x[train][:400], y[train][:400], x, y, names={0: "a", 1: "b", 2: "c"})
    assert rep["per_class"]["c"]["accuracy"] == 0.0 and rep["per_class"]["c"]["train"] == 0
    assert rep["unseen_labels_not_in_training"] == ["c"]
    assert rep["ceiling"] == pytest.approx(float((y != 2).mean()))
    assert rep["accuracy"] <= rep["ceiling"] + 1e-12 and rep["accuracy_seen_labels"] > 0.95
    assert rep["chance"] == 0.5
    p1, p2 = fit_linear_probe(x[:300], y[:300]), fit_linear_probe(x[:300], y[:300])
    assert torch.equal(p1.weight, p2.weight)
    # a constant input dimension and a single label do not break the fit
    xc = np.concatenate([x[:50], np.ones((50, 1))], 1)
    assert fit_linear_probe(xc, y[:50]).predict(xc).shape == (50,)
    assert (fit_linear_probe(x[:10], np.full(10, 7)).predict(x[10:20]) == 7).all()


@pytest.mark.parametrize("modality", ["elevation", "semantic"])
def test_reconstruction_by_class_equals_numpy(modality):
    torch.manual_seed(0)
    cfg = SWAEConfig(modality=modality, patch=PatchConfig(size=16), channels=(4,), elevation_scale_m=0.7)
    model = SWAE(cfg, seed=3).eval()
    rng = np.random.default_rng(4)
    b = 24
    if modality == "elevation":
        raw = torch.from_numpy(rng.normal(0, 0.5, (b, 16, 16)).astype(np.float32))
        x = raw.numpy().astype(np.float64)
        x = (x - x[:, 7:9, 7:9].mean((1, 2))[:, None, None]) / 0.7
        x = x[:, None]
        assert np.allclose(centre_height(raw).numpy(), raw.numpy()[:, 7:9, 7:9].mean((1, 2)), atol=1e-6)
    else:
        raw = torch.from_numpy(rng.integers(0, 256, (b, 16, 16, 3)).astype(np.uint8))
        x = raw.numpy().astype(np.float64).transpose(0, 3, 1, 2) / 255.0
    labels = np.array([0, 3, 7, 3, 0, 9] * 4)
    with torch.no_grad():
        recon = model(torch.from_numpy(x).float())[0].double().numpy()
    per_sample = ((recon - x) ** 2).mean((1, 2, 3))
    table = reconstruction_by_class(model, raw, labels)
    assert set(table) == {CLASS_NAMES[c] for c in (0, 3, 7, 9)} | {"all"}
    for c in (0, 3, 7, 9):
        m = labels == c
        row = table[CLASS_NAMES[c]]
        assert row["n"] == m.sum()
        assert row["mse"] == pytest.approx(per_sample[m].mean(), rel=1e-5)
        assert row["mse_rel"] == pytest.approx(per_sample[m].mean() / x[m].var(0).mean(), rel=1e-5)
    assert table["all"]["mse"] == pytest.approx(per_sample.mean(), rel=1e-5)


def test_centre_xy_is_the_centre_sample_of_the_patch():
    from vertiadaptor.dataset.patches import sample_points

    poses = np.array([[1.0, -2.0, 0.3, 0.1, 0.0, 0.7], [0.0, 0.0, 0.0, 0.0, 0.0, -2.9]])
    for size in (16, 17):
        patch = PatchConfig(size=size, cell_m=0.2)
        pts = sample_points(poses, patch)
        assert np.allclose(centre_xy(poses, patch), pts[:, size // 2, size // 2])


def test_sample_poses_deterministic_without_replacement(dataset):
    store = DatasetStore(dataset)
    worlds = store.world_hashes()
    a = sample_poses(store, worlds, 50, np.random.default_rng(5))
    b = sample_poses(store, worlds, 50, np.random.default_rng(5))
    assert a.keys() == b.keys() and all(np.array_equal(a[w], b[w]) for w in a)
    assert sum(len(v) for v in a.values()) == 50
    allp = np.concatenate(list(sample_poses(store, worlds, 10 ** 6, np.random.default_rng(0)).values()))
    assert len(np.unique(allp, axis=0)) == len(allp) and np.isfinite(allp).all()


def test_probe_config_errors():
    with pytest.raises(ConfigError):
        ProbeConfig(samples=1)
    with pytest.raises(ConfigError):
        ProbeConfig(l2=-1.0)


def _finite_numbers(obj, path=""):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _finite_numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _finite_numbers(v, f"{path}[{i}]")
    elif isinstance(obj, float):
        yield path, math.isfinite(obj)


def test_probe_command_end_to_end(dataset, checkpoints, tmp_path, capsys):
    out = tmp_path / "probe.json"
    argv = ["embed", "probe", "--data", str(dataset), "--elevation", str(checkpoints["elevation"]),
            "--semantic", str(checkpoints["semantic"]), "--samples", "40", "--seed", "1", "--out", str(out), "--json"]
    assert cli.main(argv) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    res = json.loads(out.read_text())
    assert line["out"] == str(out) and line["semantic_class_accuracy"] == res["semantic_class_accuracy"]
    for key in ("schema", "semantic_class_accuracy", "semantic_hardness_accuracy", "elevation_class_accuracy",
                "samples_train", "samples_unseen", "checkpoints", "worlds", "samples", "config", "probes",
                "reconstruction"):
        assert key in res, key
    assert set(res["probes"]) == {"semantic_class", "semantic_hardness", "elevation_class", "raw_pixel_class"}
    # the tiny dataset has no splits: one train world is held out, the one the SWAEs validated on
    assert res["worlds"]["unseen_from"].startswith("one train world held out")
    assert len(res["worlds"]["unseen"]) == 1 and res["worlds"]["unseen_in_swae_training"] == []
    assert res["samples_train"] == res["samples"]["train"] == 40 and res["samples_unseen"] == 40
    assert sum(res["samples"]["unseen_per_class"].values()) == 40
    for name in ("semantic_class", "elevation_class"):
        p = res["probes"][name]
        assert 0 <= p["accuracy"] <= 1 and 0 <= p["train_accuracy"] <= 1 and p["unseen_samples"] == 40
        assert np.array(p["confusion"]["matrix"]).sum() == 40
        assert list(p["per_group"]) == res["worlds"]["unseen"] and p["per_group"][res["worlds"]["unseen"][0]][
            "accuracy"] == pytest.approx(p["accuracy"])
    hard = res["probes"]["semantic_hardness"]
    assert "skipped" in hard or 0 <= hard["accuracy"] <= 1
    for split in ("train", "unseen"):
        for m in ("elevation", "semantic"):
            table = res["reconstruction"][split][m]
            assert table["all"]["n"] == 40 and sum(v["n"] for k, v in table.items() if k != "all") == 40
            assert table["all"]["mse"] > 0
    bad = [p for p, ok in _finite_numbers(res) if not ok]
    assert not bad, bad
    # the same seed gives the same result through the Python API
    store = DatasetStore(dataset)
    again = probe_embeddings(store, TerrainEncoder(checkpoints["elevation"], checkpoints["semantic"]),
                             ProbeConfig(samples=40, seed=1))
    assert again["probes"]["semantic_class"]["confusion"] == res["probes"]["semantic_class"]["confusion"]
    assert again["reconstruction"]["unseen"]["semantic"]["all"]["mse"] == pytest.approx(
        res["reconstruction"]["unseen"]["semantic"]["all"]["mse"])
