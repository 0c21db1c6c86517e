"""How much better VA could be with other adaptation data: where its accuracy on unseen worlds is lost.

For each VA-type run (va, va-vel) and each problem of a dataset's test worlds
(the evaluation protocol, :func:`~vertiadaptor.evaluate.protocol.load_eval_worlds`),
the 8-step MSE on the protocol's query windows (the evaluation's ``mse``,
logged terrain codes) of the run with coefficients from these sources:

* ``prior``: no adaptation data (the coefficients fitted on the pooled training
  worlds);
* ``buffer``: the protocol's buffer, what ``evaluate`` reports;
* ``episode``: the whole buffer episode (under same-drive it holds the scored
  windows: in-sample);
* ``recent-N``: for each query window, the N transitions just before it in its
  own episode (causal, never a scored step: what a sliding-window re-adaptation
  such as VA-dagger, or RLS, can use; windows with fewer than N before them use
  what there is, those at an episode start the prior);
* ``rls``: VA-double-dagger, recursive least squares (``RLSConfig``'s
  defaults) from the buffer's solve, updated with every transition of the
  query window's own episode before the window (after the buffer when that
  is the buffer's episode): adaptation along the drive, causal;
* ``buffer-rollout``: the buffer's solve followed by
  ``tuning_grids.ROLLOUT_STEPS`` Levenberg-Marquardt iterations on the
  buffer's own rollout MSE (``models.adaptation.rollout_fit``, ``adaptation.rollout_steps``);
* ``queries-one-step``: adaptation's least squares (one-step, in its weighting)
  on every transition of the query windows. In-sample, yet no bound: it
  minimises the one-step error, not the scored rollout MSE;
* ``queries-rollout``: from ``queries-one-step``, the same iterations on the
  scored windows themselves (in-sample: how much of the gap the
  rollout-consistent fit closes where it sees what is scored,
  ``queries_gap_closed``);
* ``ceiling``: the coefficients minimising the scored quantity itself, the
  rollout MSE on the query windows, by L-BFGS from ``ceiling_starts`` points
  (the best of prior, buffer and queries-one-step, a perturbation of it, then
  the others; :func:`~vertiadaptor.models.va.ceiling.rollout_optimal_alpha`): the
  best one constant coefficient vector per problem can do. In-sample: a
  diagnostic, never a result. It bounds the sources with one coefficient
  vector per problem (prior, buffer, episode, queries-one-step), not ``rls``
  and ``recent-N``, whose coefficients change along the drive (one per query
  window): they can beat it;
* ``path-ceiling`` (``path_ceiling``, off by default: it about doubles the
  study's cost): the best coefficient path, one vector per query window,
  whose change between consecutive windows of a
  drive is at most rls's own largest change per step on that drive (times
  1 + ``RATE_SLACK``), by L-BFGS from rls's path and from the ceiling (each
  window's vector the ceiling's), never worse than either
  (:func:`~vertiadaptor.models.va.ceiling.path_optimal_alpha`): it bounds
  rls and the ceiling. In-sample, a diagnostic. ``recent-N`` re-solves
  change the coefficients faster than rls (``rate`` in each row: the largest
  change per step of rls's and each recent-N's coefficients along a drive)
  and are bounded by neither ceiling (:data:`CEILING_BOUNDS`, written into
  the study).

``buffer_gap_closed`` is (prior - buffer) / (prior - ceiling) (``queries_gap_closed`` the same of the two
in-sample fits, ``rls_gap_closed`` (prior - rls) / (prior - path-ceiling)), per problem and
pooled (means over units of a level, then the fraction). ``paired`` holds, per
level, 95 % t intervals over worlds (each world the mean over runs and
problems) of ``buffer - prior`` (below zero: adaptation helps), of
``buffer - midpoint``, midpoint = (prior + ceiling) / 2 (below zero: the buffer
closes more than half of the gap), of ``rls - buffer`` (below zero:
VA-double-dagger beats VA*) and of ``path-ceiling - ceiling`` (at most zero: what coefficients changing along the
drive at rls's rate can gain over the best constant ones). ``mse_dof``: every source's MSE per DoF.
``coefficient_spread``: the variance of
the buffer's coefficients between the drives of one world (under the rotated other-drive protocol every drive is
a buffer once) against their variance between worlds (in a robot-family store each world has its own robot): a
between-drive variance as large as the between-world one says the coefficients fit the drive, not the robot and
the terrain. The two ceilings dominate the cost: every
L-BFGS evaluation is a float64 rollout of the windows and its backward pass.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..dataset.store import DatasetStore
from ..devices import describe_machine
from ..errors import InputError
from ..files import write_json
from ..models import RLSAdapter, RLSConfig, load_run
from ..models.adaptation.rollout_fit import RolloutWindows, gauss_newton_alpha
from ..models.metrics import accuracy
from ..models.tuning_grids import ROLLOUT_STEPS
from ..models.va.ceiling import DEFAULT_STARTS, path_optimal_alpha, path_rate, rollout_optimal_alpha
from ..parallel import LocalExecutor, single_torch_thread
from ..progress import Progress
from ..worlds.world import LEVELS
from .inputs import evaluated_worlds
from .protocol import EvalProtocol, EvalWorld, QueryWindows, load_eval_worlds
from .saved import code_digest, read_saved, saved_path
from .streaming import WindowPredictors
from .statistics import paired

SCHEMA = "vertiadaptor.ceiling/1"
CEILING_FILE = "ceiling.json"
"""the study's file in an evaluation folder (the report shows it when present)"""
SAVED_ROWS = "ceiling_rows"
"""folder (beside ceiling.json) of the rows of each run and world a rerun reuses, and of ``config.json``"""
CEILING_BOUNDS = ("ceiling: the best constant coefficient vector per problem (in-sample, L-BFGS on the scored rollout "
                  "MSE), a bound for the constant sources prior, buffer, buffer-rollout, episode, queries-one-step "
                  "and queries-rollout; path-ceiling: the best coefficient path, one vector per query window, whose "
                  "change between consecutive windows of a drive is at most rls's own largest change per step on "
                  "that drive (in-sample, L-BFGS from rls's path and from the ceiling, never worse than either), a "
                  "bound for rls and the ceiling; recent-N changes its coefficients faster (each row's rate) and is "
                  "bounded by neither; every bound up to L-BFGS's local optimum")
