"""Every file boundary checks types, finiteness, ranges and lengths (``vertiadaptor.validate``): a bad value is
one line ``error: FILE: FIELD ...`` (or ``error: --FLAG ...``) and exit 2, never a traceback, never accepted."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from vertiadaptor.cli import main
from vertiadaptor.dataset.patches import PatchConfig
from vertiadaptor.embed.swae import SWAE, SWAEConfig, save_swae
from vertiadaptor.models import VA, VAConfig, save_model
from vertiadaptor.worlds import generate_world


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


# ---- flags ---------------------------------------------------------------------------------------------------
BAD_FLAGS = {
    "worlds generate --seed -1": (["worlds", "generate", "--out", "OUT", "--seed", "-1"], "--seed must be in [0, "),
    "sim drive --seed -1": (["sim", "drive", "--world", "OUT/w", "--seed", "-1"], "--seed must be in [0, "),
    "embed train --seed -1": (["embed", "train", "--data", "OUT/d", "--out", "OUT/e", "--seed", "-1"],
                              "--seed must be in [0, "),
    "dataset split --seed -1": (["dataset", "split", "OUT/d", "--seed", "-1"], "--seed must be in [0, "),
    "train --seed -1": (["train", "--out", "OUT/r", "--seed", "-1"], "--seed must be in [0, "),
    "--size-m 1e9": (["worlds", "generate", "--out", "OUT", "--size-m", "1e9"],
                     "--size-m 1e+09 at --cell-m 0.1 is a 10000000001 x 10000000001 height map (3.73e+11 GiB"),
    "--cell-m 1e-4": (["worlds", "generate", "--out", "OUT", "--cell-m", "1e-4"],
                      "--size-m 129 at --cell-m 0.0001 is a 1290001 x 1290001 height map (6.2e+03 GiB"),
    "--cell-m 2": (["worlds", "generate", "--out", "OUT", "--cell-m", "2"], "--cell-m must be positive"),
}


@pytest.mark.parametrize("case", list(BAD_FLAGS))
def test_impossible_flags_are_refused_naming_the_flag(case, tmp_path, capsys, refused):
    argv, problem = BAD_FLAGS[case]
    refused([a.replace("OUT", str(tmp_path / "out")) for a in argv], problem)
    assert not (tmp_path / "out").exists()


# ---- world files ---------------------------------------------------------------------------------------------
BAD_WORLDS = {
    "cell_m 1e300": (lambda a: {**a, "meta": {**a["meta"], "cell_m": 1e300}}, "cell_m must be in (0, 1.0], got 1e+300"),
    "heights x 1e30": (lambda a: {**a, "heights": a["heights"] * np.float32(1e30)}, "heights must lie within +-1000 m"),
    "a start 1e6 m up": (lambda a: {**a, "start_goal": a["start_goal"] + [0, 0, 1e6]}, "start_goal z must lie on"),
    "a 128-character name": (lambda a: {**a, "meta": {**a["meta"], "name": "w" * 128}},
                             "has 128 characters, more than the 114"),
    "seed -1": (lambda a: {**a, "meta": {**a["meta"], "seed": -1}}, "seed must be >= 0, got -1"),
}


@pytest.fixture(scope="module")
def world_arrays(tmp_path_factory) -> dict:
    """The arrays and meta (a dict) of a valid 8 m world file."""
    path = generate_world("low", "rigid", 0, size_m=8.0).save(tmp_path_factory.mktemp("w") / "ok")
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return {**arrays, "meta": json.loads(str(arrays["meta"]))}


@pytest.mark.parametrize("case", list(BAD_WORLDS))
def test_bad_world_files_are_refused_before_collecting(case, world_arrays, tmp_path, capsys, refused):
    change, problem = BAD_WORLDS[case]
    worlds = tmp_path / "worlds"
    worlds.mkdir()
    arrays = change(world_arrays)
    path = worlds / "bad.world.npz"
    with open(path, "wb") as f:
        np.savez(f, **{**arrays, "meta": np.array(json.dumps(arrays["meta"]))})
    line = refused(["collect", "--worlds", str(worlds), "--out", str(tmp_path / "out.zarr"),
                             "--episodes-per-world", "1", "--seconds", "1", "--no-progress"], str(path))
    assert problem in line
    assert not (tmp_path / "out.zarr").exists()


# ---- Verti-Bench configs -------------------------------------------------------------------------------------
def _texture(cfg: dict, index: list[int]) -> dict:
    return next(t for t in cfg["textures"] if list(t["index"]) == index)


def _edited(cfg: dict, change) -> str:
    change(cfg)
    return yaml.safe_dump(cfg)


BAD_CONFIGS = {
    "a texture without terrain_type": (lambda c: _edited(c, lambda c: _texture(c, [0, 3]).pop("terrain_type")),
                                       "(patch 0,3) lacks 'terrain_type'"),
    "center_position.x: abc": (lambda c: _edited(c, lambda c: _texture(c, [0, 1])["center_position"].update(x="abc")),
                               "center_position.x must be a number, got 'abc'"),
    "length: 1e6": (lambda c: _edited(c, lambda c: c["terrain"].update(length=1e6)),
                    "terrain.length 1e+06 m (a 200000 m world at terrain scale 0.1) at 0.1 m cells is a 2000001 x "
                    "2000001 height map"),
    "a YAML syntax error": (lambda c: yaml.safe_dump(c).replace("terrain:", "terrain: [", 1),
                            "YAML syntax error at line "),
}


@pytest.mark.parametrize("case", list(BAD_CONFIGS))
def test_bad_verti_bench_configs_give_one_line_naming_the_field(case, verti_bench_world_11, tmp_path, refused):
    change, problem = BAD_CONFIGS[case]
    src, config, cfg = verti_bench_world_11
    config.write_text(change(cfg))
    line = refused(["worlds", "import-verti-bench", str(src), "--out", str(tmp_path / "out"), "--ids", "11",
                    "--terrain-scale", "0.1"], str(config))
    assert problem in line
    assert not (tmp_path / "out").exists()


# ---- model.json ----------------------------------------------------------------------------------------------
def _without(meta: dict, key: str) -> dict:
    return {k: v for k, v in meta.items() if k != key}


BAD_MODELS = {
    "a JSON list": (lambda m: [m], "model.json must be a mapping (JSON object), got list"),
    "without method": (lambda m: _without(m, "method"), "model.json lacks 'method'"),
    "without stats": (lambda m: _without(m, "stats"), "model.json lacks 'stats'"),
    "without step": (lambda m: _without(m, "step"), "model.json lacks 'step'"),
    "k NaN": (lambda m: {**m, "model": {**m["model"], "k": float("nan")}}, "model.k must be an integer, got nan"),
    "ridge NaN": (lambda m: {**m, "model": {**m["model"], "ridge": float("nan")}}, "model.ridge must be finite"),
    "ridge -1": (lambda m: {**m, "model": {**m["model"], "ridge": -1.0}}, "model: invalid VAConfig"),
    "control_mean 'abc'": (lambda m: {**m, "stats": {**m["stats"], "control_mean": "abc"}},
                           "stats.control_mean must be a list of numbers, got 'abc'"),
    "control_mean [0.0]": (lambda m: {**m, "stats": {**m["stats"], "control_mean": [0.0]}},
                           "stats.control_mean must have 2 entries, got 1"),
    "control_std 0": (lambda m: {**m, "stats": {**m["stats"], "control_std": [1.0, 0.0]}},
                      "stats.control_std[1] must be positive"),
}


@pytest.mark.parametrize("case", list(BAD_MODELS))
def test_bad_model_json_gives_one_line_naming_the_field(case, recorded_dataset, tmp_path, capsys, refused):
    change, problem = BAD_MODELS[case]
    run = tmp_path / "run"
    save_model(VA(VAConfig(k=3, hidden=12, embed_hidden=8)), run)
    (run / "model.json").write_text(json.dumps(change(_json(run / "model.json"))))
    line = refused(["evaluate", "--runs", str(run), "--data", str(recorded_dataset.path),
                             "--out", str(tmp_path / "ev")], str(run / "model.json"))
    assert problem in line


# ---- trainer state on resume ---------------------------------------------------------------------------------
TRAIN = ["train", "--method", "va", "--preset", "tiny", "--data", "synthetic:8,4", "--steps", "2", "--k", "3",
         "--hidden", "12", "--embed-hidden", "8", "--no-tensorboard", "--no-progress", "--json"]


def _state(change):
    return lambda meta: {**meta, "state": json.dumps(change(json.loads(meta["state"])))}


BAD_STATES = {
    "state not JSON": (lambda m: {**m, "state": "{"}, "trainer", "metadata state is not valid JSON"),
    "state a list": (lambda m: {**m, "state": "[]"}, "trainer", "metadata state must be a mapping"),
    "scheduler steps 'abc'": (_state(lambda s: {**s, "scheduler": {**s["scheduler"], "steps": "abc"}}), "trainer",
                              "state.scheduler.steps must be an integer, got 'abc'"),
    "history 5": (_state(lambda s: {**s, "history": 5}), "trainer", "state.history must be a list"),
    "loss EMA NaN": (_state(lambda s: {**s, "train_loss_ema": float("nan")}), "trainer",
                     "state.train_loss_ema must be finite"),
    "no param groups": (_state(lambda s: {**s, "optimizer": {**s["optimizer"], "param_groups": []}}), "trainer",
                        "state.optimizer does not fit the model's parameters"),
    "weights step 'x'": (lambda m: {**m, "step": "x"}, "weights", "metadata step must be an integer, got 'x'"),
}


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    """A finished two-step tiny VA run on the synthetic family."""
    out = tmp_path_factory.mktemp("run") / "run"
    assert main([*TRAIN, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("case", list(BAD_STATES))
def test_bad_trainer_states_are_refused_on_resume(case, trained_run, tmp_path, capsys, refused):
    change, which, problem = BAD_STATES[case]
    run = shutil.copytree(trained_run, tmp_path / "run")
    path = next(run.glob("trainer-*.safetensors")) if which == "trainer" else run / "model.safetensors"
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    save_file(load_file(str(path)), str(path), metadata=change(meta))
    assert problem in refused([*TRAIN, "--steps", "4", "--out", str(run)], str(path))


# ---- a dataset store's episodes and attributes ---------------------------------------------------------------
def _episode_attrs(store, change) -> Path:
    path = store.path / "episodes" / store.episode_ids()[0] / "zarr.json"
    meta = _json(path)
    meta["attributes"] = change(meta["attributes"])
    path.write_text(json.dumps(meta))
    return path


def _root_attrs(store, change) -> Path:
    path = store.path / "zarr.json"
    meta = _json(path)
    meta["attributes"] = change(meta["attributes"])
    path.write_text(json.dumps(meta))
    return path


def _no_episodes(store) -> Path:
    keys = store.world_hashes()
    store.set_splits({"train": keys[:4], "val": keys[4:5], "test": keys[5:]})
    shutil.rmtree(store.path / "episodes")
    (store.path / "episodes").mkdir()
    return store.path


BAD_STORES = {
    "steps NaN": (lambda s: _episode_attrs(s, lambda a: {**a, "steps": float("nan")}), "info",
                  "steps must be an integer, got nan"),
    "steps 1e308": (lambda s: _episode_attrs(s, lambda a: {**a, "steps": 1e308}), "info",
                    "steps must be an integer, got 1e+308"),
    "steps one more than logged": (lambda s: _episode_attrs(s, lambda a: {**a, "steps": a["steps"] + 1}), "info",
                                   "but the episode holds"),
    "start of two numbers": (lambda s: _episode_attrs(s, lambda a: {**a, "start": [0.0, 0.0]}), "info",
                             "start must have 3 entries"),
    "root dt_s NaN": (lambda s: _root_attrs(s, lambda a: {**a, "dt_s": float("nan")}), "info",
                      "dt_s must be finite, got nan"),
    "root dt_s 0.05": (lambda s: _root_attrs(s, lambda a: {**a, "dt_s": 0.05}), "info", "dt_s must be 0.1 s"),
    "worlds without episodes": (_no_episodes, "train", "no world of split 'train' (4 worlds) has an episode"),
}


@pytest.mark.parametrize("case", list(BAD_STORES))
def test_bad_store_attributes_give_one_line_naming_the_file(case, recorded_dataset, tmp_path, capsys, refused):
    change, command, problem = BAD_STORES[case]
    path = change(recorded_dataset)
    argv = (["dataset", "info", str(recorded_dataset.path)] if command == "info" else
            ["train", "--method", "va", "--preset", "tiny", "--data", str(recorded_dataset.path), "--embeddings",
             "none", "--out", str(tmp_path / "run"), "--no-progress"])
    assert problem in refused(argv, str(path))


# ---- SWAE checkpoints ----------------------------------------------------------------------------------------
BAD_SWAES = {
    "elevation_scale_m NaN": (lambda m: {**m, "config": {**m["config"], "elevation_scale_m": float("nan")}},
                              "config.elevation_scale_m must be finite, got nan"),
    "elevation_scale_m 1e308": (lambda m: {**m, "config": {**m["config"], "elevation_scale_m": 1e308}},
                                "config: elevation_scale_m must be in (0, 1000.0], got 1e+308"),
    "channels 'abc'": (lambda m: {**m, "config": {**m["config"], "channels": "abc"}},
                       "config.channels must be a list"),
    "patch size 2.5": (lambda m: {**m, "config": {**m["config"], "patch": {**m["config"]["patch"], "size": 2.5}}},
                       "config.patch.size must be an integer, got 2.5"),
    "without config": (lambda m: _without(m, "config"), "model.json lacks 'config'"),
    "a JSON list": (lambda m: [m], "model.json must be a mapping"),
}


@pytest.mark.parametrize("case", list(BAD_SWAES))
def test_bad_swae_configs_give_one_line_naming_the_file(case, recorded_dataset, tmp_path, capsys, refused):
    change, problem = BAD_SWAES[case]
    ckpts = {m: save_swae(SWAE(SWAEConfig(modality=m, patch=PatchConfig(size=32))), tmp_path / m)
             for m in ("elevation", "semantic")}
    meta = ckpts["elevation"] / "model.json"
    meta.write_text(json.dumps(change(_json(meta))))
    line = refused(["embed", "show", "--data", str(recorded_dataset.path), "--elevation",
                             str(ckpts["elevation"]), "--semantic", str(ckpts["semantic"]), "--out",
                             str(tmp_path / "e.png")], str(meta))
    assert problem in line
