"""The privileged method: the bicycle steering along the certified route's path, only with a route set."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vertiadaptor import cli
from vertiadaptor.errors import ConfigError
from vertiadaptor.files import write_json
from vertiadaptor.navigate.benchmark import BenchmarkConfig, run_benchmark
from vertiadaptor.navigate.certify import CertifyConfig
from vertiadaptor.navigate.methods import bicycle_method, privileged_method
from vertiadaptor.navigate.route_set import GradeConfig, build_route_set, load_route_set
from vertiadaptor.navigate.terrain import FieldSettings, RouteTerrain
from vertiadaptor.navigate.trial import TrialConfig
from vertiadaptor.sim.robots import parse_robot

SMALL = CertifyConfig(length_m=4.0, goal_radius_m=1.0, margin_m=2.5, candidates=3, drive_s=10.0, path_stride=3)
"""4 m routes on a 16 m world: a candidate is ~30 control steps"""
TRIAL = TrialConfig(timeout_s=15.0, explore_s=1.0, goal_radius_m=0.5, timing="wait")


def _distance_to_polyline(point: np.ndarray, points: np.ndarray) -> float:
    """Shortest distance from ``point`` (2,) to the polyline ``points`` (N, 2)."""
    a, d = points[:-1], np.diff(points, axis=0)
    t = np.clip(((point - a) * d).sum(-1) / np.maximum((d ** 2).sum(-1), 1e-12), 0.0, 1.0)
    return float(np.hypot(*(a + t[:, None] * d - point).T).min())


@pytest.fixture(scope="module")
def route_file(tmp_path_factory, flat_world):
    """A flat 16 m world and its route set of two certified routes (the world graded on itself), in a folder."""
    folder = tmp_path_factory.mktemp("privileged")
    world = flat_world(16.0, name="flat-16", level="low")
    (folder / "worlds").mkdir()
    world.save(folder / "worlds" / world.name)
    write_json(folder / "routes.json", build_route_set([world], parse_robot("nominal"), 2, SMALL, GradeConfig(),
                                                       calibrate_on=[world]))
    return world, folder


def test_the_privileged_planner_steers_along_the_certificate_path(route_file, stand_in, tmp_path):
    world, folder = route_file
    data = json.loads((folder / "routes.json").read_text())
    certificates = [r["certificate"] for r in data["worlds"][0]["routes"]]
    planners = []

    class Recording(stand_in):
        def act(self, pose, goal, *args, **kwargs):
            self.goals = getattr(self, "goals", []) + [goal.numpy().astype(np.float64)]
            return super().act(pose, goal, *args, **kwargs)

    def make_planner(predictor, codes, bounds):
        planners.append(Recording(1.5))
        return planners[-1]

    config = BenchmarkConfig(levels=("low",), trials=2, trial=TRIAL, route_set=load_route_set(folder / "routes.json"))
    result = run_benchmark([world], [bicycle_method(), privileged_method()], make_planner,
                           RouteTerrain(None, FieldSettings()), tmp_path / "out", config, {"case": 1})
    for k, cert in enumerate(certificates):
        # the oracle: the certificate's path in the file (xy of its poses), then its goal
        expected = np.array([*(p[:2] for p in cert["path"]), cert["goal"]])
        records = {m: json.loads((tmp_path / "out" / "trials" / world.name / m / f"trial-{k:02d}.json").read_text())
                   for m in ("bicycle", "privileged")}
        guide = records["privileged"]["guidance"]
        assert guide["limit_deg"] is None
        np.testing.assert_allclose(np.array(guide["points"]), expected, atol=5e-4)  # rounded to 1 mm
        assert records["bicycle"]["guidance"] is None
        bicycle, privileged = planners[2 * k], planners[2 * k + 1]
        assert all(np.allclose(g, cert["goal"], atol=1e-5) for g in bicycle.goals)  # straight for the goal
        on_path = [_distance_to_polyline(g, expected) for g in privileged.goals]
        assert max(on_path) < 1e-5 and len(privileged.goals) == records["privileged"]["plan_ms"]["steps"]
        assert not all(np.allclose(g, cert["goal"], atol=1e-3) for g in privileged.goals)  # points short of it too
    described = result["methods"]["privileged"]
    assert described["guide"] == "certificate" and "certified path" in described["knows"]
    assert described["uses_terrain"] is False and "guide" not in result["methods"]["bicycle"]
    assert {t["method"] for t in result["trials"]} == {"bicycle", "privileged"}
    assert "privileged" in result["table"][result["trials"][0]["level"]]


def test_the_privileged_method_is_refused_without_a_route_set(route_file, stand_in, tmp_path, capsys):
    world, folder = route_file
    with pytest.raises(ConfigError, match="privileged steers along the certified routes' paths"):
        run_benchmark([world], [privileged_method()], lambda p, t, b: stand_in(1.5),
                      RouteTerrain(None, FieldSettings()), tmp_path / "out", BenchmarkConfig(trial=TRIAL), {})
    assert cli.main(["navigate", "--worlds", str(folder / "worlds"), "--out", str(tmp_path / "nav"),
                     "--privileged", "--no-progress"]) == 2
    err = capsys.readouterr().err  # refused at parse time, in one line
    assert err.count("\n") == 1 and "--privileged steers along the certified routes' paths: give --route-set" in err
    assert not (tmp_path / "nav").exists()
