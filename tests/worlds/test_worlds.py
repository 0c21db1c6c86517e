import itertools
import json

import numpy as np
import pytest
import yaml

from vertiadaptor.cli import main
from vertiadaptor.errors import InputError
from vertiadaptor.worlds import World, generate_world, import_world
from vertiadaptor.worlds.classes import CLASSES, FRICTION_RANGE, IS_DEFORMABLE, Hardness, sample_friction
from vertiadaptor.worlds.generate import world_classes
from vertiadaptor.worlds.synthetic import plane_world
from vertiadaptor.worlds.verti_bench import PACKAGED, find_worlds, read_label_map

SMALL = dict(size_m=24.0, patch_m=8.0)


@pytest.fixture(scope="module")
def small_worlds():
    return {lv: [generate_world(lv, "mixed", s, **SMALL) for s in range(3)] for lv in ("low", "medium", "high")}


def test_save_load_round_trip(tmp_path):
    w = generate_world("medium", "mixed", 7, **SMALL)
    path = w.save(tmp_path / "w")
    assert path.name.endswith(".world.npz")
    v = World.load(path)
    for a in ("heights", "patch_class", "patch_friction", "patch_hardness", "start_goal"):
        np.testing.assert_array_equal(getattr(v, a), getattr(w, a))
    assert (v.level, v.kind, v.seed, v.name, v.cell_m, v.patch_m) == (w.level, w.kind, w.seed, w.name, w.cell_m, w.patch_m)
    assert v.metadata == json.loads(json.dumps(w.metadata))
    assert v.content_hash() == w.content_hash()


def test_generator_deterministic_and_seed_sensitive():
    a, b = generate_world("high", "rigid", 3, **SMALL), generate_world("high", "rigid", 3, **SMALL)
    c = generate_world("high", "rigid", 4, **SMALL)
    assert a.content_hash() == b.content_hash()
    np.testing.assert_array_equal(a.heights, b.heights)
    assert a.content_hash() != c.content_hash()


def test_levels_have_ordered_slope_statistics(small_worlds):
    mean = {lv: np.mean([w.slope_stats()["slope_mean_deg"] for w in ws]) for lv, ws in small_worlds.items()}
    p95 = {lv: np.mean([w.slope_stats()["slope_p95_deg"] for w in ws]) for lv, ws in small_worlds.items()}
    assert mean["low"] < mean["medium"] < mean["high"]
    assert abs(mean["low"] - 3) < 0.5 and abs(mean["medium"] - 8) < 0.5 and abs(mean["high"] - 18) < 0.5
    assert p95["high"] > 30


def test_full_size_high_world_reaches_target_tail():
    w = generate_world("high", "rigid", 0)
    assert w.n == 1291 and w.size_m == pytest.approx(129.0)
    s = w.slope_stats()
    assert s["slope_mean_deg"] == pytest.approx(18.0, abs=0.2) and s["slope_p95_deg"] > 30


@pytest.mark.parametrize("kind,window", [("mixed", 3), ("rigid", 3), ("deformable", 2)])
def test_consecutive_worlds_cover_every_class_of_their_kind(kind, window):
    pool = {"mixed": set(range(len(CLASSES))), "rigid": set(np.flatnonzero(~IS_DEFORMABLE)),
            "deformable": set(np.flatnonzero(IS_DEFORMABLE))}[kind]
    for level in ("low", "medium", "high"):
        for first in range(12):
            covered = set().union(*(world_classes(kind, first + k, level) for k in range(window)))
            assert covered == pool, (level, first)
    for level, seed in itertools.product(("low", "medium", "high"), range(12)):
        chosen = world_classes(kind, seed, level)
        assert len(set(chosen)) == len(chosen)
        if kind == "mixed":
            assert IS_DEFORMABLE[chosen].any() and not IS_DEFORMABLE[chosen].all()


def test_a_world_holds_the_classes_it_was_given():
    w = generate_world("medium", "mixed", 5, size_m=64.0)
    assert set(np.unique(w.patch_class)) <= set(world_classes("mixed", 5, "medium"))


