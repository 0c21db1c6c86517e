"""The tables of results.json: per label and level, mean, spread and count over seeds x worlds.

Per label: the adapted and the prior MSE (also per DoF, the paper's physical
table), the rollout loss, the one-step RMSE per DoF, the error against the step, adaptation time and steps,
the buffer size sweep; per label against the VA with the same input (``va``, ``va-vel``, ``va-hist``;
:func:`va_anchor`) and, streaming, against that VA's recursive least squares (``va-hist-rls``), per adapted
label against its own unadapted prior, and per ``-hist`` label against its ``-vel`` counterpart
(``paired_vs_vel``: what the command history adds), paired differences per world (averaged over the seeds
both have) with a 95% t interval and its p value; each of those tables is one family of Holm's correction
(``holm`` on every entry, ``intervals`` the count); the ablation table over the seeds every ``va`` variant
has.
"""

from __future__ import annotations

import numpy as np

from ..models.baselines.bicycle import REFERENCE
from ..worlds.world import LEVELS
from .protocol import EvalWorld
from .statistics import holm, paired, summary

HISTORY, VELOCITY = "-hist", "-vel"
"""the registry's suffixes of the command-history and the motion-only inputs (``models.registry``)"""
RLS = "-rls"
"""the streaming label suffix of VA-double-dagger (recursive least squares, ``streaming.STREAM_MODES``)"""
TUNED = "-tuned"
VA = "va"


def va_anchor(label: str, labels, mode: str = "") -> str | None:
    """The VA ``label`` is paired against: the VA with the same input (``va-hist`` for ``mlp-hist-tuned``,
    ``va-vel`` for ``node-vel``; the inputs are the registry's suffixes, a method's gain then never being its
    input's), else the paper's ``va``; the VA of an input (``va-vel``, ``va-hist``), the bicycle and every label
    whose input's VA is absent against ``va``. ``mode`` (``-rls``): that VA's label in that streaming mode
    (``va-hist-rls``). A VA evaluated only in its tuned configuration (``evaluate --no-paper``) stands in for
    its paper one (``va-hist-tuned``, ``va-hist-tuned-rls``). None when none is present but ``label`` itself."""
    parts = label.split("-")
    same_input = next((f"{VA}-{s}" for s in (HISTORY[1:], VELOCITY[1:]) if s in parts[1:]), None)
    for base in ([same_input] if same_input else []) + [VA]:
        for candidate in (base + mode, base + TUNED + mode):
            if candidate in labels:
                if candidate != label:
                    return candidate
                break
    return None


def _paired(per_world: dict, label: str, anchor: str, levels: dict[str, list[str]]) -> dict:
    """level -> paired interval of (``label`` - ``anchor``) over the level's worlds (each world's mean over the
    seeds both have; the bicycle, one seed, against every seed of the anchor)."""
    def world_mean(name, seeds, of):
        return float(np.mean([per_world[of][s][name]["mse"] for s in seeds]))
    common = [s for s in per_world[anchor] if s in per_world[label]]
    reference = label.split("-")[0] == REFERENCE
    ours, theirs = (common, common) if common and not reference else (per_world[label], per_world[anchor])
    return {lv: paired([world_mean(n, ours, label) - world_mean(n, theirs, anchor) for n in names])
            for lv, names in levels.items()}


def _history_pairs(per_world: dict, levels: dict[str, list[str]]) -> dict:
    """label -> level -> paired interval of (a ``-hist`` label - its ``-vel`` counterpart, the same label with
    ``-vel`` for ``-hist``): what the command history adds to each method, the motion input being the same."""
    return {label: _paired(per_world, label, label.replace(HISTORY, VELOCITY, 1), levels) for label in per_world
            if HISTORY in label and label.replace(HISTORY, VELOCITY, 1) in per_world}


