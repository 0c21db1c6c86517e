"""The paths figure: a title naming the world, its level and the robot; a legend with each method's outcome."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from vertiadaptor.files import write_json
from vertiadaptor.navigate.figures import outcomes, paths_figure
from vertiadaptor.worlds import generate_world


def _trial(folder, name: str, method: str, failure: str | None, robot) -> dict:
    """A trial file of a straight drive and its navigation.json summary."""
    path = np.zeros((6, 6))
    path[:, 0] = np.linspace(-3.0, 2.0, 6)
    record = {"method": method, "trial": 0, "world": "w", "success": failure is None, "failure": failure,
              "detail": "", "sim_s": 0.5, "path": path.tolist(), "control": [[0.0, 1.0]] * 5,
              "speed_mps": [1.0] * 6, "route": {"start": [-3.0, 0.0], "goal": [3.0, 0.0]}}
    write_json(folder / name, record)
    summary = {k: v for k, v in record.items() if k not in ("path", "control", "speed_mps")}
    return {**summary, "robot": robot, "file": name}


def test_outcomes_count_each_end():
    trials = [{"success": True, "failure": None}, {"success": False, "failure": "flipped"},
              {"success": True, "failure": None}]
    assert outcomes(trials) == "reached 2/3, flipped 1/3"
    assert outcomes(trials[1:2]) == "flipped"


def test_the_title_names_world_level_robot_and_the_legend_each_outcome(tmp_path):
    world = generate_world("medium", "rigid", 3, size_m=12.0)
    target = {"robot": {"name": "target", "mass_kg": 4.0}}
    trials = [_trial(tmp_path, "a.json", "va", None, target), _trial(tmp_path, "b.json", "mlp", "stuck", target),
              _trial(tmp_path, "c.json", "va", "timeout", target), _trial(tmp_path, "d.json", "bicycle", None, target)]
    fig = paths_figure(world, trials, tmp_path)
    try:
        (ax,) = [a for a in fig.axes if a.get_legend() is not None]
        assert ax.get_title() == f"{world.name}, medium level, robot target: driven paths"
        assert [t.get_text() for t in ax.get_legend().get_texts()] == \
            ["va: reached 1/2, timeout 1/2", "mlp: stuck", "bicycle: reached"]
    finally:
        plt.close(fig)
