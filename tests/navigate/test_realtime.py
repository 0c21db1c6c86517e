"""Realtime trials on a fake clock: which plan's control drives each step, the latency rounding, the budget's K."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from vertiadaptor.dataset.contract import COMMAND_HISTORY
from vertiadaptor.errors import ConfigError, InputError
from vertiadaptor.models.baselines.bicycle import KinematicBicycle
from vertiadaptor.navigate.benchmark import BenchmarkConfig, run_benchmark, size_budgets
from vertiadaptor.navigate.budget import MIN_SAMPLES, size_samples
from vertiadaptor.navigate.methods import bicycle_method
from vertiadaptor.navigate.routes import Route
from vertiadaptor.navigate.terrain import FieldSettings, RouteTerrain
from vertiadaptor.navigate.trial import TrialConfig, latency_periods, run_trial
from vertiadaptor.plan import MPPI, MPPIConfig
from vertiadaptor.sim import Simulator


class FakeClock:
    """Seconds that pass only when a test says so."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class Scripted:
    """A planner whose plan i takes ``compute[i]`` seconds of the fake clock; its row j is
    [0.1 (i + 1) + 0.01 j, 0.5 + 0.1 j]; records the pose each plan started from."""

    def __init__(self, clock: FakeClock, compute: list[float], horizon: int = 3):
        self.clock, self.compute, self.horizon = clock, compute, horizon
        self.starts, self.plan, self.elapsed, self.histories = [], torch.zeros(horizon, 2), [], []

    def reset(self) -> None:
        pass

    def set_predictor(self, predictor) -> None:
        pass

    def act(self, pose, goal, previous_pose=None, previous_controls=None, elapsed_steps=1):
        i = len(self.starts)
        self.starts.append(pose.clone())
        self.elapsed.append(elapsed_steps)
        self.histories.append(previous_controls.clone())
        self.clock.now += self.compute[i]
        self.plan = torch.tensor([[0.1 * (i + 1) + 0.01 * j, 0.5 + 0.1 * j] for j in range(self.horizon)])
        return self.plan[0].clone()


def row(i: int, j: int) -> list[float]:
    return [0.1 * (i + 1) + 0.01 * j, 0.5 + 0.1 * j]


def _drive(flat_world, planner, clock, timing, timeout_s=1.2):
    world = flat_world(30.0)
    route = Route(world.name, 0, (-8.0, 0.0), (12.0, 0.0), "test")
    return run_trial(Simulator(world), route, planner, KinematicBicycle().prior(),
                     TrialConfig(timeout_s=timeout_s, timing=timing), clock=clock)


def test_latency_is_the_compute_time_rounded_up_to_whole_periods_at_least_one():
    assert latency_periods(0.13, 0.1) == 2
    assert latency_periods(0.1, 0.1) == 1
    assert latency_periods(0.28 - 0.18, 0.1) == 1  # 0.10000000000000003 as floats subtract: still one period
    assert latency_periods(0.0, 0.1) == 1 and latency_periods(0.02, 0.1) == 1
    assert latency_periods(0.2, 0.1) == 2 and latency_periods(0.2001, 0.1) == 3 and latency_periods(0.35, 0.1) == 4


