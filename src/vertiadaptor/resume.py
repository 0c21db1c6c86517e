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


def _as_json(record: dict) -> dict[str, object]:
    """``record`` flattened to dotted names, its values as JSON holds them (tuples and lists alike)."""
    return _flat(json.loads(json.dumps(record)))


def _differing(a: dict[str, object], b: dict[str, object], ignore: Iterable[str]) -> list[str]:
    skip = set(ignore)
    return sorted(k for k in a.keys() | b.keys() if k not in skip and a.get(k, ...) != b.get(k, ...))


def differing_fields(recorded: dict, requested: dict, ignore: Iterable[str] = ()) -> list[str]:
    """Dotted names of the fields (nested dicts flattened) whose values differ, or that one side lacks;
    tuples and lists compare alike (as JSON holds them)."""
    return _differing(_as_json(recorded), _as_json(requested), ignore)


def differences(recorded: dict, requested: dict, ignore: Iterable[str] = ()) -> str:
    """The differing fields (:func:`differing_fields`) with both values, ``"NAME: A there, B here; ..."``; empty
    when the records agree."""
    a, b = _as_json(recorded), _as_json(requested)
    return "; ".join(f"{k}: {a.get(k, 'unset')} there, {b.get(k, 'unset')} here" for k in _differing(a, b, ignore))


def check_same(recorded: dict, requested: dict, path: str | Path, ignore: Iterable[str] = ()) -> None:
    """InputError naming ``path`` and every differing field (with both values) unless the records agree."""
    detail = differences(recorded, requested, ignore)
    if detail:
        raise InputError(f"holds output of another configuration ({detail}); give the same values, "
                         "resume=False to recompute from scratch, or another out folder", path, field=("resume", "out"))
