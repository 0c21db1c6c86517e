"""Robots: the named ones, robot files, the randomised family, and what each robot field does to the motion."""

import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest

from vertiadaptor.errors import InputError
from vertiadaptor.sim import SimConfig, Simulator, SinusoidExploration, drive
from vertiadaptor.ranges import format_ranges
from vertiadaptor.sim.robots import NOMINAL as NOMINAL_CHOICE
from vertiadaptor.sim.robots import (FAMILY_RANGES, draw_robot, load_robot_file, named_robots, parse_robot,
                                     robot_from_mapping, robot_record)
from vertiadaptor.sim.vehicle import VehicleConfig, ackermann
from vertiadaptor.worlds import generate_world
from vertiadaptor.worlds.synthetic import plane_world

NOMINAL = VehicleConfig()
PLANE = plane_world(20.0, 0.1)


def const(steer, speed):
    return lambda t: np.array([steer, speed])


def steady_speed(traj):
    return traj.speed_mps[-10:].mean()


def yaw_rate(traj, last=20):
    """Mean yaw rate (rad/s) over the last ``last`` control steps."""
    return np.diff(np.unwrap(traj.pose[:, 5]))[-last:].mean() / 0.1


def family_values(robot: VehicleConfig) -> dict:
    """The family's parameters (FAMILY_RANGES' names and units) read back from a robot's fields."""
    return {"mass": robot.total_mass_kg, "com_height": robot.com_offset_z_m, "friction": robot.tyre_friction_scale,
            "torque": robot.wheel_torque_limit_nm, "free_speed": robot.motor_free_speed_radps,
            "radius": robot.wheel_radius_m / NOMINAL.wheel_radius_m, "steering": math.degrees(robot.max_steer_rad),
            "offset": math.degrees(robot.steer_offset_rad), "lag": robot.steer_lag_s, "latency": robot.latency_steps,
            "pose_noise": robot.pose_noise_m, "attitude_noise": math.degrees(robot.attitude_noise_rad)}


def to_toml(record: dict) -> str:
    """A flat TOML table of a robot record; null (an infinite free speed) is left out, as TOML has no null."""
    def value(x):
        if isinstance(x, (list, tuple)):
            return "[" + ", ".join(map(value, x)) + "]"
        return json.dumps(x) if isinstance(x, str) else repr(x)
    return "".join(f"{k} = {value(x)}\n" for k, x in record.items() if x is not None)


@pytest.fixture(scope="module")
def flat():
    return plane_world(20.0, 0.1)


# ---- named robots ----------------------------------------------------------

def test_nominal_is_the_default_config():
    assert named_robots()["nominal"] == NOMINAL
    assert parse_robot("nominal").fixed == NOMINAL
    assert NOMINAL.total_mass_kg == pytest.approx(3.4)


def test_target_has_its_documented_values():
    target = named_robots()["target"]
    assert target.total_mass_kg == pytest.approx(5.0)
    assert target.name == "target"
    documented = dict(chassis_mass_kg=4.2, com_offset_z_m=0.06, tyre_friction_scale=0.55,
                      wheel_torque_limit_nm=0.35, wheel_radius_m=0.072, max_steer_rad=math.radians(22.0),
                      steer_offset_rad=math.radians(2.0), latency_steps=1)
    for name, x in documented.items():
        assert getattr(target, name) == pytest.approx(x, rel=1e-12), name
    assert target.command_radius_m == NOMINAL.wheel_radius_m  # commands still converted at 0.06 m
    others = dataclasses.replace(target, name=NOMINAL.name, **{k: getattr(NOMINAL, k) for k in documented})
    assert others == NOMINAL  # nothing else differs


def test_target_lies_outside_the_family_and_nominal_inside():
    values = family_values(named_robots()["target"])
    for name in ("friction", "torque", "radius"):
        lo, hi = FAMILY_RANGES[name]
        assert not lo <= values[name] <= hi, name
    nominal = family_values(NOMINAL)
    assert [k for k, (lo, hi) in FAMILY_RANGES.items() if not lo <= nominal[k] <= hi] == ["free_speed"]


# ---- robot files -----------------------------------------------------------

@pytest.mark.parametrize("suffix", [".json", ".toml"])
@pytest.mark.parametrize("spec", ["nominal", "target", "random"])
def test_robot_file_round_trip(tmp_path, suffix, spec):
    robot = parse_robot(spec).for_world(PLANE, 0)  # the draw has a finite free speed, the named robots none
    record = robot_record(robot)
    path = tmp_path / f"robot{suffix}"
    path.write_text(json.dumps(record) if suffix == ".json" else to_toml(record))
    assert load_robot_file(path) == robot
    assert parse_robot(str(path)).fixed == robot
    if spec != "random":
        assert record["motor_free_speed_radps"] is None
        assert suffix == ".toml" or '"motor_free_speed_radps": null' in path.read_text()


