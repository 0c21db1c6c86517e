"""Certified routes: replays arrive (re-driven by ``sim.drive``), failing drives are never certified, grades against
closed forms, thresholds from the calibration worlds only, the route-set file, and the benchmark driving it."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from vertiadaptor import cli, navigate
from vertiadaptor.errors import ConfigError, InputError
from vertiadaptor.files import write_json
from vertiadaptor.navigate.benchmark import BenchmarkConfig, run_benchmark
from vertiadaptor.navigate.certify import (CertifyConfig, candidate, certify_candidate, certify_world,
                                           exploration_policy, replay)
from vertiadaptor.navigate.methods import bicycle_method
from vertiadaptor.navigate.route_set import (GradeConfig, TerrainMaps, build_route_set, content_hash, level_of,
                                             load_route_set, read_route_set)
from vertiadaptor.navigate.routes import Route
from vertiadaptor.navigate.terrain import FieldSettings, RouteTerrain
from vertiadaptor.navigate.trial import TrialConfig
from vertiadaptor.sim.robots import NOMINAL, named_robots, parse_robot
from vertiadaptor.sim.simulator import SimConfig, Simulator, drive
from vertiadaptor.worlds.classes import Hardness
from vertiadaptor.worlds.hidden import DEFAULT_HIDDEN
from vertiadaptor.worlds.world import World

SHIPPED = Path(navigate.__file__).with_name("route_sets")
SMALL = CertifyConfig(length_m=4.0, goal_radius_m=1.0, margin_m=2.5, candidates=3, drive_s=10.0, path_stride=3)
"""routes of 4 m on 16 m worlds: a candidate is ~30 control steps"""


def _hilly(name: str, amplitude_m: float, soft_patch: bool = False, seed: int = 1) -> World:
    """A 16 m world of gentle hills (``amplitude_m``), rigid, or with its south-west patch soft sand."""
    n = 161
    c = (np.arange(n) * 0.1 - 8.0)
    xx, yy = np.meshgrid(c, c)
    heights = (amplitude_m * np.sin(xx / 1.3) * np.cos(yy / 1.7)).astype(np.float32)
    cls = np.ones((2, 2), np.uint8)
    hardness = np.full((2, 2), -1, np.int8)
    if soft_patch:
        cls[0, 0], hardness[0, 0] = 8, Hardness.SOFT
    return World(heights=heights, patch_class=cls, patch_friction=np.full((2, 2), 0.85, np.float32),
                 patch_hardness=hardness, level="medium", seed=seed, name=name, kind="mixed")


@pytest.fixture(scope="module")
def calibration_worlds():
    return [_hilly("cal-a", 0.05, seed=1), _hilly("cal-b", 0.15, soft_patch=True, seed=2)]


@pytest.fixture(scope="module")
def test_world():
    return _hilly("test-a", 0.1, soft_patch=True, seed=5)


@pytest.fixture(scope="module")
def calibrated(calibration_worlds):
    """The calibration worlds' own route set (graded with their terciles)."""
    return build_route_set(calibration_worlds, NOMINAL, 2, SMALL, GradeConfig(), calibrate_on=calibration_worlds)


def test_a_certified_route_replays_to_its_goal(flat_world):
    world = flat_world(16.0)
    robot = named_robots()["nominal"]
    entry = certify_world(world, robot, SMALL, 2)
    assert entry["certified"] == 2 and entry["candidates"] >= 2
    for cert in entry["certificates"]:
        x, y, yaw = cert["start"]
        assert math.hypot(cert["goal"][0] - x, cert["goal"][1] - y) >= SMALL.length_m  # the cut
        policy = exploration_policy(cert["policy"]["seed"], cert["policy"]["steer_amplitude"])
        assert policy.to_dict() == cert["policy"]["parameters"]
        # the oracle: sim.drive on a fresh simulator, from rest at the start and start yaw, for the steps to arrival
        traj = drive(world, policy, cert["steps_to_arrival"] * 0.1, start=(x, y, yaw),
                     config=SimConfig(vehicle=robot), noise_seed=cert["noise_seed"])
        assert traj.outcome == "ok" and len(traj.control) == cert["steps_to_arrival"]
        assert math.hypot(*(traj.pose[-1, :2] - np.array(cert["goal"]))) <= SMALL.goal_radius_m
        assert math.isclose(traj.pose[0, 5], yaw, abs_tol=0.02)  # it started facing the certificate's yaw
        np.testing.assert_allclose(np.array(cert["path"]), traj.pose[cert["path_steps"]], atol=1e-4)
        assert replay(world, cert).pose.tolist() == traj.pose.tolist()


