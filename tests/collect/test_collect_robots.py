"""Collection with ``--robot``: the robot drives, is recorded with every episode, and a resume must repeat it."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from vertiadaptor.cli import main
from vertiadaptor.collect.collector import CollectConfig, collect, plan_episodes
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.errors import ConfigError, InputError
from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.ranges import format_ranges
from vertiadaptor.sim.robots import draw_robot, named_robots, parse_robot, robot_from_mapping, robot_record
from vertiadaptor.worlds import World, generate_world

CFG = dict(episodes_per_world=2, seconds=2.0, seed=3, start_margin_m=4.0)


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("worlds")
    for level, seed in (("low", 1), ("medium", 2)):
        generate_world(level, "rigid", seed, size_m=20.0).save(d / level)
    return d


def _worlds(d: Path):
    return [(f, World.load(f)) for f in sorted(d.glob("*.world.npz"))]


def test_the_named_robot_drives_and_is_recorded(world_dir, tmp_path):
    stores = {}
    for robot in ("nominal", "target"):
        stores[robot] = store = DatasetStore(tmp_path / f"{robot}.zarr", create=True)
        list(collect(store, _worlds(world_dir), CollectConfig(**CFG, robot=parse_robot(robot)), LocalExecutor(1)))
    target = stores["target"]
    assert target.info()["robots"] == {"target": 4}
    for eid, attrs in target.episode_attrs().items():
        assert robot_from_mapping(attrs["robot"]) == named_robots()["target"]
        # same plan (ids, seeds, starts, commands), another robot: another motion
        assert attrs["start"] == stores["nominal"].episode_attrs()[eid]["start"]
        assert not np.allclose(target.episode(eid).pose[-1], stores["nominal"].episode(eid).pose[-1], atol=0.05)


def test_the_family_draws_one_robot_per_world():
    worlds = [(Path(f"/w/{k}.world.npz"), w) for k, w in
              (("a", generate_world("low", "rigid", 1, size_m=20.0)),
               ("b", generate_world("low", "rigid", 2, size_m=20.0)))]
    tasks = plan_episodes(worlds, CollectConfig(**CFG, robot=parse_robot("random")))
    by_world = {}
    for t in tasks:
        by_world.setdefault(t.world_hash, []).append(t.robot)
    assert len(by_world) == 2
    a, b = by_world.values()
    assert a[0] == a[1] and b[0] == b[1] and a[0] != b[0]
    assert tasks == plan_episodes(worlds, CollectConfig(**CFG, robot=parse_robot("random")))
    again = plan_episodes(worlds, CollectConfig(**{**CFG, "seed": 4}, robot=parse_robot("random")))
    assert again[0].robot != tasks[0].robot


def test_a_resume_with_another_robot_is_refused(world_dir, tmp_path, capsys):
    out = tmp_path / "ds.zarr"
    args = ["collect", "--worlds", str(world_dir), "--out", str(out), "--episodes-per-world", "1", "--seconds", "1",
            "--start-margin-m", "4", "--no-progress"]
    assert main(args + ["--robot", "target"]) == 0
    capsys.readouterr()
    assert main(args + ["--robot", "nominal"]) == 2
    assert "robot" in capsys.readouterr().err


def test_an_unknown_robot_is_refused_at_parse_time(world_dir, tmp_path, capsys):
    assert main(["collect", "--worlds", str(world_dir), "--out", str(tmp_path / "ds.zarr"), "--robot", "tank"]) == 2
    assert capsys.readouterr().err.startswith("error: --robot: 'tank' is not a named robot")
    assert not (tmp_path / "ds.zarr").exists()
    with pytest.raises(TypeError, match="RobotChoice"):  # the library takes the parsed robot only
        CollectConfig(robot="tank")


def test_a_store_of_episodes_collect_did_not_drive_is_refused(world_dir, tmp_path, capsys):
    source = DatasetStore(tmp_path / "source.zarr", create=True)
    list(collect(source, _worlds(world_dir)[:1], CollectConfig(**{**CFG, "episodes_per_world": 1}), LocalExecutor(1)))
    imported = DatasetStore(tmp_path / "imported.zarr", create=True)  # as `dataset import-rosbag` makes it
    episode = source.episode(source.episode_ids()[0])
    with imported.writing():
        imported.add_world(source.world(episode.world))
        imported.write_episode(episode)
    assert "collect" not in imported.attrs
    assert main(["collect", "--worlds", str(world_dir), "--out", str(imported.path), "--no-progress"]) == 2
    assert "did not drive" in capsys.readouterr().err
    assert imported.episode_ids() == [episode.id]


def test_the_robot_is_parsed_once_a_collection(world_dir, tmp_path, parse_robot_calls):
    args = ["collect", "--worlds", str(world_dir), "--out", str(tmp_path / "ds.zarr"), "--episodes-per-world", "1",
            "--seconds", "1", "--start-margin-m", "4", "--no-progress", "--robot", "random:latency=1"]
    assert main(args) == 0
    assert parse_robot_calls == ["random:latency=1"]  # where the flag is read; the plan and the store take it typed


def test_the_plan_draws_the_robot_of_the_collection_seed_and_the_world():
    """The seed recipe of the collected stores: ``f"{collection seed}/{world content hash}"``, written out."""
    worlds = [(Path("/w/a.world.npz"), generate_world("low", "rigid", 1, size_m=20.0))]
    choice = parse_robot("random")
    for seed in (0, 7):
        digest = hashlib.sha256(f"robot/{format_ranges(choice.ranges)}/{seed}/{worlds[0][1].content_hash()}"
                                .encode()).digest()
        expected = draw_robot(choice.ranges, int.from_bytes(digest[:8], "little") >> 1)
        tasks = plan_episodes(worlds, CollectConfig(**{**CFG, "seed": seed}, robot=choice))
        assert {json.dumps(t.robot) for t in tasks} == {json.dumps(robot_record(expected))}


def test_a_config_error_names_the_field_and_the_command_line_its_flag(world_dir, tmp_path, capsys):
    with pytest.raises(ConfigError) as e:
        CollectConfig(max_start_slope_deg=95.0)
    assert str(e.value) == "max_start_slope_deg must lie in (0, 90], got 95.0"
    with pytest.raises(InputError) as e:
        parse_robot("random:mass=0.5")
    message = str(e.value)
    assert message.startswith("robot random: mass 0.5 kg leaves nothing for the chassis") and "--" not in message
    for flags, line in ((["--max-start-slope-deg", "95"], "--max-start-slope-deg must lie in (0, 90], got 95.0"),
                        (["--robot", "random:mass=0.5"], "--robot random: mass 0.5 kg leaves nothing for the chassis")):
        assert main(["collect", "--worlds", str(world_dir), "--out", str(tmp_path / "ds.zarr"), *flags]) == 2
        assert capsys.readouterr().err.startswith("error: " + line)