def test_an_infinite_free_speed_in_toml(tmp_path):
    path = tmp_path / "flat-torque.toml"
    path.write_text("motor_free_speed_radps = inf\nwheel_torque_limit_nm = 0.8\n")
    assert load_robot_file(path) == VehicleConfig(name="flat-torque", wheel_torque_limit_nm=0.8)


def test_unknown_field_is_refused_naming_file_and_field(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"wheel_size_m": 0.07}))
    with pytest.raises(InputError, match="wheel_size_m") as e:
        load_robot_file(path)
    assert str(e.value).startswith(str(path))


@pytest.mark.parametrize("suffix, field, text", [
    (".json", "chassis_mass_kg", '{"chassis_mass_kg": -1.0}'),
    (".json", "latency_steps", '{"latency_steps": 1.5}'),
    (".json", "wheel_radius_m", '{"wheel_radius_m": "big"}'),
    (".json", "chassis_size_m", '{"chassis_size_m": [0.4, 0.2]}'),
    (".toml", "latency_steps", "latency_steps = 11\n"),
    (".toml", "steer_offset_rad", "steer_offset_rad = 0.5\n"),
])
def test_bad_value_is_refused_naming_file_and_field(tmp_path, suffix, field, text):
    path = tmp_path / f"bad{suffix}"
    path.write_text(text)
    with pytest.raises(InputError, match=field) as e:
        load_robot_file(path)
    assert str(e.value).startswith(str(path))


def test_unknown_robot_name_is_one_line_listing_the_named_robots():
    with pytest.raises(InputError) as e:
        parse_robot("nimble")
    message = str(e.value)
    assert "\n" not in message and "'nimble'" in message
    assert "nominal, target" in message and "random[:RANGES]" in message


def test_robot_from_mapping_refuses_a_non_table():
    with pytest.raises(InputError, match="table"):
        robot_from_mapping([1, 2])


# ---- the family ------------------------------------------------------------

def test_family_draw_is_deterministic_per_seed_and_inside_its_ranges():
    assert set(family_values(NOMINAL)) == set(FAMILY_RANGES)
    family = parse_robot("random")
    robots = [family.for_world(PLANE, k) for k in range(60)]
    assert [family.for_world(PLANE, k) for k in range(60)] == robots
    assert parse_robot("random").for_world(PLANE, 0) == robots[0]
    assert len({dataclasses.replace(r, name="") for r in robots}) == len(robots)
    assert len({r.name for r in robots}) == len(robots)
    for robot in robots:
        for name, x in family_values(robot).items():
            lo, hi = FAMILY_RANGES[name]
            assert lo - 1e-9 <= x <= hi + 1e-9, (name, x)
        assert robot.command_radius_m == NOMINAL.wheel_radius_m and robot.wheelbase_m == NOMINAL.wheelbase_m
    assert {r.latency_steps for r in robots} == {0, 1}  # the draw is rounded to whole steps
    spread = {k: np.ptp([family_values(r)[k] for r in robots]) for k in FAMILY_RANGES}
    assert all(spread[k] > 0.5 * (hi - lo) for k, (lo, hi) in FAMILY_RANGES.items()), spread


def _todays_draw(choice, key: str) -> VehicleConfig:
    """The family's robot of a world key as drawn before ``RobotChoice.for_world`` took a world and a seed."""
    digest = hashlib.sha256(f"robot/{format_ranges(choice.ranges)}/{key}".encode()).digest()
    return draw_robot(choice.ranges, int.from_bytes(digest[:8], "little") >> 1)


@pytest.mark.parametrize("spec", ["random", "random:latency=1,mass=3-4"])
def test_the_robot_of_a_world_is_the_draw_of_the_seed_and_the_worlds_content_hash(spec):
    world = generate_world("low", "rigid", 5, size_m=20.0)
    choice = parse_robot(spec)
    for seed in (0, 3, world.seed):  # sim drive and collect give their config's seed, navigate the world's
        assert choice.for_world(world, seed) == _todays_draw(choice, f"{seed}/{world.content_hash()}")
    assert choice.for_world(world, 0) != choice.for_world(world, 3)
    assert parse_robot("target").for_world(world, 3) == named_robots()["target"]


def test_the_nominal_default_is_the_named_nominal_robot():
    assert NOMINAL_CHOICE == parse_robot("nominal") and NOMINAL_CHOICE.fixed == NOMINAL


