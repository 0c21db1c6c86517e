"""The report's tables, each built from the results file (and the optional inputs) alone.

Methods are results labels (docs/evaluation.md): ``va``, its ablations
(``va-fixed``, ``va-nosem``, ...), the baselines in the paper's configuration
(``mlp``, ``node``, ``maml``) and tuned (``<label>-tuned``), the reference
``bicycle``; the tables name them as labels.py does (``VA``, ``NODE (paper)``,
``NODE (tuned)``, ...). Cells are raw values, formatted a column at a time
(numbers.py).
"""

from __future__ import annotations

from ..control import DT_S
from ..models.baselines.bicycle import REFERENCE
from ..worlds.world import LEVELS
from .document import Table, marker, table
from .labels import CAPACITY_MATCHED, TUNED, configuration, is_baseline, marked_names, method_of, name, settings
from .numbers import MISSING, Bold, Diff, format_value, setting, summary

DOFS = ("x [m]", "y [m]", "z [m]", "roll [rad]", "pitch [rad]", "yaw [rad]")
MSE_DOFS = ("x [m²]", "y [m²]", "z [m²]", "roll [rad²]", "pitch [rad²]", "yaw [rad²]")
ERROR_STEPS = (1, 8, 16, 32, 64)
"""rollout steps the error-vs-step table shows (those within the results' max horizon)"""


def levels_of(results: dict) -> list[str]:
    """The levels the results hold, lowest first, then ``all``."""
    present = {lv for by_level in results["mse"].values() for lv in by_level}
    return [lv for lv in (*LEVELS, "all") if lv in present]


def figure_level(results: dict) -> str:
    """The level of the per-DoF and error-vs-step views: ``high`` as in the paper's Fig. 3, else ``all``."""
    return "high" if "high" in levels_of(results) else "all"


def accuracy_labels(results: dict) -> list[str]:
    """VA in its paper then tuned configuration, the capacity-matched reference, each baseline in its paper
    then tuned configuration, the bicycle."""
    labels = list(results["mse"])
    baselines = [lb for lb in labels if is_baseline(results, lb) and not lb.endswith(TUNED)]
    baselines += [lb for lb in labels if is_baseline(results, lb) and lb.endswith(TUNED)
                  and lb.removesuffix(TUNED) not in baselines]
    ordered = [lb for lb in ("va", f"va{TUNED}", CAPACITY_MATCHED) if lb in labels]
    for lb in baselines:
        ordered += [x for x in (lb, f"{lb}{TUNED}") if x in labels and x not in ordered]
    return ordered + [lb for lb in labels if lb == REFERENCE]


def _in_order(results: dict, labels) -> list[str]:
    """``labels`` in the accuracy table's order, the others after them."""
    first = [lb for lb in accuracy_labels(results) if lb in labels]
    return first + [lb for lb in labels if lb not in first]


def _variants_after_va(results: dict, labels) -> list[str]:
    """``labels`` in the accuracy table's order with VA's other variants (VA-nosem, VA-vel, ...) after VA's."""
    ordered = _in_order(results, labels)
    va = [lb for lb in ordered if method_of(results, lb).startswith("va")]
    return va + [lb for lb in ordered if lb not in va]


def best_baseline(results: dict) -> str | None:
    """The baseline label (either configuration) with the lowest MSE over all test worlds."""
    candidates = [lb for lb in accuracy_labels(results) if is_baseline(results, lb)]
    return min(candidates, key=lambda lb: results["mse"][lb].get("all", {}).get("mean", float("inf")),
               default=None)


def _level_cells(by_level: dict, levels: list[str], best: dict[str, str] | None = None,
                 label: str | None = None) -> list:
    cells = []
    for lv in levels:
        cell = summary(by_level.get(lv))
        cells.append(Bold(cell) if best is not None and best.get(lv) == label and cell is not None else cell)
    return cells


def _lowest(results: dict, key: str, labels: list[str], levels: list[str]) -> dict[str, str]:
    out = {}
    for lv in levels:
        scored = [(results[key][lb][lv]["mean"], lb) for lb in labels if lv in results[key].get(lb, {})]
        if scored:
            out[lv] = min(scored)[1]
    return out


