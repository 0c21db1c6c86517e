"""Inputs that used to end in a traceback are one line ``error: FILE: problem`` (or ``error: --FLAG ...``) and exit
2: text files that are not UTF-8, numbers too large to count steps with, elevation grids whose shapes do not add
up, figure outputs that cannot be written, and messages of other libraries that span several lines."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from bag_files import drive_bag, message
from vertiadaptor import cli
from vertiadaptor.dataset.rosbag import RosbagImportConfig, read_bag
from vertiadaptor.errors import InputError
from vertiadaptor.evaluate.inputs import tuned_settings
from vertiadaptor.files import read_json
from vertiadaptor.models import VA, VAConfig, api, save_model
from vertiadaptor.worlds import World, generate_world

NOT_UTF8 = b'{"format": "\xff\xfe"}'
"""JSON whose string holds bytes that are no UTF-8"""


@pytest.fixture
def va_run(tmp_path) -> Path:
    run = tmp_path / "run"
    save_model(VA(VAConfig(k=3, hidden=12, embed_hidden=8)), run)
    return run


@pytest.fixture
def site(tmp_path) -> Path:
    """A flat 20 m world around the origin."""
    return World(heights=np.zeros((41, 41), np.float32), patch_class=np.ones((1, 1), np.uint8),
                 patch_friction=np.ones((1, 1), np.float32), patch_hardness=-np.ones((1, 1), np.int8),
                 level="low", seed=0, name="site", kind="rigid", cell_m=0.5).save(tmp_path / "site")


def _import(bag: Path, out: Path, *flags: str) -> list[str]:
    return ["dataset", "import-rosbag", str(bag), "--out", str(out), "--odom-topic", "/odom", "--cmd-topic", "/cmd",
            *flags]


# ---- text files that are not UTF-8 ---------------------------------------------------------------------------
def test_json_files_that_are_not_utf8_name_the_file(va_run, tmp_path, refused):
    (va_run / "model.json").write_bytes(NOT_UTF8)
    assert "not UTF-8 text (byte 0xff at offset 12)" in refused(
        ["adapt", "--run", str(va_run), "--data", str(tmp_path / "d.zarr"), "--episode", "e", "--out",
         str(tmp_path / "a")], str(va_run / "model.json"))
    results = tmp_path / "results.json"  # what --tuned-from reads
    results.write_bytes(NOT_UTF8)
    adapted = tmp_path / "adapted"
    adapted.mkdir()
    (adapted / "adapted.json").write_bytes(NOT_UTF8)
    for read, path in ((lambda: tuned_settings(results), results), (lambda: api.load_adapted(adapted),
                                                                     adapted / "adapted.json")):
        with pytest.raises(InputError, match=r"not UTF-8 text \(byte 0xff at offset 12\)") as e:
            read()
        assert e.value.path == path


def test_json_nested_deeper_than_python_reads_names_the_file(tmp_path):
    path = tmp_path / "deep.json"
    path.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(InputError, match="nested too deep") as e:
        read_json(path)
    assert e.value.path == path


def test_a_verti_bench_config_that_is_not_utf8_names_it(verti_bench_world_11, tmp_path, refused):
    src, config, cfg = verti_bench_world_11
    config.write_bytes(yaml.safe_dump(cfg).encode().replace(b"terrain", b"terr\xe9in", 1))
    assert "not UTF-8 text (byte 0xe9" in refused(
        ["worlds", "import-verti-bench", str(src), "--out", str(tmp_path / "out"), "--ids", "11"], str(config))
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("seed", range(3))
def test_random_bytes_as_a_bag_name_the_bag(seed, site, tmp_path, refused):
    bag = tmp_path / "random.bag"
    bag.write_bytes(np.random.default_rng(seed).bytes(2000))
    assert "unreadable bag" in refused(_import(bag, tmp_path / "d.zarr", "--world", str(site)), str(bag))
    assert not (tmp_path / "d.zarr").exists()


def test_a_bag_with_a_damaged_byte_is_read_or_refused_naming_it(tmp_path):
    """One byte of the ROS 2 bag's database inverted at a time, every 512 bytes over its pages 4 to 6 (where the
    topics' definitions lie: rosbags raised a UnicodeDecodeError there, sqlite its CorruptError)."""
    bag = drive_bag(tmp_path / "drive", 0.1 * np.arange(30))
    (database,) = bag.glob("*.db3")
    intact = database.read_bytes()
    for offset in range(4 * 4096 - 1, min(6 * 4096, len(intact)), 512):
        damaged = bytearray(intact)
        damaged[offset] ^= 0xFF
        database.write_bytes(bytes(damaged))
        try:
            read_bag(bag, RosbagImportConfig("/odom", "/cmd"))
        except InputError as e:
            assert e.path == bag, e


