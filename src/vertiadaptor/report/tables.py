"""The report's tables, each built from the results file (and the optional inputs) alone.

Methods are results labels (docs/evaluation.md): ``va``, its ablations
(``va-fixed``, ``va-nosem``, ...), the baselines in the paper's configuration
(``mlp``, ``node``, ``maml``) and tuned (``<label>-tuned``), the reference
``bicycle``.
"""

from __future__ import annotations

from ..evaluate.results import LEVELS, REFERENCE
from .document import MISSING, Table, bold, interval, mean_std, number, signed

DOFS = ("x [m]", "y [m]", "z [m]", "roll [rad]", "pitch [rad]", "yaw [rad]")
ERROR_STEPS = (1, 8, 16, 32, 64)
"""rollout steps the error-vs-step table shows (those within the results' max horizon)"""
CAPACITY_MATCHED = "va-fixed"


def levels_of(results: dict) -> list[str]:
    """The levels the results hold, lowest first, then ``all``."""
    present = {lv for by_level in results["mse"].values() for lv in by_level}
    return [lv for lv in (*LEVELS, "all") if lv in present]


def figure_level(results: dict) -> str:
    """The level of the per-DoF and error-vs-step views: ``high`` as in the paper's Fig. 3, else ``all``."""
    return "high" if "high" in levels_of(results) else "all"


def is_baseline(results: dict, label: str) -> bool:
    return results["methods"].get(label, {}).get("method") not in ("va", REFERENCE)


def accuracy_labels(results: dict) -> list[str]:
    """VA in its paper then tuned configuration, the capacity-matched reference, each baseline in its paper
    then tuned configuration, the bicycle."""
    labels = list(results["mse"])
    baselines = [lb for lb in labels if is_baseline(results, lb) and not lb.endswith("-tuned")]
    baselines += [lb for lb in labels if is_baseline(results, lb) and lb.endswith("-tuned")
                  and lb.removesuffix("-tuned") not in baselines]
    ordered = [lb for lb in ("va", "va-tuned", CAPACITY_MATCHED) if lb in labels]
    for lb in baselines:
        ordered += [x for x in (lb, f"{lb}-tuned") if x in labels and x not in ordered]
    return ordered + [lb for lb in labels if lb == REFERENCE]


def best_baseline(results: dict) -> str | None:
    """The baseline label (either configuration) with the lowest MSE over all test worlds."""
    candidates = [lb for lb in accuracy_labels(results) if is_baseline(results, lb)]
    return min(candidates, key=lambda lb: results["mse"][lb].get("all", {}).get("mean", float("inf")),
               default=None)


def configuration(results: dict, label: str) -> str:
    """What a label's adaptation is, in words."""
    if label == "va":
        return "least-squares coefficients"
    if label == CAPACITY_MATCHED:
        return "capacity-matched neural ODE reference (not adapted)"
    if label == REFERENCE:
        return "no-learning reference, gains fitted on the buffer"
    if label.endswith("-tuned"):
        chosen = [s.get("overrides", {}) for s in results.get("tuning", {}).get(label, {}).values()]
        settings = ", ".join(f"{k}={v}" for k, v in chosen[0].items()) if chosen else ""
        return f"tuned ({settings})" if settings else "tuned"
    if is_baseline(results, label):
        return "paper"
    return label


def _level_cells(by_level: dict, levels: list[str], best: dict[str, str] | None = None,
                 label: str | None = None) -> list[str]:
    cells = []
    for lv in levels:
        text = mean_std(by_level.get(lv))
        cells.append(bold(text) if best is not None and best.get(lv) == label and text != MISSING else text)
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
    rows = [[lb, configuration(results, lb), *_level_cells(results["mse"][lb], levels, best, lb),
             *(number(prior.get(lb, {}).get(lv, {}).get("mean")) for lv in levels),
             number(results["mse"][lb].get("all", {}).get("n"))] for lb in labels]
    return Table("accuracy", "Accuracy on unseen worlds: MSE of 8-step open-loop rollouts",
                 ["method", "configuration", *(f"MSE {lv}" for lv in levels), *(f"unadapted {lv}" for lv in levels),
                  "n"], rows,
                 "Mean squared 6-DoF pose error (m² and rad² averaged, the paper's Table II quantity) over the "
                 f"first {results['protocol'].get('horizon', 8)} steps, mean ± std over seeds × worlds (n); "
                 "'unadapted' is the same model before adaptation (its prior). Bold: lowest per level.")


