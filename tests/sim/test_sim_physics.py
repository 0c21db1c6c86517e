"""Physics behaviour of the simulated four-wheeler on analytic worlds."""

import dataclasses
import math

import numpy as np
import pytest

from vertiadaptor.sim import OUTCOMES, SimConfig, Simulator, drive
from vertiadaptor.sim.surfaces import SurfaceConfig
from vertiadaptor.worlds.classes import Hardness
from vertiadaptor.worlds.synthetic import plane_world


def const(steer, speed):
    return lambda t: np.array([steer, speed])


@pytest.fixture(scope="module")
def flat():
    return plane_world(20.0, 0.1)


@pytest.fixture(scope="module")
def flat_sim(flat):
    return Simulator(flat, SimConfig())


def test_rests_level_at_ride_height(flat_sim):
    v = flat_sim.vehicle
    pose = flat_sim.reset(1.0, -2.0, 0.7)
    assert pose.shape == (6,)
    np.testing.assert_allclose(pose[:2], [1.0, -2.0], atol=5e-3)
    assert abs(pose[5] - 0.7) < 1e-3
    assert abs(pose[3]) < 1e-3 and abs(pose[4]) < 2e-3
    # suspension springs are pre-loaded for the static sag: rests at the design ride height
    assert abs(pose[2] - v.ride_height_m) < 3e-3
    assert abs(v.total_mass_kg - 3.4) < 1e-9


@pytest.mark.parametrize("speed", [0.5, 1.5, 2.5])
def test_steady_speed_tracks_command_on_concrete(flat_sim, speed):
    traj = drive(flat_sim.world, const(0.0, speed), 5.0, start=(-7.0, 0.0, 0.0), sim=flat_sim)
    assert traj.outcome == "ok"
    measured = traj.speed_mps[-10:].mean()
    assert abs(measured - speed) < 0.05 * speed, measured
    # straight line: no drift sideways, heading kept
    assert abs(traj.pose[-1, 1]) < 0.15 and abs(traj.pose[-1, 5]) < 0.05


def test_positive_steer_turns_left(flat_sim):
    traj = drive(flat_sim.world, const(1.0, 1.0), 1.5, start=(0.0, 0.0, 0.0), sim=flat_sim)
    assert traj.pose[-1, 5] > 0.5  # yaw grew: counter-clockwise
    assert traj.pose[-1, 1] > 0.2
    # turning radius close to the kinematic one (wheelbase / tan 30 deg = 0.55 m), locked 4WD understeers
    right = drive(flat_sim.world, const(-1.0, 1.0), 1.5, start=(0.0, 0.0, 0.0), sim=flat_sim)
    np.testing.assert_allclose(right.pose[-1, [0, 1, 5]], traj.pose[-1, [0, 1, 5]] * [1, -1, -1], atol=0.02)


def test_trajectory_shapes_and_summary(flat_sim):
    traj = drive(flat_sim.world, const(0.2, 1.0), 2.0, start=(0.0, 0.0, 0.0), sim=flat_sim)
    assert traj.time_s.shape == (21,) and traj.pose.shape == (21, 6)
    assert traj.control.shape == (20, 2) and traj.speed_cmd_mps.shape == (20,) and traj.speed_mps.shape == (21,)
    np.testing.assert_allclose(traj.time_s[-1], 2.0)
    s = traj.summary()
    assert set(s) == {"outcome", "distance_m", "mean_speed_mps", "max_abs_roll_deg", "max_abs_pitch_deg",
                      "rtf", "sim_seconds"}
    assert s["outcome"] in OUTCOMES and s["sim_seconds"] == pytest.approx(2.0)
    assert 1.2 < s["distance_m"] < 2.1 and s["rtf"] > 1.0


def test_commands_are_clipped(flat_sim):
    traj = drive(flat_sim.world, const(5.0, 10.0), 0.5, start=(0.0, 0.0, 0.0), sim=flat_sim)
    np.testing.assert_allclose(traj.control, np.tile([1.0, 3.0], (5, 1)))


