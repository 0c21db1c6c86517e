"""Heading-aligned patches: geometry against analytic answers and symmetries."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter

from vertiadaptor.dataset import PatchConfig, PatchCutter, cut_patches, plot_patches, sample_points
from vertiadaptor.dataset.patches import HARDNESS_SHADE, class_textures, render_semantic_map
from vertiadaptor.errors import InputError
from vertiadaptor.worlds.classes import CLASS_NAMES, IS_DEFORMABLE, NUM_CLASSES, PALETTE, Hardness
from vertiadaptor.worlds.synthetic import plane_world
from vertiadaptor.worlds.world import World


def _random_world(n: int = 161, patch_m: float = 2.0, seed: int = 0, heights: np.ndarray | None = None) -> World:
    """Non-symmetric random world: smoothed noise plus a tilt, random classes."""
    rng = np.random.default_rng(seed)
    if heights is None:
        h = gaussian_filter(rng.standard_normal((n, n)), 4.0)
        h = h / h.std() + np.linspace(0, 1, n)[None, :] + np.linspace(0, 0.5, n)[:, None] ** 2
    else:
        h = heights
    p = int(round((n - 1) * 0.1 / patch_m))
    cls = rng.integers(0, NUM_CLASSES, (p, p))
    hard = np.where(IS_DEFORMABLE[cls], rng.integers(0, 3, (p, p)), int(Hardness.RIGID))
    return World(heights=h.astype(np.float32), patch_class=cls, patch_friction=np.full((p, p), 0.6),
                 patch_hardness=hard, level="low", seed=seed, name="rand", kind="mixed",
                 cell_m=0.1, patch_m=patch_m, source="synthetic")


@pytest.fixture(scope="module")
def world() -> World:
    return _random_world()


def _pose(x, y, z=0.0, yaw=0.0):
    return np.array([[x, y, z, 0.1, -0.2, yaw]])


@pytest.mark.parametrize("yaw", [0.3, 2.2, -1.9])
def test_tilted_plane_has_analytic_slopes(yaw):
    slope_deg, slope_dir = 12.0, 0.7
    w = plane_world(size_m=20.0, slope_deg=slope_deg, slope_dir_rad=slope_dir)
    cfg = PatchConfig(size=64, cell_m=0.1)
    elev = PatchCutter(w, cfg).elevation(_pose(0.4, -0.3, 0.5, yaw))[0].numpy().astype(np.float64)
    t = math.tan(math.radians(slope_deg))
    fwd = np.diff(elev, axis=-1) / cfg.cell_m  # last axis = forward
    left = np.diff(elev, axis=-2) / cfg.cell_m  # second-to-last axis = left
    np.testing.assert_allclose(fwd, t * math.cos(yaw - slope_dir), atol=2e-3)
    np.testing.assert_allclose(left, t * math.sin(slope_dir - yaw), atol=2e-3)


def test_centre_value_is_height_under_vehicle_minus_z(world):
    poses = np.array([[1.234, -2.71, 0.8, 0, 0, 0.77], [-3.3, 4.05, -0.2, 0, 0, -2.5]])
    # odd S: the centre is a sample
    elev = PatchCutter(world, PatchConfig(size=33, cell_m=0.07)).elevation(poses).numpy()
    np.testing.assert_allclose(elev[:, 16, 16], world.height_at(poses[:, :2]) - poses[:, 2], atol=1e-4)
    # even S on a plane: the centre is the mean of the four middle cells
    w = plane_world(size_m=20.0, slope_deg=15.0, slope_dir_rad=-0.4)
    e = PatchCutter(w, PatchConfig(size=32)).elevation(poses).numpy()
    np.testing.assert_allclose(e[:, 15:17, 15:17].mean((1, 2)), w.height_at(poses[:, :2]) - poses[:, 2], atol=1e-4)


def test_matches_reference_sample_points(world):
    """Every sample equals World.height_at at the documented sample point, also off the map."""
    cfg = PatchConfig(size=40, cell_m=0.13)
    poses = np.array([[2.0, 1.0, 0.3, 0, 0, 0.4], [7.5, -7.0, 0.0, 0, 0, 2.9]])  # second one straddles the edge
    elev = PatchCutter(world, cfg).elevation(poses).numpy()
    ref = world.height_at(sample_points(poses, cfg)) - poses[:, 2, None, None]
    np.testing.assert_allclose(elev, ref, atol=2e-4)
    cls = PatchCutter(world, cfg).classes(poses).numpy()
    ref_cls = world.surface_at(sample_points(poses, cfg))[0]
    assert (cls != ref_cls).mean() < 1e-3  # only float ties at patch borders may differ


def test_rotating_world_and_pose_together_leaves_patch_unchanged(world):
    rot = World(heights=np.rot90(world.heights), patch_class=np.rot90(world.patch_class),
                patch_friction=np.rot90(world.patch_friction), patch_hardness=np.rot90(world.patch_hardness),
                level="low", seed=0, name="rot", kind="mixed", cell_m=world.cell_m, patch_m=world.patch_m)
    # np.rot90 turns the map by -90 deg: the point (x, y) moves to (y, -x), yaw to yaw - pi/2
    x, y, yaw = 1.37, -0.62, 0.41
    cfg = PatchConfig(size=48, cell_m=0.1)
    a, b = PatchCutter(world, cfg), PatchCutter(rot, cfg)
    p, q = _pose(x, y, 0.2, yaw), _pose(y, -x, 0.2, yaw - math.pi / 2)
    np.testing.assert_allclose(a.elevation(p).numpy(), b.elevation(q).numpy(), atol=1e-4)
    assert (a.classes(p).numpy() != b.classes(q).numpy()).mean() < 1e-3
    # and the unrotated pose on the rotated world does see something else (the test can fail)
    assert np.abs(a.elevation(p).numpy() - b.elevation(p).numpy()).max() > 0.1


def test_whole_cell_shift_of_pose_equals_shifted_map():
    rng = np.random.default_rng(3)
    big = gaussian_filter(rng.standard_normal((200, 200)), 3.0) * 5
    di, dj = 7, 12  # rows (north), columns (east)
    w1 = _random_world(heights=big[:161, :161], seed=1)
    w2 = _random_world(heights=big[di:di + 161, dj:dj + 161], seed=1)
    cfg = PatchConfig(size=50, cell_m=0.1)
    pose = _pose(-0.83, 0.41, 0.0, 1.1)
    shifted = pose + np.array([[dj * 0.1, di * 0.1, 0, 0, 0, 0]])
    np.testing.assert_allclose(PatchCutter(w2, cfg).elevation(pose).numpy(),
                               PatchCutter(w1, cfg).elevation(shifted).numpy(), atol=1e-4)


@pytest.mark.parametrize("size,offset", [(31, 0.0), (32, 0.05)])
def test_yaw_90_rotates_patch_on_cell_centres(world, size, offset):
    """Poses on grid nodes (odd S) or half-cell offsets (even S) sample cells exactly."""
    cfg = PatchConfig(size=size, cell_m=0.1)
    cut = PatchCutter(world, cfg)
    x, y = 1.3 + offset, -0.7 + offset
    p0 = cut.elevation(_pose(x, y)).numpy()[0]
    # yaw 0: a plain window of the height map (columns east = forward, rows north = left)
    jc, ic = (x + world.half_m) / 0.1, (y + world.half_m) / 0.1
    j0, i0 = int(round(jc - (size - 1) / 2)), int(round(ic - (size - 1) / 2))
    np.testing.assert_allclose(p0, world.heights[i0:i0 + size, j0:j0 + size], atol=1e-4)
    p90 = cut.elevation(_pose(x, y, yaw=math.pi / 2)).numpy()[0]
    np.testing.assert_allclose(p90, np.rot90(p0), atol=1e-4)
    assert np.abs(p90 - p0).max() > 0.05


def test_semantic_centre_matches_class_under_vehicle(world):
    rng = np.random.default_rng(5)
    poses = np.zeros((20, 6))
    poses[:, :2] = rng.uniform(-7, 7, (20, 2))
    poses[:, 5] = rng.uniform(-3, 3, 20)
    cls_true, _, hard = world.surface_at(poses[:, :2])
    cfg = PatchConfig(size=33)
    flat = PatchCutter(world, PatchConfig(size=33, texture=False, hardness_shading=False))
    np.testing.assert_array_equal(flat.semantic(poses).numpy()[:, 16, 16], PALETTE[cls_true])
    cut = PatchCutter(world, cfg)
    np.testing.assert_array_equal(cut.classes(poses).numpy()[:, 16, 16], cls_true)
    rgb = cut.semantic(poses).numpy()[:, 16, 16].astype(float)
    shade = np.array([{-1: 1.0, 0: 1.0, 1: 0.9, 2: 0.8}[int(h)] for h in hard])
    expect = PALETTE[cls_true] * shade[:, None]
    tex_max = np.abs(class_textures()).max((1, 2))[cls_true]  # largest texture modulation per class
    assert (np.abs(rgb - expect) <= expect * tex_max[:, None] + 0.5).all()


def test_hardness_shading_never_brings_two_classes_nearer_than_the_palette_does():
    palette = PALETTE.astype(float)
    closest_pair = min(np.linalg.norm(palette[i] - palette[j]) for i, j in itertools.combinations(range(NUM_CLASSES), 2))
    colours = [(c, palette[c] * HARDNESS_SHADE[h]) for c in range(NUM_CLASSES)
               for h in ((Hardness.HARD, Hardness.MEDIUM, Hardness.SOFT) if IS_DEFORMABLE[c] else (Hardness.RIGID,))]
    for (a, rgb_a), (b, rgb_b) in itertools.combinations(colours, 2):
        if a != b:
            assert np.linalg.norm(rgb_a - rgb_b) >= closest_pair - 1e-9, (CLASS_NAMES[a], rgb_a, CLASS_NAMES[b], rgb_b)


def test_semantic_uniform_class_has_palette_mean_and_texture():
    """One class: the patch averages to the palette colour; the texture varies it."""
    for name in ("clay", "dirt", "wood", "gravel", "rock"):
        w = plane_world(size_m=20.0, surface=name)
        rgb = PatchCutter(w, PatchConfig(size=128)).semantic(_pose(0.3, 0.2, yaw=0.5)).numpy()[0]
        cid = int(w.patch_class[0, 0])
        np.testing.assert_allclose(rgb.reshape(-1, 3).mean(0), PALETTE[cid], atol=8)
        assert rgb.reshape(-1, 3).std(0).max() > 2.0


def test_textures_are_world_anchored_and_distinct(world):
    """Same world point -> same colour from two poses; textures differ by class."""
    cfg = PatchConfig(size=32)
    cut = PatchCutter(world, cfg)
    a = cut.semantic(_pose(0.05, 0.05)).numpy()[0]
    b = cut.semantic(_pose(0.05 + 0.5, 0.05 + 0.3, yaw=0.0)).numpy()[0]  # shift by (5, 3) cells
    np.testing.assert_array_equal(a[3:, 5:], b[:-3, :-5])
    tex = class_textures()
    assert np.allclose(tex.mean((1, 2)), 0, atol=1e-9)
    d = np.abs(tex[:, None] - tex[None, :]).mean((2, 3))
    assert (d + np.eye(NUM_CLASSES) > 1e-3).all()
    np.testing.assert_array_equal(render_semantic_map(world)[0], render_semantic_map(world)[0])


def test_soft_patches_are_darker():
    soft = PatchCutter(plane_world(surface="sand", hardness=Hardness.SOFT)).semantic(_pose(0, 0)).numpy()
    hard = PatchCutter(plane_world(surface="sand", hardness=Hardness.HARD)).semantic(_pose(0, 0)).numpy()
    np.testing.assert_allclose(soft.mean(), 0.8 * hard.mean(), rtol=0.02)


def test_batch_equals_per_pose_and_dtypes(world):
    rng = np.random.default_rng(9)
    poses = np.zeros((7, 6))
    poses[:, :3] = rng.uniform(-9, 9, (7, 3))  # some off the map
    poses[:, 5] = rng.uniform(-3.2, 3.2, 7)
    cut = PatchCutter(world, PatchConfig(size=24, cell_m=0.15), max_batch=3)  # chunked
    elev, rgb = cut.both(poses)
    assert elev.shape == (7, 24, 24) and elev.dtype == torch.float32
    assert rgb.shape == (7, 24, 24, 3) and rgb.dtype == torch.uint8
    for k in range(len(poses)):
        e1, r1 = cut.both(poses[k])  # (6,) accepted
        torch.testing.assert_close(elev[k:k + 1], e1, atol=1e-6, rtol=0)
        assert torch.equal(rgb[k:k + 1], r1)
    torch.testing.assert_close(cut.elevation(torch.from_numpy(poses)), elev)
    assert torch.equal(cut.semantic(poses), rgb)
    e_np, r_np = cut_patches(world, poses, PatchConfig(size=24, cell_m=0.15))
    np.testing.assert_allclose(e_np, elev.numpy(), atol=1e-6)
    e0, r0 = cut.both(np.zeros((0, 6)))
    assert e0.shape == (0, 24, 24) and r0.shape == (0, 24, 24, 3)


def test_bad_inputs(world):
    with pytest.raises(InputError):
        PatchConfig(size=0)
    with pytest.raises(InputError):
        PatchConfig(cell_m=-0.1)
    with pytest.raises(ValueError, match=r"\(B, 6\)"):
        PatchCutter(world).elevation(np.zeros((3, 5)))


def test_plot_patches_writes_png(world, tmp_path):
    t = np.linspace(0, 1, 30)
    poses = np.zeros((30, 6))
    poses[:, 0], poses[:, 1] = -5 + 10 * t, 3 * np.sin(3 * t)
    poses[:, 5] = np.arctan2(np.gradient(poses[:, 1]), np.gradient(poses[:, 0]))
    out = plot_patches(world, poses, tmp_path / "fig" / "patches.png", PatchConfig(size=48), num_show=3)
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_semantic_classes_agree_with_the_physics_when_patches_overhang_the_map():
    """A 20 m world with 8 m patches: the centred patch grid (24 m) overhangs the map, as on the 129 m
    worlds (16 x 8 m). The class under every sample must be the simulator's (World.surface_at)."""
    world = _random_world(n=201, patch_m=8.0, seed=3)
    assert world.num_patches * world.patch_m != world.size_m
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.uniform(-9, 9, (20, 2)), np.zeros(20), np.zeros((20, 2)), rng.uniform(-3, 3, 20)])
    cfg = PatchConfig(size=32, cell_m=0.1)
    cls = PatchCutter(world, cfg).classes(poses).numpy()
    ref = world.surface_at(sample_points(poses, cfg))[0]
    assert (cls != ref).mean() < 1e-3
