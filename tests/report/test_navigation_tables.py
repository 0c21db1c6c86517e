"""The report's navigation table: the paper's layout, its cells against hand-written trials, other layouts, one
table per robot."""

from __future__ import annotations

import contextlib
import io
import json
import math

import pytest

from vertiadaptor import cli
from vertiadaptor.navigate.table import navigation_summary
from vertiadaptor.report.navigation_tables import navigation_tables
from vertiadaptor.report.numbers import span

MPPI = {"samples": 256, "horizon": 16, "noise_sigma": [0.5, 1.0], "temperature": 0.5, "smoothing": 0.8, "precision": "bf16"}
NOMINAL = {"robot": {"name": "nominal"}}
TARGET = {"robot": {"name": "target"}}


def _trial(level, method, success, time_s, roll, pitch, failure="timeout", robot=NOMINAL, plan=(40.0, 100, 95.0)):
    return {"level": level, "method": method, "success": success, "failure": None if success else failure,
            "time_s": time_s if success else None, "robot": robot,
            "plan_ms": {"mean": plan[0], "steps": plan[1], "max": plan[2]},
            "abs_roll_rad": {"mean": roll, "std": 0.01, "n": 100},
            "abs_pitch_rad": {"mean": pitch, "std": 0.02, "n": 100}}


TRIALS = [_trial("low", "va*", True, 30.0, 0.05, 0.1), _trial("low", "va*", True, 34.0, 0.07, 0.1),
          _trial("low", "va*", False, None, 0.2, 0.3, failure="rollover"),
          _trial("low", "maml*", False, None, 0.09, 0.2, plan=(400.0, 50, 812.0)),
          _trial("high", "va*", True, 41.0, 0.2, 0.3)]


def blocks(t) -> dict[str, dict[str, dict[str, str]]]:
    """level -> metric -> method -> cell of a paper-layout table."""
    out, level = {}, None
    for row in t.rows:
        level = row[0] or level
        out.setdefault(level, {})[row[1]] = dict(zip(t.header[2:], row[2:]))
    return out


def test_the_paper_layout_against_hand_computed_cells():
    nav = {**navigation_summary(TRIALS), "settings": {"mppi": MPPI}, "trials": TRIALS}
    (t,) = navigation_tables(nav)
    assert t.key == "navigation" and t.header == ["level", "metric", "va*", "maml*"]
    b = blocks(t)
    assert list(b) == ["low", "high"]
    assert list(b["low"]) == ["success [95 % CI, %]", "time [s]", "roll [°]", "pitch [°]", "roll, every step [°]",
                              "pitch, every step [°]", "planning [ms/step]", "failures"]
    low, high = b["low"], b["high"]
    # Wilson 2/3: centre (2 + z^2/2) / (3 + z^2) = 0.5731, half z sqrt(2/3 + z^2/4) / (3 + z^2) = 0.3654
    assert low["success [95 % CI, %]"] == {"va*": "2/3 [20.8, 93.9]", "maml*": "0/1 [0.0, 79.3]"}
    assert high["success [95 % CI, %]"] == {"va*": "1/1 [21, 100]", "maml*": "–"}
    assert low["time [s]"] == {"va*": f"32.0 ± {math.sqrt(8):.1f}", "maml*": "–"}  # successes only
    # the successful trials' mean |roll| 0.05, 0.07 rad: mean 0.06, sd 0.01 sqrt(2) rad
    assert low["roll [°]"]["va*"] == f"{math.degrees(0.06):.2f} ± {math.degrees(0.01 * math.sqrt(2)):.2f}"
    assert low["pitch [°]"] == {"va*": f"{math.degrees(0.1):.2f} ± 0.00", "maml*": "–"}
    assert high["roll [°]"]["va*"] == f"{math.degrees(0.2):.1f}"  # one success: no sd
    # every step of the three trials: 300 poses of mean 0.05, 0.07, 0.2 and std 0.01 each
    mean = (0.05 + 0.07 + 0.2) / 3
    std = math.sqrt(0.01 ** 2 + ((0.05 - mean) ** 2 + (0.07 - mean) ** 2 + (0.2 - mean) ** 2) / 3)
    assert low["roll, every step [°]"]["va*"] == f"{math.degrees(mean):.2f} ± {math.degrees(std):.2f}"
    assert low["planning [ms/step]"] == {"va*": "40.0", "maml*": "400"}
    assert low["failures"] == {"va*": "rollover 1", "maml*": "timeout 1"} and high["failures"]["va*"] == "none"
    assert "Wilson 95 % score interval of the success rate, in percent" in t.note
    assert "each successful trial's mean |angle| over its driven steps, mean ± sd (ddof 1)" in t.note
    assert "MPPI: K = 256 samples, H = 16 steps, λ = 0.5, noise σ = (0.5, 1) (steer, speed m/s), smoothing 0.8, " \
           "bf16 rollouts." in t.note
    assert "Planning per step over every level (mean / longest, ms): va* 40.0 / 95.0, maml* 400 / 812." in t.note
    assert t.note.endswith("Robot: nominal.")


