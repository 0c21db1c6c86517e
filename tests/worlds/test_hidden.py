"""Hidden terrain multipliers: values, refusals, seeded draws, the world file, the content hash and the CLI."""

import dataclasses
import json
import math

import numpy as np
import pytest

from vertiadaptor.cli import main
from vertiadaptor.errors import InputError
from vertiadaptor.ranges import format_ranges
from vertiadaptor.worlds import World, generate_world, import_world
from vertiadaptor.worlds.hidden import (DEFAULT_HIDDEN, DEFAULT_RANGES, HIDDEN_STREAM, HiddenChoice, HiddenTerrain,
                                       parse_hidden)
from vertiadaptor.worlds.synthetic import plane_world
from vertiadaptor.worlds.verti_bench import PACKAGED, find_worlds

SMALL = dict(size_m=16.0, patch_m=8.0)
NAMES = ("friction", "sinkage", "drag", "rolling")

# content hashes of these worlds computed before worlds had hidden multipliers: splits and stores rely on them
HASHES_BEFORE_HIDDEN = {
    ("low", "rigid", 0): "7fe191a1ff97274e", ("medium", "mixed", 7): "53154c268c1b4f98",
    ("high", "deformable", 3): "e3774418f256707c"}
PACKAGED_HASHES = {10: "b9898eceb4cfa265", 11: "074d96dc4fd6327c", 14: "bff69c9796652b89", 61: "cd4807f14a47e009",
                   62: "9ec51497d6e259cb", 74: "787834f53d67a30b", 91: "44abab56d3c1a749", 92: "7a6fa7e7146d04b8",
                   93: "8e9d11c74c4289fc"}
"""as imported, start/goal pairs float32 (the hashes of the saved files, which never changed)"""
PLANE_HASH = "3c381a55369153a0"


def _uniform_draws(seed_words: list[int]) -> dict[str, float]:
    """The default ranges drawn by hand: one uniform a name, names in sorted order."""
    u = np.random.default_rng(seed_words).random(4)
    return {name: lo + (hi - lo) * x for (name, (lo, hi)), x in zip(sorted(DEFAULT_RANGES.items()), u)}


# ---- the type ----------------------------------------------------------------------------------------
def test_defaults_are_ones_and_the_default_ranges_are_documented_ones():
    h = HiddenTerrain()
    assert h.to_dict() == {"friction": 1.0, "sinkage": 1.0, "drag": 1.0, "rolling": 1.0} and h.is_default()
    assert not HiddenTerrain(drag=1.5).is_default()
    assert DEFAULT_RANGES == {"friction": (0.6, 1.4), "sinkage": (0.5, 2.0), "drag": (0.5, 2.0),
                              "rolling": (0.5, 2.0)}
    with pytest.raises(dataclasses.FrozenInstanceError):
        h.friction = 2.0


@pytest.mark.parametrize("value, message", [
    (0.0, r"must be in \(0, "), (-1.0, r"must be in \(0, "), (1e300, r"must be in \(0, "),
    (math.nan, "must be finite"), (math.inf, "must be finite"),
    ("1", "must be a number"), (True, "must be a number")])
@pytest.mark.parametrize("name", NAMES)
def test_a_multiplier_must_be_a_number_in_its_physical_range(name, value, message):
    with pytest.raises(InputError, match=f"hidden.{name} {message}"):
        HiddenTerrain(**{name: value})
    with pytest.raises(InputError, match=f"hidden.{name} {message}") as e:
        HiddenTerrain.from_dict({name: value}, "w.world.npz")
    assert str(e.value.path) == "w.world.npz"


def test_from_dict_reads_back_to_dict_and_refuses_unknown_keys():
    h = HiddenTerrain(friction=0.7, sinkage=1.9, drag=0.6, rolling=1.25)
    assert HiddenTerrain.from_dict(json.loads(json.dumps(h.to_dict()))) == h
    assert HiddenTerrain.from_dict({"drag": 2}) == HiddenTerrain(drag=2.0)  # missing keys are 1
    with pytest.raises(InputError, match=r"unknown multiplier\(s\) \['grip'\]") as e:
        HiddenTerrain.from_dict({"friction": 1.0, "grip": 2.0}, "a.world.npz")
    assert str(e.value.path) == "a.world.npz"
    with pytest.raises(InputError, match="hidden must be a mapping"):
        HiddenTerrain.from_dict([1.0], "a.world.npz")


# ---- ranges and draws ----------------------------------------------------------------------------------
def test_range_texts():
    assert parse_hidden("none") is None
    assert parse_hidden("default") == DEFAULT_RANGES
    assert parse_hidden("friction=0.8-0.9, drag=3") == {**DEFAULT_RANGES, "friction": (0.8, 0.9), "drag": (3.0, 3.0)}


