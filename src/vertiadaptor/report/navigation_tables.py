"""The navigation table from DIR/navigation.json (``vertiadaptor navigate``), read tolerantly, in the paper's layout.

The paper's layout ("Simulated Navigation Performance"): per level a block of rows (success, traversal time,
roll, pitch, then planning time and failures), one column per method. Success is ``k/N [lo, hi]``: the
Wilson 95 % score interval of the success rate in percent (the file's ``success_ci``, else computed from k
and N). With trials of several robots (``by_robot``) there is one table per robot.

The report takes the first of ``TABLE_KEYS`` that holds a two-level mapping, ``{level: {method: stats}}``
or ``{method: {level: stats}}`` (told apart by the level names) -- ``navigate.table.navigation_summary``
writes the first; failing that, it counts successes out of the ``trials`` list (entries with ``method``,
``level``, ``success``). Whatever statistics an entry holds are shown: numbers, ``{mean, std}`` summaries,
counts by name (``{"timeout": 2}``) and strings.

Beside it, when the file holds them: the paired comparison of every two methods on the trials both drove
(``pairs``: per block, a level or all levels, the both / only A / only B / neither counts and the exact McNemar
p with Holm's verdict within the block; the table says how many tests each block and the whole table hold)
and each method's successes per world (``by_world``).
"""

from __future__ import annotations

import re

from ..evaluate.statistics import wilson
from ..worlds.world import LEVELS
from .document import Table, table
from .numbers import MISSING, finite, format_value, setting, span, summary

TABLE_KEYS = ("table", "summary", "per_level", "levels", "results")
SUCCESS_KEYS = ("success", "successes", "succeeded", "success_count")
COUNT_KEYS = ("trials", "n", "N", "n_trials", "total")
SHOWN_AS_SUCCESS = ("success_of", "success_rate", "success_ci")
"""keys that repeat the success row (``"k/N"``, the rate and its interval)"""
IN_THE_NOTE = ("plan_ms_max",)
"""statistics the caption gives per method (``planning``) instead of a row per level"""
PREFERRED = ("time_s", "time", "traversal_time_s", "roll_deg_trials", "pitch_deg_trials", "roll", "roll_deg",
             "roll_rad", "pitch", "pitch_deg", "pitch_rad", "plan_ms", "failures")
HEADERS = {"time_s": "time [s]", "traversal_time_s": "traversal time [s]", "roll_deg_trials": "roll [°]",
           "pitch_deg_trials": "pitch [°]", "roll_deg": "roll [°]", "pitch_deg": "pitch [°]",
           "roll_rad": "roll [rad]", "pitch_rad": "pitch [rad]", "plan_ms": "planning [ms/step]"}
"""row labels of the statistics with a unit in their name (others are labelled by their key)"""
EVERY_STEP = {"roll_deg": "roll, every step [°]", "pitch_deg": "pitch, every step [°]"}
"""labels of the pooled angles beside the paper's per-trial ones"""
NOTES = {
    "time_s": "Time: mean ± sd (ddof 1) of the traversal time over the successful trials.",
    "roll_deg_trials": "Roll, pitch (the paper's): each successful trial's mean |angle| over its driven steps, "
                       "mean ± sd (ddof 1) over those trials; – without a success, no ± with one.",
    "roll_deg": "Every step: |angle| pooled over every driven step of every trial, failed ones included "
                "(population sd).",
    "plan_ms": "Planning: wall time of a planning step, mean over every step of the trials.",
    "failures": "Failures: the failed trials by cause.",
}
"""what a statistic of ``navigate`` is, said in the caption when the table shows it"""


TIMING = {
    "realtime": "Timing realtime: the simulator drives on while the planner thinks; a plan applies after its compute "
                "time rounded up to whole 0.1 s control periods, the car executing the previous plan meanwhile.",
    "wait": "Timing wait: simulated time stands still while the planner thinks.",
}
"""what the trials' timing (``settings.trial.timing``; wait for files without one) says in the caption"""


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


def _two_level(outer) -> dict[tuple[str, str], dict] | None:
    """(level, method) -> stats of a two-level mapping, either way round; None for anything else."""
    if not isinstance(outer, dict) or not outer or not all(
            isinstance(v, dict) and all(isinstance(s, dict) for s in v.values()) for v in outer.values()):
        return None
    level_major = set(outer) <= {*LEVELS, "all"}
    return {((a, b) if level_major else (b, a)): stats for a, inner in outer.items() for b, stats in inner.items()}


