"""Tables of the embedding quality check, from the JSON of ``vertiadaptor embed probe --out``."""

from __future__ import annotations

from .document import Table, marker, table
from .numbers import format_value

PROBES = (("semantic_class", "semantic code -> class under the vehicle"),
          ("semantic_hardness", "semantic code -> hardness (mud, sand, snow)"),
          ("elevation_class", "elevation code -> class (reference)"),
          ("raw_pixel_class", "semantic patch, 8 x 8 mean-pooled RGB -> class (reference without the SWAE)"))


def probe_table(probe: dict) -> Table:
    rows, skipped = [], []
    for key, what in PROBES:
        p = probe.get("probes", {}).get(key)
        if not isinstance(p, dict):
            continue
        if "skipped" in p:
            skipped.append(f"{marker(len(skipped))} Skipped: {p['skipped']}.")
            rows.append([what + marker(len(skipped) - 1), *[None] * 6])
            continue
        rows.append([what, *(p.get(k) for k in ("accuracy", "accuracy_seen_labels", "ceiling",
                                                "majority_accuracy", "balanced_accuracy", "train_accuracy"))])
    samples = probe.get("samples", {})
    return table("probe", "Embedding quality: linear probes on unseen worlds",
                 ["probe", "accuracy", "accuracy, classes seen in training", "ceiling", "majority", "balanced",
                  "train accuracy"], rows,
                 f"{format_value(samples.get('train'))} training and {format_value(samples.get('unseen'))} unseen "
                 "samples; ceiling: share of unseen samples whose class occurs in training; majority: always the "
                 "most frequent training label (docs/embeddings.md).", skipped)


def probe_class_table(probe: dict) -> Table | None:
    per_class = probe.get("probes", {}).get("semantic_class", {}).get("per_class")
    if not isinstance(per_class, dict):
        return None
    rows = [[name, c.get("train"), c.get("unseen"), c.get("accuracy")]
            for name, c in per_class.items()]
    return table("probe_per_class", "Semantic probe per class (unseen worlds)",
                 ["class", "train samples", "unseen samples", "accuracy"], rows)


def reconstruction_table(probe: dict) -> Table | None:
    unseen = probe.get("reconstruction", {}).get("unseen")
    if not isinstance(unseen, dict):
        return None
    classes = list(dict.fromkeys(c for table in unseen.values() for c in table))
    rows = []
    for c in classes:
        cells = []
        for modality in ("elevation", "semantic"):
            row = unseen.get(modality, {}).get(c, {})
            cells += [row.get("mse"), row.get("mse_rel")]
        rows.append([c, next((unseen[m][c]["n"] for m in unseen if c in unseen[m]), None), *cells])
    return table("reconstruction", "SWAE reconstruction error per class (unseen worlds)",
                 ["class", "samples", "elevation MSE", "elevation MSE / var", "semantic MSE", "semantic MSE / var"],
                 rows, probe.get("reconstruction", {}).get("units", ""))
