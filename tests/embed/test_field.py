import math

import numpy as np
import pytest
import torch

from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.embed.encoding import TerrainEncoder
from vertiadaptor.embed.field import EmbeddingField, FieldConfig


@pytest.fixture(scope="module")
def setup(checkpoints, dataset):
    store = DatasetStore(dataset)
    world = store.world(store.world_hashes()[0])
    enc = TerrainEncoder(checkpoints["elevation"], checkpoints["semantic"])
    cfg = FieldConfig(spacing_m=0.5, yaw_bins=8, region=(-2.0, 2.0, -1.0, 1.5))
    return world, enc, cfg, EmbeddingField.build(enc, world, cfg, chunk=100)


def test_field_matches_direct_encoding_at_lattice_points(setup):
    world, enc, cfg, field = setup
    assert field.codes.shape == (6, 9, 8, 128)
    poses = EmbeddingField.lattice_poses(world, cfg)
    pick = np.random.default_rng(0).choice(len(poses), 50, replace=False)
    direct = enc.encode_poses(world, poses[pick])
    assert torch.allclose(field(poses[pick]), direct, atol=1e-5, rtol=1e-5)
    # stored order is (y, x, yaw): the flat table row equals the lattice pose row exactly
    assert torch.equal(field(poses[pick]), field.codes.view(-1, 128)[pick])
    # roll, pitch and z do not matter; yaw is periodic
    p = poses[pick].copy()
    p[:, 2] += 5.0
    p[:, 3:5] = 0.3
    p[:, 5] += 2 * math.pi
    assert torch.allclose(field(p), direct, atol=1e-5, rtol=1e-4)


def test_field_interpolates_between_lattice_points(setup):
    world, enc, cfg, field = setup
    xs, ys, yaws = EmbeddingField.lattice_axes(world, cfg)
    c = field.codes
    # halfway in x: the mean of the two neighbours
    pose = torch.tensor([[xs[2] + 0.25, ys[1], 0.0, 0.0, 0.0, yaws[3]]], dtype=torch.float64)
    assert torch.allclose(field(pose)[0], 0.5 * (c[1, 2, 3] + c[1, 3, 3]), atol=1e-6)
    # yaw wraps: between the last bin and bin 0
    pose = torch.tensor([[xs[0], ys[0], 0.0, 0.0, 0.0, yaws[-1] + math.pi / 8]], dtype=torch.float64)
    assert torch.allclose(field(pose)[0], 0.5 * (c[0, 0, -1] + c[0, 0, 0]), atol=1e-5)
    # outside the region: clamped to the edge
    pose = torch.tensor([[xs[-1] + 10, ys[-1] + 10, 0.0, 0.0, 0.0, yaws[2]]])
    assert torch.allclose(field(pose)[0], c[-1, -1, 2], atol=1e-6)
    # batched (..., 6) queries, and a finite relative RMS error to direct encoding in between
    rng = np.random.default_rng(1)
    q = np.zeros((4, 25, 6))
    q[..., 0] = rng.uniform(xs[0], xs[-1], (4, 25))
    q[..., 1] = rng.uniform(ys[0], ys[-1], (4, 25))
    q[..., 5] = rng.uniform(-math.pi, math.pi, (4, 25))
    out = field(torch.from_numpy(q))
    assert out.shape == (4, 25, 128)
    direct = enc.encode_poses(world, q.reshape(-1, 6))
    err = float((out.reshape(-1, 128) - direct).pow(2).sum(1).mean().sqrt() /
                (direct - direct.mean(0)).pow(2).sum(1).mean().sqrt())
    assert 0 < err < 1.0, err


def test_field_save_load_round_trip(setup, tmp_path):
    field = setup[3]
    back = EmbeddingField.load(field.save(tmp_path / "f.safetensors"))
    assert torch.equal(back.codes, field.codes) and back.meta["world"] == field.meta["world"]
    q = torch.tensor([[0.3, 0.2, 0.0, 0.0, 0.0, 1.0]])
    assert torch.equal(back(q), field(q))
