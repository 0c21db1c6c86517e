"""The paper's navigation table from trial records: per level and method, success out of N, time, roll, pitch.

Per (level, method), over its trials:

* ``success`` / ``trials`` (and ``"s/N"`` as the paper prints it), failures counted by cause;
* ``time_s``: mean and std (ddof 1) of the traversal time over the *successful* trials (None without one);
* ``roll_deg`` / ``pitch_deg``: mean and std of |roll| / |pitch| over every pose driven in the trials
  (pooled from each trial's mean, std and pose count, so exactly the statistics of the concatenated
  poses), in degrees;
* ``plan_ms``: mean wall time of a planning step over every step of the trials.
"""

from __future__ import annotations

import math

import numpy as np

from ..worlds.world import LEVELS


def pooled(stats: list[dict]) -> dict:
    """Mean and population std of the union of samples given per part as {"mean", "std", "n"}."""
    n = np.array([s["n"] for s in stats], float)
    if n.sum() == 0:
        return {"mean": None, "std": None, "n": 0}
    m = np.array([s["mean"] for s in stats])
    sd = np.array([s["std"] for s in stats])
    mean = float((n * m).sum() / n.sum())
    var = float((n * (sd ** 2 + m ** 2)).sum() / n.sum() - mean ** 2)
    return {"mean": mean, "std": math.sqrt(max(var, 0.0)), "n": int(n.sum())}


def _degrees(s: dict) -> dict:
    return {k: (math.degrees(v) if k != "n" and v is not None else v) for k, v in s.items()}


def method_row(trials: list[dict]) -> dict:
    """The table cell of one method on one level (module docstring)."""
    times = [t["time_s"] for t in trials if t["success"]]
    failures: dict[str, int] = {}
    for t in trials:
        if not t["success"]:
            failures[t["failure"]] = failures.get(t["failure"], 0) + 1
    steps = sum(t["plan_ms"]["steps"] for t in trials)
    wins = len(times)
    return {
        "success": wins, "trials": len(trials), "success_of": f"{wins}/{len(trials)}",
        "time_s": None if not times else {"mean": float(np.mean(times)),
                                          "std": float(np.std(times, ddof=1)) if wins > 1 else 0.0, "n": wins},
        "roll_deg": _degrees(pooled([t["abs_roll_rad"] for t in trials])),
        "pitch_deg": _degrees(pooled([t["abs_pitch_rad"] for t in trials])),
        "plan_ms": (sum(t["plan_ms"]["mean"] * t["plan_ms"]["steps"] for t in trials) / steps) if steps else None,
        "failures": failures,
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


def table_markdown(table: dict) -> str:
    """The table as Markdown: one row per (level, method): success, time [s], |roll| and |pitch| [deg]."""
    def pm(s):
        return "--" if s is None or s.get("mean") is None else f"{s['mean']:.1f} ± {s['std']:.1f}"

    lines = ["| level | method | success | time [s] | roll [deg] | pitch [deg] |", "|---|---|---|---|---|---|"]
    for level, rows in table.items():
        for method, r in rows.items():
            lines.append(f"| {level} | {method} | {r['success_of']} | {pm(r['time_s'])} | {pm(r['roll_deg'])} | "
                         f"{pm(r['pitch_deg'])} |")
    return "\n".join(lines)
