"""Tables of the embedding quality check, from the JSON of ``vertiadaptor embed probe --out``."""

from __future__ import annotations

from .document import MISSING, Table, number

PROBES = (("semantic_class", "semantic code -> class under the vehicle"),
          ("semantic_hardness", "semantic code -> hardness (mud, sand, snow)"),
          ("elevation_class", "elevation code -> class (reference)"),
          ("raw_pixel_class", "semantic patch, 8 x 8 mean-pooled RGB -> class (reference without the SWAE)"))


def probe_table(probe: dict) -> Table:
    rows = []
    for key, what in PROBES:
        p = probe.get("probes", {}).get(key)
        if not isinstance(p, dict):
            continue
        if "skipped" in p:
            rows.append([what, f"skipped: {p['skipped']}", *[MISSING] * 5])
            continue
        rows.append([what, *(number(p.get(k)) for k in ("accuracy", "accuracy_seen_labels", "ceiling",
                                                         "majority_accuracy", "balanced_accuracy", "train_accuracy"))])
    samples = probe.get("samples", {})
    return Table("probe", "Embedding quality: linear probes on unseen worlds",
                 ["probe", "accuracy", "accuracy, classes seen in training", "ceiling", "majority", "balanced",
                  "train accuracy"], rows,
                 f"{number(samples.get('train'))} training and {number(samples.get('unseen'))} unseen samples; "
                 "ceiling: share of unseen samples whose class occurs in training; majority: always the most "
                 "frequent training label (docs/embeddings.md).")


def probe_class_table(probe: dict) -> Table | None:
    per_class = probe.get("probes", {}).get("semantic_class", {}).get("per_class")
    if not isinstance(per_class, dict):
        return None
    rows = [[name, number(c.get("train")), number(c.get("unseen")), number(c.get("accuracy"))]
            for name, c in per_class.items()]
    return Table("probe_per_class", "Semantic probe per class (unseen worlds)",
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
            cells += [number(row.get("mse")), number(row.get("mse_rel"))]
        rows.append([c, number(next((unseen[m][c]["n"] for m in unseen if c in unseen[m]), None)), *cells])
    return Table("reconstruction", "SWAE reconstruction error per class (unseen worlds)",
                 ["class", "samples", "elevation MSE", "elevation MSE / var", "semantic MSE", "semantic MSE / var"],
                 rows, probe.get("reconstruction", {}).get("units", ""))
