"""What the report reads: DIR/results.json (required) and, when present, the navigation results, the embedding
quality check (``embed probe --out``), the embedding figure (``embed show --out``) and the adaptation ceiling
(``vertiadaptor ceiling``'s ceiling.json); the results.json (and ceiling.json) of each evaluation compared with
it (name -> folder)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Mapping

from ..errors import InputError
from ..evaluate.ceiling import CEILING_FILE
from ..evaluate.ceiling import SCHEMA as CEILING_SCHEMA
from ..evaluate.results import SCHEMA as RESULTS_SCHEMA
from ..files import read_json

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NAVIGATION_FIGURES = ("paths-*.png", "frames-*.png")
"""figures of `vertiadaptor navigate` (in figures/ beside navigation.json): driven paths per world, a frame strip"""
REQUIRED_KEYS = ("protocol", "worlds", "methods", "mse")
"""keys without which a results file cannot give the accuracy table"""
COMPARE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_-]*")
"""a compared evaluation's name: it goes into table keys and titles"""


@dataclasses.dataclass
class Compared:
    """An evaluation shown beside the main one: its name, its results file and the results."""

    name: str
    results_path: Path
    results: dict
    ceiling_path: Path | None = None
    ceiling: dict | None = None


@dataclasses.dataclass
class ReportInputs:
    results_path: Path
    results: dict
    navigation_path: Path | None = None
    navigation: dict | None = None
    probe_path: Path | None = None
    probe: dict | None = None
    embed_figure: Path | None = None
    ceiling_path: Path | None = None
    ceiling: dict | None = None
    navigation_figures: list[Path] = dataclasses.field(default_factory=list)
    compared: list[Compared] = dataclasses.field(default_factory=list)


def _optional(given: Path | None, default: Path) -> Path | None:
    """``given`` (which must exist), else ``default`` when it exists, else None."""
    if given is not None:
        if not given.is_file():
            raise InputError("missing file", given)
        return given
    return default if default.is_file() else None


def _json_object(path: Path) -> dict:
    obj = read_json(path)
    if not isinstance(obj, dict):
        raise InputError(f"expected a JSON object, got {type(obj).__name__}", path)
    return obj


def load_results(path: Path) -> dict:
    """A results file of ``vertiadaptor evaluate`` (its schema and the keys the accuracy table needs)."""
    results = _json_object(path)
    if results.get("schema") != RESULTS_SCHEMA:
        raise InputError(f"unsupported results schema {results.get('schema')!r} (expected {RESULTS_SCHEMA})", path)
    missing = [k for k in REQUIRED_KEYS if not isinstance(results.get(k), (dict, list))]
    if missing:
        raise InputError(f"malformed results: missing {', '.join(missing)}", path)
    return results


def load_ceiling(directory: Path) -> tuple[Path | None, dict | None]:
    """``directory``'s ceiling.json (its schema checked) and its content, or (None, None) without one."""
    path = Path(directory) / CEILING_FILE
    if not path.is_file():
        return None, None
    ceiling = _json_object(path)
    if ceiling.get("schema") != CEILING_SCHEMA:
        raise InputError(f"unsupported ceiling schema {ceiling.get('schema')!r} (expected {CEILING_SCHEMA})", path)
    return path, ceiling


def load_compared(compare: Mapping[str, Path]) -> list[Compared]:
    """The evaluations of ``compare`` (name -> DIR): each name a simple identifier; DIR/results.json."""
    compared: list[Compared] = []
    for label, directory in compare.items():
        if not COMPARE_NAME.fullmatch(label):
            raise InputError(f"compare name {label!r}: letters, digits, _ or - starting with a letter",
                             field="compare")
        path = Path(directory) / "results.json"
        compared.append(Compared(label, path, load_results(path), *load_ceiling(Path(directory))))
    return compared


def load_inputs(directory: Path, navigation: Path | None = None, probe: Path | None = None,
                embed_figure: Path | None = None, compare: Mapping[str, Path] | None = None) -> ReportInputs:
    """The report's inputs from ``directory`` (``results.json``, ``navigation.json`` and the navigation
    figures beside it, ``probe.json``, ``embeddings.png``, ``ceiling.json``; an explicit path replaces the default
    and must exist) and the evaluations of ``compare`` (name -> DIR)."""
    directory = Path(directory)
    path = directory / "results.json"
    inputs = ReportInputs(path, load_results(path), compared=load_compared(compare or {}))
    inputs.navigation_path = _optional(navigation, directory / "navigation.json")
    if inputs.navigation_path is not None:
        inputs.navigation = _json_object(inputs.navigation_path)
        figures = inputs.navigation_path.parent / "figures"
        inputs.navigation_figures = [p for pattern in NAVIGATION_FIGURES for p in sorted(figures.glob(pattern))]
    inputs.probe_path = _optional(probe, directory / "probe.json")
    inputs.probe = _json_object(inputs.probe_path) if inputs.probe_path else None
    inputs.ceiling_path, inputs.ceiling = load_ceiling(directory)
    inputs.embed_figure = _optional(embed_figure, directory / "embeddings.png")
    if inputs.embed_figure is not None and inputs.embed_figure.read_bytes()[:8] != PNG_SIGNATURE:
        raise InputError("not a PNG file", inputs.embed_figure)
    return inputs
