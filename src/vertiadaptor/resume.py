"""The one resume rule of every long command (train, embed train, embed encode, collect, evaluate, navigate).

A command resumes by default what its output already holds when that output
was made with the same configuration; output of another configuration is
refused with one error naming the differing fields; ``--no-resume``
recomputes from scratch. Each command records its configuration beside its
output as a JSON-able dict; :func:`check_same` compares it with the one asked for.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

from .errors import InputError


def _flat(record: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, value in record.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def differing_fields(recorded: dict, requested: dict, ignore: Iterable[str] = ()) -> list[str]:
    """Dotted names of the fields (nested dicts flattened) whose values differ, or that one side lacks;
    tuples and lists compare alike (as JSON holds them)."""
    a, b = _flat(json.loads(json.dumps(recorded))), _flat(json.loads(json.dumps(requested)))
    skip = set(ignore)
    return sorted(k for k in a.keys() | b.keys() if k not in skip and a.get(k, ...) != b.get(k, ...))


def check_same(recorded: dict, requested: dict, path: str | Path, ignore: Iterable[str] = ()) -> None:
    """InputError naming ``path`` and every differing field (with both values) unless the records agree."""
    fields = differing_fields(recorded, requested, ignore)
    if fields:
        a, b = _flat(json.loads(json.dumps(recorded))), _flat(json.loads(json.dumps(requested)))
        detail = "; ".join(f"{k}: {a.get(k, 'unset')} there, {b.get(k, 'unset')} here" for k in fields)
        raise InputError(f"holds output of another configuration ({detail}); give the same values, "
                         "--no-resume to recompute from scratch, or another --out", path)
