"""A real robot's drive end to end: a ROS 2 bag of a drive on one of the tiny runs' worlds is imported, its terrain
encoded with the runs' SWAEs, VA adapted on it (``vertiadaptor adapt``) and evaluated on it (``evaluate --split all
--protocol same-drive``), each checked against the same quantities computed here through ``models.api``.

The drive is a slow arc (1 m/s, radius 4 m) near the world's centre; its z is the world's height under it and
roll / pitch follow the terrain's slope along and across the heading, so the imported poses lie on the world.
Odometry at 50 Hz, Twist commands at 20 Hz, 5 s: 49 transitions at 0.1 s, enough for a buffer of M = 12
transitions and 2 s (20 transitions) scored after it with 8-step query windows.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from test_rosbag import STORES, _build, _stamp, write_bag
from vertiadaptor import cli
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.evaluate import EvalProtocol, load_eval_worlds
from vertiadaptor.files import read_tensors
from vertiadaptor.frames import euler_zyx_to_quat, wrap_angle
from vertiadaptor.models import api
from vertiadaptor.models.metrics import accuracy
from vertiadaptor.worlds.world import World

pytestmark = pytest.mark.usefixtures("one_thread")

DURATION_S, SPEED, RADIUS = 5.0, 1.0, 4.0
M, SECONDS, SCORE_S, HORIZON, MAX_HORIZON = 12, 1.2, 2.0, 4, 8  # SECONDS: the buffer's M transitions
POSE_T = 0.02 * np.arange(int(DURATION_S / 0.02) + 1)  # s after the bag's first stamp
CMD_T = 0.007 + 0.05 * np.arange(int(DURATION_S / 0.05))


def arc_poses(world: World, t: np.ndarray) -> np.ndarray:
    """(T, 6) poses of the arc at ``t`` on ``world``: z its height, roll and pitch its slope under the robot."""
    theta = -0.4 + SPEED / RADIUS * t
    yaw = wrap_angle(theta + np.pi / 2)
    xy = np.stack([RADIUS * np.cos(theta) - RADIUS * np.cos(-0.4) + 1.0, RADIUS * np.sin(theta)], 1)
    d = 0.05
    dzdx = (world.height_at(xy + [d, 0]) - world.height_at(xy - [d, 0])) / (2 * d)
    dzdy = (world.height_at(xy + [0, d]) - world.height_at(xy - [0, d])) / (2 * d)
    along = dzdx * np.cos(yaw) + dzdy * np.sin(yaw)
    across = -dzdx * np.sin(yaw) + dzdy * np.cos(yaw)
    return np.stack([xy[:, 0], xy[:, 1], world.height_at(xy), np.arctan(across), -np.arctan(along), yaw], 1)


def drive_on(world: World, path: Path) -> Path:
    """The arc on ``world`` as a ROS 2 bag: /odom (Odometry, twist = the arc's speed), /cmd (Twist)."""
    store, odom, twist = STORES[2], "nav_msgs/msg/Odometry", "geometry_msgs/msg/Twist"
    poses = []
    for t, p in zip(POSE_T, arc_poses(world, POSE_T)):
        q = euler_zyx_to_quat(p[3:])
        poses.append((t, _build(store, odom, {
            "header": _stamp(t), "child_frame_id": "base_link",
            "pose": {"pose": {"position": {"x": p[0], "y": p[1], "z": p[2]},
                              "orientation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}}},
            "twist": {"twist": {"linear": {"x": SPEED}}}})))
    commands = [(t, _build(store, twist, {"linear": {"x": SPEED + 0.1 * np.sin(3 * t)},
                                          "angular": {"z": SPEED / RADIUS + 0.05 * np.cos(2 * t)}}))
                for t in CMD_T]
    return write_bag(path, 2, {"/odom": (odom, poses), "/cmd": (twist, commands)})


def _cli(capsys, *argv) -> dict:
    code = cli.main([*[str(a) for a in argv], "--json"])
    out = capsys.readouterr()
    assert code == 0, out.err
    return json.loads(out.out.strip().splitlines()[-1])


def test_imported_drive_is_adapted_and_evaluated_like_the_api_does(tiny_runs, tmp_path, capsys):
    world_file = sorted((tiny_runs / "worlds").glob("*.world.npz"))[0]
    world = World.load(world_file)
    bag = drive_on(world, tmp_path / "drive")
    store_path = tmp_path / "robot.zarr"

    imported = _cli(capsys, "dataset", "import-rosbag", bag, "--out", store_path, "--odom-topic", "/odom",
                    "--cmd-topic", "/cmd", "--world", world_file)
    assert imported["episodes"] == ["drive-0000"]
    episode = "drive-0000"
    store = DatasetStore(store_path)
    ep = store.episode(episode)
    assert ep.num_transitions >= M + round(SCORE_S / 0.1)
    assert ep.attrs["source"] == "rosbag" and ep.attrs["world_name"] == world.name
    # on the world: z resampled linearly between 50 Hz messages, off the bilinear height by the chord at a cell edge
    np.testing.assert_allclose(ep.pose[:, 2], world.height_at(ep.pose[:, :2]), atol=1e-3)

    _cli(capsys, "embed", "encode", "--data", store_path, "--elevation", tiny_runs / "elevation",
         "--semantic", tiny_runs / "semantic", "--no-progress")
    run = api.load(tiny_runs / "va")
    key = api.embedding_key(run)
    assert store.has_embeddings(key, episode)

    adapted_dir = tmp_path / "adapted"
    summary = _cli(capsys, "adapt", "--run", tiny_runs / "va", "--data", store_path, "--episode", episode,
                   "--seconds", SECONDS, "--out", adapted_dir)
    assert summary["steps"] == M and summary["start_step"] == 0 and summary["method"] == "va"
    loaded_run, predictor, record = api.load_adapted(adapted_dir)
    assert record["episode"] == episode and record["window"] == {"start_step": 0, "steps": M, "seconds": SECONDS}

    # The same computation in this process (the same episode window, the same least-squares solve on one
    # thread): the written coefficients are equal bit for bit.
    examples, window = api.episode_examples(run, store_path, episode, 0.0, SECONDS)
    assert (window.start_step, window.steps, window.embeddings) == (0, M, key)
    np.testing.assert_array_equal(examples.pose.numpy(), ep.pose[:M].astype(np.float32))
    want = api.adapt(run, examples).adapted_state()
    got = read_tensors(adapted_dir / api.ADAPTED_WEIGHTS)
    assert set(got) == set(want) == {"alpha"}
    assert all(torch.equal(got[n], want[n].cpu()) for n in want)
    assert all(torch.equal(predictor.adapted_state()[n].cpu(), want[n].cpu()) for n in want)

    out = tmp_path / "eval"
    _cli(capsys, "evaluate", "--runs", tiny_runs / "va", "--data", store_path, "--out", out, "--split", "all",
         "--protocol", "same-drive", "--examples", M, "--score-seconds", SCORE_S, "--horizon", HORIZON,
         "--max-horizon", MAX_HORIZON, "--no-tuned", "--no-reference", "--no-progress")
    results = json.loads((out / "results.json").read_text())
    (row,) = results["worlds"]
    assert row["name"] == world.name and row["queries"] == round(SCORE_S / 0.1) - MAX_HORIZON + 1
    (seed,) = results["per_world"]["va"]
    got_mse = results["per_world"]["va"][seed][world.name]["mse"]

    # The same query windows, scored here with the predictor `adapt` wrote and `load_adapted` read back.
    protocol = EvalProtocol(examples=M, protocol="same-drive", score_seconds=SCORE_S, horizon=HORIZON,
                            max_horizon=MAX_HORIZON)
    (problem,), skipped = load_eval_worlds(store, store.world_hashes(), key, protocol)
    assert not skipped and problem.name == world.name
    assert problem.queries.source.tolist() == [[0, t0] for t0 in range(M, M + round(SCORE_S / 0.1) - MAX_HORIZON + 1)]
    assert problem.buffer_steps(M).isdisjoint(problem.query_steps())
    buffer = problem.buffer(M)  # evaluate's buffer is the window `adapt` read
    assert all(torch.equal(getattr(buffer, f), getattr(examples, f))
               for f in ("pose", "control", "embedding", "next_pose", "previous_pose"))
    mine = accuracy(predictor, problem.queries, HORIZON, loaded_run.model.delta_scale)["mse"]
    assert got_mse == pytest.approx(mine, rel=1e-6)
    prior = results["per_world"]["va"][seed][world.name]["prior"]["mse"]  # the adaptation matters here
    assert prior == pytest.approx(accuracy(run.model.prior(), problem.queries, HORIZON, run.model.delta_scale)["mse"],
                                  rel=1e-6) and prior != pytest.approx(mine, rel=1e-3)
    assert results["mse"]["va"]["all"]["mean"] == pytest.approx(mine, rel=1e-6)
