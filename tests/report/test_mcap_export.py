"""``vertiadaptor export mcap``: a drive, an evaluation's rollouts and navigation trials written as MCAP and read
back with the ``mcap`` reader: channels, schema names and encodings, message counts, times, every message valid
against its schema, and poses, quaternions (scipy as the oracle), commands, speeds and terrain equal to the source."""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from vertiadaptor import cli
from vertiadaptor.models.baselines.bicycle import KinematicBicycle
from vertiadaptor.navigate.benchmark import BenchmarkConfig, run_benchmark
from vertiadaptor.navigate.methods import AdaptMode, NavMethod, bicycle_method
from vertiadaptor.navigate.terrain import FieldSettings, RouteTerrain
from vertiadaptor.navigate.trial import TrialConfig
from vertiadaptor.worlds import generate_world
from vertiadaptor.worlds.world import World

TRACK_TOPICS = {"pose": "foxglove.PoseInFrame", "path": "foxglove.PosesInFrame", "state": "vertiadaptor.State"}


def read_mcap(path: Path) -> dict:
    """Everything a reader gets back: per topic its schema name and the decoded messages with their log and publish
    times, and the metadata records; every message checked against its channel's JSON schema."""
    topics, metadata, validators = {}, {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            if schema.name not in validators:
                definition = json.loads(schema.data)
                jsonschema.Draft7Validator.check_schema(definition)
                assert definition["title"] == schema.name
                validators[schema.name] = jsonschema.Draft7Validator(definition)
            data = json.loads(message.data)
            validators[schema.name].validate(data)
            entry = topics.setdefault(channel.topic, {"schema": schema.name, "messages": []})
            assert entry["schema"] == schema.name
            entry["messages"].append((message.log_time, message.publish_time, message.sequence, data))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return {"topics": topics, "metadata": metadata}


def export(capsys, *args: str) -> dict:
    assert cli.main(["export", "mcap", *args, "--json"]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _times_ns(time_s: np.ndarray) -> list[int]:
    return [round(t * 1e9) for t in np.asarray(time_s, np.float64)]


def _xyz(v: dict) -> list[float]:
    return [v["x"], v["y"], v["z"]]


def _quat(q: dict) -> list[float]:
    return [q["x"], q["y"], q["z"], q["w"]]


def check_track(read: dict, name: str, frame: str, time_s: np.ndarray, pose: np.ndarray, scene_start_ns: int,
                control: np.ndarray | None = None, speed: np.ndarray | None = None) -> None:
    """A track's channels against its source: times, positions, orientations (scipy's ZYX rotation), the
    transform world -> ``frame``, the state in degrees, the commands and speeds."""
    topics = read["topics"]
    times = _times_ns(time_s)
    for kind, schema in TRACK_TOPICS.items():
        assert topics[f"/{name}/{kind}"]["schema"] == schema
    messages = topics[f"/{name}/pose"]["messages"]
    assert [m[0] for m in messages] == times and [m[1] for m in messages] == times
    assert [m[2] for m in messages] == list(range(len(times)))
    assert all(m[3]["frame_id"] == "world" and m[3]["timestamp"] == {"sec": t // 10**9, "nsec": t % 10**9}
               for t, m in zip(times, messages))
    position = np.array([_xyz(m[3]["pose"]["position"]) for m in messages])
    quat = np.array([_quat(m[3]["pose"]["orientation"]) for m in messages])
    np.testing.assert_allclose(position, pose[:, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)
    expected = Rotation.from_euler("ZYX", pose[:, [5, 4, 3]]).as_matrix()
    np.testing.assert_allclose(Rotation.from_quat(quat).as_matrix(), expected, atol=1e-12)

    transforms = [m for m in topics["/tf"]["messages"] if m[3]["child_frame_id"] == frame]
    assert [m[0] for m in transforms] == times
    assert all(m[3]["parent_frame_id"] == "world" for m in transforms)
    np.testing.assert_array_equal([_xyz(m[3]["translation"]) for m in transforms], position)
    np.testing.assert_array_equal([_quat(m[3]["rotation"]) for m in transforms], quat)

    (path,) = topics[f"/{name}/path"]["messages"]
    assert path[0] == scene_start_ns
    np.testing.assert_array_equal([_xyz(p["position"]) for p in path[3]["poses"]], position)

    states = topics[f"/{name}/state"]["messages"]
    assert [m[0] for m in states] == times
    angles = np.array([[m[3]["roll_deg"], m[3]["pitch_deg"], m[3]["yaw_deg"]] for m in states])
    np.testing.assert_allclose(angles, pose[:, 3:6] * 180 / math.pi, rtol=1e-13, atol=1e-12)
    if speed is None:
        assert all("speed_mps" not in m[3] for m in states)
    else:
        np.testing.assert_allclose([m[3]["speed_mps"] for m in states], speed, rtol=0, atol=1e-6)
    if control is None:
        assert f"/{name}/command" not in topics
    else:
        commands = topics[f"/{name}/command"]
        assert commands["schema"] == "vertiadaptor.Command"
        assert [m[0] for m in commands["messages"]] == times[:len(control)]
        np.testing.assert_allclose([[m[3]["steer"], m[3]["speed_mps"]] for m in commands["messages"]], control,
                                   rtol=0, atol=1e-6)


def grid_heights(read: dict) -> tuple[dict, np.ndarray]:
    """The terrain grid message and its elevation field, (rows, cols)."""
    ((time_ns, _, _, grid),) = read["topics"]["/terrain"]["messages"]
    assert read["topics"]["/terrain"]["schema"] == "foxglove.Grid"
    assert grid["fields"] == [{"name": "elevation", "offset": 0, "type": 7}] and grid["cell_stride"] == 4
    assert grid["row_stride"] == 4 * grid["column_count"] and grid["frame_id"] == "world"
    values = np.frombuffer(base64.b64decode(grid["data"]), "<f4").reshape(-1, grid["column_count"])
    return grid, values


def check_terrain_on_world(read: dict, world: World, xy: np.ndarray) -> None:
    """The grid's cells, centred on height samples: each cell's value is the world's height at its centre, and
    the grid covers every point of ``xy`` (N, 2)."""
    grid, values = grid_heights(read)
    cell, origin = grid["cell_size"]["x"], grid["pose"]["position"]
    rows, cols = np.mgrid[0:values.shape[0], 0:values.shape[1]]
    centres = np.stack([origin["x"] + (cols + 0.5) * cell, origin["y"] + (rows + 0.5) * cell], -1)
    np.testing.assert_allclose(values, world.height_at(centres), rtol=0, atol=6e-4)  # the crop keeps mm
    assert origin["z"] == pytest.approx(values.min())
    assert (xy >= [origin["x"], origin["y"]]).all()
    assert (xy <= [origin["x"] + cell * values.shape[1], origin["y"] + cell * values.shape[0]]).all()


def test_a_drive_reads_back_as_the_store_holds_it(recorded_dataset, tmp_path, capsys):
    store = recorded_dataset
    episode = max(store.episodes(), key=lambda e: e.num_transitions)
    out = tmp_path / "drive.mcap"
    result = export(capsys, "--data", str(store.path), "--episode", episode.id, "--out", str(out))
    read = read_mcap(out)
    steps = len(episode.pose)
    assert read["topics"].keys() == {"/drive/pose", "/drive/path", "/drive/state", "/drive/command", "/tf",
                                     "/terrain"}
    counts = {topic: len(entry["messages"]) for topic, entry in read["topics"].items()}
    assert counts == result["topics"] == {"/drive/pose": steps, "/drive/path": 1, "/drive/state": steps,
                                          "/drive/command": steps - 1, "/tf": steps, "/terrain": 1}
    assert result["start_s"] == 0.0 and result["end_s"] == pytest.approx(0.1 * (steps - 1))
    assert _times_ns(episode.time_s) == [round(1e8 * k) for k in range(steps)]  # the drive's time: step * 0.1 s
    check_track(read, "drive", "base_link", episode.time_s, episode.pose, 0, episode.control, episode.speed_mps)
    check_terrain_on_world(read, store.world(episode.world), episode.pose[:, :2])
    assert read["metadata"]["source"]["episode"] == episode.id
    assert read["metadata"]["drive"]["outcome"] == episode.outcome
    # the same command writes the same bytes, and nothing is left beside the file
    again = tmp_path / "again.mcap"
    export(capsys, "--data", str(store.path), "--episode", episode.id, "--out", str(again))
    assert again.read_bytes() == out.read_bytes() and sorted(p.name for p in tmp_path.iterdir()) == [
        "again.mcap", "data.zarr", "drive.mcap"]


def test_evaluation_rollouts_read_back_at_the_episodes_times(results, results_dir, tmp_path, capsys):
    out = tmp_path / "rollouts.mcap"
    result = export(capsys, "--evaluation", str(results_dir), "--out", str(out))
    read = read_mcap(out)
    shown = results["trajectories"]
    start, dt = shown["start"], shown["dt_s"]
    truth = np.array(shown["ground_truth"])
    time_s = (start + np.arange(len(truth))) * dt
    scene_start = round(start * dt * 1e9)
    check_track(read, "ground_truth", "base_link", time_s, truth, scene_start)
    for label, poses in shown["predicted"].items():
        check_track(read, f"predicted/{label}", f"{label}/base_link", time_s, np.array(poses), scene_start)
        assert read["metadata"][f"predicted/{label}"]["label"] == label
    assert result["tracks"] == ["ground_truth", *(f"predicted/{label}" for label in shown["predicted"])]
    assert len(read["topics"]["/tf"]["messages"]) == len(truth) * (1 + len(shown["predicted"]))
    assert {m[0] for m in read["topics"]["/tf"]["messages"]} == set(_times_ns(time_s))
    grid, values = grid_heights(read)
    terrain = shown["terrain"]
    np.testing.assert_array_equal(values, np.array(terrain["heights"], np.float32))
    assert grid["cell_size"] == {"x": terrain["cell_m"], "y": terrain["cell_m"]}
    assert grid["pose"]["position"]["x"] == terrain["x_min"] - terrain["cell_m"] / 2
    assert grid["pose"]["position"]["y"] == terrain["y_min"] - terrain["cell_m"] / 2
    assert read["metadata"]["source"]["world"] == shown["world"]


class TowardGoal:
    """A stand-in planner: steer for the goal at 1.5 m/s."""

    rollouts, plan = None, torch.zeros(1, 2)

    def reset(self) -> None:
        pass

    def set_predictor(self, predictor) -> None:
        pass

    def act(self, pose, goal, previous_pose=None, previous_controls=None, elapsed_steps=1) -> torch.Tensor:
        error = math.remainder(math.atan2(float(goal[1] - pose[1]), float(goal[0] - pose[0])) - float(pose[5]),
                               2 * math.pi)
        self.rollouts = torch.stack([pose, pose])
        self.plan = torch.tensor([[max(-1.0, min(1.0, 2.0 * error)), 1.5]])
        return self.plan[0].clone()


@pytest.fixture(scope="module")
def navigation_run(tmp_path_factory) -> tuple[Path, World]:
    """A navigation run on one low world of 20 m: two methods, one trial each, driven by :class:`TowardGoal`."""
    root = tmp_path_factory.mktemp("navigation")
    world = generate_world("low", "rigid", 0, size_m=20.0)
    world.save(root / "worlds" / world.name)
    methods = [bicycle_method(), NavMethod("bicycle-prior", KinematicBicycle(), AdaptMode("none"), uses_terrain=False)]
    config = BenchmarkConfig(levels=("low",), trials=1, trial=TrialConfig(timeout_s=4.0, explore_s=1.0, timing="wait"))
    run_benchmark([world], methods, lambda predictor, terrain, bounds: TowardGoal(),
                  RouteTerrain(None, FieldSettings()), root / "out", config, {"case": 1})
    return root, world


def test_navigation_trials_read_back_with_their_routes_and_terrain(navigation_run, tmp_path, capsys):
    root, world = navigation_run
    out = tmp_path / "trials.mcap"
    result = export(capsys, "--navigation", str(root / "out"), "--worlds", str(root / "worlds"), "--out", str(out))
    read = read_mcap(out)
    navigation = json.loads((root / "out" / "navigation.json").read_text())
    assert result["tracks"] == ["bicycle/trial-0", "bicycle-prior/trial-0"]
    driven = []
    for name, summary in zip(result["tracks"], navigation["trials"]):
        record = json.loads((root / "out" / summary["file"]).read_text())
        pose, control = np.array(record["path"]), np.array(record["control"])
        assert len(control) == len(pose) - 1 > 0
        check_track(read, name, f"{name}/base_link", 0.1 * np.arange(len(pose)), pose, 0, control,
                    np.array(record["speed_mps"]))
        (route,) = read["topics"][f"/{name}/route"]["messages"]
        ends = np.array([_xyz(p["position"]) for p in route[3]["poses"]])
        np.testing.assert_allclose(ends[:, :2], [record["route"]["start"], record["route"]["goal"]], atol=1e-12)
        np.testing.assert_allclose(ends[:, 2], world.height_at(ends[:, :2]), atol=1e-9)
        assert read["metadata"][name]["method"] == summary["method"]
        driven.append(pose[:, :2])
    check_terrain_on_world(read, world, np.vstack(driven))

    # one trial number only; without --worlds no terrain
    export(capsys, "--navigation", str(root / "out" / "navigation.json"), "--trial", "0", "--out", str(out))
    assert "/terrain" not in read_mcap(out)["topics"]
    assert cli.main(["export", "mcap", "--navigation", str(root / "out"), "--trial", "3", "--out", str(out)]) == 2
    assert capsys.readouterr().err == (f"error: {root / 'out' / 'navigation.json'}: no trial 3 of world "
                                       f"'{world.name}' (worlds: {world.name})\n")


def _two_worlds(navigation_run, tmp_path) -> Path:
    """navigation.json of ``navigation_run`` with its trials listed again under a second world name."""
    root, _ = navigation_run
    navigation = json.loads((root / "out" / "navigation.json").read_text())
    navigation["trials"] += [{**t, "world": "other"} for t in navigation["trials"]]
    path = root / "out" / "two-worlds.json"
    path.write_text(json.dumps(navigation))
    return path


@pytest.mark.parametrize("case", ["no source", "two sources", "episode without data", "data without episode",
                                  "world without navigation", "not mcap", "missing episode",
                                  "results without trajectories", "two worlds", "missing navigation"])
def test_bad_input_is_one_error_line_naming_the_file(case, recorded_dataset, results, navigation_run, tmp_path,
                                                     capsys):
    out = str(tmp_path / "x.mcap")
    old = tmp_path / "old"
    old.mkdir()
    (old / "results.json").write_text(json.dumps({k: v for k, v in results.items() if k != "trajectories"}))
    data = str(recorded_dataset.path)
    argv, names = {
        "no source": (["--out", out], "give exactly one of --data, --evaluation, --navigation (got none)"),
        "two sources": (["--data", data, "--episode", "e", "--evaluation", str(old), "--out", out], "--evaluation"),
        "episode without data": (["--evaluation", str(old), "--episode", "e", "--out", out], "--episode"),
        "data without episode": (["--data", data, "--out", out], "--episode"),
        "world without navigation": (["--evaluation", str(old), "--world", "w", "--out", out], "--world"),
        "not mcap": (["--evaluation", str(old), "--out", str(tmp_path / "x.json")], "must end in .mcap"),
        "missing episode": (["--data", data, "--episode", "nope", "--out", out], f"{data}: episode nope not in"),
        "results without trajectories": (["--evaluation", str(old), "--out", out],
                                         f"{old / 'results.json'}: no trajectories section"),
        "two worlds": (["--navigation", str(_two_worlds(navigation_run, tmp_path)), "--out", out],
                       "choose one with --world"),
        "missing navigation": (["--navigation", str(tmp_path), "--out", out],
                               f"{tmp_path / 'navigation.json'}: missing file"),
    }[case]
    assert cli.main(["export", "mcap", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and names in err, err
    assert not Path(out).exists()