"""what the ceiling bounds, written into the study (``ceiling_bounds``)"""


def gap_closed(prior: float, buffer: float, ceiling: float) -> float | None:
    """(prior - buffer) / (prior - ceiling); None when the ceiling is no better than the prior."""
    return (prior - buffer) / (prior - ceiling) if prior > ceiling else None


def sources(recent: Sequence[int], path_ceiling: bool = False) -> list[str]:
    """The coefficient sources of a study with ``recent`` (and the path ceiling), in the tables' order."""
    return ["prior", "buffer", "buffer-rollout", "episode", *(f"recent-{n}" for n in recent), "rls",
            "queries-one-step", "queries-rollout", "ceiling", *(["path-ceiling"] if path_ceiling else [])]


def _query_rollout_windows(model, queries: QueryWindows, horizon: int) -> RolloutWindows:
    """The scored query windows as the rollout fit's windows (their first ``horizon`` steps)."""
    return RolloutWindows(queries.pose[:, :horizon + 1], queries.control[:, :horizon],
                          queries.embedding[:, :horizon], queries.previous_pose if model.motion_input else None,
                          queries.previous_controls if model.command_history else None)


def _window_scores(model, world: EvalWorld, horizon: int, predictors: Sequence) -> tuple[float, list[float]]:
    """The MSE and MSE per DoF ``(6,)`` over the query windows, window q scored with ``predictors[q]`` (VA
    predictors of one model in one batched rollout, ``streaming.WindowPredictors``)."""
    a = accuracy(WindowPredictors(predictors, horizon), world.queries.head(horizon), horizon, model.delta_scale)
    return a["mse"], a["mse_dof"]


