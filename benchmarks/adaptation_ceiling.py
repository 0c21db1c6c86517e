"""How much better VA could be with other adaptation data: where its accuracy on unseen worlds is lost.

For each VA-type run (va, va-vel) and each test world of a dataset (the
evaluation protocol, ``evaluate.protocol.load_eval_worlds``), the 8-step MSE on
the protocol's query windows (the evaluation's ``mse``, logged terrain codes)
of the run with coefficients from these sources:

* ``prior``: no adaptation data (the coefficients fitted on the pooled training
  worlds);
* ``buffer``: the protocol's buffer (the first ``--examples`` transitions of one
  episode), what ``evaluate`` reports;
* ``episode``: the whole buffer episode;
* ``recent-N``: for each query window, the N transitions just before it in its
  own episode (causal, never a scored step: what a sliding-window re-adaptation
  such as VA-dagger, or RLS, can use; windows with fewer than N before them use
  what there is, those at an episode start the prior);
* ``queries-one-step``: adaptation's least squares (one-step, in its weighting)
  on every transition of the query windows (all of their steps, not only the
  scored ones). In-sample, yet no bound: it minimises the one-step error, not
  the scored rollout MSE, and can score worse than the prior;
* ``ceiling``: the coefficients minimising the scored quantity itself, the
  8-step rollout MSE on the query windows, by L-BFGS from the best of prior,
  buffer and queries-one-step (``models.ceiling.rollout_optimal_alpha``,
  float64, at most ``--ceiling-iters`` iterations): the best one coefficient
  vector per world can do. In-sample (fitted to the very windows it is scored
  on): a diagnostic, never a result.

``buffer_gap_closed``: the fraction (prior - buffer) / (prior - ceiling) of the
prior -> ceiling gap that the buffer adaptation closes (negative: the buffer
is worse than the prior), per world (in ``per_world``) and pooled (means over
units of each level, then the fraction). Reading: buffer -> ceiling is what a
better choice of one coefficient vector per world could win (the buffer does
not describe where the queries drive); recent-N what re-adapting on the last
N steps wins without looking ahead (it may beat the ceiling: one vector per
window, not per world). The ceiling dominates the run time: every L-BFGS
evaluation is a float64 rollout of the windows and its backward pass, about
4 s for the paper's k = 24 and 64 windows on one CPU thread, tens of them per
unit (``ceiling_fit`` in ``per_world``). Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from vertiadaptor.dataset.splits import held_out_worlds
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.devices import describe_machine
from vertiadaptor.evaluate.protocol import EvalProtocol, QueryWindows, load_eval_worlds
from vertiadaptor.models import load_run
from vertiadaptor.models.ceiling import rollout_optimal_alpha
from vertiadaptor.models.metrics import accuracy


def window(queries: QueryWindows, q: int, steps: int) -> QueryWindows:
    """Query window ``q`` alone, cut to its first ``steps`` transitions."""
    previous = None if queries.previous_pose is None else queries.previous_pose[q:q + 1]
    return QueryWindows(queries.pose[q:q + 1, :steps + 1], queries.control[q:q + 1, :steps],
                        queries.embedding[q:q + 1, :steps], queries.source[q:q + 1], previous)


def gap_closed(prior: float, buffer: float, ceiling: float) -> float | None:
    """(prior - buffer) / (prior - ceiling); None when the ceiling is no better than the prior."""
    return (prior - buffer) / (prior - ceiling) if prior > ceiling else None


def world_mse(model, world, horizon: int, examples: int, recent: list[int], ceiling_iters: int) -> dict:
    """The 8-step MSE of ``model`` on ``world``'s queries for every source, the buffer's share of the prior ->
    ceiling gap and how the ceiling was found."""
    queries, scale = world.queries, model.delta_scale

    def mse(predictor, on=queries):
        return accuracy(predictor, on, horizon, scale)["mse"]

    fits = {"prior": model.prior(), "buffer": model.adapt(world.buffer(examples)),
            "queries-one-step": model.adapt(queries.transitions())}
    _, ceiling, info = rollout_optimal_alpha(model, queries, horizon, {n: p.alpha for n, p in fits.items()},
                                             ceiling_iters)
    out = {"prior": mse(fits["prior"]), "buffer": mse(fits["buffer"]), "episode": mse(model.adapt(world.buffer(None))),
           "queries-one-step": mse(fits["queries-one-step"]), "ceiling": ceiling}
    out["buffer_gap_closed"] = gap_closed(out["prior"], out["buffer"], ceiling)
    out["ceiling_fit"] = {n: info[n] for n in ("start", "iterations", "evaluations", "stopped", "grad_max")}
    before = {n: [] for n in recent}
    for q, (episode, start) in enumerate(queries.source):
        own = window(queries, q, horizon)
        for n in recent:
            m = min(n, int(start))
            before[n].append(mse(model.adapt(world.stretch(int(episode), int(start) - m, m)) if m else model.prior(),
                                 own))
    return out | {f"recent-{n}": float(np.mean(v)) for n, v in before.items()}


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--runs", nargs="+", required=True, help="trained va / va-vel runs (seeds of one label)")
    ap.add_argument("--data", required=True)
    ap.add_argument("--embeddings", default="auto")
    ap.add_argument("--split", default="test")
    ap.add_argument("--examples", type=int, default=281)
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--recent", type=int, nargs="*", default=[20, 50, 281], help="N of the recent-N sources")
    ap.add_argument("--ceiling-iters", type=int, default=100, help="L-BFGS iterations of the ceiling at most")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    store = DatasetStore(args.data)
    protocol = EvalProtocol(examples=args.examples, horizon=args.horizon)
    worlds, skipped = load_eval_worlds(store, held_out_worlds(store, (args.split,)).held,
                                       store.resolve_embedding_key(args.embeddings), protocol)
    t0, rows = time.perf_counter(), []
    for path in args.runs:
        run = load_run(path)
        if not hasattr(run.model, "alpha_prior"):
            raise SystemExit(f"error: {path}: not a VA-type run (method {run.method})")
        run.model.eval()
        with torch.no_grad():
            for w in worlds:
                rows.append({"run": path, "world": w.name, "level": w.level, "kind": w.kind,
                             **world_mse(run.model, w, args.horizon, args.examples, args.recent,
                                         args.ceiling_iters)})
    sources = ["prior", "buffer", "episode", *(f"recent-{n}" for n in args.recent), "queries-one-step", "ceiling"]
    levels = sorted({r["level"] for r in rows}) + ["all"]
    summary = {lv: {s: float(np.mean([r[s] for r in rows if lv in ("all", r["level"])])) for s in sources}
               for lv in levels}
    closed = {lv: gap_closed(m["prior"], m["buffer"], m["ceiling"]) for lv, m in summary.items()}
    helped = {s: int(sum(r[s] < r["prior"] for r in rows)) for s in sources[1:]}
    return {"benchmark": "adaptation_ceiling", "machine": describe_machine(torch.device("cpu")),
            "runs": args.runs, "data": args.data, "examples": args.examples,
            "horizon": args.horizon, "ceiling_iters": args.ceiling_iters, "mse": summary,
            "buffer_gap_closed": closed, "better_than_prior": helped, "units": len(rows),
            "per_world": rows, "skipped": skipped, "wall_s": time.perf_counter() - t0}


if __name__ == "__main__":
    print(json.dumps(main()))