def test_pose_noise_is_seeded_by_the_certificate(flat_world):
    world = flat_world(16.0)
    noisy = dataclasses.replace(named_robots()["nominal"], pose_noise_m=0.01, attitude_noise_rad=0.005)
    cert = certify_world(world, noisy, SMALL, 1)["certificates"][0]
    again, other = replay(world, cert), replay(world, {**cert, "noise_seed": cert["noise_seed"] + 1})
    assert np.array_equal(again.pose, replay(world, cert).pose)
    np.testing.assert_allclose(again.pose[cert["path_steps"]], np.array(cert["path"]), atol=1e-4)
    assert np.abs(other.pose - again.pose).max() > 1e-3  # the seed is what reproduces the noise


def test_a_drive_into_a_wall_is_never_certified(flat_world):
    world = flat_world(16.0)
    c = np.arange(world.n) * world.cell_m - world.half_m
    xx, yy = np.meshgrid(c, c)
    world.heights[np.maximum(np.abs(xx), np.abs(yy)) > 3.0] = 1.0  # a 1 m cliff 3 m around the centre
    config = dataclasses.replace(SMALL, margin_m=1.0, length_m=6.0, drive_s=8.0)
    # starts within 1 m of the centre: no point inside the cliff is 6 m from one (at most 4 sqrt(2) = 5.7 m)
    entry = certify_world(world, named_robots()["nominal"], config, 3)
    assert entry["certified"] == 0 and entry["candidates"] == 3
    assert set(entry["rejected"]) <= {"stuck", "flipped"} and sum(entry["rejected"].values()) == 3


def test_a_failure_outcome_before_the_goal_rejects(flat_world, monkeypatch):
    world = flat_world(16.0)
    sim = Simulator(world, SimConfig())
    step = sim.step

    def flips_at_step_5(u):
        info = step(u)
        if sim.time_s > 0.45 and sim.outcome is None:
            sim.outcome, sim.detail = "flipped", "monkeypatched"
            info = dataclasses.replace(info, outcome="flipped", detail="monkeypatched")
        return info

    monkeypatch.setattr(sim, "step", flips_at_step_5)
    outcome = certify_candidate(sim, candidate(world, 0, SMALL), SMALL)
    assert outcome.certificate is None and outcome.rejected == "flipped"


def test_grade_features_match_closed_forms(flat_world):
    world = flat_world(24.0)
    c = np.arange(world.n) * world.cell_m - world.half_m
    world.heights[:] = np.tan(np.radians(10.0)) * c[None, :]  # a 10 degree plane rising east
    world.patch_class[:, :1], world.patch_hardness[:, :1] = 8, Hardness.MEDIUM  # x < -4 m: medium sand
    maps = TerrainMaps(world, GradeConfig())
    grade = maps.grade(np.array([[-8.0, 0.0], [0.0, 0.0]]))  # half on sand, half on concrete
    assert math.isclose(grade["slope_mean_deg"], 10.0, abs_tol=1e-4)  # float32 heights
    assert math.isclose(grade["slope_max_deg"], 10.0, abs_tol=1e-4)
    assert grade["roughness_cm"] < 1e-3  # a plane has no residual from its box mean
    n_soft = np.sum(np.arange(0, 8.0 + 1e-9, 0.25) - 8.0 < -4.0)  # points every 0.25 m, x < -4 on sand
    assert math.isclose(grade["deformable_share"], n_soft / 33)
    assert math.isclose(grade["softness"], 2 * n_soft / 33)  # medium = softness step 2
    assert math.isclose(grade["score"], 10.0 + 5.0 * 2 * n_soft / 33, abs_tol=1e-3)
    assert [level_of(s, [1.0, 2.0]) for s in (0.5, 1.0, 1.5, 2.0, 3.0)] == ["low", "medium", "medium", "high", "high"]