def test_one_table_per_robot():
    trials = TRIALS + [_trial("low", "va*", False, None, 0.3, 0.3, failure="stuck", robot=TARGET)]
    tables = navigation_tables({**navigation_summary(trials), "trials": trials})
    assert [t.key for t in tables] == ["navigation-nominal", "navigation-target"]
    assert tables[1].title == "Navigation on unseen worlds, robot target" and tables[1].note.endswith("target.")
    assert blocks(tables[0])["low"]["success [95 % CI, %]"]["va*"] == "2/3 [20.8, 93.9]"
    target = blocks(tables[1])
    assert list(target) == ["low"] and tables[1].header[2:] == ["va*"]
    assert target["low"]["success [95 % CI, %]"] == {"va*": "0/1 [0.0, 79.3]"}
    assert target["low"]["failures"] == {"va*": "stuck 1"}
    assert all("Planning per step over every level and robot (mean / longest, ms)" in t.note for t in tables)


NAV_STATS = {("low", "va-once"): {"success": 5, "trials": 5, "time_s": {"mean": 31.2, "std": 2.5, "n": 5},
                                  "roll_deg": 4.1, "pitch_deg": 6.3},
             ("low", "maml-once"): {"success": 4, "trials": 5, "time_s": 35.0, "roll_deg": 5.0, "pitch_deg": 7.7},
             ("high", "va-once"): {"success": 3, "trials": 5, "time_s": 44.4, "roll_deg": 9.9, "pitch_deg": 12.5}}


def navigation(layout: str) -> dict:
    """NAV_STATS as a navigation file: a table by method then level, or bare trials."""
    if layout == "trials":
        return {"trials": [{"method": m, "level": lv, "success": k < s["success"]}
                           for (lv, m), s in NAV_STATS.items() for k in range(s["trials"])]}
    nested: dict = {}
    for (lv, m), s in NAV_STATS.items():
        nested.setdefault(m, {})[lv] = s
    return {"schema": "anything", "table": nested, "trials": []}


@pytest.mark.parametrize("layout", ["method-major", "trials"])
def test_the_navigation_table_reads_either_layout_and_bare_trials(layout):
    (t,) = navigation_tables(navigation(layout))
    b = blocks(t)
    assert t.header[2:] == ["va-once", "maml-once"] and list(b) == ["low", "high"]
    # the interval computed from k and N when the file has none: 5/5, 4/5, 3/5
    assert b["low"]["success [95 % CI, %]"] == {"va-once": "5/5 [57, 100]", "maml-once": "4/5 [37.6, 96.4]"}
    assert b["high"]["success [95 % CI, %]"] == {"va-once": "3/5 [23.1, 88.2]", "maml-once": "–"}
    if layout == "method-major":
        assert list(b["low"])[1:] == ["time [s]", "roll [°]", "pitch [°]"]
        assert b["low"]["time [s]"] == {"va-once": "31.2 ± 2.5", "maml-once": "35.0"}
        assert b["low"]["roll [°]"] == {"va-once": "4.10", "maml-once": "5.00"}
        assert b["high"]["pitch [°]"]["va-once"] == "12.5"
    else:
        assert list(b["low"]) == ["success [95 % CI, %]"]
    assert navigation_tables({"trials": [], "anything": 1}) == []