def aggregate(per_world: dict, worlds: list[EvalWorld], sweep: tuple[int, ...]) -> dict:
    world_level = {w.name: w.level for w in worlds}  # a world once, however many problems it has
    levels = {lv: [n for n, level in world_level.items() if level == lv] for lv in LEVELS}
    levels = {lv: ns for lv, ns in levels.items() if ns} | {"all": list(world_level)}
    out = {k: {} for k in ("mse", "mse_prior", "loss", "mse_per_dof", "mse_per_dof_prior", "mse_per_dof_one_step",
                           "error_vs_step", "adapt_s",
                           "adapt_steps", "adapt_steps_run", "paired_vs_va", "paired_vs_prior", "examples_sweep")}
    for label, seeds in per_world.items():
        def units(names, get):
            return [get(seeds[s][n]) for s in seeds for n in names]
        for key, get in (("mse", lambda r: r["mse"]), ("mse_prior", lambda r: r["prior"]["mse"]),
                         ("loss", lambda r: r["loss"])):
            out[key][label] = {lv: summary(units(names, get)) for lv, names in levels.items()}
        for key, get in (("mse_per_dof", lambda r: r["mse_dof"]),
                         ("mse_per_dof_prior", lambda r: r["prior"]["mse_dof"])):
            out[key][label] = {lv: np.mean(units(names, get), 0).tolist() for lv, names in levels.items()}
        out["mse_per_dof_one_step"][label] = {
            lv: np.mean(units(names, lambda r: r["one_step_rmse"]), 0).tolist() for lv, names in levels.items()}
        out["error_vs_step"][label] = {lv: {
            q: {"mean": np.mean(units(names, lambda r: r[q]), 0).tolist(),
                "std": np.std(units(names, lambda r: r[q]), 0).tolist()} for q in ("pos_err_m", "ang_err_rad")}
            for lv, names in levels.items()}
        out["adapt_s"][label] = summary(units(levels["all"], lambda r: r["adapt_s"]))
        out["adapt_steps"][label] = summary(units(levels["all"], lambda r: r["adapt_steps"]))
        out["adapt_steps_run"][label] = summary(units(levels["all"], lambda r: r["adapt_steps_run"]))
        if sweep and all("sweep" in row for rows in seeds.values() for row in rows.values()):
            out["examples_sweep"][label] = {
                lv: {str(m): float(np.mean(units(names, lambda r: r["sweep"][str(m)]))) for m in sweep}
                for lv, names in levels.items()}
    anchors = {label: va_anchor(label, per_world) for label in per_world}
    out["paired_vs_va"] = {label: _paired(per_world, label, anchor, levels) for label, anchor in anchors.items()
                           if anchor is not None}
    out["paired_vs_va_anchor"] = {label: anchor for label, anchor in anchors.items() if anchor is not None}
    rls = {label: va_anchor(label, per_world, RLS) for label in per_world}
    if any(label.endswith(RLS) for label in per_world):
        out["paired_vs_rls"] = {label: _paired(per_world, label, anchor, levels) for label, anchor in rls.items()
                                if anchor is not None}
        out["paired_vs_rls_anchor"] = {label: anchor for label, anchor in rls.items() if anchor is not None}
    history = _history_pairs(per_world, levels)
    if history:
        out["paired_vs_vel"] = history
    for label, seeds in per_world.items():
        diffs = {n: float(np.mean([seeds[s][n]["mse"] - seeds[s][n]["prior"]["mse"] for s in seeds]))
                 for n in levels["all"]}
        if label.split("-")[0] != REFERENCE and any(d != 0.0 for d in diffs.values()):  # a model that adapts
            out["paired_vs_prior"][label] = {lv: paired([diffs[n] for n in names]) for lv, names in levels.items()}
    out["intervals"] = {key: holm(d for by_level in out[key].values() for d in by_level.values())
                        for key in ("paired_vs_va", "paired_vs_prior", "paired_vs_vel", "paired_vs_rls")
                        if key in out}
    variants = [label for label in per_world if label.startswith("va")]
    seeds = [s for s in per_world[variants[0]] if all(s in per_world[v] for v in variants)] if variants else []
    out["ablation_seeds"] = seeds
    out["ablation"] = {label: {lv: summary([per_world[label][s][n]["mse"] for s in seeds for n in names])
                               for lv, names in levels.items()} for label in variants} if seeds else {}
    return out