def test_thresholds_are_the_calibration_terciles_and_test_worlds_never_move_them(calibrated, calibration_worlds,
                                                                                  test_world, tmp_path):
    scores = [r["grade"]["score"] for w in calibrated["worlds"] for r in w["routes"]]
    assert len(scores) == calibrated["grading"]["calibration"]["routes"] == 4
    assert calibrated["grading"]["thresholds"] == list(np.quantile(scores, [1 / 3, 2 / 3]))
    assert [r["grade"]["level"] for w in calibrated["worlds"] for r in w["routes"]] == \
        ["low" if s < q[0] else "medium" if s < q[1] else "high" for s in scores
         for q in [calibrated["grading"]["thresholds"]]]
    graded = build_route_set([test_world], NOMINAL, 2, SMALL, GradeConfig(), calibrate_on=calibration_worlds)
    assert graded["grading"] == calibrated["grading"]  # the same thresholds, whatever the test world's scores
    write_json(tmp_path / "cal.json", calibrated)
    reused = build_route_set([test_world], NOMINAL, 1, SMALL, GradeConfig(), thresholds_from=tmp_path / "cal.json")
    assert reused["grading"]["thresholds"] == calibrated["grading"]["thresholds"]
    assert reused["grading"]["calibration"]["route_set"] == calibrated["hash"]
    assert reused["worlds"][0]["routes"][0] == graded["worlds"][0]["routes"][0]
    with pytest.raises(InputError, match="grading.config"):
        build_route_set([test_world], NOMINAL, 3, SMALL, GradeConfig(softness_deg=1.0),
                        thresholds_from=tmp_path / "cal.json")
    with pytest.raises(ConfigError, match=r"calibrate_on \(training worlds\) or thresholds \(a route-set file\)"):
        build_route_set([test_world], NOMINAL, 3, SMALL, GradeConfig())


def test_the_route_set_file_round_trips_and_a_damaged_one_names_its_field(calibrated, calibration_worlds, tmp_path):
    path = tmp_path / "routes.json"
    write_json(path, calibrated)
    data, loaded = read_route_set(path)
    assert data == calibrated and loaded.hash == calibrated["hash"] == content_hash(calibrated)
    world = calibration_worlds[1]
    routes = loaded.routes_for(world, 3)
    first = calibrated["worlds"][1]["routes"]
    assert [r.index for r in routes] == [0, 1, 0]  # repeated in order past its own count
    way = tuple(tuple(p[:2]) for p in first[0]["certificate"]["path"]) + (tuple(first[0]["goal"]),)
    assert routes[0] == Route(world.name, 0, tuple(first[0]["start"]), tuple(first[0]["goal"]), "certified",
                              start_yaw=first[0]["start_yaw"], level=first[0]["grade"]["level"], certified_path=way)
    other = _hilly(world.name, 0.2, seed=9)
    with pytest.raises(InputError, match="content hash"):
        loaded.routes_for(other, 1)
    broken = json.loads(json.dumps(calibrated))
    broken["worlds"][0]["routes"][1]["goal"] = [1.0]
    write_json(path, broken)
    with pytest.raises(InputError) as e:
        load_route_set(path)
    assert str(e.value) == f"{path}: worlds[0].routes[1].goal must have 2 entries, got 1"
    broken = json.loads(json.dumps(calibrated))
    broken["worlds"][0]["routes"][0]["certificate"]["path"][2] = [0.0, 1.0]
    write_json(path, broken)
    with pytest.raises(InputError) as e:
        load_route_set(path)
    assert str(e.value) == f"{path}: worlds[0].routes[0].certificate.path[2] must have 6 entries, got 2"
    edited = json.loads(json.dumps(calibrated))
    edited["worlds"][0]["routes"][0]["grade"]["level"] = "high" if \
        edited["worlds"][0]["routes"][0]["grade"]["level"] != "high" else "low"
    write_json(path, edited)
    with pytest.raises(InputError, match=r"hash: .* does not match the file's content"):
        load_route_set(path)
    path.write_text(json.dumps({**calibrated, "schema": "vertiadaptor.routes/0"}))
    with pytest.raises(InputError, match="schema must be 'vertiadaptor.routes/1'"):
        load_route_set(path)