def _rls_predictors(model, world: EvalWorld, examples: int, rls: RLSConfig) -> dict[int, object]:
    """VA-double-dagger at each query window's start (by window index): recursive least squares from the
    buffer's solve (VA*), updated in order with every transition of the window's own episode before the
    window that is not in the buffer (other-drive: from the episode's start; same-drive: after the buffer)."""
    out = {}
    for episode in sorted({int(e) for e, _ in world.queries.source}):
        windows = sorted((int(s), q) for q, (e, s) in enumerate(world.queries.source) if int(e) == episode)
        t = examples if episode == world.buffer_episode else 0
        drive = world.stretch(episode, 0, windows[-1][0]) if windows[-1][0] > t else None
        adapter = RLSAdapter(model, rls, examples=world.buffer(examples))
        for start, q in windows:
            for step in range(t, start):
                adapter.observe(drive.pose[step], drive.control[step], drive.embedding[step], drive.next_pose[step],
                                drive.previous_pose[step], drive.previous_controls[step])
            t = max(t, start)
            out[q] = adapter.predictor  # a copy of the coefficients now
    return out


def _recent_fits(model, world: EvalWorld, recent: Sequence[int]) -> dict[str, dict[int, object]]:
    """recent-N for every N of ``recent``: VA* on the N transitions before each query window (fewer at a drive's
    start; the prior before its first), by window index; the bases run once over each drive for every N
    (``VA.adapt_windows``)."""
    fits: dict[str, dict[int, object]] = {f"recent-{n}": {} for n in recent}
    by_episode: dict[int, list[tuple[str, int, int, int]]] = {}
    for q, (e, s) in enumerate(world.queries.source.tolist()):
        for n in recent:
            if s == 0:
                fits[f"recent-{n}"][q] = model.prior()
            else:
                by_episode.setdefault(e, []).append((f"recent-{n}", q, s - min(n, s), s))
    for e, wanted in by_episode.items():
        drive = world.stretch(e, 0, max(hi for *_, hi in wanted))
        for (name, q, _, _), fit in zip(wanted, model.adapt_windows(drive, [(lo, hi) for *_, lo, hi in wanted])):
            fits[name][q] = fit
    return fits


def _path(at: dict[int, object]) -> torch.Tensor:
    """The coefficients ``(Q, k)`` of per-window predictors ``at`` (by window index)."""
    return torch.stack([at[q].alpha for q in range(len(at))])