@pytest.mark.parametrize("text, message", [
    ("", "^hidden is empty"), ("  ", "^hidden is empty"), ("grip=1-2", "unknown parameter 'grip'"),
    ("friction=0-1", "friction range 0-1 must be positive"),
    ("sinkage=-1-2", "sinkage range -1-2 must be positive"), ("friction=1e300", "must be at most 10"),
    ("sinkage=1-3", "sinkage range 1-3 must be at most 2.5"),
    ("drag=2-1", "LOW <= HIGH"), ("defaults", "NAME=LOW-HIGH")])
def test_bad_range_texts_are_refused_naming_the_field(text, message):
    with pytest.raises(InputError, match=message) as e:
        parse_hidden(text)
    assert str(e.value).startswith("hidden") and e.value.field == "hidden"


def test_draws_follow_the_ranges_and_the_seed():
    got = HiddenChoice.from_flag("default").draw(np.random.default_rng(5))
    assert got.to_dict() == pytest.approx(_uniform_draws([5]))
    assert HiddenChoice.from_flag("default").draw(np.random.default_rng(5)) == got
    assert HiddenChoice.from_flag("default").draw(np.random.default_rng(6)) != got
    fixed = HiddenChoice.from_flag("friction=0.7,sinkage=1.5").draw(np.random.default_rng(0))
    assert (fixed.friction, fixed.sinkage) == (0.7, 1.5)
    assert 0.5 <= fixed.drag <= 2.0 and 0.5 <= fixed.rolling <= 2.0
    rng = np.random.default_rng(1)
    assert HiddenChoice.from_flag("none").draw(rng).is_default() and rng.random() == np.random.default_rng(1).random()
    for s in range(50):
        d = HiddenChoice.from_flag("default").draw(np.random.default_rng(s)).to_dict()
        assert all(DEFAULT_RANGES[k][0] <= v <= DEFAULT_RANGES[k][1] for k, v in d.items())


# ---- the world --------------------------------------------------------------------------------------------
def test_save_load_round_trip_and_meta_layout(tmp_path):
    hidden = HiddenTerrain(friction=0.65, sinkage=1.75, drag=0.5, rolling=2.0)
    w = dataclasses.replace(plane_world(6.0, 0.1), hidden=hidden)
    path = w.save(tmp_path / "w")
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
    assert meta["hidden"] == {"friction": 0.65, "sinkage": 1.75, "drag": 0.5, "rolling": 2.0}
    v = World.load(path)
    assert v.hidden == hidden and v.content_hash() == w.content_hash()
    assert v.summary()["hidden"] == hidden.to_dict()


def _rewrite_meta(path, change) -> None:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    change(meta)
    arrays["meta"] = np.array(json.dumps(meta))
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def test_a_file_without_hidden_loads_as_ones_and_bad_hidden_names_the_file(tmp_path):
    path = plane_world(6.0, 0.1).save(tmp_path / "w")
    _rewrite_meta(path, lambda m: m.pop("hidden"))
    assert World.load(path).hidden.is_default()
    for bad, message in (({"friction": -0.5}, r"hidden.friction must be in \(0, 10.0\], got -0.5"),
                         ({"sinkage": 1e300}, r"hidden.sinkage must be in \(0, 2.5\], got 1e\+300"),
                         ({"friction": 1.0, "mud": 2.0}, r"unknown multiplier\(s\) \['mud'\]"),
                         ("x", "hidden must be a mapping")):
        _rewrite_meta(path, lambda m: m.update(hidden=bad))
        with pytest.raises(InputError, match=message) as e:
            World.load(path)
        assert e.value.path == path


def test_a_world_refuses_hidden_of_another_type():
    with pytest.raises(InputError, match="hidden must be a HiddenTerrain"):
        dataclasses.replace(plane_world(6.0, 0.1), hidden={"friction": 1.0})


def test_hashes_of_worlds_without_hidden_are_unchanged():
    for (level, kind, seed), expected in HASHES_BEFORE_HIDDEN.items():
        assert generate_world(level, kind, seed, size_m=24.0).content_hash() == expected
    assert plane_world().content_hash() == PLANE_HASH
    assert sorted(find_worlds(PACKAGED)) == sorted(PACKAGED_HASHES)
    for world_id, expected in PACKAGED_HASHES.items():
        assert import_world(PACKAGED, world_id).content_hash() == expected, world_id


def test_hidden_multipliers_change_the_hash_only_when_not_ones():
    w = plane_world(6.0, 0.1)
    assert dataclasses.replace(w, hidden=HiddenTerrain()).content_hash() == w.content_hash()
    hashes = {dataclasses.replace(w, hidden=HiddenTerrain(**{name: 1.5})).content_hash() for name in NAMES}
    assert len(hashes) == 4 and w.content_hash() not in hashes


