"""The results file's ``trajectories`` section: the shown query, each method's rollout of it, the terrain crop."""

import json

import numpy as np
import torch

from vertiadaptor import cli
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.evaluate import EvalProtocol, load_eval_worlds
from vertiadaptor.models.baselines.bicycle import KinematicBicycle

PROTOCOL = EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=3)


def test_trajectories_hold_the_longest_high_query_its_rollouts_and_the_terrain(recorded_dataset, tmp_path, capsys):
    store = recorded_dataset
    assert cli.main(["dataset", "split", str(store.path), "--test-worlds", "high-mixed-0002,high-mixed-0005",
                     "--val-worlds", "medium-mixed-0001", "--allow-missing-classes", "--json"]) == 0
    run, out = tmp_path / "va", tmp_path / "eval"
    assert cli.main(["train", "--data", str(store.path), "--embeddings", "none", "--out", str(run), "--preset", "tiny",
                     "--steps", "1", "--num-trajectories", "4", "--num-examples", "2", "--no-progress"]) == 0
    assert cli.main(["evaluate", "--runs", str(run), "--data", str(store.path), "--out", str(out), "--embeddings",
                     "none", "--examples", "12", "--horizon", "4", "--max-horizon", "8", "--query-stride", "3",
                     "--no-tuned", "--json"]) == 0
    capsys.readouterr()
    res = json.loads((out / "results.json").read_text())
    traj = res["trajectories"]
    assert set(traj["predicted"]) == {"va", "bicycle"} and traj["seed"] == {"va": "0", "bicycle": "0"}
    assert res["wall_s"] > 0

    store = DatasetStore(store.path)  # reopened: the split was written through another handle
    worlds, _ = load_eval_worlds(store, store.splits()["test"], None, PROTOCOL)
    high = list({w.name: w for w in reversed(worlds) if w.level == "high"}.values())  # each world's first problem
    assert high and traj["level"] == "high"
    paths = {(w.name, tuple(w.queries.source[i])): np.linalg.norm(np.diff(w.queries.pose[i, :, :2].numpy(), axis=0),
                                                                 axis=1).sum()
             for w in high for i in range(len(w.queries))}
    assert max(paths, key=paths.get) == (traj["world"], (traj["episode"], traj["start"]))

    key = next(w.key for w in high if w.name == traj["world"])  # ground truth straight from the store
    episode_ids = [e for e, a in store.episode_attrs().items() if a["world"] == key]
    logged = store.episode(episode_ids[traj["episode"]]).pose[traj["start"]:traj["start"] + 9]
    np.testing.assert_allclose(traj["ground_truth"], logged, atol=1e-5)

    world = next(w for w in high if w.name == traj["world"])
    i = [tuple(s) for s in world.queries.source].index((traj["episode"], traj["start"]))
    bicycle = KinematicBicycle().adapt(world.buffer(12))
    with torch.no_grad():
        want = bicycle.rollout(world.queries.pose[i:i + 1, 0], world.queries.control[i:i + 1],
                               world.queries.embedding[i:i + 1])[0]
    np.testing.assert_allclose(traj["predicted"]["bicycle"], want.numpy(), atol=1e-5)
    assert np.asarray(traj["predicted"]["va"]).shape == (9, 6)

    terrain, w = traj["terrain"], store.world(key)
    h = np.asarray(terrain["heights"])
    x = terrain["x_min"] + terrain["cell_m"] * np.arange(h.shape[1])
    y = terrain["y_min"] + terrain["cell_m"] * np.arange(h.shape[0])
    grid = np.stack(np.meshgrid(x, y), axis=-1)  # (rows = y, cols = x, 2)
    np.testing.assert_allclose(h, w.height_at(grid), atol=1e-3)
    xy = logged[:, :2]
    assert (xy >= [x[0], y[0]]).all() and (xy <= [x[-1], y[-1]]).all()
    assert x[-1] - x[0] >= min(6.0, w.size_m) - 2 * terrain["cell_m"]