@pytest.mark.parametrize("kind", ["rigid", "deformable", "mixed"])
def test_surface_kinds_and_parameters(kind):
    w = generate_world("low", kind, 1, size_m=64.0)
    deform = IS_DEFORMABLE[w.patch_class]
    if kind == "rigid":
        assert not deform.any()
    elif kind == "deformable":
        assert deform.all()
    else:
        assert deform.any() and (~deform).any()
    assert (w.patch_hardness[~deform] == Hardness.RIGID).all()
    assert np.isin(w.patch_hardness[deform], [0, 1, 2]).all()
    assert ((w.patch_friction >= FRICTION_RANGE[0]) & (w.patch_friction <= FRICTION_RANGE[1])).all()


def test_friction_follows_class_distribution():
    ids = np.repeat(np.arange(10), 20000)
    f = sample_friction(ids, np.random.default_rng(0))
    for c in CLASSES:
        values = f[ids == c.id]
        assert values.mean() == pytest.approx(c.friction_mean, abs=0.005)
        assert values.std() == pytest.approx(c.friction_sd, abs=0.005)  # clipping is far in the tails
    assert f.min() >= FRICTION_RANGE[0] and f.max() <= FRICTION_RANGE[1]


def test_start_goal_pairs_opposite_on_terrain():
    w = generate_world("medium", "rigid", 2, **SMALL)
    sg = w.start_goal
    assert sg.shape == (10, 2, 3)
    np.testing.assert_allclose(sg[:, 0, :2], -sg[:, 1, :2], atol=1e-5)
    np.testing.assert_allclose(sg[..., 2], w.height_at(sg[..., :2]), atol=1e-5)
    assert (np.abs(sg[..., :2]) < w.half_m - 1).all()


def test_height_at_is_bilinear_on_plane():
    w = plane_world(size_m=10.0, slope_deg=20.0)
    xy = np.random.default_rng(0).uniform(-4.9, 4.9, (100, 2))
    np.testing.assert_allclose(w.height_at(xy), (xy[:, 0] + 5.0) * np.tan(np.radians(20)), atol=1e-4)


def test_verti_bench_import_matches_labels_and_friction(verti_bench_dir):
    w = import_world(verti_bench_dir, 10)
    cfg = yaml.safe_load((verti_bench_dir / "Configs/Final/config10_high.yaml").read_text())
    assert (w.level, w.kind, w.n, w.patch_m) == ("high", "rigid", 1291, 8.0)
    labels = read_label_map(verti_bench_dir, 10)
    m = labels.shape[0]
    xy = np.stack(np.meshgrid(np.arange(m) - 63.5, np.arange(m) - 64.5), -1)
    cls, fric, _ = w.surface_at(xy)
    np.testing.assert_array_equal(cls, labels)
    for t in cfg["textures"]:
        r, c = t["index"]
        assert w.patch_friction[15 - r, c] == pytest.approx(t["friction"], rel=1e-6)
    # start/goal pairs carried over, z on the terrain
    start = np.array([p["start"][:2] for p in cfg["positions"]])
    np.testing.assert_allclose(w.start_goal[:, 0, :2], start, atol=1e-4)
    # height range follows the YAML scaling (rocks add at most a few tenths of a metre)
    assert 0 <= w.heights.min() and w.heights.max() <= cfg["terrain"]["max_height"] + 0.5


def test_verti_bench_heights_follow_image(verti_bench_dir):
    from PIL import Image

    w = import_world(verti_bench_dir, 11, rock_scale=0.0)
    img = np.asarray(Image.open(verti_bench_dir / "Worlds/11.bmp").convert("L"), float)[::-1]
    expected = img / 255.0 * 4.8
    node = np.arange(129) * 129 / 128 - 64.5  # source pixels span the 129 m world
    xy = np.stack(np.meshgrid(node, node), -1)
    np.testing.assert_allclose(w.height_at(xy), expected, atol=0.02)


