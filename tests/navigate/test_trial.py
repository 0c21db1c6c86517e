"""A trial with the stand-in planner: success and its time, failure causes, exploration, online re-adaptation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from vertiadaptor.dataset.contract import Transitions
from vertiadaptor.errors import ConfigError
from vertiadaptor.models.baselines.bicycle import KinematicBicycle
from vertiadaptor.navigate.methods import AdaptMode, NavMethod
from vertiadaptor.navigate.routes import Route
from vertiadaptor.navigate.trial import TrialConfig, explore, run_trial
from vertiadaptor.sim import Simulator


def test_a_trial_on_flat_ground_reaches_the_goal(flat_world, stand_in):
    world = flat_world(30.0)
    sim = Simulator(world)
    route = Route(world.name, 0, (-8.0, 0.0), (8.0, 2.0), "test")
    planner = stand_in(speed_mps=2.0)
    prior = KinematicBicycle().prior()
    result = run_trial(sim, route, planner, prior, TrialConfig(goal_radius_m=1.5, timeout_s=30.0, timing="wait"))
    r = result.record
    assert r["success"] and r["failure"] is None
    assert planner.resets == 1 and planner.predictors == [prior]
    path = np.array(r["path"])
    dist = np.hypot(path[:, 0] - 8.0, path[:, 1] - 2.0)
    first = int(np.argmax(dist <= 1.5))  # the first pose within the goal radius ends the trial
    assert first == len(path) - 1 and (dist[:-1] > 1.5).all()
    assert r["time_s"] == pytest.approx(0.1 * first) == pytest.approx(r["sim_s"])
    # ~14.6 m to the radius at 2 m/s (plus the wheels spinning up): between 7.3 s and 9 s
    assert 14.6 / 2.0 <= r["time_s"] <= 9.0
    assert r["plan_ms"]["steps"] == len(r["plan_ms_per_step"]) == len(r["control"]) == first
    roll = np.abs(result.trajectory.pose[:, 3])  # the record's path is rounded to 0.1 mm / 0.1 mrad
    np.testing.assert_allclose(result.trajectory.pose, path, atol=5e-5, rtol=0)
    assert r["abs_roll_rad"] == {"mean": pytest.approx(roll.mean()), "std": pytest.approx(roll.std()),
                                 "n": len(path)}
    assert len(result.trajectory.qpos) == len(path)
    # the planner is told the pose one step before (the start pose itself at the first step)
    previous = torch.stack(planner.previous).double()
    torch.testing.assert_close(previous[1:], torch.from_numpy(result.trajectory.pose[:first - 1]), atol=1e-6, rtol=0)
    torch.testing.assert_close(previous[0], torch.from_numpy(result.trajectory.pose[0]), atol=1e-6, rtol=0)


def test_timeout_and_leaving_the_map_are_failures(flat_world, stand_in):
    world = flat_world(20.0)
    sim = Simulator(world)
    waiting = stand_in(speed_mps=0.0)  # never moves: not "stuck" (it was told to wait), so it times out
    r = run_trial(sim, Route(world.name, 0, (0.0, 0.0), (5.0, 0.0), "test"), waiting, KinematicBicycle().prior(),
                  TrialConfig(timeout_s=2.0, timing="wait")).record
    assert not r["success"] and r["failure"] == "timeout" and r["sim_s"] == pytest.approx(2.0)
    assert r["time_s"] is None and len(r["control"]) == 20
    # a goal beyond the edge: the simulator ends the run 1 m from it (x > 9 m on a 20 m world)
    r = run_trial(sim, Route(world.name, 0, (4.0, 0.0), (30.0, 0.0), "test"), stand_in(speed_mps=2.0),
                  KinematicBicycle().prior(), TrialConfig(timeout_s=20.0, timing="wait")).record
    assert r["failure"] == "left_map" and r["path"][-1][0] > 9.0 and max(p[0] for p in r["path"][:-1]) <= 9.0


def test_exploration_examples_follow_the_drive(flat_world):
    world = flat_world(30.0)
    sim = Simulator(world)
    route = Route(world.name, 0, (0.0, 0.0), (10.0, 0.0), "test")
    ex = explore(sim, route, 3.0, [3, 0], lambda poses: poses[:, :2].repeat(1, 64))
    pose = ex.trajectory.pose
    assert len(ex.examples) == len(pose) - 1 == 30
    torch.testing.assert_close(ex.examples.pose, torch.from_numpy(pose[:-1]).float())
    torch.testing.assert_close(ex.examples.next_pose, torch.from_numpy(pose[1:]).float())
    torch.testing.assert_close(ex.examples.embedding[:, :2], torch.from_numpy(pose[:-1, :2]).float())
    torch.testing.assert_close(ex.examples.previous_pose[1:], ex.examples.pose[:-1])  # the pose one step before
    torch.testing.assert_close(ex.examples.previous_pose[0], ex.examples.pose[0])  # from rest
    assert math.isclose(pose[0, 5], route.start_yaw, abs_tol=0.05)
    again = explore(sim, route, 3.0, [3, 0])  # the same drive for every method: deterministic in the seed
    np.testing.assert_array_equal(again.trajectory.pose, pose)


def test_every_mode_hands_a_readapted_predictor_every_period(flat_world, stand_in):
    world = flat_world(30.0)
    sim = Simulator(world)
    method = NavMethod("bicycle-dagger", KinematicBicycle(), AdaptMode.from_flag("every:1s"), uses_terrain=False)
    planner = stand_in(speed_mps=1.0, gain=0.5)
    start = method.model.prior()
    result = run_trial(sim, Route(world.name, 0, (-10.0, 0.0), (10.0, 0.0), "test"), planner, start,
                       TrialConfig(timeout_s=3.5, timing="wait"), method.online_adapter(0.1))
    r = result.record
    assert r["failure"] == "timeout" and r["adaptations"] == 3  # at 1, 2 and 3 s
    assert planner.predictors[0] is start and len(planner.predictors) == 4
    # re-adaptation k fits exactly the transitions of second k (window = period = 10 steps)
    pose = torch.from_numpy(result.trajectory.pose).float()
    control = torch.from_numpy(result.trajectory.control).float()
    for k, got in enumerate(planner.predictors[1:]):
        s = slice(10 * k, 10 * (k + 1))
        want = method.model.adapt(Transitions(pose[s], control[s], torch.zeros(10, 128), pose[10 * k + 1:10 * k + 11]))
        for name in ("speed_gain", "steer_gain", "tau_s"):
            torch.testing.assert_close(getattr(got, name), getattr(want, name))
    assert AdaptMode.from_flag("every:5s").suffix == "-dagger" and AdaptMode.from_flag("once").suffix == "*"


def test_an_adaptation_mode_is_parsed_once_into_its_kind_and_period():
    modes = {"once": ("once", None), "none": ("none", None), "rls": ("rls", None), "every:5s": ("every", 5.0),
             "every:2.5s": ("every", 2.5)}
    for text, (kind, period) in modes.items():
        mode = AdaptMode.from_flag(text)
        assert (mode.kind, mode.period_s, mode.spec) == (kind, period, text)
    for bad in ("sometimes", "every:0s", "every:5", "every:-1s", "Once"):
        with pytest.raises(ConfigError, match="is not once, none, rls or every:Ns") as caught:
            AdaptMode.from_flag(bad)
        assert caught.value.field == "adapt"
    for kind, period in (("every", None), ("once", 5.0), ("every", 0.0), ("sometimes", None)):
        with pytest.raises(ConfigError, match="with a period > 0 s"):
            AdaptMode(kind, period)