def test_deterministic(flat):
    pol = lambda t: np.array([math.sin(1.3 * t), 1.5 + math.sin(3.1 * t)])  # noqa: E731
    a = drive(flat, pol, 4.0, start=(0.0, 1.0, 0.3))
    sim = Simulator(flat)
    b = drive(flat, pol, 4.0, start=(0.0, 1.0, 0.3), sim=sim)
    drive(flat, const(1.0, 3.0), 2.0, start=(3.0, 3.0, 2.0), sim=sim)  # another episode in between
    c = drive(flat, pol, 4.0, start=(0.0, 1.0, 0.3), sim=sim)
    np.testing.assert_array_equal(a.pose, b.pose)
    np.testing.assert_array_equal(a.pose, c.pose)
    np.testing.assert_array_equal(a.speed_mps, c.speed_mps)


def ramp_progress(deg, friction, surface="concrete", hardness=None, seconds=8.0, start_x=-3.0):
    """Largest distance (m, along the slope) the car gets up a ramp starting at x = -2."""
    w = plane_world(20.0, 0.1, slope_deg=deg, surface=surface, friction=friction, hardness=hardness,
                    flat_margin_m=8.0)
    traj = drive(w, const(0.0, 1.5), seconds, start=(start_x, 0.0, 0.0))
    return (traj.pose[:, 0].max() + 2.0) / math.cos(math.radians(deg)), traj


def test_climbs_20deg_ramp_at_mu_1():
    up, traj = ramp_progress(20.0, 1.0)
    assert traj.outcome == "ok"
    assert up > 4.0
    assert traj.pose[-1, 0] == pytest.approx(traj.pose[:, 0].max())  # still climbing at the end
    assert math.degrees(traj.pose[-1, 4]) == pytest.approx(-20.0, abs=2.0)  # nose up = negative pitch (ZYX)


def test_cannot_climb_35deg_ramp_at_mu_0_6():
    up, traj = ramp_progress(35.0, 0.6)
    assert up < 1.5  # momentum only: tan 35 deg = 0.70 > 0.6
    assert traj.pose[-1, 0] < traj.pose[:, 0].max() - 0.3  # slides back down


def test_soft_snow_stalls_on_20deg_ramp():
    up, traj = ramp_progress(20.0, None, surface="snow", hardness=Hardness.SOFT, seconds=12.0)
    assert up < 1.0
    assert traj.outcome == "stuck"


def test_flips_across_50deg_side_slope():
    w = plane_world(20.0, 0.1, slope_deg=50.0, slope_dir_rad=math.pi / 2, friction=1.0, flat_margin_m=6.0)
    traj = drive(w, const(0.0, 1.5), 8.0, start=(-6.0, 2.0, 0.0))
    assert traj.outcome == "flipped"
    assert traj.summary()["max_abs_roll_deg"] > 70.0
    assert traj.sim_seconds < 8.0  # the episode stopped early


def test_tilted_past_the_limit_when_time_runs_out_is_flipped():
    """Stopped 0.3 s after the tilt first exceeds 70 deg (before the 1 s flip timer): flipped, at the end."""
    w = plane_world(20.0, 0.1, slope_deg=50.0, slope_dir_rad=math.pi / 2, friction=1.0, flat_margin_m=6.0)
    full = drive(w, const(0.0, 1.5), 8.0, start=(-6.0, 2.0, 0.0))
    tilt = np.degrees(np.arccos(np.cos(full.pose[:, 3]) * np.cos(full.pose[:, 4])))  # ZYX: body z . world z
    first = int(np.argmax(tilt > 70.0))
    assert first > 0 and full.outcome == "flipped"
    seconds = (first + 2) * 0.1  # the poses first .. first + 2 are tilted: 0.3 s
    traj = drive(w, const(0.0, 1.5), seconds, start=(-6.0, 2.0, 0.0))
    assert traj.sim_seconds == pytest.approx(seconds)
    assert traj.outcome == "flipped" and "ended" in traj.detail and "0.3 s" in traj.detail
    sim = Simulator(w)  # the per-step checks alone would call it ok
    sim.reset(-6.0, 2.0, 0.0)
    assert all(sim.step(np.array([0.0, 1.5])).outcome is None for _ in range(first + 2))
    assert sim.finish() == ("flipped", traj.detail)