def test_realtime_applies_each_plan_after_its_latency_and_executes_the_last_one_meanwhile(flat_world):
    clock = FakeClock()
    planner = Scripted(clock, [0.13, 0.05, 0.1, 0.35, 0.02, 0.3, 0.05])
    result = _drive(flat_world, planner, clock, "realtime")
    r = result.record
    # by hand, each plan on its own time base (row a - s at step a for a plan started at step s): plan 0 (step 0,
    # 2 periods) at step 2 with its row 2; plan 1 (step 2, 1) at 3, row 1; plan 2 (step 3, 1) at 4-7, rows 1, 2 and
    # then its last row held past the 3-step horizon; plan 3 (step 4, 4 periods) at 8: row 4, so its last; plan 4
    # (step 8, 1) at 9-11, rows 1, 2, 2; plan 5 (step 9, 3 periods) would apply at 12: the timeout comes first
    want = [[0, 0], [0, 0], row(0, 2), row(1, 1), row(2, 1), row(2, 2), row(2, 2), row(2, 2), row(3, 2), row(4, 1),
            row(4, 2), row(4, 2)]
    np.testing.assert_allclose(r["control"], want, atol=1e-6, rtol=0)
    np.testing.assert_allclose(result.trajectory.control, want, atol=1e-6, rtol=0)
    assert r["failure"] == "timeout" and len(r["control"]) == 12
    # each plan started from the pose of its step
    started = [0, 2, 3, 4, 8, 9]
    assert len(planner.starts) == len(started) == r["plan_ms"]["steps"]
    for pose, step in zip(planner.starts, started):
        torch.testing.assert_close(pose, torch.from_numpy(result.trajectory.pose[step]).float())
    assert r["latency_periods"] == [2, 1, 1, 4, 1, 3]
    assert planner.elapsed == [1, 2, 1, 1, 4, 1]  # steps since the plan before: its warm start moves on by as many
    for history, step in zip(planner.histories, started):  # the commands applied before each start, zeros before
        assert history.shape == (COMMAND_HISTORY, 2)
        np.testing.assert_allclose(history[COMMAND_HISTORY - step:], np.reshape(want[:step], (-1, 2)), atol=1e-6,
                                   rtol=0)
        assert not history[:COMMAND_HISTORY - step].any()
    assert r["timing"] == {"mode": "realtime", "latency_histogram": {"1": 3, "2": 1, "3": 1, "4": 1},
                           "deadline_misses": 3, "plans": 6, "held_steps": 2}
    assert r["plan_ms_per_step"] == pytest.approx([130, 50, 100, 350, 20, 300])


def test_wait_plans_every_step_and_applies_its_first_control_whatever_it_took(flat_world):
    clock = FakeClock()
    compute = [0.13, 0.05, 0.1, 0.35, 0.02, 0.3, 0.05, 0.25, 0.01, 0.01]
    planner = Scripted(clock, compute)
    result = _drive(flat_world, planner, clock, "wait", timeout_s=1.0)
    r = result.record
    np.testing.assert_allclose(r["control"], [row(i, 0) for i in range(10)], atol=1e-6, rtol=0)
    for step, pose in enumerate(planner.starts):
        torch.testing.assert_close(pose, torch.from_numpy(result.trajectory.pose[step]).float())
    assert r["timing"] == {"mode": "wait", "latency_histogram": {"1": 6, "2": 1, "3": 2, "4": 1},
                           "deadline_misses": 4, "plans": 10, "held_steps": 0}


class SlowMPPI(MPPI):
    """MPPI whose every planning step takes 0.15 s of a fake clock; keeps each plan it made."""

    def __init__(self, clock: FakeClock, *args):
        super().__init__(*args)
        self.clock, self.plans = clock, []

    def act(self, *args, **kwargs):
        u = super().act(*args, **kwargs)
        self.clock.now += 0.15
        self.plans.append(self.plan.clone())
        return u


def test_mppi_is_a_realtime_planner_its_plans_applied_two_periods_late_on_their_own_time(flat_world):
    clock = FakeClock()
    planner = SlowMPPI(clock, KinematicBicycle().prior(), None, (-15.0, 15.0, -15.0, 15.0),
                       MPPIConfig(samples=16, horizon=5))
    result = _drive(flat_world, planner, clock, "realtime", timeout_s=1.0)
    control = result.trajectory.control  # the record rounds to 1e-4
    np.testing.assert_array_equal(control[:2], 0.0)
    for k in range(1, 5):  # plan k - 1 (started at step 2k - 2) drives steps 2k and 2k + 1 with its rows 2 and 3
        np.testing.assert_allclose(control[2 * k:2 * k + 2], planner.plans[k - 1][2:4].numpy(), atol=1e-6, rtol=0)
    assert result.record["timing"]["latency_histogram"] == {"2": 5}


