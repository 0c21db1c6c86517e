"""Adaptation time of VA (k = 24, h = 313) on 281 transitions vs one evaluation of the integrated bases.

va_adapt_s: ``VA.adapt(examples)`` (finite checks, chunked Gram accumulation in
mini-batches of 256, Cholesky solve). basis_forward_s: ``VA.basis_increments``
on the same 281 samples at once (the RK4 step of all k networks, nothing
else). Untrained weights (timing only). Medians over interleaved repeats; the
ratio is of the two medians of this run. Last stdout line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from vertiadaptor.dataset import SyntheticFamily
from vertiadaptor.devices import describe_machine
from vertiadaptor.models import VA, VAConfig
from vertiadaptor.models.normalization import estimate_stats


def main() -> dict:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=281)
    ap.add_argument("--k", type=int, default=24)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    fam = SyntheticFamily(seed=0)
    train, _ = fam.splits(16, 4)
    stats = estimate_stats(train, torch.Generator().manual_seed(0), num_batches=1)
    model = VA(VAConfig(k=args.k), stats).eval()
    b = train.sample(1, 29, 10, torch.Generator().manual_seed(1)).transitions()
    ex = b.slice(slice(0, args.samples))
    ex = type(ex)(ex.pose[0], ex.control[0], ex.embedding[0], ex.next_pose[0])
    assert len(ex) == args.samples, len(ex)

    def forward():
        with torch.no_grad():
            return model.basis_increments(ex.pose, ex.control, ex.embedding)

    def adapt():
        return model.adapt(ex).alpha

    for _ in range(3):  # warm-up
        forward(), adapt()
    t_fwd, t_ad = [], []
    for _ in range(args.repeats):
        t = time.perf_counter(); forward(); t_fwd.append(time.perf_counter() - t)  # noqa: E702
        t = time.perf_counter(); adapt(); t_ad.append(time.perf_counter() - t)  # noqa: E702
    fwd, ad = statistics.median(t_fwd), statistics.median(t_ad)
    return {"benchmark": "adaptation", "machine": describe_machine(torch.device("cpu")),
            "samples": args.samples, "k": args.k, "hidden": model.config.hidden_dim,
            "threads": torch.get_num_threads(), "repeats": args.repeats,
            "va_adapt_s": ad, "basis_forward_s": fwd, "va_to_forward_ratio": ad / fwd,
            "va_adapt_min_s": min(t_ad), "basis_forward_min_s": min(t_fwd), "target_ratio": 1.3,
            "meets_target": ad / fwd <= 1.3}


if __name__ == "__main__":
    print(json.dumps(main()))