def test_family_ranges_fix_parameters():
    family = parse_robot("random:latency=1,friction=0.8")
    robots = [family.for_world(PLANE, k) for k in range(20)]
    assert {r.latency_steps for r in robots} == {1}
    assert {r.tyre_friction_scale for r in robots} == {0.8}
    assert len({r.chassis_mass_kg for r in robots}) == 20  # the rest still drawn
    assert family.describe() == {"family": "attitude_noise=0-0.3,com_height=0-0.06,free_speed=60-200,friction=0.8,"
                                           "lag=0-0.15,latency=1,mass=2.7-5.1,offset=-2-2,pose_noise=0-0.01,"
                                           "radius=0.85-1.15,steering=20-35,torque=0.4-1.2"}


# ---- physics: each field against a closed form or a second computation ----

@pytest.mark.parametrize("latency", [1, 2])
def test_latency_is_the_command_late_by_whole_steps(flat, latency):
    """Bit for bit: the robot with latency driven by u(k) is the latency-free robot driven by u(k - latency)
    with zero commands before."""
    u = np.array([[math.sin(1.3 * k / 10), 1.5 + math.sin(3.1 * k / 10)] for k in range(41)])
    step = lambda t: int(round(t / 0.1))  # noqa: E731
    late = drive(flat, lambda t: u[step(t)], 4.0, start=(0.0, 1.0, 0.3),
                 config=SimConfig(vehicle=VehicleConfig(latency_steps=latency)))
    shifted = drive(flat, lambda t: u[step(t) - latency] if step(t) >= latency else np.zeros(2), 4.0,
                    start=(0.0, 1.0, 0.3))
    np.testing.assert_array_equal(late.pose, shifted.pose)
    np.testing.assert_array_equal(late.speed_mps, shifted.speed_mps)
    np.testing.assert_array_equal(late.control, u[:40])  # the log keeps the command as given


def test_speed_gain_error_of_a_larger_wheel(flat):
    """A 0.072 m wheel commanded as 0.06 m runs 1.2x the command (times the nominal robot's own tracking ratio)."""
    nominal = steady_speed(drive(flat, const(0.0, 1.5), 5.0, start=(-7.0, 0.0, 0.0))) / 1.5
    big = drive(flat, const(0.0, 1.5), 5.0, start=(-7.0, 0.0, 0.0),
                config=SimConfig(vehicle=VehicleConfig(wheel_radius_m=0.072)))
    assert big.outcome == "ok"
    tolerance = abs(1.0 - nominal) * 1.2 + 0.01
    assert steady_speed(big) / 1.5 == pytest.approx(1.2, abs=tolerance)
    assert steady_speed(big) / 1.5 == pytest.approx(1.2 * nominal, rel=0.005)


def test_tyre_friction_scale_is_world_friction():
    """Tyre friction x0.5 on friction 1.0 is, bit for bit, the nominal robot on friction 0.5."""
    pol = lambda t: np.array([math.sin(1.3 * t), 1.5 + math.sin(3.1 * t)])  # noqa: E731
    scaled = Simulator(plane_world(20.0, 0.1, friction=1.0),
                       SimConfig(vehicle=VehicleConfig(tyre_friction_scale=0.5)))
    slippery = Simulator(plane_world(20.0, 0.1, friction=0.5))
    a = drive(scaled.world, pol, 4.0, start=(0.0, 1.0, 0.3), sim=scaled)
    b = drive(slippery.world, pol, 4.0, start=(0.0, 1.0, 0.3), sim=slippery)
    g = scaled.index.wheel_geoms
    np.testing.assert_array_equal(scaled.model.geom_friction[g], slippery.model.geom_friction[g])
    np.testing.assert_array_equal(a.pose, b.pose)
    grippy = drive(scaled.world, pol, 4.0, start=(0.0, 1.0, 0.3))
    assert np.abs(grippy.pose - a.pose).max() > 0.1  # and the scale does matter


@pytest.mark.parametrize("offset", [0.1, -0.05])
def test_steering_offset_turns_a_straight_command(flat, offset):
    """A straight command turns at the kinematic bicycle's yaw rate v tan(offset) / L, less the locked 4WD's
    understeer (measured 0.80 of it at full lock, 0.83-0.87 at these angles: within 0.75-1.0), and as the
    trim-free robot commanded to the same centre angle (within 2 %: the trim is also held while settling)."""
    robot = VehicleConfig(steer_offset_rad=offset)
    traj = drive(flat, const(0.0, 1.0), 4.0, start=(0.0, 0.0, 0.0), config=SimConfig(vehicle=robot))
    kinematic = steady_speed(traj) * math.tan(offset) / robot.wheelbase_m
    assert 0.75 < yaw_rate(traj) / kinematic < 1.0
    commanded = drive(flat, const(offset / NOMINAL.max_steer_rad, 1.0), 4.0, start=(0.0, 0.0, 0.0))
    assert yaw_rate(traj) == pytest.approx(yaw_rate(commanded), rel=0.02)


