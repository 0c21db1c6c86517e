"""The matmul peak that the benchmarks' FLOP rates are fractions of, and the bases' FLOP count.

The peak of a precision is the fastest ``torch.bmm`` (inputs already in that dtype, the fastest of
``repeats`` calls) over the shapes the bases actually multiply: every layer ``(k, rows, in, out)`` of the
stacked networks (``models/basis.py``: one ``bmm`` per layer) at the row counts the work uses (the
planner's tiles of samples, the adaptation's chunks of transitions). A rate measured over the same
matmuls plus the work around them cannot exceed it, except by timing noise on a shared machine:
:func:`bounded_peak` raises the peak to such a rate and says so.

FLOPs of the bases: 4 RK4 stages x k networks x 2 sum(in x out) a sample, the first layer at its full
inputs (the code computes the held inputs' part once per step, so it does ~1-2 % less); biases, ReLUs and
everything outside the bases not counted.

Run alone (``python benchmarks/matmul_peak.py [--threads N] [--repeats R]``): the fp32 (and, where the
hardware multiplies bf16, bf16) peak of the demo VA (k = 12, h = 221) and the paper's (k = 24, h = 313) at
the planner's rows (256 samples and the 1-row nominal plan) and the adaptation's (141 and 140 of 281
transitions). Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Iterable, Sequence

import torch

from vertiadaptor.devices import describe_machine, emulated_bf16_reason
from vertiadaptor.models import VAConfig

MODELS = {"demo": VAConfig.preset("demo"), "paper": VAConfig.preset("paper")}
PLANNER_ROWS = (256, 1)
"""rows of the planner's matmuls at K = 256: the samples' tile and the nominal plan's rollout"""
ADAPTATION_ROWS = (141, 140)
"""rows of the adaptation's matmuls on 281 transitions (``VA.inner_products``' balanced chunks)"""
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def times_s(fn, repeats: int, device: torch.device, warmup=None) -> tuple[list[float], list[float]]:
    """Wall and process-CPU seconds of ``fn``, ``repeats`` calls after one warm-up call (of ``warmup``,
    default ``fn``)."""
    (warmup or fn)()
    sync(device)
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        sync(device)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return wall, cpu


def basis_flops_per_sample(config: VAConfig) -> int:
    """FLOPs of one model step of one sample: 4 RK4 stages x k networks x 2 sum(in x out)."""
    sizes = config.layer_sizes
    return 4 * config.k * 2 * sum(i * o for i, o in zip(sizes[:-1], sizes[1:]))


def layer_shapes(configs: Iterable[VAConfig], rows: Iterable[int]) -> list[tuple[int, int, int, int]]:
    """The ``(k, rows, in, out)`` of every layer of every config at every row count (no duplicates)."""
    rows = tuple(rows)
    shapes = {(c.k, m, i, o) for c in configs for m in rows
              for i, o in zip(c.layer_sizes[:-1], c.layer_sizes[1:])}
    return sorted(shapes)


def matmul_peak(shapes: Sequence[tuple[int, int, int, int]], dtype: torch.dtype, device: torch.device,
                repeats: int) -> dict:
    """GFLOP/s of ``torch.bmm`` on each of ``shapes`` (its fastest repeat, wall and process CPU time) and the
    best of them: ``{"gflops", "gflops_cpu_time", "by_shape"}``."""
    rows = {}
    for b, m, k, n in shapes:
        x = torch.randn(b, m, k, device=device).to(dtype)
        w = torch.randn(b, k, n, device=device).to(dtype)
        seconds, cpu_seconds = map(min, times_s(lambda: torch.bmm(x, w), repeats, device))
        flops = 2 * b * m * k * n
        rows[f"{b}x{m}x{k}x{n}"] = {"gflops": flops / seconds / 1e9,
                                     "gflops_cpu_time": flops / max(cpu_seconds, 1e-9) / 1e9}
    return {key: max(r[key] for r in rows.values()) for key in ("gflops", "gflops_cpu_time")} | {"by_shape": rows}


def best_of(*peaks: dict) -> dict:
    """The per-key best of several :func:`matmul_peak` results of the same shapes (e.g. before and after the
    timed work), with each pass's best."""
    return {key: max(p[key] for p in peaks) for key in ("gflops", "gflops_cpu_time")} | {
        "passes": [{key: p[key] for key in ("gflops", "gflops_cpu_time")} for p in peaks],
        "by_shape": {shape: {key: max(p["by_shape"][shape][key] for p in peaks)
                             for key in ("gflops", "gflops_cpu_time")} for shape in peaks[0]["by_shape"]}}


def bounded_peak(peak: dict, achieved: Iterable[float], key: str = "gflops") -> tuple[float, bool]:
    """The peak of ``key`` and whether a rate in ``achieved`` (GFLOP/s of work made of the same matmuls)
    exceeded it: then that rate is the peak (the matmuls were timed at a busier moment; fractions stay <= 1)."""
    best = max(achieved, default=0.0)
    return (best, True) if best > peak[key] else (peak[key], False)


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cpu")
    skipped = emulated_bf16_reason(device)
    out = {}
    for tag, dtype in DTYPES.items():
        if tag == "bf16" and skipped:
            continue
        out[tag] = {f"{name}_{use}": matmul_peak(layer_shapes([config], rows), dtype, device, args.repeats)
                    for name, config in MODELS.items()
                    for use, rows in (("planner", PLANNER_ROWS), ("adaptation", ADAPTATION_ROWS))}
    return {"benchmark": "matmul_peak", "machine": describe_machine(device), "threads": torch.get_num_threads(),
            "repeats": args.repeats, "bf16_skipped": skipped,
            "peak_gflops": {tag: {use: p["gflops"] for use, p in uses.items()} for tag, uses in out.items()},
            "by_shape": {tag: {use: p["by_shape"] for use, p in uses.items()} for tag, uses in out.items()}}


if __name__ == "__main__":
    result = main()
    for tag, uses in result["peak_gflops"].items():
        print(tag, ", ".join(f"{use} {g:.1f} GFLOP/s" for use, g in uses.items()))
    print(json.dumps(result))