def test_the_command_writes_the_same_file_for_the_same_inputs(calibration_worlds, test_world, tmp_path, capsys):
    (tmp_path / "cal").mkdir()
    (tmp_path / "test").mkdir()
    calibration_worlds[1].save(tmp_path / "cal" / calibration_worlds[1].name)
    test_world.save(tmp_path / "test" / test_world.name)
    args = ["routes", "certify", "--worlds", str(tmp_path / "test"), "--calibrate-on", str(tmp_path / "cal"),
            "--routes-per-world", "1", "--length-m", "4", "--goal-radius-m", "1", "--margin-m", "2.5",
            "--candidates", "3", "--drive-s", "10", "--path-stride", "3", "--no-progress", "--json"]
    assert cli.main([*args, "--out", str(tmp_path / "a.json")]) == 0
    summary = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert cli.main([*args, "--out", str(tmp_path / "b.json")]) == 0
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    data = json.loads((tmp_path / "a.json").read_text())
    world = summary["worlds"][test_world.name]
    assert world["certified"] == len(data["worlds"][0]["routes"]) == 1
    assert world["certified_share"] == 1 / world["candidates"] and summary["hash"] == data["hash"]
    assert cli.main(["routes", "certify", "--worlds", str(tmp_path / "test"), "--out", str(tmp_path / "c.json")]) == 2
    assert "--calibrate-on" in capsys.readouterr().err
    drive = ["navigate", "--worlds", str(tmp_path / "test"), "--out", str(tmp_path / "nav"), "--route-set",
             str(tmp_path / "a.json"), "--levels", "medium", "--trials", "1", "--explore-s", "1", "--timeout-s", "5",
             "--goal-radius-m", "1", "--mppi.samples", "8", "--mppi.horizon", "4", "--no-figures", "--no-progress",
             "--json"]
    assert cli.main(drive) == 0
    trial = json.loads((tmp_path / "nav" / "trials" / test_world.name / "bicycle" / "trial-00.json").read_text())
    route = data["worlds"][0]["routes"][0]
    assert (trial["route"]["start"], trial["route"]["goal"]) == (route["start"], route["goal"])
    assert trial["level"] == route["grade"]["level"] and trial["settings"]["route_set"] == data["hash"]
    capsys.readouterr()
    assert cli.main([*drive, "--robot", "target"]) == 2
    assert capsys.readouterr().err == f"error: {tmp_path / 'a.json'}: --robot target drives target, and the route " \
                                      "set was certified for robot nominal\n"


def test_the_benchmark_drives_exactly_the_route_sets_routes(calibrated, calibration_worlds, stand_in, tmp_path):
    path = tmp_path / "routes.json"
    write_json(path, calibrated)
    route_set = load_route_set(path)
    config = BenchmarkConfig(levels=("medium",), trials=2, trial=TrialConfig(timeout_s=15.0, explore_s=1.0,
                                                                             goal_radius_m=SMALL.goal_radius_m),
                             route_set=route_set)
    result = run_benchmark(calibration_worlds, [bicycle_method()], lambda p, t, b: stand_in(1.5),
                           RouteTerrain(None, FieldSettings()), tmp_path / "out", config, {"case": 1})
    expected = {(w["name"], k): r for w in calibrated["worlds"] for k, r in enumerate(w["routes"][:2])}
    assert len(result["trials"]) == len(expected) == 4
    for t in result["trials"]:
        r = expected[(t["world"], t["trial"])]
        assert (list(t["route"]["start"]), list(t["route"]["goal"]), t["route"]["start_yaw"]) == \
            (r["start"], r["goal"], r["start_yaw"])
        assert t["level"] == r["grade"]["level"] and t["world_level"] == "medium"
        record = json.loads((tmp_path / "out" / t["file"]).read_text())
        assert record["settings"]["route_set"] == calibrated["hash"]
        assert math.isclose(record["path"][0][5], r["start_yaw"], abs_tol=0.02)
    assert set(result["table"]) == {r["grade"]["level"] for r in expected.values()}
    other = dataclasses.replace(route_set, hash="0" * 16)
    with pytest.raises(InputError, match="route_set"):  # resume refuses the trials of another route set
        run_benchmark(calibration_worlds, [bicycle_method()], lambda p, t, b: stand_in(1.5),
                      RouteTerrain(None, FieldSettings()), tmp_path / "out",
                      dataclasses.replace(config, route_set=other), {"case": 1})
    with pytest.raises(InputError, match="robot target drives target, and the route set was certified for robot "
                                         "nominal"):
        BenchmarkConfig(robot=parse_robot("target"), route_set=route_set)
    assert parse_robot("nominal").describe()["robot"]["name"] == "nominal"