def test_generated_hidden_multipliers_are_seeded_per_world_and_leave_the_terrain_alone():
    plain = generate_world("medium", "mixed", 7, **SMALL)
    a = generate_world("medium", "mixed", 7, hidden=HiddenChoice.from_flag("default"), **SMALL)
    assert a.hidden.to_dict() == pytest.approx(_uniform_draws([7, 1, 2, HIDDEN_STREAM]))  # seed, medium, mixed
    assert generate_world("medium", "mixed", 7, hidden=DEFAULT_HIDDEN, **SMALL).hidden == a.hidden
    for name in ("heights", "patch_class", "patch_friction", "patch_hardness", "start_goal"):
        np.testing.assert_array_equal(getattr(a, name), getattr(plain, name))
    assert plain.hidden.is_default() and a.content_hash() != plain.content_hash()
    others = [generate_world(lv, "mixed", s, hidden=HiddenChoice.from_flag("default"), **SMALL).hidden
              for lv, s in (("medium", 8), ("low", 7), ("high", 7))]
    assert len({a, *others}) == 4
    fixed = generate_world("low", "rigid", 0, hidden=HiddenChoice.from_flag("friction=1.3"), **SMALL).hidden
    # a fixed value takes no draw: drag, rolling and sinkage take the first three
    drag, rolling, sinkage = 0.5 + 1.5 * np.random.default_rng([0, 0, 0, HIDDEN_STREAM]).random(3)
    assert fixed == HiddenTerrain(friction=1.3, sinkage=sinkage, drag=drag, rolling=rolling)


def test_imported_hidden_multipliers_are_seeded_by_the_world_id():
    plain = import_world(PACKAGED, 11, cell_m=0.5)
    a = import_world(PACKAGED, 11, cell_m=0.5, hidden=HiddenChoice.from_flag("default"))
    assert a.hidden.to_dict() == pytest.approx(_uniform_draws([11, HIDDEN_STREAM]))
    assert import_world(PACKAGED, 11, cell_m=0.5, hidden=HiddenChoice.from_flag("default")).hidden == a.hidden
    np.testing.assert_array_equal(a.heights, plain.heights)
    np.testing.assert_array_equal(a.patch_friction, plain.patch_friction)
    assert import_world(PACKAGED, 93, cell_m=0.5, hidden=HiddenChoice.from_flag("default")).hidden != a.hidden
    with pytest.raises(InputError, match="^hidden: unknown parameter 'grip'"):
        HiddenChoice.from_flag("grip=1")


# ---- the CLI ----------------------------------------------------------------------------------------------
def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_cli_generate_and_import_with_hidden(tmp_path, capsys):
    argv = ["worlds", "generate", "--levels", "low", "--size-m", "8", "--count", "2", "--hidden", "drag=1.5",
            "--json"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    first = _last_json(capsys)["worlds"]
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    assert [w["hidden"] for w in _last_json(capsys)["worlds"]] == [w["hidden"] for w in first]  # same command
    loaded = [World.load(w["path"]).hidden for w in first]
    assert [h.drag for h in loaded] == [1.5, 1.5] and loaded[0] != loaded[1]
    assert main(["worlds", "info", first[0]["path"], "--json"]) == 0
    assert _last_json(capsys)["hidden"] == loaded[0].to_dict()
    assert main(["worlds", "generate", "--levels", "low", "--size-m", "8", "--out", str(tmp_path / "c"),
                 "--json"]) == 0
    assert World.load(_last_json(capsys)["worlds"][0]["path"]).hidden.is_default()  # the default: none

    assert main(["worlds", "import-verti-bench", str(PACKAGED), "--out", str(tmp_path / "vb"), "--ids", "11",
                 "--hidden", "default", "--json"]) == 0
    (imported,) = _last_json(capsys)["worlds"]
    assert World.load(imported["path"]).hidden.to_dict() == pytest.approx(_uniform_draws([11, HIDDEN_STREAM]))


@pytest.mark.parametrize("command", [["generate"], ["import-verti-bench", str(PACKAGED)]])
def test_cli_refuses_a_bad_hidden_text_before_writing(command, tmp_path, capsys):
    assert main(["worlds", *command, "--out", str(tmp_path / "w"), "--hidden", "friction=0-1"]) == 2
    assert "--hidden: friction range 0-1 must be positive" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_cli_help_names_the_default_ranges(capsys):
    assert main(["worlds", "generate", "--help"]) == 0
    help_text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    assert "--hidden" in help_text and format_ranges(DEFAULT_RANGES) in help_text.replace(" ", "")