# ---- numbers too large to count steps with -------------------------------------------------------------------
@pytest.mark.parametrize("flag", ["--seconds", "--start-s"])
def test_adapt_refuses_an_infinite_window_naming_the_flag(flag, va_run, tmp_path, refused):
    line = refused(["adapt", "--run", str(va_run), "--data", str(tmp_path / "d.zarr"), "--episode", "e", "--out",
                    str(tmp_path / "a"), flag, "inf"], f"{flag} must be finite, got inf")
    assert not (tmp_path / "a").exists(), line


@pytest.mark.parametrize("flags, window", [(["--seconds", "1e308"], "1e+308 s from 0 s"),
                                           (["--start-s", "1e308", "--seconds", "1"], "1 s from 1e+308 s")])
def test_adapt_refuses_a_window_of_1e308_s_as_one_that_does_not_fit(flags, window, va_run, recorded_dataset, tmp_path,
                                                                   refused):
    episode = recorded_dataset.episode_ids()[0]
    line = refused(["adapt", "--run", str(va_run), "--data", str(recorded_dataset.path), "--episode", episode,
                    "--out", str(tmp_path / "a"), *flags], str(recorded_dataset.path))
    assert f"a window of {window} does not fit episode {episode!r}, which has 40 usable transitions" in line


def test_a_rock_at_1e308_m_is_refused_naming_the_field(verti_bench_world_11, tmp_path, refused):
    src, config, cfg = verti_bench_world_11
    cfg["obstacles"] = {"rocks": [{"position": {"x": 1e308, "y": 0.0}, "scale": 1.0}]}
    config.write_text(yaml.safe_dump(cfg))
    assert "obstacles.rocks[0].position.x must be in [-4096.0, 4096.0], got 1e+308" in refused(
        ["worlds", "import-verti-bench", str(src), "--out", str(tmp_path / "out"), "--ids", "11"], str(config))


# ---- elevation grids whose shapes do not add up --------------------------------------------------------------
def _occupancy(width: int, height: int, values: int):
    return message("nav_msgs/msg/OccupancyGrid", info={"resolution": 0.5, "width": width, "height": height,
                                                       "origin": {"orientation": {"w": 1.0}}},
                   data=np.zeros(values, np.int8))


def _grid_map(layers: list[str], data: list):
    return message("grid_map_msgs/msg/GridMap", info={"resolution": 0.5, "length_x": 20.0, "length_y": 20.0,
                                                      "pose": {"orientation": {"w": 1.0}}},
                   layers=layers, basic_layers=layers, data=data)


def _layer(labels: list[str], sizes: list[int]):
    dims = [message("std_msgs/msg/MultiArrayDimension", label=label, size=size, stride=size)
            for label, size in zip(labels, sizes)]
    return message("std_msgs/msg/Float32MultiArray", layout={"dim": dims}, data=np.zeros(1600, np.float32))


