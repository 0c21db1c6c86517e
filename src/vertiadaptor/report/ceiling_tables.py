"""The adaptation ceiling's table, from the ceiling.json of ``vertiadaptor ceiling`` beside an evaluation."""

from __future__ import annotations

from .document import Table, table
from .numbers import Diff

SOURCE_HEADERS = {"prior": "prior", "buffer": "buffer (VA*)", "buffer-rollout": "buffer, rollout fit",
                  "episode": "whole buffer drive", "rls": "RLS along the drive (VA‡)",
                  "queries-one-step": "one-step fit on the queries", "queries-rollout": "rollout fit on the queries",
                  "ceiling": "ceiling", "path-ceiling": "path ceiling (at RLS's rate)"}
DOFS = ("x [m²]", "y [m²]", "z [m²]", "roll [rad²]", "pitch [rad²]", "yaw [rad²]")


def _source_header(source: str) -> str:
    if source.startswith("recent-"):
        return f"last {source.removeprefix('recent-')} before each query"
    return SOURCE_HEADERS.get(source, source)


def _diff(d: dict | None) -> Diff | None:
    return None if d is None else Diff(d["mean"], *d["ci95"])


def ceiling_table(ceiling: dict, key: str = "ceiling", title_prefix: str = "") -> Table:
    """Per level: the MSE of every coefficient source, the share of the prior -> ceiling gap the buffer closes,
    and the paired intervals of buffer - prior, buffer - midpoint and RLS - buffer over worlds."""
    sources = ceiling["sources"]
    rows = []
    for level, mse in ceiling["mse"].items():
        closed = ceiling["buffer_gap_closed"].get(level)
        in_sample = (ceiling.get("queries_gap_closed") or {}).get(level, {}).get("queries-rollout")
        pair = ceiling["paired"].get(level, {})
        rows.append([level, *(mse.get(s) for s in sources), None if closed is None else 100 * closed,
                     None if in_sample is None else 100 * in_sample,
                     _diff(pair.get("buffer_minus_prior")), _diff(pair.get("buffer_minus_midpoint")),
                     _diff(pair.get("rls_minus_buffer")), ceiling["worlds"].get(level), ceiling["units"].get(level)])
    runs = len(ceiling["runs"])
    note = (f"{ceiling['horizon']}-step rollout MSE on the query windows ({ceiling['protocol']} protocol, buffer "
            f"{ceiling['examples']} transitions) of {runs} VA run{'s' if runs > 1 else ''} with the coefficients "
            "of each source, mean over runs × problems (units). Ceiling: L-BFGS on the scored MSE of the query "
            "windows themselves (in-sample: the best one coefficient vector per problem, never a result). Gap "
            "closed: (prior − buffer) / (prior − ceiling) of the means; in-sample: the same of the rollout fit on the "
            "queries (Levenberg-Marquardt on the scored windows from their one-step fit). Paired: 95% t interval over worlds (each "
            "the mean over its units); buffer − prior below zero: adaptation helps; buffer − midpoint below zero: "
            "the buffer closes more than half of the gap, midpoint = (prior + ceiling) / 2; RLS − buffer below "
            "zero: recursive least squares along the query's drive (causal) beats the one buffer solve.")
    return table(key, f"{title_prefix}Adaptation ceiling: VA's MSE per coefficient source",
                 ["level", *map(_source_header, sources), "gap closed [%]", "in-sample rollout fit [%]",
                  "buffer − prior [95% CI]",
                  "buffer − midpoint [95% CI]", "RLS − buffer [95% CI]", "worlds", "units"], rows, note)


def ceiling_dof_table(ceiling: dict, key: str = "ceiling_dof", title_prefix: str = "") -> Table | None:
    """Every source's MSE per DoF over all worlds (the paper's per-DoF layout); None for a file without it."""
    dofs = (ceiling.get("mse_dof") or {}).get("all")
    if not dofs:
        return None
    rows = [[_source_header(s), *dofs[s], sum(dofs[s]) / 6] for s in ceiling["sources"] if s in dofs]
    return table(key, f"{title_prefix}Adaptation ceiling per DoF (all test worlds)", ["coefficients", *DOFS, "MSE"],
                 rows, "The sources of the table above, MSE per DoF of the same rollouts; MSE: the mean of the six.")


def coefficient_spread_table(ceiling: dict, key: str = "coefficient_spread", title_prefix: str = "") -> Table | None:
    """Per run: the variance of the buffer's coefficients between the drives of a world against between worlds
    (``coefficient_spread`` of ceiling.json); None for a file without it."""
    spread = ceiling.get("coefficient_spread")
    if not spread:
        return None
    rows = [[run.rstrip("/").rsplit("/", 1)[-1], v["between_drives"], v["between_worlds"],
             v["between_drives"] / v["between_worlds"] if v["between_worlds"] > 0 else None, v["worlds"], v["drives"]]
            for run, v in spread["per_run"].items()]
    rows.append(["mean over runs", spread["between_drives"], spread["between_worlds"], spread["ratio"], None, None])
    return table(key, f"{title_prefix}Where the adapted coefficients vary: between drives against between worlds",
                 ["run", "between drives of a world", "between worlds", "ratio", "worlds", "drives"], rows,
                 "Variance of the buffer's least-squares coefficients (summed over the k bases): between the drives "
                 "of one world, each the buffer of one problem (mean over worlds), and between the worlds' mean "
                 "coefficients (each world its own robot in a robot-family store). A ratio near or above one: the "
                 "solve fits the drive's command history, not the robot and the terrain.")
