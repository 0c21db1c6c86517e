"""The methods' names in the report and the footnotes that say each one's settings.

A results label (docs/evaluation.md) is a registry method, its ablation flags and ``-tuned`` for the tuned
configuration: ``va``, ``va-tuned``, ``va-fixed``, ``va-nosem``, ``node``, ``node-tuned``, ``bicycle``, ...
The tables show it as the method's name, the flags and the configuration: ``VA``, ``VA (tuned)``,
``VA-fixed``, ``VA-nosem``, ``NODE (paper)``, ``NODE (tuned)``, ``bicycle``. What a configuration is (the
settings tuning chose, what the references do) goes into a footnote below the accuracy table, keyed by a
superscript marker on the name.
"""

from __future__ import annotations

from ..models.baselines.bicycle import REFERENCE
from .document import marker
from .numbers import setting

NAMES = {"va": "VA", "va-vel": "VA-vel", "va-hist": "VA-hist", "mlp": "MLP", "mlp-vel": "MLP-vel",
         "mlp-hist": "MLP-hist", "node": "NODE", "node-vel": "NODE-vel", "node-hist": "NODE-hist", "maml": "MAML",
         "maml-vel": "MAML-vel", "maml-hist": "MAML-hist", REFERENCE: "bicycle"}
"""registry methods (and the reference) as the tables name them"""
CAPACITY_MATCHED = "va-fixed"
TUNED = "-tuned"


def method_of(results: dict, label: str) -> str:
    """The registry method of a results label (when the file does not say: its first dash-separated part, with
    ``-vel`` or ``-hist`` where it follows)."""
    parts = label.split("-")
    return results["methods"].get(label, {}).get("method") or \
        "-".join(parts[:2] if parts[1:2] in (["vel"], ["hist"]) else parts[:1])


def is_baseline(results: dict, label: str) -> bool:
    return method_of(results, label) not in ("va", REFERENCE)


def _in_paper_configuration(results: dict, label: str) -> bool:
    """A baseline (MLP, NODE, MAML, their -vel variants) without ablation flags, adapted with the paper's settings; VA-type
    methods are the paper's own and carry no suffix."""
    method = method_of(results, label)
    return label == method and is_baseline(results, label) and not method.startswith("va")


STREAMED = {"-dagger": "†", "-rls": "‡"}
"""the streaming protocol's modes after the first adaptation (``evaluate.streaming``) and their marks"""


def name(results: dict, label: str) -> str:
    """The label as the tables show it: ``VA``, ``VA (tuned)``, ``VA-nosem``, ``NODE (paper)``, ``bicycle``;
    a streaming mode marked: ``VA (tuned)†`` (re-adapted periodically), ``VA‡`` (recursive least squares)."""
    for suffix, mark in STREAMED.items():
        if label.endswith(suffix):
            return name(results, label.removesuffix(suffix)) + mark
    method = method_of(results, label)
    bare = label.removesuffix(TUNED)
    flags = bare[len(method):] if bare.startswith(method) else ""
    shown = NAMES.get(method, method) + flags if bare.startswith(method) else bare
    if label.endswith(TUNED):
        return f"{shown} (tuned)"
    return f"{shown} (paper)" if _in_paper_configuration(results, label) else shown


def settings(overrides: dict) -> str:
    """Configuration overrides as ``key=value``, comma-separated."""
    return ", ".join(f"{k}={setting(v)}" for k, v in overrides.items())


def _tuned(results: dict, label: str) -> str:
    by_seed = {seed: settings(entry.get("overrides", {})) or "the defaults"
               for seed, entry in (results.get("tuning") or {}).get(label, {}).items()}
    source = results.get("tuning_source") or {}
    where = (f"Tuned settings chosen by the evaluation of {source.get('path')}" if source.get("from") == "results"
             else "Tuned on the validation worlds")
    if not by_seed:
        return f"{where} (the chosen settings are not in this results file)."
    groups: dict[str, list[str]] = {}
    for seed, chosen in by_seed.items():
        groups.setdefault(chosen, []).append(seed)
    chosen = "; ".join(f"{text} ({'seed' if len(seeds) == 1 else 'seeds'} {', '.join(seeds)})"
                       for text, seeds in groups.items())
    return f"{where}: {chosen}."


def configuration(results: dict, label: str) -> str | None:
    """What a label's configuration is, as its footnote says it (None for an ablation variant, which the
    ablation table's note explains)."""
    for suffix in STREAMED:
        if label.endswith(suffix):
            p = results.get("protocol", {})
            how = (f"re-adapted every {setting(p.get('stream_period_s', '?'))} s on the last {p.get('examples', '?')} "
                   "transitions" if suffix == "-dagger" else
                   f"recursive least squares after every transition (forgetting {setting(p.get('stream_forgetting', '?'))})")
            return f"Streaming: {configuration(results, label.removesuffix(suffix)) or name(results, label.removesuffix(suffix))}; then {how}."
    if label == method_of(results, label) and label.startswith("va"):
        return "Coefficients from one regularised least-squares solve on the buffer (the paper's adaptation)."
    if label == CAPACITY_MATCHED:
        return "Capacity-matched neural ODE reference: one trained coefficient vector, not adapted."
    if label == REFERENCE:
        return "Kinematic bicycle, no learning: speed and steering gains and a speed lag fitted on the buffer."
    if label.endswith(TUNED):
        return _tuned(results, label)
    if _in_paper_configuration(results, label):
        return "The paper's adaptation settings (docs/evaluation.md)."
    return None


def marked_names(results: dict, labels: list[str], notes) -> tuple[dict[str, str], list[str]]:
    """Each label's name with the marker of its note (``notes(label)``: the note's text or None), and the
    footnotes (``marker text``) in order; labels with the same note share its marker."""
    markers: dict[str, str] = {}
    shown = {}
    for lb in labels:
        text = notes(lb)
        if text is not None and text not in markers:
            markers[text] = marker(len(markers))
        shown[lb] = name(results, lb) + (markers[text] if text is not None else "")
    return shown, [f"{m} {text}" for text, m in markers.items()]
