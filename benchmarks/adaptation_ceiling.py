"""How much better VA could be with other adaptation data: where its accuracy on unseen worlds is lost.

For each VA-type run and each test world of a dataset (the evaluation protocol,
``evaluate.protocol.load_eval_worlds``), the 8-step MSE on the protocol's query
windows of the run adapted on these data sources, from none to the queries
themselves:

* ``prior``: no adaptation data (the coefficients fitted on the pooled training
  worlds);
* ``buffer``: the protocol's buffer (the first ``--examples`` transitions of one
  episode), what ``evaluate`` reports;
* ``episode``: the whole buffer episode;
* ``recent-N``: for each query window, the N transitions just before it in its
  own episode (causal, never a scored step: what a sliding-window re-adaptation
  such as VA-dagger, or RLS, can use; windows with fewer than N before them use
  what there is, those at an episode start the prior);
* ``queries``: every transition of the query windows (in-sample: the
  coefficients are fitted to the very data they are scored on), about the best
  one coefficient vector per world can do.

Reading: buffer -> queries is what a better choice of one coefficient vector
per world could win (the buffer does not describe where the queries drive);
recent-N what re-adapting on the last N steps wins without looking ahead;
prior -> queries the most that adapting one coefficient vector per world can
win at all. ``queries`` is a diagnostic (in-sample), never a result. Last stdout line:
one JSON object.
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
from vertiadaptor.models.metrics import accuracy


def window(queries: QueryWindows, q: int, steps: int) -> QueryWindows:
    """Query window ``q`` alone, cut to its first ``steps`` transitions."""
    previous = None if queries.previous_pose is None else queries.previous_pose[q:q + 1]
    return QueryWindows(queries.pose[q:q + 1, :steps + 1], queries.control[q:q + 1, :steps],
                        queries.embedding[q:q + 1, :steps], queries.source[q:q + 1], previous)


def world_mse(model, world, horizon: int, examples: int, recent: list[int]) -> dict[str, float]:
    """The 8-step MSE of ``model`` on ``world``'s queries for every source."""
    queries, scale = world.queries, model.delta_scale

    def mse(predictor, on=queries):
        return accuracy(predictor, on, horizon, scale)["mse"]

    out = {"prior": mse(model.prior()), "buffer": mse(model.adapt(world.buffer(examples))),
           "episode": mse(model.adapt(world.buffer(None))), "queries": mse(model.adapt(queries.transitions()))}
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
                             **world_mse(run.model, w, args.horizon, args.examples, args.recent)})
    sources = ["prior", "buffer", "episode", *(f"recent-{n}" for n in args.recent), "queries"]
    levels = sorted({r["level"] for r in rows}) + ["all"]
    summary = {lv: {s: float(np.mean([r[s] for r in rows if lv in ("all", r["level"])])) for s in sources}
               for lv in levels}
    helped = {s: int(sum(r[s] < r["prior"] for r in rows)) for s in sources[1:]}
    return {"benchmark": "adaptation_ceiling", "machine": describe_machine(torch.device("cpu")),
            "runs": args.runs, "data": args.data, "examples": args.examples,
            "horizon": args.horizon, "mse": summary, "better_than_prior": helped, "units": len(rows),
            "per_world": rows, "skipped": skipped, "wall_s": time.perf_counter() - t0}


if __name__ == "__main__":
    print(json.dumps(main()))
