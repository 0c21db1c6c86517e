"""Absurd but finite values in a robot, a robot family, a world's hidden multipliers or a Verti-Bench config are
refused with their physical range, in one line naming the file and the field, before anything runs."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import yaml

from vertiadaptor.worlds import generate_world


@pytest.fixture
def worlds_dir(tmp_path):
    folder = tmp_path / "worlds"
    generate_world("low", "rigid", 0, size_m=8.0).save(folder / "w")
    return folder


ROBOTS = {
    "mass 1e30": ({"chassis_mass_kg": 1e30}, "chassis_mass_kg must be in (0.0, 50.0], got 1e+30"),
    "spring 1e300": ({"spring_npm": 1e300}, "spring_npm must be in (0.0, 100000.0], got 1e+300"),
    "centre of mass 1e9 m up": ({"com_offset_z_m": 1e9}, "com_offset_z_m must be in [-0.5, 0.5], got 1000000000.0"),
    "a 5 m chassis": ({"chassis_size_m": [5.0, 0.2, 0.1]}, "chassis_size_m[0] must be in (0.0, 2.0], got 5.0"),
}


@pytest.mark.parametrize("case", list(ROBOTS))
def test_an_absurd_robot_file_is_refused_before_a_store_exists(case, worlds_dir, tmp_path, refused):
    fields, message = ROBOTS[case]
    robot = tmp_path / "robot.json"
    robot.write_text(json.dumps(fields))
    line = refused(["collect", "--worlds", str(worlds_dir), "--out", str(tmp_path / "d.zarr"), "--robot", str(robot),
                    "--episodes-per-world", "1", "--seconds", "1", "--no-progress"], f"{robot}: ")
    assert message in line and not (tmp_path / "d.zarr").exists()


@pytest.mark.parametrize("family, message", [
    ("random:mass=1e30", "--robot random: chassis_mass_kg must be in (0.0, 50.0]"),
    ("random:torque=0.5-1e9", "--robot random: wheel_torque_limit_nm must be in (0.0, 100.0], got 1000000000.0"),
    ("random:latency=0-30", "--robot random: latency_steps must be in [0, 10], got 30")])
def test_a_robot_family_that_could_draw_an_absurd_robot_is_refused(family, message, worlds_dir, tmp_path, refused):
    line = refused(["collect", "--worlds", str(worlds_dir), "--out", str(tmp_path / "d.zarr"), "--robot", family,
                    "--no-progress"], "--robot random: ")
    assert message in line and not (tmp_path / "d.zarr").exists()


def _with_hidden(path, hidden: dict) -> None:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    arrays["meta"] = np.array(json.dumps({**meta, "hidden": {**meta["hidden"], **hidden}}))
    with open(path, "wb") as f:
        np.savez(f, **arrays)


@pytest.mark.parametrize("hidden, message", [
    ({"friction": 1e300}, "hidden.friction must be in (0, 10.0], got 1e+300"),
    ({"sinkage": 1e300}, "hidden.sinkage must be in (0, 2.5], got 1e+300"),
    ({"drag": 11.0}, "hidden.drag must be in (0, 10.0], got 11.0")])
def test_absurd_hidden_multipliers_in_a_world_file_are_refused(hidden, message, worlds_dir, tmp_path, refused):
    (world,) = worlds_dir.glob("*.world.npz")
    _with_hidden(world, hidden)
    assert message in refused(["worlds", "info", str(world)], f"{world}: ")
    line = refused(["collect", "--worlds", str(worlds_dir), "--out", str(tmp_path / "d.zarr"), "--no-progress"],
                   f"{world}: ")
    assert message in line and not (tmp_path / "d.zarr").exists()


@pytest.mark.parametrize("text, message", [("friction=1e300", "friction range 1e+300-1e+300 must be at most 10"),
                                           ("sinkage=1-3", "sinkage range 1-3 must be at most 2.5")])
def test_absurd_hidden_ranges_are_refused_naming_the_flag(text, message, tmp_path, refused):
    line = refused(["worlds", "generate", "--levels", "low", "--size-m", "8", "--count", "1", "--out",
                    str(tmp_path / "w"), "--hidden", text], "--hidden: ")
    assert message in line and not (tmp_path / "w").exists()


def _edit_first_texture(cfg: dict, **values) -> dict:
    return {**cfg, "textures": [{**cfg["textures"][0], **values}, *cfg["textures"][1:]]}


@pytest.mark.parametrize("case, change, message", [
    ("a fractional texture index", lambda c: _edit_first_texture(c, index=[0.5, 1]),
     "textures[0].index[0] must be an integer, got 0.5"),
    ("a boolean texture index", lambda c: _edit_first_texture(c, index=[True, 1]),
     "textures[0].index[0] must be an integer, got True"),
    ("a rock scale of 1e300", lambda c: {**c, "obstacles": {"rocks": [{"position": {"x": 0, "y": 0}, "scale": 1e300}]}},
     "obstacles.rocks[0].scale must be in [0, 10.0], got 1e+300")])
def test_absurd_verti_bench_values_are_refused_in_one_line_without_warnings(case, change, message,
                                                                            verti_bench_world_11, tmp_path, refused):
    src, config, cfg = verti_bench_world_11
    config.write_text(yaml.safe_dump(change(cfg)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning on the way would fail the command
        line = refused(["worlds", "import-verti-bench", str(src), "--out", str(tmp_path / "out"), "--ids", "11",
                        "--terrain-scale", "0.1"], f"{config}: ")
    assert message in line and not (tmp_path / "out").exists()


@pytest.mark.parametrize("flag, message", [("--rock-scale", "rock_scale must be in [0, 10.0], got 1e+300"),
                                           ("--terrain-scale", "terrain_scale must be in (0, 10.0], got 1e+300")])
def test_absurd_import_scales_are_refused_in_one_line_without_warnings(flag, message, verti_bench_world_11,
                                                                      tmp_path, refused):
    src, config, cfg = verti_bench_world_11
    config.write_text(yaml.safe_dump(cfg))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        refused(["worlds", "import-verti-bench", str(src), "--out", str(tmp_path / "out"), "--ids", "11", flag,
                 "1e300"], message)
    assert not (tmp_path / "out").exists()