def paired_table(results: dict) -> Table | None:
    paired = results.get("paired_vs_va") or {}
    if not paired:
        return None
    levels = [lv for lv in levels_of(results) if any(lv in p for p in paired.values())]
    order = [lb for lb in accuracy_labels(results) if lb in paired] + [lb for lb in paired
                                                                          if lb not in accuracy_labels(results)]
    rows = []
    for lb in order:
        cells = []
        for lv in levels:
            d = paired[lb].get(lv)
            cells.append(MISSING if d is None else f"{signed(d['mean'])} {interval(*d['ci95'])}")
        rows.append([lb, *cells, number(paired[lb].get("all", {}).get("n"))])
    return Table("paired", "Paired differences against VA (method minus VA, MSE)", ["method", *levels, "worlds"],
                 rows, "Mean of per-world differences (each side averaged over the seeds both have; the bicycle "
                       "against VA's seed mean) with a 95% t interval; negative: better than VA. The interval is – "
                       "with a single world.")


def adaptation_table(results: dict) -> Table | None:
    if not results.get("adapt_s"):
        return None
    labels = [lb for lb in accuracy_labels(results) if lb in results["adapt_s"]]
    labels += [lb for lb in results["adapt_s"] if lb not in labels]
    rows = [[lb, mean_std(results["adapt_s"][lb]), number(results.get("adapt_steps", {}).get(lb, {}).get("mean")),
             number(results.get("adapt_steps_run", {}).get(lb, {}).get("mean"))] for lb in labels]
    return Table("adaptation", "Adaptation time and steps", ["method", "adaptation wall s", "steps kept",
                                                             "steps computed"], rows,
                 f"One adaptation on each world's {results['protocol'].get('examples', '')}-transition buffer, "
                 "timed after a warm-up (mean ± std over seeds × worlds); steps kept: gradient steps behind the "
                 "returned weights (0 for a closed form or when the prior was kept); steps computed: the cost.")


def loss_table(results: dict) -> Table | None:
    if not results.get("loss"):
        return None
    levels = levels_of(results)
    labels = [lb for lb in accuracy_labels(results) if lb in results["loss"]]
    return Table("loss", "Training loss on the same rollouts", ["method", *levels],
                 [[lb, *_level_cells(results["loss"][lb], levels)] for lb in labels],
                 "Sum over steps and DoFs of (error / sigma)², mean over queries (sigma: the model's target "
                 "scale; 1 for the bicycle).")


def ablation_table(results: dict) -> Table | None:
    ablation = results.get("ablation") or {}
    if not ablation:
        return None
    levels = levels_of(results)
    best = _lowest(results, "ablation", list(ablation), levels)
    prior = results.get("mse_prior", {})
    rows = [[lb, *_level_cells(ablation[lb], levels, best, lb),
             *(number(prior.get(lb, {}).get(lv, {}).get("mean")) for lv in levels)] for lb in ablation]
    return Table("ablation", "Ablation of VA's inputs and training options (MSE)",
                 ["VA variant", *levels, *(f"unadapted {lv}" for lv in levels)], rows,
                 f"Seeds {', '.join(results.get('ablation_seeds') or ['?'])}, those every variant has (the "
                 "unadapted columns: all of a variant's seeds). -nosem: without the semantic code, -noelev: "
                 "without the elevation code, -fixed: not adapted (one trained coefficient vector), -unweighted: "
                 "the paper's loss, -normreg: basis-norm regulariser, -clip: gradient clipping, -vel: "
                 "velocity-aware.")