def accuracy_table(results: dict) -> Table:
    levels = levels_of(results)
    labels = accuracy_labels(results)
    best = _lowest(results, "mse", labels, levels)
    prior = results.get("mse_prior", {})
    shown, footnotes = marked_names(results, labels, lambda lb: configuration(results, lb))
    rows = [[shown[lb], *_level_cells(results["mse"][lb], levels, best, lb),
             *(prior.get(lb, {}).get(lv, {}).get("mean") for lv in levels),
             results["mse"][lb].get("all", {}).get("n")] for lb in labels]
    horizon = results["protocol"].get("horizon", 8)
    return table("accuracy", f"Accuracy on unseen worlds: MSE of {horizon}-step open-loop rollouts",
                 ["method", *(f"MSE {lv}" for lv in levels), *(f"unadapted {lv}" for lv in levels), "n"], rows,
                 "Mean squared 6-DoF pose error (m² and rad² averaged, the paper's Table II quantity) over the "
                 f"first {horizon} steps, mean ± std over seeds × worlds (n); "
                 "'unadapted' is the same model before adaptation (its prior). Bold: lowest per level.", footnotes)


def protocol_text(results: dict) -> str:
    """The protocol in words: which driving adapts and which scores a model, where rollouts read the terrain."""
    p = results["protocol"]
    examples = p.get("examples", "?")
    if p.get("protocol") in ("same-drive", "streaming"):
        drive = (f"same-drive (each drive adapted on its first {examples} transitions and scored from every pose of "
                 f"its next {setting(p.get('score_seconds', '?'))} s, or of what it has when it ended earlier)")
        if p["protocol"] == "streaming":
            drive = ("streaming (" + drive[len("same-drive ("):-1] + "; each window scored by the model as it stands "
                     f"when the window starts: † re-adapted every {setting(p.get('stream_period_s', '?'))} s on the "
                     f"last {examples} transitions, ‡ recursive least squares after every transition, forgetting "
                     f"{setting(p.get('stream_forgetting', '?'))})")
    else:
        buffers = p.get("buffers", 1)  # files before the rotation: the first drive
        which = "every drive in turn" if buffers is None else \
            ("one drive" if buffers == 1 else f"each of the first {buffers} drives in turn")
        drive = (f"other-drive (adapted on the first {examples} transitions of {which}, scored on the world's "
                 "other drives)")
    return f"{drive}, terrain codes read at the {p.get('terrain_at', 'logged')} poses"


def per_dof_table(results: dict, level: str = "all") -> Table | None:
    """MSE per DoF of every label, adapted and unadapted, in the layout of the paper's physical-experiment table
    (None for a results file without ``mse_per_dof``)."""
    adapted, prior = results.get("mse_per_dof") or {}, results.get("mse_per_dof_prior") or {}
    labels = [lb for lb in _variants_after_va(results, adapted) if level in adapted[lb]]
    if not labels:
        return None
    lowest = [min(adapted[lb][level][i] for lb in labels) for i in range(6)]
    rows = []
    for lb in labels:
        dofs = adapted[lb][level]
        rows.append([name(results, lb), *(Bold(v) if v == low else v for v, low in zip(dofs, lowest)),
                     sum(dofs) / 6, results["mse"].get(lb, {}).get(level, {}).get("n")])
        unadapted = prior.get(lb, {}).get(level)
        if unadapted is not None and unadapted != dofs:
            rows.append([f"{name(results, lb)}, unadapted", *unadapted, sum(unadapted) / 6,
                         (results.get("mse_prior") or {}).get(lb, {}).get(level, {}).get("n")])
    horizon = results["protocol"].get("horizon", 8)
    return table("per_dof", f"MSE per DoF of {horizon}-step open-loop rollouts ({level} test worlds)",
                 ["method", *MSE_DOFS, "overall", "n"], rows,
                 f"Mean squared pose error per DoF over the first {horizon} steps ({horizon * DT_S:g} s) of each "
                 "rollout, in the paper's physical-experiment layout: x, y, z in m², roll, pitch, yaw in rad² (angle "
                 "errors wrapped); overall: the mean of the six (the accuracy table's MSE). Protocol: "
                 f"{protocol_text(results)}. Mean over {len(results['worlds'])} test worlds × each method's seeds "
                 "(n: seeds × worlds). 'unadapted': the same model before adaptation, left out where it equals the "
                 "adapted model (a model that is not adapted) or the file does not hold it. Bold: lowest per DoF "
                 "after adaptation.")