def test_verti_bench_deformable_world(verti_bench_dir):
    w = import_world(verti_bench_dir, 61)
    assert w.kind == "deformable" and IS_DEFORMABLE[w.patch_class].all()
    assert np.isin(w.patch_hardness, [0, 1, 2]).all()
    assert w.content_hash() == import_world(verti_bench_dir, 61).content_hash()


def test_an_imported_world_has_the_content_hash_it_has_once_saved_and_loaded(verti_bench_dir, tmp_path):
    w = import_world(verti_bench_dir, 11)
    assert w.start_goal.dtype == np.float32
    assert World.load(w.save(tmp_path / "w.world.npz")).content_hash() == w.content_hash()


def test_the_packaged_verti_bench_worlds_are_verti_bench_s_own(verti_bench_dir):
    """The packaged copy holds Verti-Bench's files unchanged, so an imported world is the same World."""
    if verti_bench_dir == PACKAGED:
        pytest.skip("no Verti-Bench folder beside this checkout to compare the packaged copy with")
    packaged, full = find_worlds(PACKAGED), find_worlds(verti_bench_dir)
    assert set(packaged) <= set(full) and (PACKAGED / "LICENSE").read_bytes() == (verti_bench_dir / "LICENSE").read_bytes()
    for world_id, files in packaged.items():
        for ours, theirs in zip(files, full[world_id]):
            assert ours.name == theirs.name and ours.read_bytes() == theirs.read_bytes(), ours
        np.testing.assert_array_equal(read_label_map(PACKAGED, world_id), read_label_map(verti_bench_dir, world_id))
    ours, theirs = import_world(PACKAGED, 92), import_world(verti_bench_dir, 92)
    assert ours.content_hash() == theirs.content_hash() and ours.summary() == theirs.summary()


def test_bad_inputs_name_file_and_problem(tmp_path, verti_bench_dir):
    with pytest.raises(InputError, match="square"):
        World(heights=np.zeros((4, 5)), patch_class=np.zeros((1, 1)), patch_friction=np.ones((1, 1)),
              patch_hardness=-np.ones((1, 1)), level="low", seed=0, name="x", kind="rigid")
    with pytest.raises(InputError, match="NaN"):
        World(heights=np.full((4, 4), np.nan), patch_class=np.zeros((1, 1)), patch_friction=np.ones((1, 1)),
              patch_hardness=-np.ones((1, 1)), level="low", seed=0, name="x", kind="rigid")
    with pytest.raises(InputError, match="unknown class id"):
        World(heights=np.zeros((4, 4)), patch_class=np.full((1, 1), 12), patch_friction=np.ones((1, 1)),
              patch_hardness=-np.ones((1, 1)), level="low", seed=0, name="x", kind="rigid")
    junk = tmp_path / "junk.world.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="junk.world.npz"):
        World.load(junk)
    with pytest.raises(InputError, match="no such world file"):
        World.load(tmp_path / "missing.world.npz")
    with pytest.raises(InputError, match="Worlds/ and Configs/Final/"):
        import_world(tmp_path, 1)
    with pytest.raises(InputError, match="available ids"):
        import_world(verti_bench_dir, 999)


def test_cli_generate_show_and_errors(tmp_path, capsys):
    assert main(["worlds", "generate", "--out", str(tmp_path), "--levels", "low", "--size-m", "16",
                 "--seed", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["count"] == 1 and out["worlds"][0]["level"] == "low"
    path = out["worlds"][0]["path"]
    assert main(["worlds", "show", path, "--out", str(tmp_path / "w.png")]) == 0
    assert (tmp_path / "w.png").stat().st_size > 10_000
    capsys.readouterr()
    assert main(["worlds", "generate", "--out", str(tmp_path), "--levels", "steep"]) == 2
    assert "--levels: unknown value 'steep'; choose from low, medium, high" in capsys.readouterr().err
    assert main(["worlds", "info", str(tmp_path / "nope.world.npz")]) == 2
    assert "no such world file" in capsys.readouterr().err
