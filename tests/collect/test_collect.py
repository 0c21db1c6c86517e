import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vertiadaptor.cli import main
from vertiadaptor.collect.collector import CollectConfig, collect, plan_episodes
from vertiadaptor.dataset.sampler import DatasetSampler
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import InputError
from vertiadaptor.frames import compose_body_delta
from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.worlds import World, generate_world

CFG = CollectConfig(episodes_per_world=3, seconds=3.0, seed=11, start_margin_m=4.0)


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("worlds")
    for level, seed in (("low", 1), ("high", 2)):
        generate_world(level, "mixed", seed, size_m=20.0).save(d / f"{level}")
    return d


def _worlds(d: Path):
    return [(f, World.load(f)) for f in sorted(d.glob("*.world.npz"))]


def _files(store_dir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(store_dir)): p.read_bytes() for p in sorted(store_dir.rglob("*"))
            if p.is_file() and p.parts[len(store_dir.parts)] in ("episodes", "worlds")}


@pytest.fixture(scope="module")
def full_store(world_dir, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ds") / "full.zarr"
    list(collect(DatasetStore(path, create=True), _worlds(world_dir), CFG, LocalExecutor(1)))
    return path


def test_same_seed_gives_identical_bytes(world_dir, full_store, tmp_path):
    again = tmp_path / "again.zarr"
    list(collect(DatasetStore(again, create=True), _worlds(world_dir), CFG, LocalExecutor(2)))
    a, b = _files(full_store), _files(again)
    assert a.keys() == b.keys() and len(a) > 20
    assert all(a[k] == b[k] for k in a)
    other = tmp_path / "other.zarr"
    list(collect(DatasetStore(other, create=True), _worlds(world_dir),
                 CollectConfig(1, 3.0, seed=12, start_margin_m=4.0), LocalExecutor(1)))
    ep = DatasetStore(other).episode_ids()[0]
    assert not np.array_equal(DatasetStore(other).episode(ep).pose, DatasetStore(full_store).episode(ep).pose)


def test_interrupted_collection_resumes_without_loss_or_duplicates(world_dir, full_store, tmp_path):
    path = tmp_path / "resumed.zarr"
    gen = collect(DatasetStore(path, create=True), _worlds(world_dir), CFG, LocalExecutor(1))
    next(gen), next(gen)
    gen.close()  # interrupted after two episodes
    # a kill in the middle of a write leaves a partial episode in the writer's staging
    (path / ".staging" / "12345" / "low-partial").mkdir(parents=True)
    (path / ".staging" / "12345" / "low-partial" / "zarr.json").write_text("{trunc")
    store = DatasetStore(path)
    assert len(store.episode_ids()) == 2 and (path / ".staging").exists()  # a reader changes nothing
    progress = list(collect(store, _worlds(world_dir), CFG, LocalExecutor(1)))
    assert progress[-1]["new"] == 4 and progress[-1]["done"] == 6
    assert _files(path) == _files(full_store) and not (path / ".staging" / "12345").exists()


@pytest.mark.slow
def test_sigkill_mid_collection_then_rerun(world_dir, full_store, tmp_path):
    path = tmp_path / "killed.zarr"
    cmd = [sys.executable, "-m", "vertiadaptor.cli", "collect", "--worlds", str(world_dir), "--out", str(path),
           "--episodes-per-world", "3", "--seconds", "3", "--seed", "11", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    episodes = path / "episodes"
    while proc.poll() is None and not (episodes.is_dir() and any(p.is_dir() for p in episodes.iterdir())):
        pass  # wait for the first finished episode, then kill without warning
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    rerun = subprocess.run(cmd, capture_output=True, text=True)
    assert rerun.returncode == 0, rerun.stderr
    assert _files(path).keys() == _files(full_store).keys()


def test_store_killed_during_creation_still_opens(world_dir, full_store, tmp_path):
    path = tmp_path / "half.zarr"
    DatasetStore(path, create=True)
    (path / "episodes" / "zarr.json").unlink()  # as a kill between zarr's metadata writes left it
    (path / "episodes" / "zarr.abc.partial").write_text("{")
    list(collect(DatasetStore(path, create=True), _worlds(world_dir), CFG, LocalExecutor(1)))
    assert DatasetStore(path).info()["episodes"] == 6
    assert {k for k in _files(path) if "partial" not in k} == set(_files(full_store))
    with pytest.raises(InputError, match="not a dataset store"):
        DatasetStore(world_dir, create=True)


def test_plan_and_policy_parameters(world_dir):
    plan = plan_episodes(_worlds(world_dir), CFG)
    assert len(plan) == 6 and len({t.episode_id for t in plan}) == 6
    assert plan == plan_episodes(_worlds(world_dir), CFG)
    for t in plan:
        assert abs(t.start[0]) <= 6.0 and abs(t.start[1]) <= 6.0


def test_episodes_log_consistent_10hz_data(full_store):
    store = DatasetStore(full_store)
    for eid in store.episode_ids():
        ep = store.episode(eid)
        t = ep.num_transitions
        assert ep.pose.shape == (t + 1, 6) and ep.control.shape == (t, 2) and ep.speed_mps.shape == (t + 1,)
        np.testing.assert_allclose(np.diff(ep.time_s), 0.1, atol=1e-9)
        np.testing.assert_allclose(ep.control[:, 1], ep.speed_cmd_mps)
        assert ep.attrs["outcome"] in ("ok", "flipped", "stuck", "out_of_bounds", "diverged")
        assert ep.attrs["policy"]["max_speed_mps"] == 3.0
        assert (ep.control[:, 1] <= 3.0 + 1e-6).all() and (np.abs(ep.control[:, 0]) <= 1 + 1e-6).all()


def test_body_frame_targets_integrate_back_to_logged_trajectory(full_store):
    store = DatasetStore(full_store)
    sampler = DatasetSampler(store, "train")
    for world in sampler.world_keys:
        tr = sampler.transitions(world)
        assert (tr["state"][:, [0, 1, 2, 5]] == 0).all()
        start = 0
        for ep in sampler.episodes[world]:
            pose = ep.pose[0]
            for d in tr["target"][start:start + len(ep.control)]:
                pose = compose_body_delta(pose, d)
            start += len(ep.control)
            np.testing.assert_allclose(pose[:5], ep.pose[-1, :5], atol=1e-9)
            assert abs(np.angle(np.exp(1j * (pose[5] - ep.pose[-1, 5])))) < 1e-9


def test_sampler_windows_come_from_logged_episodes(full_store):
    sampler = DatasetSampler(DatasetStore(full_store), "train")
    batch = sampler.sample(2, 3, 5, torch.Generator().manual_seed(0))
    assert batch.pose.shape == (2, 3, 6, 6) and batch.control.shape == (2, 3, 5, 2)
    assert batch.embedding.shape == (2, 3, 5, 128)
    for f in range(2):
        eps = sampler.episodes[sampler.world_keys[int(batch.world_ids[f])]]
        for n in range(3):
            window = batch.pose[f, n].double().numpy()
            found = any(np.allclose(e.pose[k:k + 6], window, atol=1e-4)
                        for e in eps for k in range(len(e.pose) - 5))
            assert found
    again = sampler.sample(2, 3, 5, torch.Generator().manual_seed(0))
    assert torch.equal(batch.pose, again.pose)


def test_cli_collect_info_split(world_dir, tmp_path, capsys):
    out = tmp_path / "cli.zarr"
    assert main(["collect", "--worlds", str(world_dir), "--out", str(out), "--episodes-per-world", "1",
                 "--seconds", "2", "--no-progress", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["episodes"] == 2 and res["worlds"] == 2
    assert main(["dataset", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"worlds", "episodes", "samples", "hours", "outcomes"} <= set(info)
    assert info["hours"] == pytest.approx(info["samples"] * 0.1 / 3600)
    assert sum(info["samples_per_class"].values()) == info["samples"]
    assert main(["dataset", "split", str(out), "--test-worlds", "high-mixed-0002", "--allow-missing-classes",
                 "--json"]) == 0
    split = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert split["worlds"]["test"] == ["high-mixed-0002"] and split["train"] == 1
    assert main(["dataset", "show", str(out), "--out", str(tmp_path / "ep.png"), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (tmp_path / "ep.png").stat().st_size > 10_000 and shown["steps"] == 20
    assert main(["dataset", "split", str(out), "--test-worlds", "nope"]) == 2
    assert "unknown world 'nope'" in capsys.readouterr().err
    assert main(["collect", "--worlds", str(world_dir), "--out", str(out), "--seconds", "5", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "seconds: 2.0 there, 5.0 here" in err[0]
    assert main(["collect", "--worlds", str(world_dir), "--out", str(out), "--episodes-per-world", "1",
                 "--seconds", "1", "--no-resume", "--json"]) == 0  # recomputed from scratch with the new plan
    captured = capsys.readouterr()
    redone = json.loads(captured.out.strip().splitlines()[-1])
    assert redone["episodes"] == 2 and redone["new_sim_s"] == pytest.approx(2 * 10 * 0.1, abs=0.25)
    assert "collect" in captured.err  # the bar goes to stderr, --json or not
    assert DatasetStore(out).attrs["collect"]["seconds"] == 1.0
    assert main(["dataset", "info", str(tmp_path / "missing")]) == 2
    assert "not a dataset" in capsys.readouterr().err


@pytest.mark.slow
def test_ray_executor_gives_the_same_episodes(world_dir, full_store, tmp_path):
    ray = pytest.importorskip("ray")
    from vertiadaptor.parallel import RayExecutor

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        path = tmp_path / "ray.zarr"
        list(collect(DatasetStore(path, create=True), _worlds(world_dir), CFG, RayExecutor()))
    finally:
        ray.shutdown()
    assert _files(path) == _files(full_store)