def _paired_rows(results: dict, key: str) -> tuple[list[str], list[list]]:
    """The levels and rows (name, a :class:`Diff` per level, worlds) of one paired table of results.json."""
    paired = results.get(key) or {}
    levels = [lv for lv in levels_of(results) if any(lv in p for p in paired.values())]
    rows = []
    for lb in _in_order(results, paired):
        cells = [None if (d := paired[lb].get(lv)) is None else Diff(d["mean"], *d["ci95"], d.get("holm", False))
                 for lv in levels]
        rows.append([name(results, lb), *cells, paired[lb].get("all", {}).get("n")])
    return levels, rows


def _family(results: dict, key: str) -> str:
    """How many intervals the table holds and which survive Holm's correction (files that say)."""
    n = (results.get("intervals") or {}).get(key)
    if n is None:
        return ""
    survive = sum(bool(d.get("holm")) for by_level in results[key].values() for d in by_level.values())
    return (f" The table holds {n} interval{'s' if n != 1 else ''}; * marks the {survive} whose difference "
            "survives Holm's correction over all of them (family-wise error 5%).")


def _paired_table(results: dict, key: str, table_id: str, title: str, note: str) -> Table | None:
    """One paired table of results.json (``key``), its note followed by the count of intervals it holds."""
    levels, rows = _paired_rows(results, key)
    if not rows:
        return None
    return table(table_id, title, ["method", *levels, "worlds"], rows, note + _family(results, key))


def _against(results: dict, key: str) -> str:
    """``: A, B against C; D against E`` from the anchors of a paired table (label -> anchor), or nothing."""
    by_anchor: dict[str, list[str]] = {}
    for lb, anchor in (results.get(key) or {}).items():
        by_anchor.setdefault(anchor, []).append(name(results, lb))
    against = "; ".join(f"{', '.join(lbs)} against {name(results, anchor)}" for anchor, lbs in by_anchor.items())
    return f": {against}" if against else ""


def paired_table(results: dict) -> Table | None:
    return _paired_table(results, "paired_vs_va", "paired",
                         "Paired differences against VA (method minus the VA with the same input, MSE)",
                         "Each method against the VA that reads the same input (a -vel or -hist method against "
                         "VA-vel or VA-hist where the file holds it, the others against VA)"
                         + _against(results, "paired_vs_va_anchor") + ". Mean of per-world differences (each side "
                         "averaged over the seeds both have; the bicycle against VA's seed mean) with a 95% t "
                         f"interval; negative: better than that VA. The interval is {MISSING} with a single world.")


def rls_table(results: dict) -> Table | None:
    """Under the streaming protocol: every label minus VA-double-dagger (recursive least squares) of the VA
    with the same input (``paired_vs_rls_anchor``)."""
    return _paired_table(results, "paired_vs_rls", "paired_rls",
                         "Paired differences against VA‡ (method minus VA with recursive least squares, MSE)",
                         "Streaming protocol: every model scored on each window as it stands when the window starts, "
                         "against the VA‡ that reads the same input" + _against(results, "paired_vs_rls_anchor")
                         + ". Mean of per-world differences with a 95% t interval; positive: worse than that VA‡. "
                         f"The interval is {MISSING} with a single world.")


def history_table(results: dict) -> Table | None:
    """Every ``-hist`` label minus its ``-vel`` counterpart: what the last commands add to the motion input."""
    return _paired_table(results, "paired_vs_vel", "paired_history",
                         "What the command history adds (-hist minus -vel of the same method, MSE)",
                         "Both with the previous step's motion as input; -hist also reads the last commands. Mean of "
                         "per-world differences with a 95% t interval; negative: the history helped. The interval "
                         f"is {MISSING} with a single world.")


def prior_table(results: dict) -> Table | None:
    """Adapted minus unadapted per model: whether adaptation beat the model's own prior."""
    return _paired_table(results, "paired_vs_prior", "adapted_vs_prior",
                         "Adaptation against each model's own prior (adapted minus unadapted, MSE)",
                         "Mean of per-world differences between the adapted model and the same trained model before "
                         "adaptation (both averaged over the model's seeds), with a 95% t interval over worlds; "
                         f"negative: adaptation helped. Protocol: {protocol_text(results)}. Models that are not "
                         "adapted are left out.")


