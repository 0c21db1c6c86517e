"""Trials recorded into a dataset store: the episode is the drive (replayed in the simulator), its policy is the
planner's, a second recording skips, one of other settings is refused."""

from __future__ import annotations

import numpy as np
import pytest

from vertiadaptor.dataset.store import DatasetStore, episode_policy
from vertiadaptor.errors import InputError
from vertiadaptor.files import read_json
from vertiadaptor.navigate.benchmark import BenchmarkConfig, run_benchmark
from vertiadaptor.navigate.methods import bicycle_method
from vertiadaptor.navigate.record import PLANNER_POLICY, record_trials
from vertiadaptor.navigate.terrain import FieldSettings, RouteTerrain
from vertiadaptor.navigate.trial import TrialConfig
from vertiadaptor.sim.simulator import Simulator


@pytest.fixture
def driven(flat_world, stand_in, tmp_path):
    """Two trials of the bicycle method on a flat world (the stand-in planner), and how to drive them again."""
    worlds = [flat_world(24.0, name="flat-low", level="low")]
    config = BenchmarkConfig(levels=("low",), trials=2, trial=TrialConfig(timeout_s=6.0, explore_s=1.0,
                                                                                timing="wait"))

    def run(out, settings):
        return run_benchmark(worlds, [bicycle_method()], lambda predictor, terrain, bounds: stand_in(1.0),
                             RouteTerrain(None, FieldSettings()), out, config, settings)
    return worlds, config, run, tmp_path


def test_a_recorded_trial_is_the_drive_and_a_second_recording_skips_it(driven):
    worlds, config, run, tmp = driven
    result = run(tmp / "nav", {"case": 1})
    store = DatasetStore(tmp / "drives.zarr", create=True)
    summary = record_trials(store, tmp / "nav", result["trials"], worlds, config)
    assert summary["new"] == 2 and summary["skipped"] == 0 and summary["unrecorded"] == []
    key = worlds[0].content_hash()
    ids = sorted(store.episode_ids())
    assert ids == [f"flat-low-{key[:8]}-planner-bicycle-{k:04d}" for k in range(2)]
    for k, eid in enumerate(ids):
        episode, trial = store.episode(eid), read_json(tmp / "nav" / result["trials"][k]["file"])
        assert episode_policy(episode.attrs) == PLANNER_POLICY
        assert episode.attrs["policy"]["method"] == "bicycle" and episode.attrs["policy"]["trial"] == k
        expected = {None: "ok", "timeout": "ok", "stuck": "stuck", "rollover": "flipped", "left_map": "out_of_bounds"}
        assert episode.attrs["outcome"] == expected[trial["failure"]]
        assert episode.attrs["success"] == trial["success"]
        np.testing.assert_allclose(episode.pose, np.array(trial["path"]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(episode.control, np.array(trial["control"]), rtol=1e-6)
        # the oracle: the simulator driven again by the recorded commands from the route's start
        sim = Simulator(worlds[0], config.sim_for(worlds[0]))
        route = config.routes_of(worlds[0])[k]
        poses = [sim.reset(*route.start, route.start_yaw)]
        for u in episode.control:
            poses.append(sim.step(u.astype(np.float64)).pose)
        np.testing.assert_allclose(np.array(poses), episode.pose, atol=2e-3)
        assert len(episode.control) > 20  # a real drive, not an empty one
    assert store.info()["policies"] == {"planner": 2}
    again = record_trials(store, tmp / "nav", result["trials"], worlds, config)
    assert again["new"] == 0 and again["skipped"] == 2
    other = run(tmp / "nav-other", {"case": 2})
    with pytest.raises(InputError, match=f"episode {ids[0]} came from another navigation run or with other "
                                         r"settings \(policy.settings: "):
        record_trials(store, tmp / "nav-other", other["trials"], worlds, config)
    assert len(store.episode_ids()) == 2