def test_holds_45deg_side_slope_at_mu_1():
    w = plane_world(20.0, 0.1, slope_deg=45.0, slope_dir_rad=math.pi / 2, friction=1.0, flat_margin_m=6.0)
    traj = drive(w, const(0.0, 1.5), 4.0, start=(-6.0, 2.0, 0.0))
    assert traj.outcome == "ok"
    assert traj.summary()["max_abs_roll_deg"] < 55.0


def test_soft_sand_slows_and_sinks():
    res = {}
    for surf, hard in (("concrete", None), ("sand", Hardness.SOFT), ("sand", Hardness.HARD)):
        w = plane_world(20.0, 0.1, surface=surf, hardness=hard)
        traj = drive(w, const(0.0, 1.5), 5.0, start=(-6.0, 0.0, 0.0))
        assert traj.outcome == "ok"
        res[hard] = (traj.speed_mps[-10:].mean(), traj.pose[-10:, 2].mean())  # flat world: z = height above terrain
    v_c, z_c = res[None]
    v_s, z_s = res[Hardness.SOFT]
    v_h, z_h = res[Hardness.HARD]
    assert 0.6 < v_s < 0.9 < 1.4 < v_c  # prototype: 1.5 m/s command -> 0.75 m/s in soft sand
    assert v_s < v_h < v_c
    assert z_c - z_s == pytest.approx(0.020, abs=0.004)  # 20 mm sinkage (radius reduction)
    assert z_c - z_h == pytest.approx(0.005, abs=0.003)


def sand_speed(command, hardness=Hardness.SOFT, surfaces=SurfaceConfig()):
    w = plane_world(20.0, 0.1, surface="sand", hardness=hardness)
    traj = drive(w, const(0.0, command), 5.0, start=(-6.0, 0.0, 0.0), config=SimConfig(surfaces=surfaces))
    assert traj.outcome == "ok"
    return traj.speed_mps[-10:].mean()


def test_soil_resistance_slows_sand():
    """The compaction resistance is what brings sand to its calibrated speeds (docs/simulator.md); slip-sinkage
    adds to it."""
    assert sand_speed(1.5) == pytest.approx(0.74, abs=0.02)
    assert sand_speed(3.0) == pytest.approx(1.27, abs=0.03)
    assert sand_speed(1.5, Hardness.MEDIUM) == pytest.approx(1.11, abs=0.03)
    assert sand_speed(1.5, Hardness.HARD) == pytest.approx(1.35, abs=0.03)
    without = SurfaceConfig(soil_resistance=0.0)
    assert sand_speed(1.5, surfaces=without) > sand_speed(1.5) + 0.08
    assert sand_speed(3.0, surfaces=without) > sand_speed(3.0) + 0.15
    no_slip_sinkage = sand_speed(3.0, surfaces=SurfaceConfig(slip_sinkage=0.0))
    assert sand_speed(3.0) + 0.05 < no_slip_sinkage < sand_speed(3.0, surfaces=without) - 0.05