def _count(v):
    """A mean count that is whole (every unit took as many steps) as the integer it is."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


def adaptation_table(results: dict) -> Table | None:
    if not results.get("adapt_s"):
        return None
    rows = [[name(results, lb), summary(results["adapt_s"][lb]),
             _count(results.get("adapt_steps", {}).get(lb, {}).get("mean")),
             _count(results.get("adapt_steps_run", {}).get(lb, {}).get("mean"))]
            for lb in _in_order(results, results["adapt_s"])]
    return table("adaptation", "Adaptation time and steps", ["method", "adaptation wall s", "steps kept",
                                                             "steps computed"], rows,
                 f"One adaptation on each world's {results['protocol'].get('examples', '')}-transition buffer, "
                 "timed after a warm-up (mean ± std over seeds × worlds); steps kept: gradient steps behind the "
                 "returned weights (0 for a closed form or when the prior was kept); steps computed: the cost.")


def loss_table(results: dict) -> Table | None:
    if not results.get("loss"):
        return None
    levels = levels_of(results)
    labels = [lb for lb in accuracy_labels(results) if lb in results["loss"]]
    return table("loss", "Training loss on the same rollouts", ["method", *levels],
                 [[name(results, lb), *_level_cells(results["loss"][lb], levels)] for lb in labels],
                 "Sum over steps and DoFs of (error / sigma)², mean over queries (sigma: the model's target "
                 "scale; 1 for the bicycle).")


def ablation_table(results: dict) -> Table | None:
    ablation = results.get("ablation") or {}
    if not set(ablation) - {"va", "va-tuned"}:  # VA in its two configurations alone is no ablation
        return None
    levels = levels_of(results)
    best = _lowest(results, "ablation", list(ablation), levels)
    prior = results.get("mse_prior", {})
    rows = [[name(results, lb), *_level_cells(ablation[lb], levels, best, lb),
             *(prior.get(lb, {}).get(lv, {}).get("mean") for lv in levels)] for lb in ablation]
    return table("ablation", "Ablation of VA's inputs and training options (MSE)",
                 ["VA variant", *levels, *(f"unadapted {lv}" for lv in levels)], rows,
                 f"Seeds {', '.join(results.get('ablation_seeds') or ['?'])}, those every variant has (the "
                 "unadapted columns: all of a variant's seeds). -nosem: without the semantic code, -noelev: "
                 "without the elevation code, -fixed: not adapted (one trained coefficient vector), -unweighted: "
                 "the paper's loss, -normreg: basis-norm regulariser, -posels: least squares weighted in pose units "
                 "(m, rad) instead of sigma, -anydrive: example windows from any drive (also the queries'), -clip: "
                 "gradient clipping, -vel: velocity-aware, -hist: the motion and the commands before each step.")


def one_step_table(results: dict) -> Table | None:
    per_dof = results.get("mse_per_dof_one_step") or {}
    level = figure_level(results)
    labels = [lb for lb in accuracy_labels(results) if level in per_dof.get(lb, {})]
    if not labels:
        return None
    rows = [[name(results, lb), *per_dof[lb][level], sum(per_dof[lb][level]) / 6] for lb in labels]
    return table("one_step", f"One-step RMSE per DoF ({level} level)", ["method", *DOFS, "mean"], rows,
                 "RMS error of one-step predictions from every logged pose of the query windows (the paper's "
                 "Fig. 3 left); mean: the average of the six.")


def error_steps(results: dict) -> list[int]:
    return [s for s in ERROR_STEPS if s <= results["protocol"].get("max_horizon", 64)]


def error_vs_step_table(results: dict) -> Table | None:
    curves = results.get("error_vs_step") or {}
    level = figure_level(results)
    labels = [lb for lb in accuracy_labels(results) if level in curves.get(lb, {})]
    steps = error_steps(results)
    if not labels or not steps:
        return None
    rows = []
    for lb in labels:
        c = curves[lb][level]
        rows.append([name(results, lb), *(c["pos_err_m"]["mean"][s - 1] for s in steps),
                     *(c["ang_err_rad"]["mean"][s - 1] for s in steps)])
    return table("error_vs_step", f"Error vs prediction step ({level} level)",
                 ["method", *(f"position {s} [m]" for s in steps), *(f"angle {s} [rad]" for s in steps)], rows,
                 "Mean over queries of the norm of the position error and of the (roll, pitch, yaw) error at the "
                 "given step of the open-loop rollout (0.1 s a step).")


def sweep_sizes(results: dict) -> list[str]:
    """The buffer sizes of the sweep (as the JSON keys), smallest first, ``0`` (whole episode) last."""
    sizes = {m for by_level in (results.get("examples_sweep") or {}).values() for v in by_level.values() for m in v}
    return sorted(sizes, key=lambda m: (int(m) == 0, int(m)))


def sweep_table(results: dict) -> Table | None:
    sweep = results.get("examples_sweep") or {}
    sizes = sweep_sizes(results)
    if not sizes:
        return None
    rows = [[name(results, lb), *(sweep[lb].get("all", {}).get(m) for m in sizes)] for lb in _in_order(results,
                                                                                                         sweep)]
    return table("examples_sweep", "Adaptation buffer size: MSE over all test worlds",
                 ["method", *(f"M = {m}" if int(m) else "whole episode" for m in sizes)], rows,
                 "MSE after adapting on the first M transitions of the buffer episode.")


def _fixed_settings(entry: dict) -> dict:
    """The settings every candidate of a tuning table shares."""
    candidates = [r.get("overrides", {}) for r in entry.get("table", [])] or [entry.get("overrides", {})]
    return {k: v for k, v in candidates[0].items() if all(c.get(k, object()) == v for c in candidates)}


def tuning_table(results: dict) -> Table | None:
    tuning = results.get("tuning") or {}

    def shared(label: str) -> str | None:
        fixed = {k: v for entry in tuning[label].values() for k, v in _fixed_settings(entry).items()}
        return f"Every candidate: {settings(fixed)}." if fixed else None

    shown, footnotes = marked_names(results, list(tuning), shared)
    rows = []
    for label, seeds in tuning.items():
        for seed, entry in seeds.items():
            chosen = entry.get("overrides", {})
            fixed = _fixed_settings(entry)
            row = next((r for r in entry.get("table", []) if r.get("overrides") == chosen), {})
            varied = settings({k: v for k, v in chosen.items() if k not in fixed})
            if "stream_forgetting" in entry:  # streaming: VA-double-dagger's forgetting factor, chosen too
                varied = ", ".join(filter(None, [varied, f"rls forgetting={entry['stream_forgetting']['choice']:g}"]))
            rows.append([shown[label], seed, varied or "(one candidate)", row.get("mse"), len(entry.get("table", []))])
    if not rows:
        return None
    return table("tuning", "Tuned settings, chosen on the validation worlds",
                 ["method", "seed", "chosen settings", "validation MSE", "settings tried"], rows,
                 "Chosen settings: those the candidates differ in, at the candidate with the lowest validation "
                 "MSE; the ones all candidates share are in the footnotes.", footnotes)


def protocol_table(results: dict) -> Table:
    rows = [[k, str(v)] for k, v in results["protocol"].items() if v is not None]  # unset options left out
    rows += [[k, str(results[k])] for k in ("data", "split", "embeddings") if k in results]
    rows += [[f"version {k}", str(v)] for k, v in (results.get("versions") or {}).items()]
    if "wall_s" in results:
        rows.append(["evaluate wall s", format_value(results["wall_s"])])
    execution = results.get("execution") or {}
    if execution:
        threads = f"{execution.get('workers')} x {execution.get('torch_threads')}"
        rows.append(["evaluate workers x torch threads", threads])
        rows.append(["runs evaluated / reused", f"{execution.get('runs_evaluated')} / {execution.get('runs_reused')}"])
    return table("protocol", "Protocol, data and versions", ["item", "value"], rows,
                 "examples: adaptation buffer transitions (contiguous, one episode); horizon: steps of the MSE; "
                 f"max_horizon: query window length; {protocol_text(results)} (docs/evaluation.md).")


def worlds_table(results: dict) -> Table:
    rows = [[w.get("name", ""), w.get("level", ""), w.get("kind", ""), w.get("buffer_episode"),
             w.get("episodes"), w.get("queries")] for w in results["worlds"]]
    skipped = results.get("skipped_worlds") or {}
    reasons = list(dict.fromkeys(skipped.values()))
    rows += [[world + marker(reasons.index(reason)), MISSING, MISSING, None, None, None]
             for world, reason in skipped.items()]
    return table("worlds", "Test worlds", ["world", "level", "kind", "buffer episode", "episodes", "queries"], rows,
                 footnotes=[f"{marker(i)} Skipped: {reason}." for i, reason in enumerate(reasons)])


def seeds_table(results: dict) -> Table:
    rows = [[name(results, label), label, ", ".join(results.get("seeds", {}).get(label, m.get("seeds", []))),
             ", ".join(m.get("runs", [])) or MISSING] for label, m in results["methods"].items()]
    return table("seeds", "Methods, seeds and runs", ["method", "results label", "seeds", "runs"], rows)