def one_step_table(results: dict) -> Table | None:
    per_dof = results.get("mse_per_dof_one_step") or {}
    level = figure_level(results)
    labels = [lb for lb in accuracy_labels(results) if level in per_dof.get(lb, {})]
    if not labels:
        return None
    rows = [[lb, *(number(v) for v in per_dof[lb][level]), number(sum(per_dof[lb][level]) / 6)] for lb in labels]
    return Table("one_step", f"One-step RMSE per DoF ({level} level)", ["method", *DOFS, "mean"], rows,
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
        rows.append([lb, *(number(c["pos_err_m"]["mean"][s - 1]) for s in steps),
                     *(number(c["ang_err_rad"]["mean"][s - 1]) for s in steps)])
    return Table("error_vs_step", f"Error vs prediction step ({level} level)",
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
    labels = [lb for lb in accuracy_labels(results) if lb in sweep] + [lb for lb in sweep
                                                                         if lb not in accuracy_labels(results)]
    rows = [[lb, *(number(sweep[lb].get("all", {}).get(m)) for m in sizes)] for lb in labels]
    return Table("examples_sweep", "Adaptation buffer size: MSE over all test worlds",
                 ["method", *(f"M = {m}" if int(m) else "whole episode" for m in sizes)], rows,
                 "MSE after adapting on the first M transitions of the buffer episode.")


def tuning_table(results: dict) -> Table | None:
    tuning = results.get("tuning") or {}
    rows = []
    for label, seeds in tuning.items():
        for seed, entry in seeds.items():
            chosen = entry.get("overrides", {})
            row = next((r for r in entry.get("table", []) if r.get("overrides") == chosen), {})
            rows.append([label, seed, ", ".join(f"{k}={v}" for k, v in chosen.items()) or "(defaults)",
                         number(row.get("mse")), number(len(entry.get("table", [])))])
    if not rows:
        return None
    return Table("tuning", "Tuned settings, chosen on the validation worlds",
                 ["method", "seed", "chosen settings", "validation MSE", "settings tried"], rows)


def protocol_table(results: dict) -> Table:
    rows = [[k, str(v)] for k, v in results["protocol"].items()]
    rows += [[k, str(results[k])] for k in ("data", "split", "embeddings") if k in results]
    rows += [[f"version {k}", str(v)] for k, v in (results.get("versions") or {}).items()]
    if "wall_s" in results:
        rows.append(["evaluate wall s", number(results["wall_s"])])
    execution = results.get("execution") or {}
    if execution:
        threads = f"{execution.get('workers')} x {execution.get('torch_threads')}"
        rows.append(["evaluate workers x torch threads", threads])
        rows.append(["runs evaluated / reused", f"{execution.get('runs_evaluated')} / {execution.get('runs_reused')}"])
    return Table("protocol", "Protocol, data and versions", ["item", "value"], rows,
                 "examples: adaptation buffer transitions (contiguous, one episode); horizon: steps of the MSE; "
                 "max_horizon: query window length; queries come from the world's other episodes "
                 "(docs/evaluation.md).")


def worlds_table(results: dict) -> Table:
    rows = [[w.get("name", ""), w.get("level", ""), w.get("kind", ""), number(w.get("buffer_episode")),
             number(w.get("episodes")), number(w.get("queries"))] for w in results["worlds"]]
    rows += [[name, MISSING, MISSING, MISSING, MISSING, f"skipped: {reason}"]
             for name, reason in (results.get("skipped_worlds") or {}).items()]
    return Table("worlds", "Test worlds", ["world", "level", "kind", "buffer episode", "episodes", "queries"], rows)


def seeds_table(results: dict) -> Table:
    rows = [[label, m.get("method", ""), ", ".join(results.get("seeds", {}).get(label, m.get("seeds", []))),
             ", ".join(m.get("runs", [])) or MISSING] for label, m in results["methods"].items()]
    return Table("seeds", "Methods, seeds and runs", ["label", "method", "seeds", "runs"], rows)