GRIDS = {
    "an occupancy grid of 40 x 40 cells holding 1000 values": (
        "nav_msgs/msg/OccupancyGrid", _occupancy(40, 40, 1000),
        "the occupancy grid holds 1000 values, not its 40 x 40 cells"),
    "a grid map whose elevation layer has no data": (
        "grid_map_msgs/msg/GridMap", _grid_map(["elevation"], []),
        "the grid map has 1 layers but data for 0"),
    "a grid map layer without its dimensions": (
        "grid_map_msgs/msg/GridMap", _grid_map(["elevation"], [_layer([], [])]),
        "the elevation layer's dimensions are [], not column_index and row_index"),
    "a grid map layer of 40 x 30 holding 1600 values": (
        "grid_map_msgs/msg/GridMap", _grid_map(["elevation"], [_layer(["column_index", "row_index"], [40, 30])]),
        "the elevation layer holds 1600 values, not 30 x 40"),
}


@pytest.mark.parametrize("case", list(GRIDS))
def test_elevation_grids_whose_shapes_do_not_add_up_name_the_bag(case, tmp_path, refused):
    type_, grid, problem = GRIDS[case]
    bag = drive_bag(tmp_path / "mapped", 0.1 * np.arange(30), {"/map": (type_, [(0.0, grid)])})
    assert problem in refused(_import(bag, tmp_path / "d.zarr", "--elevation-topic", "/map"), str(bag))
    assert not (tmp_path / "d.zarr").exists()


# ---- figure outputs ------------------------------------------------------------------------------------------
def test_figure_outputs_are_checked_before_any_work(recorded_dataset, tmp_path, refused):
    """The world and the store named do not exist or are not read: the output is refused first."""
    missing = str(tmp_path / "no-such-world.world.npz")
    assert "--out must end in .png, .pdf, .svg (the formats it is written in), not '.json'" in refused(
        ["worlds", "show", missing, "--out", str(tmp_path / "w.json")], str(tmp_path / "w.json"))
    assert "--out must end in .png, .pdf, .svg" in refused(
        ["dataset", "show", str(tmp_path / "no-store"), "--out", str(tmp_path / "ep.txt")], str(tmp_path / "ep.txt"))
    assert "--plot must end in .png, .pdf, .svg (the formats it is written in), not '.xyz'" in refused(
        ["sim", "drive", "--world", missing, "--plot", str(tmp_path / "p.xyz")], str(tmp_path / "p.xyz"))
    assert "--frames must end in .png" in refused(
        ["sim", "drive", "--world", missing, "--frames", str(tmp_path / "f")], str(tmp_path / "f"))
    dangling = tmp_path / "w.png"
    os.symlink(tmp_path / "nowhere" / "w.png", dangling)
    assert "is a symlink to" in refused(["worlds", "show", missing, "--out", str(dangling)], str(dangling))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.zarr", "w.png"]  # nothing written


def test_a_figure_in_a_supported_format_is_written(tmp_path, capsys):
    world = generate_world("low", "rigid", 0, size_m=8.0).save(tmp_path / "w")
    assert cli.main(["worlds", "show", str(world), "--out", str(tmp_path / "w.svg"), "--json"]) == 0
    assert (tmp_path / "w.svg").read_text().lstrip().startswith("<?xml")


# ---- messages of other libraries -----------------------------------------------------------------------------
def test_a_broken_ros2_metadata_yaml_is_one_line_naming_it(site, tmp_path, refused):
    bag = drive_bag(tmp_path / "drive", 0.1 * np.arange(30))
    text = (bag / "metadata.yaml").read_text()
    (bag / "metadata.yaml").write_text(text.replace("rosbag2_bagfile_information:", "rosbag2_bagfile_information: [",
                                                    1))
    line = refused(_import(bag, tmp_path / "d.zarr", "--world", str(site)), str(bag / "metadata.yaml"))
    assert "YAML syntax error at line" in line


def test_a_message_over_several_lines_is_printed_as_one(monkeypatch, tmp_path, refused):
    def load(path):
        raise InputError("a problem\n  told\n    over three lines", path)
    monkeypatch.setattr(World, "load", staticmethod(load))
    path = str(tmp_path / "w.world.npz")
    assert refused(["worlds", "info", path], path) == f"error: {path}: a problem told over three lines"