def _grid(nav: dict) -> dict[tuple[str, str], dict] | None:
    """(level, method) -> stats, from the first table-like entry."""
    return next((g for g in (_two_level(nav.get(key)) for key in TABLE_KEYS) if g), None)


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


def _success(stats: dict | None):
    """``k/N [lo, hi]`` (Wilson 95 %, percent), ``k/N`` when no interval can be had, the success alone without N."""
    if stats is None:
        return None
    k = next((stats[key] for key in SUCCESS_KEYS if key in stats), None)
    n = next((stats[key] for key in COUNT_KEYS if key in stats), None)
    if k is None or n is None:
        return _cell(k)
    ci = stats.get("success_ci")
    if isinstance(ci, dict) and finite(ci.get("lo")) and finite(ci.get("hi")):
        lo, hi = ci["lo"], ci["hi"]
    elif isinstance(k, int) and isinstance(n, int) and 0 <= k <= n and n >= 1:
        lo, hi = wilson(k, n)
    else:
        return f"{_text(k)}/{_text(n)}"
    return f"{_text(k)}/{_text(n)} {span(100 * lo, 100 * hi)}"


def _statistic(stats: dict | None, field: str):
    if stats is None:
        return None
    if field == "failures" and stats.get(field) == {}:
        return "none"
    return _cell(stats.get(field))


def _note(fields: list[str], nav: dict) -> str:
    parts = ["From navigation.json (vertiadaptor navigate), the paper's layout: a block of rows per level, a column "
             "per method. Success: successful trials k of N with the Wilson 95 % score interval of the success "
             "rate, in percent."]
    parts += [text for field, text in NOTES.items() if field in fields]
    mppi = (nav.get("settings") or {}).get("mppi")
    if isinstance(mppi, dict) and "samples" in mppi:
        sigma = mppi.get("noise_sigma")
        sigma = ", ".join(setting(v) for v in sigma) if isinstance(sigma, list) else setting(sigma)
        parts.append(f"MPPI: K = {setting(mppi['samples'])} samples, H = {setting(mppi.get('horizon'))} steps, "
                     f"λ = {setting(mppi.get('temperature'))}, noise σ = ({sigma}) (steer, speed m/s), smoothing "
                     f"{setting(mppi.get('smoothing'))}{', bf16 rollouts' if mppi.get('precision') == 'bf16' else ''}.")
    trial = (nav.get("settings") or {}).get("trial")
    timing = trial.get("timing", "wait") if isinstance(trial, dict) else None
    if timing in TIMING:
        budget = trial.get("budget_ms")
        parts.append(TIMING[timing] + ("" if budget is None else
                                       f" MPPI's K sized to a planning budget of {setting(budget)} ms per method."))
    plan = nav.get("planning")
    if isinstance(plan, dict) and plan:
        shown = [f"{m} {format_value(p.get('mean'))} / {format_value(p.get('max'))}" for m, p in plan.items()
                 if isinstance(p, dict)]
        robots = nav.get("by_robot")
        pooled = "every level and robot" if isinstance(robots, dict) and len(robots) > 1 else "every level"
        parts.append(f"Planning per step over {pooled} (mean / longest, ms): {', '.join(shown)}.")
        misses = [f"{m} {p['deadline_misses']} of {p.get('steps')}" for m, p in plan.items()
                  if isinstance(p, dict) and "deadline_misses" in p]
        if misses:
            parts.append(f"Plans that took longer than one control period: {', '.join(misses)}.")
    return " ".join(parts)