@torch.no_grad()
def problem_mse(model, world: EvalWorld, horizon: int, examples: int, recent: Sequence[int],
                ceiling_iters: int, rls: RLSConfig | None = None, ceiling_starts: int = DEFAULT_STARTS,
                path_ceiling: bool = False) -> dict:
    """The ``horizon``-step MSE of ``model`` on ``world``'s queries for every source (and per DoF, ``dof``), the
    buffer's share of the prior -> ceiling gap and how the ceiling was found; with ``path_ceiling``, the
    path ceiling (at most ``ceiling_iters`` L-BFGS iterations per start), RLS's share of the prior -> path
    ceiling gap and how the path ceiling was found. ``rate``: the largest change of the coefficients per step
    along a drive of rls and each recent-N."""
    queries = world.queries

    def scores(predictor) -> tuple[float, list[float]]:
        a = accuracy(predictor, queries, horizon, model.delta_scale)
        return a["mse"], a["mse_dof"]

    rolling = model.with_adaptation(dataclasses.replace(model.config.adaptation, rollout_steps=ROLLOUT_STEPS))
    fits = {"prior": model.prior(), "buffer": model.adapt(world.buffer(examples)),
            "buffer-rollout": rolling.adapt(world.buffer(examples)),
            "episode": model.adapt(world.buffer(None)), "queries-one-step": model.adapt(queries.transitions())}
    fitted, _ = gauss_newton_alpha(model.pose_increments, fits["queries-one-step"].alpha,
                                   _query_rollout_windows(model, queries, horizon), ROLLOUT_STEPS)
    fits["queries-rollout"] = model.load_adapted_state({"alpha": fitted})
    starts = {n: fits[n].alpha for n in ("prior", "buffer", "queries-one-step", "queries-rollout")}
    alpha, ceiling, info = rollout_optimal_alpha(model, queries, horizon, starts, ceiling_iters, ceiling_starts)
    found = {n: scores(p) for n, p in fits.items()}
    at = _recent_fits(model, world, recent)
    at["rls"] = _rls_predictors(model, world, examples, rls or RLSConfig())
    for n, predictors in at.items():
        found[n] = _window_scores(model, world, horizon, [predictors[q] for q in range(len(predictors))])
    found["ceiling"] = (ceiling, scores(model.load_adapted_state({"alpha": alpha}))[1])
    paths = {n: _path(p) for n, p in at.items()}
    if path_ceiling:
        rls_path = paths["rls"]
        path, path_mse, path_info = path_optimal_alpha(
            model, queries, horizon, {"rls": rls_path, "ceiling": alpha.expand_as(rls_path)},
            path_rate(rls_path, queries.source), ceiling_iters)
        path = path.to(model.alpha_prior.dtype)
        found["path-ceiling"] = (path_mse, _window_scores(model, world, horizon,
                                                          [model.load_adapted_state({"alpha": a}) for a in path])[1])
    out = {n: v[0] for n, v in found.items()}
    out["dof"] = {n: v[1] for n, v in found.items()}
    out["rate"] = {n: max(path_rate(p, queries.source, slack=0.0).values()) for n, p in paths.items()}
    out["buffer_gap_closed"] = gap_closed(out["prior"], out["buffer"], ceiling)
    out["queries_gap_closed"] = {n: gap_closed(out["prior"], out[n], ceiling)
                                 for n in ("queries-one-step", "queries-rollout")}
    out["ceiling_fit"] = {n: info[n] for n in ("start", "iterations", "evaluations", "stopped", "grad_max")} | {
        "runs": [{n: r[n] for n in ("start", "mse", "iterations", "stopped")} for r in info["runs"]]}
    if path_ceiling:
        out["rls_gap_closed"] = gap_closed(out["prior"], out["rls"], path_mse)
        out["path_ceiling_fit"] = {n: path_info[n] for n in ("start", "iterations", "evaluations", "stopped",
                                                              "grad_max", "max_ratio", "at_bound")} | {
            "rate": {str(e): b for e, b in path_info["rate"].items()},
            "runs": [{n: r[n] for n in ("start", "mse", "iterations", "stopped")} for r in path_info["runs"]]}
    out["alpha"] = {"buffer": fits["buffer"].alpha.tolist(), "ceiling": alpha.tolist()}
    return out


def coefficient_spread(rows: list[dict], source: str = "buffer") -> dict | None:
    """Where the ``source`` coefficients vary: per run, the variance (summed over the k coefficients) between
    the drives of one world (each drive the buffer of one problem; mean over worlds with two or more) against
    the variance between the worlds' means (each world its own robot in a robot-family store); then the mean
    over runs. None when no world has two problems or there are fewer than two worlds."""
    per_run = {}
    for run in sorted({r["run"] for r in rows}):
        worlds = {}
        for r in rows:
            if r["run"] == run and "alpha" in r:
                worlds.setdefault(r["world"], []).append(r["alpha"][source])
        within = [float(np.var(np.asarray(a), axis=0, ddof=1).sum()) for a in worlds.values() if len(a) > 1]
        means = np.asarray([np.mean(a, axis=0) for a in worlds.values()])
        if within and len(means) > 1:
            per_run[run] = {"between_drives": float(np.mean(within)),
                            "between_worlds": float(np.var(means, axis=0, ddof=1).sum()),
                            "worlds": len(means), "drives": sum(len(a) for a in worlds.values())}
    if not per_run:
        return None
    mean = {key: float(np.mean([v[key] for v in per_run.values()])) for key in ("between_drives", "between_worlds")}
    return {"source": source, **mean, "ratio": mean["between_drives"] / mean["between_worlds"]
            if mean["between_worlds"] > 0 else None, "per_run": per_run}


