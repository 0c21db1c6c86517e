"""Microseconds per recursive-least-squares update of VA's coefficients (models/rls.py).

One update = one transition (D = 6 outputs) absorbed by
``RecursiveLeastSquares.update`` with forgetting 0.99 (so the trace cap runs
too) and change detection off (``--detect-changes`` to time it on): k = 12 and
24, float32 and float64, a single problem and ``--batch`` independent problems
at once (time per call; divide by the batch for a per-problem figure). The
basis increments G are precomputed (random, fixed): this times the update
alone, not the basis networks. Per configuration: ``--repeats`` timings of
``--updates`` consecutive updates, each call timed; the median over repeats of
the per-repeat median call is reported. Last stdout line: one
JSON object; ``us_per_update`` is the k = 24, single-problem, float64 figure
(target < 100 us on the development CPU).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from vertiadaptor.devices import describe_machine
from vertiadaptor.models.rls import RecursiveLeastSquares, RLSConfig

TARGET_US = 100.0


def time_updates(k: int, batch: int | None, dtype: torch.dtype, updates: int, repeats: int,
                 config: RLSConfig) -> float:
    """Median over ``repeats`` of the median microseconds of one ``update`` call among ``updates`` calls
    (per-call medians: the machine is shared, and a preempted call says nothing about the update)."""
    g = torch.Generator().manual_seed(k)
    lead = () if batch is None else (batch,)
    truth = torch.randn(*lead, k, generator=g, dtype=torch.float64)
    G = torch.randn(updates, *lead, k, 6, generator=g, dtype=torch.float64)
    y = torch.einsum("t...kd,...k->t...d", G, truth) + 0.1 * torch.randn(updates, *lead, 6, generator=g,
                                                                        dtype=torch.float64)
    G, y = G.to(dtype), y.to(dtype)
    times = []
    for _ in range(repeats + 1):  # the first pass warms up
        rls = RecursiveLeastSquares.from_prior(torch.zeros(*lead, k, dtype=dtype), 1e-3, config, dtype)
        calls = []
        for i in range(updates):
            t = time.perf_counter()
            rls.update(G[i], y[i])
            calls.append(time.perf_counter() - t)
        times.append(statistics.median(calls) * 1e6)
    return statistics.median(times[1:])


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--updates", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batch", type=int, default=64, help="independent problems of the batched runs")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--detect-changes", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    config = RLSConfig(forgetting=0.99, detect_changes=args.detect_changes)
    rows = []
    for k in (12, 24):
        for dtype in (torch.float32, torch.float64):
            for batch in (None, args.batch):
                us = time_updates(k, batch, dtype, args.updates, args.repeats, config)
                rows.append({"k": k, "dtype": str(dtype).removeprefix("torch."), "batch": batch or 1,
                             "us_per_call": us, "us_per_problem": us / (batch or 1)})
    headline = next(r["us_per_call"] for r in rows if r["k"] == 24 and r["dtype"] == "float64" and r["batch"] == 1)
    return {"benchmark": "rls_update", "machine": describe_machine(torch.device("cpu")),
            "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
            "updates": args.updates, "repeats": args.repeats, "detect_changes": args.detect_changes,
            "rows": rows, "us_per_update": headline, "target_us": TARGET_US, "meets_target": headline < TARGET_US}


if __name__ == "__main__":
    result = main()
    for row in result["rows"]:
        print(f"k={row['k']:2d} {row['dtype']:7s} batch={row['batch']:3d}: {row['us_per_call']:8.1f} us/call, "
              f"{row['us_per_problem']:7.2f} us/problem")
    print(json.dumps(result))
