"""The navigation table: the aggregation against hand-computed values on hand-written trial records."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vertiadaptor.navigate.table import (by_world_markdown, navigation_summary, pairs_markdown, robot_labels,
                                         table_markdown)

NOMINAL = {"robot": {"name": "nominal", "wheelbase_m": 0.32}}
TARGET = {"robot": {"name": "target", "wheelbase_m": 0.30}}


def _trial(method, level, success, time_s, roll, pitch, failure=None, plan=(2.0, 10, 3.0), robot=None):
    roll, pitch = np.abs(np.asarray(roll, float)), np.abs(np.asarray(pitch, float))
    t = {"method": method, "level": level, "success": success, "time_s": time_s, "failure": failure,
         "abs_roll_rad": {"mean": roll.mean(), "std": roll.std(), "n": roll.size},
         "abs_pitch_rad": {"mean": pitch.mean(), "std": pitch.std(), "n": pitch.size},
         "plan_ms": {"mean": plan[0], "steps": plan[1], "max": plan[2]}}
    if robot is not None:
        t["settings"] = {"robot": robot}
    return t


R1, R2, R3 = [0.1, -0.2, 0.3], [0.0, 0.4], [0.05, 0.05, -0.05, 0.05]
P1, P2, P3 = [0.1, 0.1, 0.1], [0.2, 0.0], [0.0] * 4
TRIALS = [_trial("va*", "medium", True, 20.0, R1, P1, plan=(2.0, 10, 4.0), robot=NOMINAL),
          _trial("va*", "medium", True, 26.0, R2, P2, plan=(5.0, 30, 9.0), robot=NOMINAL),
          _trial("va*", "medium", False, None, R3, P3, failure="rollover", robot=TARGET),
          _trial("va*", "medium", False, None, [0.2], [0.1], failure="timeout", robot=TARGET),
          _trial("va*", "medium", False, None, [0.1], [0.1], failure="rollover", robot=TARGET),
          _trial("maml*", "medium", False, None, [0.5], [0.5], failure="stuck", robot=NOMINAL),
          _trial("va*", "low", True, 10.0, [0.1, 0.3], [0.2], robot=NOMINAL)]


def test_the_table_against_hand_computed_values():
    summary = navigation_summary(TRIALS)
    table = summary["table"]
    assert list(table) == ["low", "medium"] and list(table["medium"]) == ["va*", "maml*"]
    va = table["medium"]["va*"]
    assert (va["success"], va["trials"], va["success_of"], va["success_rate"]) == (2, 5, "2/5", 0.4)
    # 2/5: centre 3.920730 / 8.841459, half z sqrt(6/5 + z^2/4) / 8.841459
    assert (va["success_ci"]["lo"], va["success_ci"]["hi"]) == pytest.approx((0.117621, 0.769276), abs=1e-6)
    assert va["success_ci"]["level"] == 0.95 and va["success_ci"]["method"] == "wilson"
    assert va["time_s"] == pytest.approx({"mean": 23.0, "std": math.sqrt(18.0), "n": 2})  # successes only
    # the paper's roll, pitch: per successful trial the mean |angle|, then mean and sd (ddof 1) over them
    roll_means = np.degrees([0.2, 0.2])
    assert va["roll_deg_trials"] == pytest.approx({"mean": roll_means.mean(), "std": 0.0, "n": 2})
    pitch_means = np.degrees([0.1, 0.1])
    assert va["pitch_deg_trials"] == pytest.approx({"mean": pitch_means.mean(), "std": 0.0, "n": 2})
    every = np.degrees(np.abs(np.array(R1 + R2 + R3 + [0.2, 0.1])))  # all 11 poses of the five trials
    assert va["roll_deg"] == pytest.approx({"mean": every.mean(), "std": every.std(), "n": 11})
    assert va["pitch_deg"]["mean"] == pytest.approx(math.degrees(0.7 / 11))
    assert va["plan_ms"] == pytest.approx((2.0 * 10 + 5.0 * 30 + 2.0 * 30) / 70) and va["plan_ms_max"] == 9.0
    assert va["failures"] == {"rollover": 2, "timeout": 1} and list(va["failures"]) == ["rollover", "timeout"]
    maml = table["medium"]["maml*"]
    assert maml["success_of"] == "0/1" and maml["time_s"] is None and maml["failures"] == {"stuck": 1}
    assert maml["roll_deg_trials"] is None and maml["pitch_deg_trials"] is None
    assert maml["success_ci"]["lo"] == 0.0 and maml["success_ci"]["hi"] == pytest.approx(0.793451, abs=1e-6)
    low = table["low"]["va*"]
    assert low["time_s"] == {"mean": 10.0, "std": None, "n": 1}  # no sd of one success
    assert low["roll_deg_trials"] == pytest.approx({"mean": math.degrees(0.2), "std": None, "n": 1})
    assert low["failures"] == {} and low["success_ci"]["hi"] == 1.0
    assert summary["planning"]["va*"] == pytest.approx({"mean": (20 + 150 + 20 * 3 + 20) / 80, "max": 9.0,
                                                        "steps": 80, "trials": 6})
    assert summary["planning"]["maml*"] == {"mean": 2.0, "max": 3.0, "steps": 10, "trials": 1}


def test_trials_of_several_robots_are_tabled_per_robot():
    summary = navigation_summary(TRIALS)
    assert summary["robots"] == ["nominal", "target"]
    nominal, target = summary["by_robot"]["nominal"], summary["by_robot"]["target"]
    assert list(nominal) == ["low", "medium"] and list(nominal["medium"]) == ["va*", "maml*"]
    assert nominal["medium"]["va*"]["success_of"] == "2/2" and nominal["medium"]["va*"]["failures"] == {}
    assert list(target) == ["medium"] and list(target["medium"]) == ["va*"]
    assert target["medium"]["va*"]["success_of"] == "0/3" and target["medium"]["va*"]["time_s"] is None
    assert target["medium"]["va*"]["failures"] == {"rollover": 2, "timeout": 1}
    bare = navigation_summary([{k: v for k, v in t.items() if k != "settings"} for t in TRIALS])
    assert "robots" not in bare and "by_robot" not in bare and bare["table"] == summary["table"]


def test_robot_labels():
    other_nominal = {"robot": {"name": "nominal", "wheelbase_m": 0.5}}
    trials = [{"robot": NOMINAL}, {"settings": {"robot": NOMINAL}}, {"robot": {"family": "mass=0.8:1.2"}},
              {"robot": other_nominal}, {}, {"robot": {"family": ""}}]
    assert robot_labels(trials) == ["nominal", "nominal", "random:mass=0.8:1.2", "nominal #2", None, "random"]


def test_the_markdown_shows_the_interval_and_the_papers_angles():
    text = table_markdown(navigation_summary(TRIALS)["table"])
    lines = text.splitlines()
    assert lines[0].startswith("| level | method | success [95% CI] |") and len(lines) == 2 + 3
    assert f"| medium | va* | 2/5 [12, 77]% | 23.0 ± 4.2 | {math.degrees(0.2):.1f} ± 0.0 |" in text
    assert "| low | va* | 1/1 [21, 100]% | 10.0 |" in text
    assert text.endswith("| stuck 1 |") and "| rollover 2, timeout 1 |" in text


def _route_trial(method, world, level, route, success, robot=NOMINAL):
    return {"method": method, "world": world, "level": level, "route": {"index": route}, "trial": route,
            "success": bool(success), "time_s": 10.0 if success else None, "failure": None if success else "timeout",
            "abs_roll_rad": {"mean": 0.1, "std": 0.0, "n": 1}, "abs_pitch_rad": {"mean": 0.1, "std": 0.0, "n": 1},
            "plan_ms": {"mean": 2.0, "steps": 10, "max": 3.0}, "robot": robot}


OUTCOMES = {("A", "w1", "low"): [1, 1, 1, 1, 1], ("B", "w1", "low"): [1, 0, 0, 1, 0], ("C", "w1", "low"): [0, 1, 1],
            ("A", "w2", "medium"): [1, 1, 0, 1, 1], ("B", "w2", "medium"): [0, 0, 0, 1, 0],
            ("A", "w3", "medium"): [1] * 5, ("B", "w3", "medium"): [0] * 5}
PAIRED = [_route_trial(m, w, lv, k, s) for (m, w, lv), wins in OUTCOMES.items() for k, s in enumerate(wins)] + [
    _route_trial("A", "w1", "low", 0, True, robot=TARGET)]  # no other method drove route 0 with the target robot


def test_methods_are_compared_on_the_trials_they_share_with_the_exact_mcnemar_test():
    pairs = navigation_summary(PAIRED)["pairs"]
    assert list(pairs) == ["low", "medium", "all"]
    rows = {block: {(r["a"], r["b"]): r for r in family["rows"]} for block, family in pairs.items()}
    count = ("paired", "both", "only_a", "only_b", "neither")
    # by hand from OUTCOMES (the target robot's trial pairs with nothing)
    assert [rows["low"][("A", "B")][k] for k in count] == [5, 2, 3, 0, 0]
    assert [rows["low"][("A", "C")][k] for k in count] == [3, 2, 1, 0, 0]
    assert [rows["low"][("B", "C")][k] for k in count] == [3, 0, 1, 2, 0]
    assert list(rows["medium"]) == [("A", "B")] and [rows["medium"][("A", "B")][k] for k in count] == [10, 1, 8, 0, 1]
    assert [rows["all"][("A", "B")][k] for k in count] == [15, 3, 11, 0, 1]
    # exact two-sided binomial: 2 (1/2)^3 for 3 to 0, 2 (1/2)^8, 2 (1/2)^11; 1 for 1 to 0 and 1 to 2
    assert rows["low"][("A", "B")]["p"] == pytest.approx(0.25) and rows["low"][("A", "C")]["p"] == 1.0
    assert rows["low"][("B", "C")]["p"] == 1.0
    assert rows["medium"][("A", "B")]["p"] == pytest.approx(2 / 2 ** 8)
    assert rows["all"][("A", "B")]["p"] == pytest.approx(2 / 2 ** 11)
    # Holm within each block: 3 tests in low and all, 1 in medium
    assert [pairs[b]["tests"] for b in pairs] == [3, 1, 3]
    assert {b: [r["holm"] for r in f["rows"]] for b, f in pairs.items()} == {
        "low": [False, False, False], "medium": [True], "all": [True, False, False]}
    markdown = pairs_markdown(pairs).splitlines()
    assert "| all (3) | A | B | 15 | 3 | 11 | 0 | 1 | 0.000977 | yes |" in markdown
    assert len(markdown) == 2 + 3 + 1 + 3


def test_success_per_world_shows_each_world_s_routes_together():
    by_world = navigation_summary(PAIRED)["by_world"]
    assert {w: {m: c["success_of"] for m, c in v["methods"].items()} for w, v in by_world.items()} == {
        "w1": {"A": "6/6", "B": "2/5", "C": "2/3"}, "w2": {"A": "4/5", "B": "1/5"}, "w3": {"A": "5/5", "B": "0/5"}}
    assert [v["level"] for v in by_world.values()] == ["low", "medium", "medium"]
    assert by_world_markdown(by_world).splitlines()[-1] == "| w3 | medium | 5/5 | 0/5 | -- |"
    assert "pairs" not in navigation_summary(TRIALS) and "by_world" not in navigation_summary(TRIALS)  # no worlds


def test_planning_sums_the_deadline_misses_and_latencies_of_timed_trials():
    timed = [{**_trial("va*", "low", True, 10.0, [0.1], [0.1]),
              "timing": {"mode": "realtime", "latency_histogram": hist, "deadline_misses": misses}}
             for hist, misses in (({"1": 3, "2": 1}, 1), ({"1": 1, "10": 2}, 2))]
    plan = navigation_summary(timed + [_trial("maml*", "low", True, 10.0, [0.1], [0.1])])["planning"]
    assert plan["va*"]["deadline_misses"] == 3 and plan["va*"]["latency_histogram"] == {"1": 4, "2": 1, "10": 2}
    assert list(plan["va*"]["latency_histogram"]) == ["1", "2", "10"]  # by periods, not as text
    assert "deadline_misses" not in plan["maml*"]  # a record without timing (an earlier file) claims none
