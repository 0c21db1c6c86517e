"""The paper's navigation table from trial records: per level and method, success out of N, time, roll, pitch.

Per (level, method), over its trials (``method_row``):

* ``success`` / ``trials`` (and ``"k/N"`` as the paper prints it, ``success_of``), ``success_rate`` k/N and
  ``success_ci``: the Wilson 95 % score interval of the success rate (``evaluate.statistics.wilson``);
* ``time_s``: mean and std (ddof 1; None with one success) of the traversal time over the *successful*
  trials (None without one);
* ``roll_deg_trials`` / ``pitch_deg_trials``: the paper's "roll, pitch mean ± sd": each *successful* trial's
  mean |roll| / |pitch| over its driven poses, then mean and std (ddof 1) over those trials. The paper's table
  says so itself: its sd is "-" with one success and the whole cell "-" with none, and its sds (0.04-1.3
  degrees) are the spread between trials, not over time steps (that spread is as large as the mean);
* ``roll_deg`` / ``pitch_deg``: mean and population std of |roll| / |pitch| pooled over every pose driven
  in *every* trial, failed ones included (from each trial's mean, std and pose count, so exactly the
  statistics of the concatenated poses);
* ``plan_ms``: mean wall time of a planning step over every step of the trials, ``plan_ms_max`` the longest;
* ``failures``: the trials' ``failure`` causes counted (most frequent first).

Trials that carry a robot (``settings["robot"]`` in a trial file, ``robot`` in navigation.json's summaries)
are also tabled per robot (``navigation_summary``). Angles in degrees.

Paired comparisons (``paired_outcomes``): the methods drive the same routes, so two methods' trials pair up by
world, route index and robot. Per pair of methods, on the trials both drove: how many both reached, only the
first, only the second, neither, and the exact McNemar p of the discordant counts
(``evaluate.statistics.mcnemar_exact``), per level and over every level. Each block (a level, or all levels)
is one family of tests: Holm's correction at 5 % within it (``evaluate.statistics.holm``) says which
differences survive; nothing is claimed across blocks. Routes of one world are not independent (the same
terrain), so ``success_by_world`` shows each method's successes per world beside it.
"""

from __future__ import annotations

import json
import math

import numpy as np

from ..evaluate.statistics import ALPHA, holm, mcnemar_exact, wilson
from ..worlds.world import LEVELS


def pooled(stats: list[dict]) -> dict:
    """Mean and population std of the union of samples given per part as {"mean", "std", "n"}."""
    stats = [s for s in stats if s["n"]]
    n = np.array([s["n"] for s in stats], float)
    if n.sum() == 0:
        return {"mean": None, "std": None, "n": 0}
    m = np.array([s["mean"] for s in stats])
    sd = np.array([s["std"] for s in stats])
    mean = float((n * m).sum() / n.sum())
    var = float((n * (sd ** 2 + m ** 2)).sum() / n.sum() - mean ** 2)
    return {"mean": mean, "std": math.sqrt(max(var, 0.0)), "n": int(n.sum())}


def sample_stats(values: list[float]) -> dict | None:
    """Mean and sample std (ddof 1; None for one value) of ``values``; None when there are none."""
    if not values:
        return None
    return {"mean": float(np.mean(values)), "std": float(np.std(values, ddof=1)) if len(values) > 1 else None,
            "n": len(values)}


def _degrees(s: dict) -> dict:
    return {k: (math.degrees(v) if k != "n" and v is not None else v) for k, v in s.items()}


def _per_trial_degrees(trials: list[dict], key: str) -> dict | None:
    return sample_stats([math.degrees(t[key]["mean"]) for t in trials if t[key]["n"]])


def method_row(trials: list[dict]) -> dict:
    """The table cell of one method on one level (module docstring)."""
    wins = [t for t in trials if t["success"]]
    k, n = len(wins), len(trials)
    lo, hi = wilson(k, n)
    failures: dict[str, int] = {}
    for t in trials:
        if not t["success"]:
            failures[t["failure"]] = failures.get(t["failure"], 0) + 1
    steps = sum(t["plan_ms"]["steps"] for t in trials)
    longest = [t["plan_ms"]["max"] for t in trials if t["plan_ms"].get("max") is not None]
    return {
        "success": k, "trials": n, "success_of": f"{k}/{n}", "success_rate": k / n,
        "success_ci": {"lo": lo, "hi": hi, "level": 0.95, "method": "wilson"},
        "time_s": sample_stats([t["time_s"] for t in wins]),
        "roll_deg_trials": _per_trial_degrees(wins, "abs_roll_rad"),
        "pitch_deg_trials": _per_trial_degrees(wins, "abs_pitch_rad"),
        "roll_deg": _degrees(pooled([t["abs_roll_rad"] for t in trials])),
        "pitch_deg": _degrees(pooled([t["abs_pitch_rad"] for t in trials])),
        "plan_ms": (sum(t["plan_ms"]["mean"] * t["plan_ms"]["steps"] for t in trials) / steps) if steps else None,
        "plan_ms_max": max(longest) if longest else None,
        "failures": dict(sorted(failures.items(), key=lambda kv: (-kv[1], str(kv[0])))),
    }


