"""A world's hidden terrain multipliers in the simulator's surfaces: hand-computed values and one drive."""

import dataclasses

import numpy as np
import pytest

from vertiadaptor.sim import SimConfig, Simulator, drive
from vertiadaptor.sim.surfaces import SurfaceConfig, patch_surfaces
from vertiadaptor.worlds import World
from vertiadaptor.worlds.classes import class_id
from vertiadaptor.worlds.hidden import HiddenTerrain
from vertiadaptor.worlds.synthetic import plane_world

CFG = SurfaceConfig(sink_m=(0.004, 0.01, 0.02), rolling_m=(0.002, 0.005, 0.01), drag_nspm=(0.4, 1.0, 3.0))


def _two_by_two(hidden: HiddenTerrain) -> World:
    """Patches (row, col): (0, 0) concrete 0.8, (0, 1) gravel 0.5, (1, 0) sand soft 0.6, (1, 1) mud hard 0.4."""
    cls = np.array([[class_id("concrete"), class_id("gravel")], [class_id("sand"), class_id("mud")]], np.uint8)
    return World(heights=np.zeros((81, 81), np.float32), patch_class=cls,
                 patch_friction=np.array([[0.8, 0.5], [0.6, 0.4]], np.float32),
                 patch_hardness=np.array([[-1, -1], [2, 0]], np.int8), level="low", seed=0, name="grid",
                 kind="mixed", patch_m=4.0, hidden=hidden)


def test_multipliers_scale_the_surface_parameters_by_hand():
    hidden = HiddenTerrain(friction=1.25, sinkage=1.5, drag=0.5, rolling=2.0)
    ps = patch_surfaces(_two_by_two(hidden), CFG)
    np.testing.assert_allclose(ps.friction[..., 0], [[1.0, 0.625], [0.75, 0.5]], rtol=1e-6)  # f32 patch values
    np.testing.assert_allclose(ps.sink_m, [[0.0, 0.0], [0.03, 0.006]])
    np.testing.assert_allclose(ps.drag_nspm, [[0.0, 0.0], [1.5, 0.2]])
    np.testing.assert_allclose(ps.friction[..., 2], [[0.0, 0.0], [0.02, 0.004]])
    plain = patch_surfaces(_two_by_two(HiddenTerrain()), CFG)
    np.testing.assert_array_equal(ps.friction[..., 1], plain.friction[..., 1])  # torsional: not a hidden knob
    for name in ("solref", "solimp", "condim", "class_id", "hardness"):
        np.testing.assert_array_equal(getattr(ps, name), getattr(plain, name))
    np.testing.assert_allclose(plain.friction[..., 0], [[0.8, 0.5], [0.6, 0.4]], rtol=1e-6)
    np.testing.assert_allclose(plain.sink_m, [[0.0, 0.0], [0.02, 0.004]])


def _yaw_after_hard_turn(world: World) -> float:
    """Yaw (rad) gained in 2 s of full left steer at a 2 m/s command."""
    traj = drive(world, lambda t: np.array([1.0, 2.0]), 2.0, start=(0.0, -3.0, 0.0), sim=Simulator(world, SimConfig()))
    assert traj.outcome == "ok"
    return float(np.unwrap(traj.pose[:, 5])[-1] - traj.pose[0, 5])


def test_hidden_friction_changes_how_hard_the_car_turns():
    """On flat concrete of friction 0.5 a full-lock turn at 2 m/s slides (lateral demand ~7 m/s^2 against
    mu g ~3-7 m/s^2): more grip turns the car further in the same 2 s."""
    base = plane_world(12.0, 0.1, friction=0.5)
    yaw = {f: _yaw_after_hard_turn(dataclasses.replace(base, hidden=HiddenTerrain(friction=f))) for f in (0.6, 1.4)}
    assert yaw[1.4] - yaw[0.6] > 0.5, yaw
    assert _yaw_after_hard_turn(base) == pytest.approx(_yaw_after_hard_turn(
        dataclasses.replace(base, hidden=HiddenTerrain())), abs=1e-9)
