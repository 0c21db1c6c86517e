"""Scene construction: hfield orientation, vehicle parameters, Ackermann split, surfaces."""

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from vertiadaptor.sim import SimConfig, Simulator
from vertiadaptor.sim.scene import build_model, build_spec
from vertiadaptor.sim.surfaces import SurfaceConfig, patch_surfaces
from vertiadaptor.sim.vehicle import VehicleConfig, ackermann
from vertiadaptor.worlds.classes import Hardness
from vertiadaptor.worlds.synthetic import plane_world


def asymmetric_world():
    """Heights that differ under any swap or flip of rows/columns."""
    base = plane_world(12.0, 0.1)
    n = base.n
    c = (np.arange(n) - (n - 1) / 2) * base.cell_m
    x, y = np.meshgrid(c, c)
    h = 0.03 * x + 0.07 * y + 0.2 * np.exp(-((x - 2.0) ** 2 + (y + 1.0) ** 2) / 2.0)
    return dataclasses.replace(base, heights=h.astype(np.float32), name="asym")


def ray_height(model, data, x, y):
    geomid = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(model, data, np.array([x, y, 50.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
    return 50.0 - dist


def test_hfield_matches_world_grid():
    w = asymmetric_world()
    model, idx = build_model(w, VehicleConfig(), {"timestep": 0.002, "iterations": 50, "ls_iterations": 20})
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(0)
    for _ in range(20):  # grid nodes: exact
        i, j = rng.integers(5, w.n - 5, size=2)
        x, y = -w.half_m + j * w.cell_m, -w.half_m + i * w.cell_m
        assert ray_height(model, data, x, y) == pytest.approx(float(w.heights[i, j]), abs=1e-4)
    for _ in range(20):  # inside cells: bilinear vs MuJoCo's triangles, close on a smooth world
        x, y = rng.uniform(-5, 5, size=2)
        assert ray_height(model, data, x, y) == pytest.approx(float(w.height_at(np.array([x, y]))), abs=2e-3)


@pytest.mark.parametrize("xy", [(3.0, -2.0), (-2.5, 3.5), (1.0, 1.0)])
def test_car_settles_on_world_height(xy):
    """The car rests at World.height_at(x, y) + ride height (along the normal) on a tilted plane."""
    w = plane_world(20.0, 0.1, slope_deg=8.0, slope_dir_rad=0.5)
    sim = Simulator(w)
    pose = sim.reset(*xy, yaw=0.3, settle_s=1.5)
    ground = float(w.height_at(np.array(pose[:2])))
    tilt = math.radians(8.0)
    # chassis centre sits ride_height along the normal above the ground point under it
    expect = ground + sim.vehicle.ride_height_m / math.cos(tilt)
    assert pose[2] == pytest.approx(expect, abs=0.01)
    # normal of the ramp expressed through roll/pitch at yaw 0.3: uphill direction 0.5 rad
    rel = 0.5 - pose[5]
    assert math.degrees(pose[4]) == pytest.approx(-math.degrees(math.atan(math.tan(tilt) * math.cos(rel))), abs=1.0)
    assert math.degrees(pose[3]) == pytest.approx(math.degrees(math.atan(math.tan(tilt) * math.sin(rel)
                                                                         * math.cos(-pose[4]))), abs=1.0)


def test_vehicle_parameters_in_model():
    w = plane_world(6.0, 0.1)
    v = VehicleConfig()
    spec, _ = build_spec(w, v, {"timestep": 0.002, "iterations": 50, "ls_iterations": 20})
    assert spec.compiler.degree is False or spec.compiler.degree == 0
    model, idx = build_model(w, v, {"timestep": 0.002, "iterations": 50, "ls_iterations": 20})
    assert mujoco.mj_getTotalmass(model) == pytest.approx(3.4, abs=1e-6)
    assert model.opt.timestep == 0.002 and model.opt.iterations == 50 and model.opt.ls_iterations == 20
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    assert (model.geom_priority[idx.wheel_geoms] > model.geom_priority[idx.terrain_geom]).all()
    np.testing.assert_allclose(model.geom_size[idx.wheel_geoms, :2], [[0.06, 0.0225]] * 4)
    np.testing.assert_allclose(model.actuator_forcerange[idx.wheel_actuators], [[-1.2, 1.2]] * 4)
    # springref = -static sag, so the suspension rests at 0
    susp = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"susp_{k}") for k in ("fl", "fr", "rl", "rr")]
    np.testing.assert_allclose(model.qpos_spring[model.jnt_qposadr[susp]], -v.static_sag_m)
    wheel_xy = model.body_pos[idx.wheel_bodies]  # wheel bodies sit at their corner's origin
    assert wheel_xy.shape == (4, 3)


def test_ackermann_split():
    left, right = ackermann(math.radians(30.0), 0.32, 0.25)
    assert left > math.radians(30.0) > right > 0  # left turn: the left wheel is inside
    assert 1 / math.tan(right) - 1 / math.tan(left) == pytest.approx(0.25 / 0.32)
    l2, r2 = ackermann(-math.radians(30.0), 0.32, 0.25)
    assert (l2, r2) == pytest.approx((-right, -left))
    assert ackermann(0.0, 0.32, 0.25) == (0.0, 0.0)


def test_surface_table():
    w = plane_world(10.0, 0.1, surface="sand", hardness=Hardness.SOFT)
    ps = patch_surfaces(w)
    cfg = SurfaceConfig()
    assert ps.condim[0, 0] == 6 and ps.sink_m[0, 0] == cfg.sink_m[2] and ps.drag_nspm[0, 0] == cfg.drag_nspm[2]
    assert ps.friction[0, 0, 0] == pytest.approx(0.55) and ps.friction[0, 0, 2] == cfg.rolling_m[2]
    r = patch_surfaces(plane_world(10.0, 0.1, friction=0.42))
    assert r.condim[0, 0] == 3 and r.sink_m[0, 0] == 0 and r.drag_nspm[0, 0] == 0
    assert r.friction[0, 0, 0] == pytest.approx(0.42)


def test_wheel_geoms_take_the_patch_under_them():
    """Two patch columns (concrete | soft mud): wheels on each side carry that patch's parameters."""
    base = plane_world(16.0, 0.1)
    w = dataclasses.replace(
        base, patch_class=np.array([[1, 7], [1, 7]], np.uint8),
        patch_friction=np.array([[0.9, 0.45], [0.9, 0.45]], np.float32),
        patch_hardness=np.array([[-1, 2], [-1, 2]], np.int8), patch_m=8.05, kind="mixed")
    sim = Simulator(w, SimConfig())
    sim.reset(-0.05, 3.0, 0.0)  # straddling x = 0.05: front wheels on mud, rear wheels on concrete
    g = sim.index.wheel_geoms  # order fl, fr, rl, rr
    np.testing.assert_allclose(sim.model.geom_friction[g, 0], [0.45, 0.45, 0.9, 0.9], rtol=1e-6)
    np.testing.assert_array_equal(sim.model.geom_condim[g], [6, 6, 3, 3])
    np.testing.assert_allclose(sim.model.geom_size[g, 0], [0.04, 0.04, 0.06, 0.06], atol=1e-9)