def test_max_steer_scales_the_full_lock_radius(flat):
    """Full-lock radius (speed / yaw rate) ~ L / tan(max_steer): the ratio of two robots' radii within 3 %
    (the understeer factor is common to both)."""
    radius = {}
    for deg in (20.0, 30.0):
        traj = drive(flat, const(1.0, 1.0), 4.0, start=(0.0, 0.0, 0.0),
                     config=SimConfig(vehicle=VehicleConfig(max_steer_rad=math.radians(deg))))
        radius[deg] = steady_speed(traj) / yaw_rate(traj)
    expected = math.tan(math.radians(30.0)) / math.tan(math.radians(20.0))
    assert radius[20.0] / radius[30.0] == pytest.approx(expected, rel=0.03)
    assert radius[30.0] > NOMINAL.wheelbase_m / math.tan(math.radians(30.0))  # understeer, never oversteer


def test_steering_lag_is_a_first_order_filter(flat):
    """The steering servo set point after each control step is the exact first-order response to the
    piecewise-constant centre angle (whatever the chunking inside the step), Ackermann split."""
    robot = VehicleConfig(steer_lag_s=0.12, steer_offset_rad=0.02)
    sim = Simulator(flat, SimConfig(vehicle=robot))
    sim.reset(0.0, 0.0, 0.0)
    cfg = sim.config
    chunk_s = cfg.timestep_s * cfg.steps_per_control / cfg.drag_updates
    decay = math.exp(-cfg.drag_updates * chunk_s / robot.steer_lag_s)
    centre = robot.steer_offset_rad
    for steer in (0.7, 0.7, -0.4, 1.0):
        sim.step(np.array([steer, 1.0]))
        target = steer * robot.max_steer_rad + robot.steer_offset_rad
        centre = target + (centre - target) * decay
        split = ackermann(centre, robot.wheelbase_m, robot.track_m)
        np.testing.assert_allclose(sim.data.ctrl[sim.index.steer_actuators], split, rtol=1e-12, atol=1e-15)
    first = 0.7 * robot.max_steer_rad * (1 - math.exp(-cfg.control_dt_s / robot.steer_lag_s))
    assert first == pytest.approx(0.7 * robot.max_steer_rad * (1 - decay))
    nominal = Simulator(flat)
    nominal.reset(0.0, 0.0, 0.0)
    nominal.step(np.array([0.7, 1.0]))
    np.testing.assert_allclose(nominal.data.ctrl[nominal.index.steer_actuators],
                               ackermann(0.7 * NOMINAL.max_steer_rad, NOMINAL.wheelbase_m, NOMINAL.track_m))


def test_motor_curve_caps_the_top_speed(flat):
    """Free speed 30 rad/s: a 3 m/s command tops out just under 30 x 0.06 = 1.8 m/s."""
    traj = drive(flat, const(0.0, 3.0), 5.0, start=(-7.0, 0.0, 0.0),
                 config=SimConfig(vehicle=VehicleConfig(motor_free_speed_radps=30.0)))
    free = 30.0 * NOMINAL.wheel_radius_m
    assert traj.outcome == "ok"
    assert traj.speed_mps.max() <= free
    assert steady_speed(traj) == pytest.approx(free, rel=0.04)


def test_pose_noise_is_white_with_its_deviation_and_leaves_the_physics(flat):
    """Logged minus true pose: per-axis standard deviation pose_noise_m / attitude_noise_rad within five
    standard errors (sigma / sqrt(2 n)), zero mean within five (sigma / sqrt(n)); physics and outcome as without."""
    sigma = np.repeat([0.01, math.radians(0.3)], 3)
    noisy_robot = VehicleConfig(pose_noise_m=0.01, attitude_noise_rad=math.radians(0.3))
    pol = const(0.5, 1.0)
    noisy = drive(flat, pol, 30.0, start=(0.0, 0.0, 0.0), config=SimConfig(vehicle=noisy_robot),
                  record_state=True, noise_seed=3)
    clean = drive(flat, pol, 30.0, start=(0.0, 0.0, 0.0), record_state=True, noise_seed=3)
    np.testing.assert_array_equal(noisy.qpos, clean.qpos)
    np.testing.assert_array_equal(noisy.speed_mps, clean.speed_mps)
    assert noisy.outcome == clean.outcome == "ok"
    err = noisy.pose - clean.pose
    n = len(err)
    assert n == 301
    np.testing.assert_array_less(np.abs(err.std(0) / sigma - 1.0), 5 / math.sqrt(2 * n))
    np.testing.assert_array_less(np.abs(err.mean(0) / sigma), 5 / math.sqrt(n))
    again = drive(flat, pol, 3.0, start=(0.0, 0.0, 0.0), config=SimConfig(vehicle=noisy_robot), noise_seed=3)
    np.testing.assert_array_equal(again.pose, noisy.pose[:31])
    other = drive(flat, pol, 3.0, start=(0.0, 0.0, 0.0), config=SimConfig(vehicle=noisy_robot), noise_seed=4)
    assert not np.array_equal(other.pose, again.pose)


