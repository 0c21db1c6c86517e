"""The Python API (models/api.py): adapt on arrays or an episode, save and reload, roll out with terrain codes."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import tiny_adapt_runs
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.embed.field import FieldConfig
from vertiadaptor.errors import InputError
from vertiadaptor.models import api

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "adapt_and_rollout.py"


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="session")
def episode(tiny_runs) -> str:
    return sorted(DatasetStore(tiny_runs / "data.zarr").episode_attrs())[0]


def _controls(k: int = 5, h: int = 6) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    return torch.stack([torch.rand(k, h, generator=g) * 2 - 1, torch.rand(k, h, generator=g) * 2], -1)


def test_va_coefficients_are_the_ridge_solve_of_the_window(tiny_runs, episode):
    run = api.load(tiny_runs / "va")
    examples, window = api.episode_examples(run, tiny_runs / "data.zarr", episode, start_s=0.3, seconds=2.5)
    assert (window.start_step, window.steps, len(examples)) == (3, 25, 25)
    alpha = api.adapt(run, examples).adapted_state()["alpha"]
    model = run.model
    with torch.no_grad():
        G = model.basis_increments(examples.pose, examples.control, examples.embedding).double()  # (M, k, 6)
        y = model.conditioning.normalized_targets(examples.pose, examples.next_pose).double()  # (M, 6)
    M, k = G.shape[:2]
    A = torch.cat([G.permute(0, 2, 1).reshape(M * 6, k), (M * model.config.ridge) ** 0.5 * torch.eye(k).double()])
    b = torch.cat([y.reshape(M * 6), torch.zeros(k).double()])
    want = torch.linalg.lstsq(A, b[:, None]).solution[:, 0]
    torch.testing.assert_close(alpha.double(), want, rtol=1e-6, atol=1e-8)


def test_arrays_and_the_episode_window_give_the_same_examples(tiny_runs, episode):
    run = api.load(tiny_runs / "va")
    store = DatasetStore(tiny_runs / "data.zarr")
    key = api.embedding_key(run)
    ep = store.episode(episode)
    codes = store.read_embeddings(key, episode)
    from_arrays = api.examples_from_arrays(ep.pose[:21], ep.control[:20], codes[:20])
    from_episode, _ = api.episode_examples(run, tiny_runs / "data.zarr", episode, 0.0, 2.0)
    for field in ("pose", "control", "embedding", "next_pose", "previous_pose"):
        assert torch.equal(getattr(from_arrays, field), getattr(from_episode, field)), field
    with pytest.raises(ValueError, match="poses"):
        api.examples_from_arrays(ep.pose[:20], ep.control[:20], codes[:20])


@pytest.mark.parametrize("method", tiny_adapt_runs.METHODS)
def test_a_saved_adaptation_predicts_exactly_what_the_adapted_model_does(tiny_runs, episode, method, tmp_path):
    run = api.load(tiny_runs / method)
    adapted, record = api.adapt_episode(run, tiny_runs / "data.zarr", episode, 0.0, 2.0, tmp_path / "adapted")
    run2, loaded, meta = api.load_adapted(tmp_path / "adapted")
    assert meta == record and meta["method"] == method and meta["window"] == {"start_step": 0, "steps": 20,
                                                                              "seconds": 2.0}
    assert meta["run"]["sha256"] == json.loads((tiny_runs / method / "model.json").read_text())["sha256"]
    store = DatasetStore(tiny_runs / "data.zarr")
    ep = store.episode(episode)
    world = store.world(ep.attrs["world"])
    terrain = api.terrain_codes(run, world)
    x0, before = torch.as_tensor(ep.pose[21]), torch.as_tensor(ep.pose[20])
    for lookup in (terrain, api.terrain_codes(run2, world)):
        a = api.rollout(adapted, x0, _controls(), terrain, previous_pose=before)
        b = api.rollout(loaded, x0, _controls(), lookup, previous_pose=before)
        assert a.shape == (5, 7, 6) and torch.equal(a, b) and torch.equal(a[:, 0], x0.float().expand(5, 6))
    for name, t in adapted.adapted_state().items():
        assert torch.equal(loaded.adapted_state()[name], t), name


def test_rollout_looks_codes_up_at_the_predicted_poses_and_runs_in_bf16(tiny_runs, episode):
    run = api.load(tiny_runs / "va")
    predictor = api.adapt(run, api.episode_examples(run, tiny_runs / "data.zarr", episode, 0.0, 2.0)[0])
    store = DatasetStore(tiny_runs / "data.zarr")
    world = store.world(store.episode(episode).attrs["world"])
    terrain, seen = api.terrain_codes(run, world), []
    x0, u = torch.as_tensor(store.episode(episode).pose[20]), _controls()

    def recording(poses):
        seen.append(poses.clone())
        return terrain(poses)
    poses = api.rollout(predictor, x0, u, recording)
    assert len(seen) == 6 and all(torch.equal(s, poses[:, t]) for t, s in enumerate(seen))
    fixed = torch.stack([terrain(p) for p in seen], 1)  # the same codes given in advance: the same rollout
    torch.testing.assert_close(api.rollout(predictor, x0, u, fixed), poses, rtol=1e-5, atol=1e-5)
    bf16 = api.rollout(predictor, x0, u, terrain, precision="bf16")
    assert bf16.dtype == torch.float32 and (bf16 - poses).abs().max() < 0.05
    flat = api.world_from_heights(np.zeros((81, 81)), 0.1)
    on_flat = api.rollout(predictor, torch.zeros(6), u, api.terrain_codes(run, flat))
    assert on_flat.shape == (5, 7, 6) and torch.isfinite(on_flat).all()


def test_the_terrain_functions_and_rollout_resolve_auto_on_the_runs_device(tiny_runs, episode, cpu_bf16):
    """On a CPU without bf16 hardware auto is fp32: the default's codes and rollout exactly. On one with bf16
    units auto is bf16: the rollout is the bf16 one, and the terrain functions encode in bf16, whose codes have
    a cache key of their own, so a run trained on fp32 codes refuses them, naming the precision."""
    run = api.load(tiny_runs / "va")
    predictor = api.adapt(run, api.episode_examples(run, tiny_runs / "data.zarr", episode, 0.0, 2.0)[0])
    store = DatasetStore(tiny_runs / "data.zarr")
    world = store.world(store.episode(episode).attrs["world"])
    config = FieldConfig(spacing_m=2.0, yaw_bins=2, region=(-2.0, 0.0, -2.0, 0.0))
    x0, u = torch.as_tensor(store.episode(episode).pose[20]), _controls()
    poses = torch.as_tensor(store.episode(episode).pose[:8], dtype=torch.float32)
    codes, field = api.terrain_codes(run, world), api.terrain_field(run, world, config)
    cpu_bf16(False)
    assert torch.equal(api.terrain_codes(run, world, precision="auto")(poses), codes(poses))
    assert torch.equal(api.terrain_field(run, world, config, precision="auto").codes, field.codes)
    assert torch.equal(api.rollout(predictor, x0, u, codes, precision="auto"), api.rollout(predictor, x0, u, codes))
    cpu_bf16(True)
    assert torch.equal(api.rollout(predictor, x0, u, codes, precision="auto"),
                       api.rollout(predictor, x0, u, codes, precision="bf16"))
    for encode in (lambda: api.terrain_codes(run, world, precision="auto"),
                   lambda: api.terrain_field(run, world, config, precision="auto")):
        with pytest.raises(InputError, match=f"trained on codes {api.embedding_key(run)}.* in bf16 give"):
            encode()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_adapt_and_rollout_on_cuda_match_the_cpu(tiny_runs, episode):
    cpu, gpu = api.load(tiny_runs / "va"), api.load(tiny_runs / "va", "cuda")
    store = DatasetStore(tiny_runs / "data.zarr")
    world = store.world(store.episode(episode).attrs["world"])
    x0 = torch.as_tensor(store.episode(episode).pose[20])
    out = []
    for run in (cpu, gpu):
        pred = api.adapt(run, api.episode_examples(run, tiny_runs / "data.zarr", episode, 0.0, 2.0)[0])
        out.append(api.rollout(pred, x0, _controls(), api.terrain_codes(run, world)).cpu())
    torch.testing.assert_close(out[1], out[0], rtol=1e-3, atol=1e-3)
    gpu_bf16 = api.rollout(pred, x0, _controls(), api.terrain_codes(gpu, world), precision="bf16").cpu()
    assert (gpu_bf16 - out[0]).abs().max() < 0.05


def test_refusals_name_the_file(tiny_runs, episode, tmp_path):
    run = api.load(tiny_runs / "va")
    with pytest.raises(InputError, match="no episode 'nope'") as e:
        api.episode_examples(run, tiny_runs / "data.zarr", "nope")
    assert e.value.path == tiny_runs / "data.zarr"
    with pytest.raises(InputError, match="does not fit episode"):
        api.episode_examples(run, tiny_runs / "data.zarr", episode, 1.0, 3.5)
    with pytest.raises(InputError, match="not a run directory"):
        api.load(tiny_runs)
    api.adapt_episode(run, tiny_runs / "data.zarr", episode, 0.0, 1.0, tmp_path / "a")
    weights = tmp_path / "a" / api.ADAPTED_WEIGHTS
    api.adapt_episode(run, tiny_runs / "data.zarr", episode, 1.0, 1.0, tmp_path / "b")
    weights.write_bytes((tmp_path / "b" / api.ADAPTED_WEIGHTS).read_bytes())
    with pytest.raises(InputError, match="sha256") as e:
        api.load_adapted(tmp_path / "a")
    assert e.value.path == weights
    with pytest.raises(InputError, match="not from"):
        api.load_adapted(tmp_path / "b", run_dir=tiny_runs / "node")


def test_the_example_script_runs(tiny_runs, episode, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", [str(EXAMPLE), "--run", str(tiny_runs / "node"), "--data",
                                      str(tiny_runs / "data.zarr"), "--episode", episode, "--seconds", "2", "--out",
                                      str(tmp_path / "adapted"), "--samples", "8", "--horizon", "5"])
    runpy.run_path(str(EXAMPLE), run_name="__main__")
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["method"] == "node" and result["poses"] == [8, 6, 6] and result["finite"]
    assert (tmp_path / "adapted" / api.ADAPTED_META).exists()