def navigation_table(trials: list[dict]) -> dict:
    """{level: {method: row}} for the levels present (in LEVELS order), methods in first-seen order."""
    table: dict[str, dict] = {}
    for level in LEVELS:
        of_level = [t for t in trials if t["level"] == level]
        methods = list(dict.fromkeys(t["method"] for t in of_level))
        if methods:
            table[level] = {m: method_row([t for t in of_level if t["method"] == m]) for m in methods}
    return table


def robot_of(trial: dict) -> dict | str | None:
    """The robot a trial record carries: ``robot`` (navigation.json's summaries) or ``settings["robot"]``."""
    return trial["robot"] if "robot" in trial else (trial.get("settings") or {}).get("robot")


def _robot_name(robot: dict | str) -> str:
    if isinstance(robot, str):
        return robot
    if isinstance(robot.get("robot"), dict) and "name" in robot["robot"]:
        return str(robot["robot"]["name"])
    if "family" in robot:
        return f"random:{robot['family']}" if robot["family"] else "random"
    return "robot"


def robot_labels(trials: list[dict]) -> list[str | None]:
    """Each trial's robot as a short label (its name, ``random:RANGES`` for a family; robots of one name but
    other fields get ``name #2``, ...), None for a trial without one."""
    labels: dict[str, str] = {}
    out = []
    for t in trials:
        robot = robot_of(t)
        if robot is None:
            out.append(None)
            continue
        key = json.dumps(robot, sort_keys=True)
        if key not in labels:
            name = _robot_name(robot)
            same = sum(1 for v in labels.values() if v == name or v.startswith(name + " #"))
            labels[key] = name if not same else f"{name} #{same + 1}"
        out.append(labels[key])
    return out


def planning(trials: list[dict]) -> dict:
    """Per method (first-seen order) over every level: mean and max wall ms of a planning step, steps, trials;
    for trials that record their timing also ``deadline_misses`` (plans that took over one control period) and
    ``latency_histogram`` (plans by latency in periods), summed."""
    out = {}
    for m in dict.fromkeys(t["method"] for t in trials):
        own = [t for t in trials if t["method"] == m]
        steps = sum(t["plan_ms"]["steps"] for t in own)
        longest = [t["plan_ms"]["max"] for t in own if t["plan_ms"].get("max") is not None]
        out[m] = {"mean": sum(t["plan_ms"]["mean"] * t["plan_ms"]["steps"] for t in own) / steps if steps else None,
                  "max": max(longest) if longest else None, "steps": steps, "trials": len(own)}
        timed = [t["timing"] for t in own if t.get("timing")]
        if timed:
            histogram: dict[str, int] = {}
            for timing in timed:
                for periods, count in timing["latency_histogram"].items():
                    histogram[periods] = histogram.get(periods, 0) + count
            out[m].update(deadline_misses=sum(timing["deadline_misses"] for timing in timed),
                          latency_histogram=dict(sorted(histogram.items(), key=lambda kv: int(kv[0]))))
    return out


def _pairing(trials: list[dict]) -> dict[str, dict[tuple, dict]]:
    """{method: {(world, route index, robot): trial}} of the trials that name their world (the first trial of
    a key when one repeats)."""
    out: dict[str, dict[tuple, dict]] = {}
    for t, robot in zip(trials, robot_labels(trials)):
        if t.get("world") is None:
            continue
        key = (t["world"], (t.get("route") or {}).get("index", t.get("trial")), robot)
        out.setdefault(t["method"], {}).setdefault(key, t)
    return out


def _pair_row(a: str, b: str, first: list[dict], second: list[dict]) -> dict:
    both = sum(x["success"] and y["success"] for x, y in zip(first, second))
    only_a = sum(x["success"] and not y["success"] for x, y in zip(first, second))
    only_b = sum(y["success"] and not x["success"] for x, y in zip(first, second))
    return {"a": a, "b": b, "paired": len(first), "both": both, "only_a": only_a, "only_b": only_b,
            "neither": len(first) - both - only_a - only_b, "p": mcnemar_exact(only_a, only_b)}


