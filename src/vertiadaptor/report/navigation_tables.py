"""The navigation table from DIR/navigation.json (``vertiadaptor navigate``), read tolerantly.

The paper's layout: per level and method, success out of N trials, traversal
time, roll and pitch. The report takes the first of ``TABLE_KEYS`` that holds
a two-level mapping, ``{level: {method: stats}}`` or ``{method: {level:
stats}}`` (told apart by the level names) -- ``navigate.table.navigation_table``
writes the first; failing that, it counts successes out of the ``trials``
list (entries with ``method``, ``level``, ``success``). Whatever statistics an
entry holds are shown: numbers, ``{mean, std}`` summaries, counts by name
(``{"timeout": 2}``) and strings.
"""

from __future__ import annotations

from ..worlds.world import LEVELS
from .document import Table, table
from .numbers import MISSING, format_value, summary

TABLE_KEYS = ("table", "summary", "per_level", "levels", "results")
SUCCESS_KEYS = ("success", "successes", "succeeded", "success_count")
COUNT_KEYS = ("trials", "n", "N", "n_trials", "total")
SHOWN_AS_SUCCESS = ("success_of",)
"""keys that repeat the success column (``"s/N"``)"""
PREFERRED = ("time_s", "time", "traversal_time_s", "roll", "roll_deg", "roll_rad", "pitch", "pitch_deg", "pitch_rad",
             "plan_ms", "failures")
HEADERS = {"time_s": "time [s]", "traversal_time_s": "traversal time [s]", "roll_deg": "roll [°]",
           "pitch_deg": "pitch [°]", "roll_rad": "roll [rad]", "pitch_rad": "pitch [rad]", "plan_ms": "planning [ms]"}
"""column headers of the statistics with a unit in their name (others are headed by their key)"""


def _cell(value):
    """A statistic as a table cell: a number or ``{mean, std}`` summary as such, counts by name as text."""
    if isinstance(value, dict) and "mean" in value:
        return summary(value)
    if isinstance(value, dict):
        return ", ".join(f"{k} {_text(v)}" for k, v in value.items()) or MISSING
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (int, float)):
        return value
    return value if isinstance(value, str) else None


def _text(value) -> str:
    cell = _cell(value)
    return cell if isinstance(cell, str) else format_value(cell)


def _grid(nav: dict) -> dict[tuple[str, str], dict] | None:
    """(level, method) -> stats, from the first table-like entry."""
    for key in TABLE_KEYS:
        outer = nav.get(key)
        if not isinstance(outer, dict) or not outer or not all(
                isinstance(v, dict) and all(isinstance(s, dict) for s in v.values()) for v in outer.values()):
            continue
        level_major = set(outer) <= {*LEVELS, "all"}
        return {((a, b) if level_major else (b, a)): stats for a, inner in outer.items() for b, stats in inner.items()}
    return None


def _from_trials(nav: dict) -> dict[tuple[str, str], dict] | None:
    trials = [t for t in nav.get("trials", []) if isinstance(t, dict) and "method" in t and "level" in t]
    if not trials:
        return None
    grid: dict[tuple[str, str], dict] = {}
    for t in trials:
        stats = grid.setdefault((str(t["level"]), str(t["method"])), {"success": 0, "trials": 0})
        stats["trials"] += 1
        stats["success"] += int(bool(t.get("success")))
    return grid


def navigation_table(nav: dict) -> Table | None:
    grid = _grid(nav) or _from_trials(nav)
    if not grid:
        return None
    order = {lv: i for i, lv in enumerate((*LEVELS, "all"))}
    keys = sorted(grid, key=lambda lm: (order.get(lm[0], len(order)), lm[0]))
    fields = list(dict.fromkeys(f for stats in grid.values() for f in stats
                                if f not in SUCCESS_KEYS + COUNT_KEYS + SHOWN_AS_SUCCESS
                                and not isinstance(stats[f], list)))
    fields.sort(key=lambda f: PREFERRED.index(f) if f in PREFERRED else len(PREFERRED))
    rows = []
    for level, method in keys:
        stats = grid[level, method]
        success = next((stats[k] for k in SUCCESS_KEYS if k in stats), None)
        count = next((stats[k] for k in COUNT_KEYS if k in stats), None)
        shown = f"{_text(success)}/{_text(count)}" if success is not None and count is not None else _cell(success)
        rows.append([level, method, shown, *(_cell(stats.get(f)) for f in fields)])
    header = ["level", "method", "success", *(HEADERS.get(f, f) for f in fields)]
    return table("navigation", "Navigation on unseen worlds", header, rows,
                 "From navigation.json (vertiadaptor navigate): success out of N trials, then every statistic "
                 "the file gives per level and method.")