class Timed:
    """A stand-in planner whose step takes ``samples`` x 0.5 ms of the fake clock plus ``extra_ms`` (one value
    per step, the first one the untimed warm-up)."""

    def __init__(self, clock: FakeClock, samples: int, extra_ms: list[float] | None = None):
        self.clock, self.samples, self.extra_ms, self.steps = clock, samples, list(extra_ms or []), 0
        self.plan = torch.zeros(1, 2)

    def reset(self) -> None:
        self.steps = 0

    def set_predictor(self, predictor) -> None:
        pass

    def act(self, pose, goal, previous_pose=None, previous_controls=None, elapsed_steps=1):
        extra = self.extra_ms[self.steps] if self.steps < len(self.extra_ms) else 0.0
        self.clock.now += 1e-3 * (0.5 * self.samples + extra)
        self.steps += 1
        self.plan = torch.tensor([[0.0, 1.0]])
        return self.plan[0].clone()


def test_the_budget_fits_an_affine_cost_to_two_timed_sizes_and_solves_for_k():
    clock = FakeClock()
    pose, goal = torch.zeros(6), torch.tensor([5.0, 0.0])
    made = []

    def planner_at(samples):
        # a step costs 0.5 ms a sample (Timed) + 40 ms fixed; at K = 512 the medians of 5 noisy steps
        extra = [5000.0, 34.0, 44.0, 40.0, 684.0, 24.0] if samples == 512 else [40.0] * 6
        made.append(samples)
        return Timed(clock, samples, extra)

    sized = size_samples(planner_at, 512, 104.0, pose, goal, steps=5, clock=clock)
    # medians: 296 ms at 512, 72 ms at 64 -> b = 224 / 448 = 0.5, a = 40; K' = (104 - 40) / 0.5 = 128
    assert sized == {"budget_ms": 104.0, "configured_samples": 512, "configured_ms": pytest.approx(296.0),
                     "probe_samples": 64, "probe_ms": pytest.approx(72.0), "fixed_ms": pytest.approx(40.0),
                     "per_sample_ms": pytest.approx(0.5), "reachable": True, "samples": 128,
                     "ms": pytest.approx(104.0), "steps": 5}
    assert made == [512, 64, 128]
    assert size_samples(planner_at, 512, 140.0, pose, goal, clock=clock)["samples"] == 200  # (140 - 40) / 0.5
    assert size_samples(planner_at, 512, 1000.0, pose, goal, clock=clock)["samples"] == 512  # never above K
    unreachable = size_samples(planner_at, 512, 30.0, pose, goal, clock=clock)  # below the fixed 40 ms
    assert unreachable["samples"] == MIN_SAMPLES and unreachable["reachable"] is False
    with pytest.raises(ConfigError):
        TrialConfig(budget_ms=0.0)
    with pytest.raises(ConfigError):
        TrialConfig(timing="later")


def test_the_benchmark_drives_with_the_sized_k_and_records_it(flat_world, tmp_path):
    clock = FakeClock()
    worlds = [flat_world(24.0, name="flat-low")]
    config = BenchmarkConfig(levels=("low",), trials=1,
                             trial=TrialConfig(timeout_s=0.5, explore_s=1.0, timing="wait", budget_ms=16.0))
    made = []

    def make_planner(predictor, terrain, bounds, samples=None):
        made.append(samples)
        return Timed(clock, samples)

    settings = {"mppi": {"samples": 64}}
    terrain = RouteTerrain(None, FieldSettings())
    sized = size_budgets(worlds, [bicycle_method()], make_planner, terrain, tmp_path, config, settings, clock=clock)
    assert sized["bicycle"]["samples"] == 32 and sized["bicycle"]["configured_ms"] == pytest.approx(32.0)
    assert made == [64, 8, 32]  # the configured K, the probe K / 8, the chosen K
    nav = run_benchmark(worlds, [bicycle_method()], make_planner, terrain, tmp_path, config, settings)
    assert made == [64, 8, 32, 32]  # the sizing is read back from OUT, the trial planned at K = 32
    (trial,) = nav["trials"]
    assert trial["budget"] == sized["bicycle"] and nav["budget"] == {"bicycle": sized["bicycle"]}
    assert json.loads((tmp_path / trial["file"]).read_text())["settings"]["mppi"] == {"samples": 64}
    with pytest.raises(InputError, match="samples: 64 there, 128 here"):  # another configured K: refused
        size_budgets(worlds, [bicycle_method()], make_planner, terrain, tmp_path, config, {"mppi": {"samples": 128}})
