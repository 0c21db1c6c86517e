"""Hostile or impossible inputs: one line ``error: FILE: problem`` and exit 2, never a traceback, never
a path outside the output."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from vertiadaptor.errors import InputError
from vertiadaptor.files import check_name
from vertiadaptor.worlds import World, generate_world


@pytest.fixture(scope="module")
def world_arrays(tmp_path_factory) -> dict[str, np.ndarray]:
    """The arrays and meta (a dict) of a valid 8 m world file."""
    path = generate_world("low", "rigid", 0, size_m=8.0).save(tmp_path_factory.mktemp("w") / "ok")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return {**arrays, "meta": json.loads(str(arrays["meta"]))}


def _world_file(tmp_path, arrays: dict, name: str = "bad") -> str:
    path = tmp_path / f"{name}.world.npz"
    meta = arrays["meta"]
    with open(path, "wb") as f:
        np.savez(f, **{**arrays, "meta": np.array(meta if isinstance(meta, str) else json.dumps(meta))})
    return str(path)


@pytest.mark.parametrize("name", ["../../x", "a/b", "..", ".hidden", "", "x" * 129, "a\\b", "a b"])
def test_unsafe_names_are_refused_everywhere(name, recorded_dataset):
    with pytest.raises(InputError, match="not a safe name"):
        check_name(name, "world name")
    with pytest.raises(InputError, match="not a safe name"):
        World(**{**_world_kwargs(), "name": name})
    with pytest.raises(InputError, match="episode id .* not a safe name"):
        recorded_dataset.episode(name)
    with pytest.raises(InputError, match="embedding key .* not a safe name"):
        recorded_dataset.embedding_group(name)
    with pytest.raises(InputError, match="not a safe name"):
        recorded_dataset.has_embeddings(name, recorded_dataset.episode_ids()[0])


def _world_kwargs() -> dict:
    w = generate_world("low", "rigid", 0, size_m=8.0)
    return dict(heights=w.heights, patch_class=w.patch_class, patch_friction=w.patch_friction,
                patch_hardness=w.patch_hardness, level=w.level, seed=w.seed, name=w.name, kind=w.kind)


@pytest.mark.parametrize("name", ["../../escaped", "a/b"])
def test_a_world_named_to_escape_the_store_is_refused(name, world_arrays, tmp_path, capsys, refused):
    worlds = tmp_path / "worlds"
    worlds.mkdir()
    bad = _world_file(worlds, {**world_arrays, "meta": {**world_arrays["meta"], "name": name}})
    line = refused(["collect", "--worlds", str(worlds), "--out", str(tmp_path / "deep" / "out.zarr"),
                             "--episodes-per-world", "1", "--seconds", "1", "--no-progress"], bad)
    assert "world name" in line and "not a safe name" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["worlds"]  # nothing written, inside or outside


BAD_WORLDS = {
    "cell_m as a string": (lambda a: {**a, "meta": {**a["meta"], "cell_m": "0.1"}}, "cell_m must be a number"),
    "meta = 5": (lambda a: {**a, "meta": "5"}, "metadata must be a JSON object"),
    "heights as strings": (lambda a: {**a, "heights": a["heights"].astype(str)}, "heights must be a numeric array"),
    "start_goal (3, 7)": (lambda a: {**a, "start_goal": np.zeros((3, 7), np.float32)}, "start_goal must have shape"),
    "a non-numeric seed": (lambda a: {**a, "meta": {**a["meta"], "seed": "zero"}}, "seed must be an integer"),
    "a NaN start point": (lambda a: {**a, "start_goal": np.where(np.arange(6).reshape(1, 2, 3) == 0, np.nan,
                                                                a["start_goal"][:1])}, "must be finite"),
    "a start 1e6 m out": (lambda a: {**a, "start_goal": np.full((1, 2, 3), 1e6, np.float32)}, "inside the map"),
    "a 1 m world": (lambda a: {**a, "heights": a["heights"][:11, :11], "start_goal": np.zeros((0, 2, 3))},
                    "smaller than the 4 m"),
    "a name with a slash": (lambda a: {**a, "meta": {**a["meta"], "name": "a/b"}}, "not a safe name"),
}


@pytest.mark.parametrize("case", list(BAD_WORLDS))
def test_bad_world_files_give_one_line_naming_the_file(case, world_arrays, tmp_path, capsys, refused):
    change, problem = BAD_WORLDS[case]
    path = _world_file(tmp_path, change(world_arrays))
    assert problem in refused(["worlds", "info", path], path)


@pytest.mark.parametrize("flags, problem", [(["--size-m", "inf"], "--size-m must be a finite number"),
                                            (["--size-m", "1"], "--size-m must be a finite number >= 4"),
                                            (["--cell-m", "nan"], "--cell-m must be positive")])
def test_impossible_generate_flags(flags, problem, tmp_path, capsys, refused):
    assert problem in refused(["worlds", "generate", "--out", str(tmp_path), *flags], "")


def _edit_texture(cfg, change):
    change(cfg["textures"][0])
    return cfg


BAD_CONFIGS = {
    "a texture without index": (lambda c: _edit_texture(c, lambda t: t.pop("index")), "needs an index"),
    "textures as a mapping": (lambda c: {**c, "textures": {"a": 1}}, "'textures' must be a list"),
    "positions: 5": (lambda c: {**c, "positions": 5}, "'positions' must be a list"),
    "a rock without position": (lambda c: {**c, "obstacles": {"rocks": [{"scale": 1.0}]}}, "lacks its position"),
    "friction 'slippery'": (lambda c: _edit_texture(c, lambda t: t.update(friction="slippery")),
                            "friction must be a number"),
    "negative friction": (lambda c: _edit_texture(c, lambda t: t.update(friction=-0.5)),
                          "friction must be positive"),
    "length: -10": (lambda c: {**c, "terrain": {**c["terrain"], "length": -10}}, "terrain.length must be positive"),
    "NaN max_height": (lambda c: {**c, "terrain": {**c["terrain"], "max_height": float("nan")}},
                       "terrain.max_height must be finite"),
    "terrain_type: weird": (lambda c: {**c, "terrain_type": "weird"}, "kind must be one of"),
    "a NaN start": (lambda c: {**c, "positions": [{"start": [float("nan"), 0, 0], "goal": [1, 1, 0]}]},
                    "must be finite"),
    "a goal 1e6 m out": (lambda c: {**c, "positions": [{"start": [0, 0, 0], "goal": [1e6, 0, 0]}]},
                         "inside the map"),
}


@pytest.mark.parametrize("case", list(BAD_CONFIGS))
def test_bad_verti_bench_configs_give_one_line_naming_the_config(case, verti_bench_world_11, tmp_path, refused):
    change, problem = BAD_CONFIGS[case]
    src, config, cfg = verti_bench_world_11
    config.write_text(yaml.safe_dump(change(cfg)))
    line = refused(["worlds", "import-verti-bench", str(src), "--out", str(tmp_path / "out"), "--ids", "11",
                    "--terrain-scale", "0.1"], str(config))
    assert problem in line


def test_collect_into_a_file_and_unreadable_runs(recorded_dataset, tmp_path, capsys, refused):
    target = tmp_path / "a-file"
    target.write_text("x")
    worlds = tmp_path / "worlds"
    generate_world("low", "rigid", 0, size_m=8.0).save(worlds / "w")
    assert "is a file" in refused(["collect", "--worlds", str(worlds), "--out", str(target),
                                            "--no-progress"], str(target))
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.json").write_text("{broken")
    assert "not valid JSON" in refused(["evaluate", "--runs", str(run), "--data", str(recorded_dataset.path),
                                                 "--out", str(tmp_path / "ev")], str(run / "model.json"))
    assert "max_queries" in refused(["evaluate", "--runs", str(run), "--data", str(recorded_dataset.path),
                                              "--out", str(tmp_path / "ev"), "--max-queries", "0"], "")
