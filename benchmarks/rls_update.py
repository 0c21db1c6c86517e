"""Microseconds per recursive-least-squares update of VA's coefficients (models/va/rls.py), and per observed
transition including the bases.

``update_us``: one ``RecursiveLeastSquares.update`` call, the k x k algebra alone (k = 12, float64, one
problem): one transition (D = 6 outputs) absorbed with forgetting 0.99 (so the trace cap runs too) and
change detection off (``--detect-changes`` to time it on); the basis increments G are precomputed
(random, fixed). The update is one compiled call (``models/va/rls_kernel.py``, numba; compiled, or loaded from
its cache, before the timing); ``compile_s``: that first call in this process (the on-disk cache's load
when one exists; a cold compile takes seconds). Target: 30 us. ``observe_us``: one ``RLSAdapter.observe``
call with the demo VA (k = 12, h = 221, untrained weights): the finite checks, the bases' RK4 step on the
transition (``least_squares_terms``) and the update; the bases dominate it. ``rows``: the update alone at
k = 12 and 24, float32 and float64, one problem and ``--batch`` independent problems at once (time per
call; one compiled call updates the problems one after another). Per configuration: ``--repeats`` timings
of ``--updates`` consecutive calls, each call timed; the median over repeats of the per-repeat median call
is reported (per-call medians: the machine may be shared, and a preempted call says nothing about the
update). ``numpy_call_us``: one trivial numpy call timed the same way, the unit of Python-level overhead
an update is made of, to read the others by on a loaded machine. ``--quick``: 200 calls x 3 repeats. Last
stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np
import torch

from vertiadaptor.devices import describe_machine
from vertiadaptor.models import VA, VAConfig
from vertiadaptor.models.va.rls import RecursiveLeastSquares, RLSAdapter, RLSConfig

TARGET_US = 30.0
"""update_us at most this"""


def median_call_us(call, make_state, updates: int, repeats: int) -> float:
    """Median over ``repeats`` (after one warm-up pass) of the median microseconds of ``call(state, i)`` among
    ``updates`` calls on a fresh ``make_state()``."""
    times = []
    for _ in range(repeats + 1):
        state, calls = make_state(), []
        for i in range(updates):
            t = time.perf_counter()
            call(state, i)
            calls.append(time.perf_counter() - t)
        times.append(statistics.median(calls) * 1e6)
    return statistics.median(times[1:])


def time_updates(k: int, batch: int | None, dtype: torch.dtype, updates: int, repeats: int,
                 config: RLSConfig) -> float:
    """Microseconds of one ``update`` call (:func:`median_call_us`) on random transitions of known
    coefficients."""
    g = torch.Generator().manual_seed(k)
    lead = () if batch is None else (batch,)
    truth = torch.randn(*lead, k, generator=g, dtype=torch.float64)
    G = torch.randn(updates, *lead, k, 6, generator=g, dtype=torch.float64)
    y = torch.einsum("t...kd,...k->t...d", G, truth) + 0.1 * torch.randn(updates, *lead, 6, generator=g,
                                                                        dtype=torch.float64)
    G, y = list(G.to(dtype)), list(y.to(dtype))  # sliced before the timing
    return median_call_us(lambda rls, i: rls.update(G[i], y[i]), lambda: RecursiveLeastSquares.from_prior(
        torch.zeros(*lead, k, dtype=dtype), 1e-3, config, dtype), updates, repeats)


def time_first_update(k: int, config: RLSConfig) -> float:
    """Seconds of this process's first ``update`` call: numba compiles the kernel or loads it from its cache."""
    rls = RecursiveLeastSquares.from_prior(torch.zeros(k, dtype=torch.float64), 1e-3, config)
    start = time.perf_counter()
    rls.update(torch.zeros(k, 6, dtype=torch.float64), torch.zeros(6, dtype=torch.float64))
    return time.perf_counter() - start


def time_numpy_call(updates: int, repeats: int) -> float:
    """Microseconds of one trivial numpy call (an in-place add of two 12 x 13 arrays): the unit an update is
    made of, to read ``update_us`` on a loaded machine by."""
    a, b = np.ones((12, 13)), np.ones((12, 13))
    return median_call_us(lambda _, i: np.add(a, b, out=a), lambda: None, updates, repeats)


def time_observe(updates: int, repeats: int, config: RLSConfig) -> float:
    """Microseconds of one ``RLSAdapter.observe`` call with the demo VA on random transitions."""
    torch.manual_seed(0)
    model = VA(VAConfig.preset("demo")).eval()
    g = torch.Generator().manual_seed(1)
    pose, next_pose = (list(0.1 * torch.randn(updates, 6, generator=g)) for _ in range(2))
    control, embedding = list(torch.randn(updates, 2, generator=g)), list(torch.randn(updates, 128, generator=g))
    return median_call_us(lambda adapter, i: adapter.observe(pose[i], control[i], embedding[i], next_pose[i]),
                          lambda: RLSAdapter(model, config), updates, repeats)


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--updates", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--quick", action="store_true", help="200 updates x 3 repeats")
    ap.add_argument("--batch", type=int, default=64, help="independent problems of the batched runs")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--detect-changes", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    updates, repeats = (200, 3) if args.quick else (args.updates, args.repeats)
    config = RLSConfig(forgetting=0.99, detect_changes=args.detect_changes)
    compile_s = time_first_update(12, config)
    rows = []
    for k in (12, 24):
        for dtype in (torch.float32, torch.float64):
            for batch in (None, args.batch):
                us = time_updates(k, batch, dtype, updates, repeats, config)
                rows.append({"k": k, "dtype": str(dtype).removeprefix("torch."), "batch": batch or 1,
                             "us_per_call": us, "us_per_problem": us / (batch or 1)})
    update_us = next(r["us_per_call"] for r in rows if r["k"] == 12 and r["dtype"] == "float64" and r["batch"] == 1)
    return {"benchmark": "rls_update", "machine": describe_machine(torch.device("cpu")),
            "load_average": os.getloadavg(), "threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
            "updates": updates, "repeats": repeats, "detect_changes": args.detect_changes,
            "compile_s": compile_s, "update_us": update_us,
            "update_means": "the k x k algebra of one transition, k = 12, float64, G precomputed",
            "observe_us": time_observe(updates, repeats, config),
            "observe_means": "RLSAdapter.observe with the demo VA (k = 12, h = 221): the bases' RK4 step on the "
                             "transition and the update",
            "numpy_call_us": time_numpy_call(updates, repeats),
            "target_us": TARGET_US, "meets_target": update_us <= TARGET_US, "rows": rows}


if __name__ == "__main__":
    result = main()
    for row in result["rows"]:
        print(f"k={row['k']:2d} {row['dtype']:7s} batch={row['batch']:3d}: {row['us_per_call']:8.1f} us/call, "
              f"{row['us_per_problem']:7.2f} us/problem")
    print(f"update_us {result['update_us']:.1f} (target {TARGET_US:.0f}), compile_s {result['compile_s']:.2f}, "
          f"observe_us {result['observe_us']:.1f}, "
          f"numpy_call_us {result['numpy_call_us']:.2f} on {result['machine']['cpu']}")
    print(json.dumps(result))