def paired_outcomes(trials: list[dict]) -> dict:
    """{block: {"tests", "alpha", "rows"}} for every level present (LEVELS order) and ``all``: a row per pair of
    methods (first-seen order) with paired trials in the block: ``a``, ``b``, ``paired``, ``both``, ``only_a``,
    ``only_b``, ``neither``, the exact McNemar ``p`` and ``holm`` (survives Holm at ``alpha`` within the block of
    ``tests`` rows); {} when no two methods share a trial."""
    by_method = _pairing(trials)
    methods = list(by_method)
    blocks = {}
    for block in [lv for lv in LEVELS if any(t.get("level") == lv for t in trials)] + ["all"]:
        rows = []
        for i, a in enumerate(methods):
            for b in methods[i + 1:]:
                keys = [k for k, t in by_method[a].items() if k in by_method[b]
                        and (block == "all" or t["level"] == block)]
                if keys:
                    rows.append(_pair_row(a, b, [by_method[a][k] for k in keys], [by_method[b][k] for k in keys]))
        if rows:
            blocks[block] = {"tests": holm(rows, ALPHA), "alpha": ALPHA, "rows": rows}
    return blocks


def success_by_world(trials: list[dict]) -> dict:
    """{world: {"level", "methods": {method: {"success", "trials", "success_of"}}}} for the trials that name
    their world (worlds and methods in first-seen order)."""
    out: dict[str, dict] = {}
    for t in trials:
        if t.get("world") is None:
            continue
        world = out.setdefault(t["world"], {"level": t["level"], "methods": {}})
        cell = world["methods"].setdefault(t["method"], {"success": 0, "trials": 0})
        cell["success"] += int(bool(t["success"]))
        cell["trials"] += 1
    for world in out.values():
        for cell in world["methods"].values():
            cell["success_of"] = f"{cell['success']}/{cell['trials']}"
    return out


def navigation_summary(trials: list[dict]) -> dict:
    """navigation.json's tables: ``table`` over every trial ({level: {method: row}}), ``planning`` per method,
    ``pairs`` (``paired_outcomes``) and ``by_world`` (``success_by_world``) when trials name their world and,
    when trials carry a robot, ``robots`` (their labels, first-seen) and ``by_robot`` ({robot: table})."""
    summary = {"table": navigation_table(trials), "planning": planning(trials)}
    pairs, by_world = paired_outcomes(trials), success_by_world(trials)
    if pairs:
        summary["pairs"] = pairs
    if by_world:
        summary["by_world"] = by_world
    labels = robot_labels(trials)
    robots = list(dict.fromkeys(lb for lb in labels if lb is not None))
    if robots:
        summary["robots"] = robots
        summary["by_robot"] = {r: navigation_table([t for t, lb in zip(trials, labels) if lb == r]) for r in robots}
    return summary


def table_markdown(table: dict) -> str:
    """The table as Markdown: one row per (level, method): success with its 95 % interval, time [s], the paper's
    roll and pitch [deg], planning ms per step and failures."""
    def pm(s):
        if s is None or s.get("mean") is None:
            return "--"
        return f"{s['mean']:.1f}" + ("" if s.get("std") is None else f" ± {s['std']:.1f}")

    lines = ["| level | method | success [95% CI] | time [s] | roll [deg] | pitch [deg] | plan [ms] | failures |",
             "|---|---|---|---|---|---|---|---|"]
    for level, rows in table.items():
        for method, r in rows.items():
            ci = r["success_ci"]
            plan = "--" if r["plan_ms"] is None else f"{r['plan_ms']:.0f}"
            failures = ", ".join(f"{cause} {count}" for cause, count in r["failures"].items()) or "none"
            lines.append(f"| {level} | {method} | {r['success_of']} [{100 * ci['lo']:.0f}, {100 * ci['hi']:.0f}]% | "
                         f"{pm(r['time_s'])} | {pm(r['roll_deg_trials'])} | {pm(r['pitch_deg_trials'])} | {plan} | "
                         f"{failures} |")
    return "\n".join(lines)



def pairs_markdown(pairs: dict) -> str:
    """``paired_outcomes`` as Markdown: a row per block and pair of methods, with the block's number of tests."""
    lines = ["| block (tests) | A | B | paired | both | only A | only B | neither | McNemar p | Holm 5 % |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for block, family in pairs.items():
        for r in family["rows"]:
            lines.append(f"| {block} ({family['tests']}) | {r['a']} | {r['b']} | {r['paired']} | {r['both']} | "
                         f"{r['only_a']} | {r['only_b']} | {r['neither']} | {r['p']:.3g} | "
                         f"{'yes' if r['holm'] else 'no'} |")
    return "\n".join(lines)


def by_world_markdown(by_world: dict) -> str:
    """``success_by_world`` as Markdown: a row per world, a column per method (k/N)."""
    methods = list(dict.fromkeys(m for w in by_world.values() for m in w["methods"]))
    lines = ["| world | level | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for name, w in by_world.items():
        cells = [w["methods"][m]["success_of"] if m in w["methods"] else "--" for m in methods]
        lines.append(f"| {name} | {w['level']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