# ---- the target robot against the nominal one ------------------------------

def tracking(traj, speed_freq_hz):
    """(speed lag s: the cross-correlation peak of measured vs commanded speed within half a speed period,
    mean |lateral velocity| m/s, mean |measured - commanded speed| m/s)."""
    cmd, v = traj.speed_cmd_mps, traj.speed_mps[1:]
    a, b = cmd - cmd.mean(), v - v.mean()
    lags = range(max(1, min(10, int(0.5 / speed_freq_hz / 0.1))) + 1)
    lag = 0.1 * int(np.argmax([a[:len(a) - k] @ b[k:] / (len(a) - k) for k in lags]))
    vel = np.diff(traj.pose[:, :2], axis=0) / 0.1
    yaw = traj.pose[:-1, 5] + 0.5 * np.angle(np.exp(1j * np.diff(traj.pose[:, 5])))
    lateral = -np.sin(yaw) * vel[:, 0] + np.cos(yaw) * vel[:, 1]
    return lag, np.abs(lateral).mean(), np.abs(v - cmd).mean()


@pytest.mark.parametrize("slope_deg", [0.0, 15.0])
def test_target_tracks_speed_later_and_worse_than_nominal(slope_deg):
    """Same world, start and sinusoidal commands: the target's speed lags by at least one more step and misses
    the command by over 1.5x as much (measured 1.9x at least over 12 policies on either world); on the slope it
    slips sideways over 1.5x as much (2-5x on 11 of 12 policies, so the three are pooled)."""
    world = plane_world(40.0, 0.1, slope_deg=slope_deg)
    lateral = {"nominal": 0.0, "target": 0.0}
    for seed in range(3):
        pol = SinusoidExploration.sample(np.random.default_rng(seed))
        res = {}
        for name, robot in named_robots().items():
            traj = drive(world, pol, 10.0, start=(0.0, 0.0, 0.0), config=SimConfig(vehicle=robot))
            assert traj.outcome == "ok"
            res[name] = tracking(traj, pol.speed_freq_hz)
            lateral[name] += res[name][1]
        assert res["target"][0] >= res["nominal"][0] + 0.1 - 1e-9
        assert res["target"][2] > 1.5 * res["nominal"][2]
    if slope_deg > 0:
        assert lateral["target"] > 1.5 * lateral["nominal"]


def test_soil_forces_act_only_on_wheels_over_deformable_patches():
    """Sand (x < 0) next to concrete: while the car crosses, a wheel already on concrete (its radius still
    recovering) feels no soil force, whatever the other wheels are on."""
    base = plane_world(40.0, 0.1)
    n = 2  # two columns of patches: sand west, concrete east
    world = dataclasses.replace(
        base, patch_class=np.tile(np.array([[8, 1]], np.uint8), (n, 1)),
        patch_friction=np.tile(np.array([[0.55, 0.85]], np.float32), (n, 1)),
        patch_hardness=np.tile(np.array([[2, -1]], np.int8), (n, 1)), patch_m=40.1 / n, kind="mixed")
    sim = Simulator(world, SimConfig())
    seen = []
    real = sim._soil_forces

    def recording():
        forces = real()
        seen.append((forces.copy(), sim._sink[sim._patch].copy()))
        return forces
    sim._soil_forces = recording
    drive(world, lambda t: np.array([0.0, 1.5]), 6.0, start=(-3.0, 0.0, 0.0), sim=sim)
    mixed = [(f, sink) for f, sink in seen if (sink > 0).any() and (sink == 0).any()]
    assert mixed, "the car never straddled the border"
    for forces, sink in mixed:
        assert np.all(forces[sink == 0] == 0.0) and np.abs(forces[sink > 0]).sum() > 0