def test_sinkage_is_rate_limited_at_a_class_border():
    """Concrete (x < 0) next to soft sand (x >= 0): crossing the border causes no vertical spike."""
    base = plane_world(20.0, 0.1)
    n = 3  # patches of 20.1 / 3 m; the middle column is sand
    w = dataclasses.replace(
        base, patch_class=np.tile(np.array([[1, 8, 1]], np.uint8), (n, 1)),
        patch_friction=np.tile(np.array([[0.85, 0.55, 0.85]], np.float32), (n, 1)),
        patch_hardness=np.tile(np.array([[-1, 2, -1]], np.int8), (n, 1)),
        patch_m=20.1 / n, kind="mixed")
    traj = drive(w, const(0.0, 2.0), 9.0, start=(-6.0, 0.0, 0.0))
    assert traj.outcome == "ok" and traj.pose[-1, 0] > 3.4  # drove through sand back onto concrete
    dz = np.diff(traj.pose[:, 2])
    assert np.abs(dz).max() < 0.01
    z = traj.pose[:, 2]
    in_sand = (traj.pose[:, 0] > -3.0) & (traj.pose[:, 0] < 3.0)
    assert z[in_sand].min() < z[0] - 0.015


def test_out_of_bounds(flat_sim):
    traj = drive(flat_sim.world, const(0.0, 3.0), 10.0, start=(5.0, 0.0, 0.0), sim=flat_sim)
    assert traj.outcome == "out_of_bounds"
    assert 9.0 - 0.35 < traj.pose[-1, 0] < 9.35  # stopped right after crossing half size - 1 m
    assert traj.sim_seconds < 3.0


def test_stepping_after_end_does_not_advance(flat_sim):
    drive(flat_sim.world, const(0.0, 3.0), 10.0, start=(5.0, 0.0, 0.0), sim=flat_sim)
    before = flat_sim.data.qpos.copy()
    info = flat_sim.step(np.array([0.0, 3.0]))
    assert info.outcome == "out_of_bounds"
    np.testing.assert_array_equal(before, flat_sim.data.qpos)


def test_stuck_needs_a_nonzero_command(flat_sim):
    traj = drive(flat_sim.world, const(0.0, 0.0), 6.0, start=(0.0, 0.0, 0.0), sim=flat_sim)
    assert traj.outcome == "ok"  # told to stand still: not stuck
    cfg = SimConfig(stuck_min_cmd_mps=0.0)
    traj = drive(flat_sim.world, const(0.0, 0.0), 6.0, start=(0.0, 0.0, 0.0), config=cfg)
    assert traj.outcome == "stuck" and traj.sim_seconds == pytest.approx(5.0)


def test_nan_state_is_diverged_not_raised(flat_sim):
    flat_sim.reset(0.0, 0.0, 0.0)
    flat_sim.data.qvel[:] = np.nan
    info = flat_sim.step(np.array([0.0, 1.0]))
    assert info.outcome == "diverged"
    assert np.isfinite(info.pose).all()
    flat_sim.reset(0.0, 0.0, 0.0)  # reusable afterwards
    assert flat_sim.step(np.array([0.0, 1.0])).outcome is None


def test_nan_command_is_diverged(flat_sim):
    traj = drive(flat_sim.world, lambda t: np.array([0.0, np.nan if t > 0.45 else 1.0]), 2.0,
                 start=(0.0, 0.0, 0.0), sim=flat_sim)
    assert traj.outcome == "diverged"
    assert traj.control.shape == (5, 2) and traj.pose.shape == (6, 6)


def test_huge_velocity_diverges_or_recovers_without_raising(flat_sim):
    flat_sim.reset(0.0, 0.0, 0.0)
    flat_sim.data.qvel[2] = 1e12
    info = flat_sim.step(np.array([0.0, 1.0]))
    assert info.outcome in ("diverged", "out_of_bounds")


def test_diverged_step_is_not_logged(flat_sim):
    class Blowup:
        """Drives normally, then corrupts the state before the 4th command."""

        def __call__(self, t):
            if t > 0.25:
                flat_sim.data.qvel[:] = np.nan
            return np.array([0.0, 1.0])

    traj = drive(flat_sim.world, Blowup(), 2.0, start=(0.0, 0.0, 0.0), sim=flat_sim)
    assert traj.outcome == "diverged"
    assert traj.control.shape == (3, 2) and traj.pose.shape == (4, 6)
    assert np.abs(np.diff(traj.pose[:, 0])).max() < 0.2  # no jump to a made-up pose