def _paper_table(grid: dict[tuple[str, str], dict], key: str, title: str, nav: dict, robot: str | None) -> Table:
    order = {lv: i for i, lv in enumerate((*LEVELS, "all"))}
    cells = sorted(grid, key=lambda lm: (order.get(lm[0], len(order)), lm[0]))
    levels = list(dict.fromkeys(lv for lv, _ in cells))
    methods = list(dict.fromkeys(m for _, m in cells))
    fields = list(dict.fromkeys(f for stats in grid.values() for f in stats
                                if f not in SUCCESS_KEYS + COUNT_KEYS + SHOWN_AS_SUCCESS + IN_THE_NOTE
                                and not isinstance(stats[f], list)))
    fields.sort(key=lambda f: PREFERRED.index(f) if f in PREFERRED else len(PREFERRED))
    labels = {f: (EVERY_STEP[f] if f in EVERY_STEP and f"{f}_trials" in fields else HEADERS.get(f, f)) for f in fields}
    rows = []
    for level in levels:
        rows.append([level, "success [95 % CI, %]", *(_success(grid.get((level, m))) for m in methods)])
        rows += [["", labels[f], *(_statistic(grid.get((level, m)), f) for m in methods)] for f in fields]
    note = _note(fields, nav) + (f" Robot: {robot}." if robot else "")
    return table(key, title, ["level", "metric", *methods], rows, note)


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "robot"


def _paper_tables(nav: dict) -> list[Table]:
    by_robot = nav.get("by_robot")
    if isinstance(by_robot, dict) and len(by_robot) > 1:
        grids = {robot: _two_level(t) for robot, t in by_robot.items()}
        if all(grids.values()):
            return [_paper_table(g, f"navigation-{_slug(robot)}", f"Navigation on unseen worlds, robot {robot}",
                                 nav, robot) for robot, g in grids.items()]
    grid = _grid(nav) or _from_trials(nav)
    if not grid:
        return []
    robots = nav.get("robots")
    robot = robots[0] if isinstance(robots, list) and len(robots) == 1 else None
    return [_paper_table(grid, "navigation", "Navigation on unseen worlds", nav, robot)]


PAIR_COUNTS = ("paired", "both", "only_a", "only_b", "neither")


def _pairs_table(nav: dict) -> Table | None:
    """The paired comparison (``pairs``: {block: {tests, alpha, rows}}); None when the file has none."""
    pairs = nav.get("pairs")
    if not isinstance(pairs, dict):
        return None
    families = {b: f for b, f in pairs.items() if isinstance(f, dict) and isinstance(f.get("rows"), list)}
    rows = [[block, r.get("a"), r.get("b"), *(r.get(k) for k in PAIR_COUNTS), r.get("p"),
             "yes" if r.get("holm") else "no"]
            for block, f in families.items() for r in f["rows"] if isinstance(r, dict)]
    if not rows:
        return None
    tests = {b: f.get("tests", len(f["rows"])) for b, f in families.items()}
    alpha = next((f["alpha"] for f in families.values() if finite(f.get("alpha"))), 0.05)
    note = (f"Every two methods on the trials both drove, paired by world, route and robot: trials both reached the "
            f"goal in, only A, only B, neither. p: the exact McNemar test (two-sided binomial on the only-A and "
            f"only-B counts). Holm: whether the difference survives Holm's correction at {setting(alpha)} within "
            f"its block. The table holds {sum(tests.values())} tests "
            f"({', '.join(f'{b} {n}' for b, n in tests.items())}); no claim is made across blocks, and routes of "
            f"one world share their terrain (see the successes per world).")
    return table("navigation-pairs", "Navigation: paired success of every two methods",
                 ["block", "A", "B", "paired", "both", "only A", "only B", "neither", "McNemar p", "Holm"], rows, note)


def _by_world_table(nav: dict) -> Table | None:
    """Successes per world and method (``by_world``); None when the file has none."""
    by_world = nav.get("by_world")
    if not isinstance(by_world, dict) or not by_world:
        return None
    worlds = {w: v for w, v in by_world.items() if isinstance(v, dict) and isinstance(v.get("methods"), dict)}
    methods = list(dict.fromkeys(m for v in worlds.values() for m in v["methods"]))
    rows = [[w, v.get("level"), *(_success(v["methods"].get(m)) for m in methods)] for w, v in worlds.items()]
    note = "Successful trials k of N per world (its routes, every robot), with the Wilson 95 % interval in percent."
    return table("navigation-worlds", "Navigation: success per world", ["world", "level", *methods], rows, note)


def navigation_tables(nav: dict) -> list[Table]:
    """The navigation table(s) of a navigation file: one per robot when ``by_robot`` holds several, else one
    (key ``navigation``), then the paired comparison and the successes per world when the file holds them; none
    when the file holds no table and no trials."""
    tables = _paper_tables(nav)
    if not tables:
        return []
    return tables + [t for t in (_pairs_table(nav), _by_world_table(nav)) if t is not None]