def summarise(rows: list[dict], recent: Sequence[int]) -> dict:
    """Per level (and ``all``): the mean MSE of every source over the units (run x problem), the pooled share
    of the gap the buffer closes (and, with the path ceiling in every row, the share of the prior -> path ceiling
    gap rls closes), the units below the prior per source, and the paired intervals over worlds."""
    path_ceiling = all("path-ceiling" in r for r in rows)
    names = sources(recent, path_ceiling)
    levels = [lv for lv in LEVELS if any(r["level"] == lv for r in rows)] + ["all"]
    unit = {lv: [r for r in rows if lv in ("all", r["level"])] for lv in levels}
    mse = {lv: {s: float(np.mean([r[s] for r in rs])) for s in names} for lv, rs in unit.items()}
    closed = {lv: gap_closed(m["prior"], m["buffer"], m["ceiling"]) for lv, m in mse.items()}
    in_sample = {lv: {n: gap_closed(m["prior"], m[n], m["ceiling"]) for n in ("queries-one-step", "queries-rollout")}
                 for lv, m in mse.items()}
    better = {lv: {s: int(sum(r[s] < r["prior"] for r in rs)) for s in names[1:]} for lv, rs in unit.items()}

    def per_world(rs: list[dict], value) -> list[float]:
        worlds = sorted({r["world"] for r in rs})
        return [float(np.mean([value(r) for r in rs if r["world"] == w])) for w in worlds]

    paired_out = {lv: {"buffer_minus_prior": paired(per_world(rs, lambda r: r["buffer"] - r["prior"])),
                       "buffer_minus_midpoint": paired(per_world(
                           rs, lambda r: r["buffer"] - (r["prior"] + r["ceiling"]) / 2)),
                       "rls_minus_buffer": paired(per_world(rs, lambda r: r["rls"] - r["buffer"])),
                       "buffer_rollout_minus_buffer": paired(per_world(
                           rs, lambda r: r["buffer-rollout"] - r["buffer"])),
                       **({"path_ceiling_minus_ceiling": paired(per_world(
                           rs, lambda r: r["path-ceiling"] - r["ceiling"]))} if path_ceiling else {})}
                  for lv, rs in unit.items()}
    dof = {lv: {s: np.mean([r["dof"][s] for r in rs], 0).tolist() for s in names} for lv, rs in unit.items()}
    rls_closed = {lv: gap_closed(m["prior"], m["rls"], m["path-ceiling"]) for lv, m in mse.items()} \
        if path_ceiling else None
    return {"mse": mse, "mse_dof": dof, "buffer_gap_closed": closed, "queries_gap_closed": in_sample,
            **({"rls_gap_closed": rls_closed} if path_ceiling else {}),
            "better_than_prior": better,
            "paired": paired_out, "coefficient_spread": coefficient_spread(rows),
            "units": {lv: len(rs) for lv, rs in unit.items()},
            "worlds": {lv: len({r["world"] for r in rs}) for lv, rs in unit.items()}}


@dataclasses.dataclass(frozen=True)
class CeilingTask:
    """One unit of the study: a VA-type run on one test world (every problem of it under ``protocol``)."""

    run: Path
    data: Path
    world: str
    """the world's key in the dataset"""
    embeddings: str | None
    protocol: EvalProtocol
    recent: tuple[int, ...]
    ceiling_iters: int
    ceiling_starts: int = DEFAULT_STARTS
    path_ceiling: bool = False

    def record(self) -> str:
        """The configuration part of the task's saved file name (the run's files and the code are added)."""
        return json.dumps({**dataclasses.asdict(self), "run": None}, sort_keys=True, default=str)


def world_rows(task: CeilingTask) -> list[dict]:
    """The rows of :func:`problem_mse` of ``task``'s run on every problem of its world (in problem order)."""
    worlds, _ = load_eval_worlds(DatasetStore(task.data), [task.world], task.embeddings, task.protocol)
    model = load_run(task.run).model.eval()
    return [{"run": str(task.run), "world": w.name, "level": w.level, "kind": w.kind,
             "buffer_episode": w.buffer_episode, "buffer_policy": w.episodes[w.buffer_episode].policy,
             "query_policies": w.query_policies(),
             **problem_mse(model, w, task.protocol.horizon, task.protocol.examples, task.recent, task.ceiling_iters,
                           ceiling_starts=task.ceiling_starts, path_ceiling=task.path_ceiling)}
            for w in worlds]