@pytest.mark.parametrize("robot", ["nominal", "target"])
def test_the_shipped_route_sets_are_of_the_packaged_unseen_verti_bench_worlds(robot):
    shipped = SHIPPED / f"verti-bench-test-{robot}.json"
    data, route_set = read_route_set(shipped)
    calibration, _ = read_route_set(SHIPPED / f"verti-bench-train-{robot}.json")
    assert data["grading"]["thresholds"] == calibration["grading"]["thresholds"]
    assert data["grading"]["calibration"]["route_set"] == calibration["hash"]
    assert {w["name"] for w in calibration["worlds"]}.isdisjoint(route_set.worlds)
    BenchmarkConfig(robot=parse_robot(robot), route_set=route_set)  # certified for this robot


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["nominal", "target"])
def test_the_shipped_route_sets_match_the_imported_worlds_and_replay(robot, tmp_path):
    from vertiadaptor.worlds.verti_bench import PACKAGED, import_world
    data, route_set = read_route_set(SHIPPED / f"verti-bench-test-{robot}.json")
    for world_id in (11, 62, 92):  # the navigation preset's unseen worlds, imported as it imports them
        # through a file, as navigate reads it (a freshly imported world holds float64 start/goal pairs)
        world = World.load(import_world(PACKAGED, world_id, hidden=DEFAULT_HIDDEN).save(tmp_path / "w"))
        if route_set.worlds[world.name][1]:
            assert route_set.routes_for(world, 1)[0].source == "certified"
            if world_id == 11:  # one certificate replayed: it still arrives
                cert = next(w for w in data["worlds"] if w["name"] == world.name)["routes"][0]["certificate"]
                traj = replay(world, cert)
                assert traj.outcome == "ok" and math.hypot(*(traj.pose[-1, :2] - cert["goal"])) <= 1.5
        else:
            with pytest.raises(InputError, match="no certified route"):
                route_set.routes_for(world, 1)


def test_a_world_the_set_certified_no_route_on_is_left_out_and_listed(calibrated, calibration_worlds, stand_in,
                                                                      tmp_path):
    """A world the route set holds with no certified route (none was drivable) is not driven, the others are, and
    navigation.json names it; a world the set lacks is still refused."""
    emptied = copy.deepcopy(calibrated)
    emptied["worlds"][1]["routes"], emptied["worlds"][1]["certified"] = [], 0
    emptied["hash"] = content_hash(emptied)
    write_json(tmp_path / "routes.json", emptied)
    route_set = load_route_set(tmp_path / "routes.json")
    config = BenchmarkConfig(levels=("medium",), trials=1, trial=TrialConfig(timeout_s=15.0, explore_s=1.0,
                                                                             goal_radius_m=SMALL.goal_radius_m),
                             route_set=route_set)
    result = run_benchmark(calibration_worlds, [bicycle_method()], lambda p, t, b: stand_in(1.5),
                           RouteTerrain(None, FieldSettings()), tmp_path / "out", config, {"case": 1})
    assert result["uncertified_worlds"] == [calibration_worlds[1].name]
    assert {t["world"] for t in result["trials"]} == {calibration_worlds[0].name}
    with pytest.raises(InputError, match="no world of levels medium with a route"):
        run_benchmark(calibration_worlds[1:], [bicycle_method()], lambda p, t, b: stand_in(1.5),
                      RouteTerrain(None, FieldSettings()), tmp_path / "out2", config, {"case": 1})
    with pytest.raises(InputError, match="has no routes for world"):
        route_set.routes_for(_hilly("elsewhere", 0.1, seed=9), 1)