def test_span_writes_both_bounds_at_the_larger_ones_decimals():
    assert span(23.07, 88.24) == "[23.1, 88.2]" and span(56.55, 100.0) == "[57, 100]"
    assert span(0.0, 43.448) == "[0.0, 43.4]" and span(0.1176, 0.7693) == "[0.118, 0.769]"


def test_the_report_shows_a_table_per_robot(results_dir):
    trials = TRIALS + [_trial("low", "va*", True, 29.0, 0.1, 0.1, robot=TARGET)]
    (results_dir / "navigation.json").write_text(json.dumps({**navigation_summary(trials), "trials": trials,
                                                             "settings": {"mppi": MPPI}}))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert cli.main(["report", str(results_dir), "--json"]) == 0
    summary = json.loads(out.getvalue().strip().splitlines()[-1])
    assert {"navigation-nominal", "navigation-target"} <= set(summary["tables"])
    md = (results_dir / "report.md").read_text()
    assert "| low | success [95 % CI, %] | 1/1 [21, 100] |" in md and "MPPI: K = 256 samples" in md


def _routed(method, world, level, route, success):
    return {**_trial(level, method, success, 20.0, 0.1, 0.1), "world": world, "route": {"index": route},
            "timing": {"mode": "realtime", "latency_histogram": {"1": 8, "3": 2}, "deadline_misses": 2}}


def test_the_paired_comparison_and_the_successes_per_world_are_tabled():
    wins = {("va*", "w1", "low"): [1, 1, 1, 1], ("maml*", "w1", "low"): [0, 0, 1, 0],
            ("va*", "w2", "high"): [1, 0], ("maml*", "w2", "high"): [0, 0]}
    trials = [_routed(m, w, lv, k, bool(s)) for (m, w, lv), outcome in wins.items() for k, s in enumerate(outcome)]
    nav = {**navigation_summary(trials), "trials": trials,
           "settings": {"mppi": MPPI, "trial": {"timing": "realtime", "budget_ms": 100.0}}}
    paper, pairs, worlds = navigation_tables(nav)
    assert [paper.key, pairs.key, worlds.key] == ["navigation", "navigation-pairs", "navigation-worlds"]
    # low: both 1, only va* 3 -> p = 2 / 2^3; high: only va* 1 -> p = 1; all: only va* 4 -> 2 / 2^4
    assert pairs.header == ["block", "A", "B", "paired", "both", "only A", "only B", "neither", "McNemar p", "Holm"]
    assert pairs.rows == [["low", "va*", "maml*", "4", "1", "3", "0", "0", "0.250", "no"],
                          ["high", "va*", "maml*", "2", "0", "1", "0", "1", "1.00", "no"],
                          ["all", "va*", "maml*", "6", "1", "4", "0", "1", "0.125", "no"]]
    assert "The table holds 3 tests (low 1, high 1, all 1); no claim is made across blocks" in pairs.note
    # Wilson 1/4: centre (1 + z^2/2) / (4 + z^2) = 0.3725, half z sqrt(3/4 + z^2/4) / (4 + z^2) = 0.3269
    assert worlds.rows[0] == ["w1", "low", f"4/4 {span(51.0, 100)}", f"1/4 {span(4.56, 69.9)}"]
    assert worlds.rows[1][:2] == ["w2", "high"] and [c.split()[0] for c in worlds.rows[1][2:]] == ["1/2", "0/2"]
    assert "Timing realtime: the simulator drives on while the planner thinks" in paper.note
    assert "sized to a planning budget of 100 ms per method" in paper.note
    assert "Plans that took longer than one control period: va* 12 of 600, maml* 12 of 600." in paper.note