def _timed_rows(item: tuple[int, CeilingTask]) -> tuple[int, list[dict], float]:
    started = time.perf_counter()
    return item[0], world_rows(item[1]), time.perf_counter() - started


def ceiling_study(runs: Sequence[Path], data: Path, protocol: EvalProtocol, split: str = "test",
                  embeddings: str = "auto", recent: Sequence[int] = (20, 50, 281), ceiling_iters: int = 100,
                  workers: int = 1, saved: Path | None = None, progress: Progress | None = None,
                  ceiling_starts: int = DEFAULT_STARTS, path_ceiling: bool = False) -> dict:
    """Every source's MSE for each VA-type run of ``runs`` on each problem of ``data``'s ``split`` worlds under
    ``protocol`` (``rows``, in run then world order), and :func:`summarise` of them. A run that is not VA-type
    is refused by name before any work. Each (run, world) is a task of its own, computed in ``workers``
    processes (one torch thread each; 1: in this process); with ``saved``, a folder, each task's rows are
    written there as it finishes and read back by a rerun of the same study with the same code (resume).
    ``path_ceiling``: compute the ``path-ceiling`` source (:func:`problem_mse`)."""
    store = DatasetStore(data)
    key = store.resolve_embedding_key(embeddings)
    worlds, skipped = load_eval_worlds(store, evaluated_worlds(store, split), key, protocol)
    for path in runs:
        run = load_run(path)
        if not hasattr(run.model, "alpha_prior"):
            raise InputError(f"not a VA-type run (method {run.method}): the ceiling is over VA's coefficients", path)
    names = {w.key: w.name for w in worlds}
    tasks = [CeilingTask(Path(path), Path(data), world, key, protocol, tuple(recent), ceiling_iters, ceiling_starts,
                         path_ceiling) for path in runs for world in sorted(names, key=names.get)]
    files, done = {}, {}
    if saved is not None:
        code = code_digest()
        files = {i: saved_path(saved, f"{t.run.name}-{names[t.world]}", t.run, code, t.record())
                 for i, t in enumerate(tasks)}
        done = {i: rows for i, f in files.items() if (rows := read_saved(f)) is not None}
    progress = progress or Progress("ceiling", enabled=False)
    progress.start(len(tasks), len(done))
    started = time.perf_counter()
    pending = [(i, t) for i, t in enumerate(tasks) if i not in done]
    for i, rows, wall in LocalExecutor(workers, initializer=single_torch_thread).imap_unordered(_timed_rows, pending):
        done[i] = rows
        if i in files:
            write_json(files[i], {"run": str(tasks[i].run), "entries": rows})
        progress.note(f"{tasks[i].run.name} on {names[tasks[i].world]}: {wall:.0f} s")
        progress.advance(1)
    progress.close()
    rows = [row for i in range(len(tasks)) for row in done[i]]
    return {"schema": SCHEMA, "machine": describe_machine(torch.device("cpu")), "runs": [str(r) for r in runs],
            "data": str(data), "split": split, "protocol": protocol.protocol, "buffer_policy": protocol.buffer_policy,
            "query_policy": protocol.query_policy, "examples": protocol.examples,
            "horizon": protocol.horizon, "ceiling_iters": ceiling_iters, "ceiling_starts": ceiling_starts,
            "path_ceiling": path_ceiling, "ceiling_bounds": CEILING_BOUNDS, "sources": sources(recent, path_ceiling),
            **summarise(rows, recent), "per_world": rows, "skipped": skipped,
            "execution": {"workers": workers, "tasks": len(tasks), "reused": len(tasks) - len(pending)},
            "wall_s": round(time.perf_counter() - started, 1)}
