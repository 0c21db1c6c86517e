"""``vertiadaptor sim drive`` and the trajectory plot."""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from vertiadaptor.cli import main
from vertiadaptor.errors import ConfigError, InputError
from vertiadaptor.sim import IdentificationExploration
from vertiadaptor.sim.commands import DriveCommand, DriveConfig, run_drive
from vertiadaptor.ranges import format_ranges
from vertiadaptor.sim.robots import draw_robot, parse_robot, robot_record
from vertiadaptor.worlds import World
from vertiadaptor.worlds.synthetic import plane_world


@pytest.fixture(scope="module")
def world_file(tmp_path_factory):
    w = plane_world(16.0, 0.1)
    w.start_goal = np.array([[[-3.0, -3.0, 0.0], [3.0, 3.0, 0.0]]], np.float32)
    return w.save(tmp_path_factory.mktemp("worlds") / "flat")


def test_drive_prints_summary_json(world_file, tmp_path, capsys):
    plot = tmp_path / "run.png"
    rc = main(["sim", "drive", "--world", str(world_file).removesuffix(".world.npz"), "--seconds", "3",
               "--policy", "constant", "--speed", "1.0", "--plot", str(plot), "--json"])
    assert rc == 0
    out = capsys.readouterr().out.strip().splitlines()
    res = json.loads(out[-1])
    assert res["outcome"] == "ok" and res["sim_seconds"] == pytest.approx(3.0)
    assert res["start"] == pytest.approx([-3.0, -3.0, np.pi / 4])  # first start, facing its goal
    assert 2.0 < res["distance_m"] < 3.2
    assert plot.is_file() and plot.stat().st_size > 10_000


def test_sinusoid_is_seeded(world_file):
    def run(seed):
        return run_drive(DriveCommand(world=world_file, drive=DriveConfig(seconds=2.0, seed=seed, start_x=0.0,
                                                                          start_y=0.0)))

    a, b, c = run(5), run(5), run(6)
    assert a["distance_m"] == b["distance_m"] and a["policy"] == b["policy"]
    assert a["policy"] != c["policy"]


@pytest.mark.parametrize("kw,msg", [({"seconds": -1.0}, "seconds"), ({"settle_s": float("nan")}, "settle"),
                                    ({"speed": float("inf")}, "finite")])
def test_bad_values_are_config_errors(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        DriveConfig(**kw)


def test_bad_video_suffix_is_refused_naming_the_flag(world_file):
    with pytest.raises(InputError, match=r"--video must end in \.gif, \.mp4 .*, not '\.avi'"):
        DriveCommand(world=world_file, video=Path("out.avi"))


def test_missing_world_is_one_line_error(tmp_path, capsys):
    assert main(["sim", "drive", "--world", str(tmp_path / "nope")]) == 2
    assert "no such world file" in capsys.readouterr().err


def test_start_outside_world_is_input_error(world_file):
    with pytest.raises(InputError, match="outside the world"):
        run_drive(DriveCommand(world=world_file, drive=DriveConfig(seconds=1.0, start_x=50.0, start_y=0.0)))


def test_robot_flag_drives_the_named_robot_and_records_it(world_file, tmp_path):
    def run(robot):
        return run_drive(DriveCommand(world=world_file, drive=DriveConfig(
            seconds=3.0, policy="constant", speed=1.0, start_x=-3.0, start_y=0.0, start_yaw=0.0,
            robot=parse_robot(robot))))

    nominal, target = run("nominal"), run("target")
    assert nominal["robot"]["name"] == "nominal" and target["robot"]["name"] == "target"
    assert target["robot"]["latency_steps"] == 1
    # wheels x1.2 at commands converted for the nominal radius: about 20 % farther, less the latency's 0.1 s
    assert target["distance_m"] / nominal["distance_m"] == pytest.approx(1.2 * 2.9 / 3.0, rel=0.06)
    robot_file = tmp_path / "heavy.json"
    robot_file.write_text(json.dumps({"chassis_mass_kg": 3.5}))
    assert run(str(robot_file))["robot"] == {**nominal["robot"], "name": "heavy", "chassis_mass_kg": 3.5}


def test_unknown_robot_is_a_one_line_error(world_file, capsys):
    assert main(["sim", "drive", "--world", str(world_file), "--robot", "tank"]) == 2
    err = capsys.readouterr().err
    assert "'tank' is not a named robot (nominal, target)" in err and len(err.strip().splitlines()) == 1


def test_a_random_robot_is_parsed_once_and_drawn_from_the_drives_seed_and_the_world(world_file, capsys,
                                                                                      parse_robot_calls):
    """The seed recipe of ``sim drive``: ``f"{--seed}/{world content hash}"``, written out."""
    assert main(["sim", "drive", "--world", str(world_file), "--seconds", "0.5", "--seed", "4", "--robot", "random",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert parse_robot_calls == ["random"]
    choice = parse_robot("random")
    digest = hashlib.sha256(f"robot/{format_ranges(choice.ranges)}/4/{World.load(world_file).content_hash()}"
                            .encode()).digest()
    assert res["robot"] == robot_record(draw_robot(choice.ranges, int.from_bytes(digest[:8], "little") >> 1))
    assert res["config"]["robot"] == "random"  # the flag's text, as before the config held the parsed robot


def test_identification_drive_is_seeded_and_recorded(world_file):
    res = run_drive(DriveCommand(world=world_file, drive=DriveConfig(seconds=1.0, seed=7, policy="identification")))
    expected = IdentificationExploration.sample(np.random.default_rng(7)).to_dict()
    assert res["policy"] == expected and res["policy"]["type"] == "identification"
