"""Saved per-run results and their fingerprints: what lets an interrupted evaluation resume.

Each run's result (evaluate) or each run and world's (ceiling) is written as
it finishes to ``folder/NAME-DIGEST.json``; the digest covers the run's
weights and config, the configuration, the worlds (:func:`inputs_digest` for
evaluate) and the package's code, so a saved result is reused only for exactly
the same computation.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from ..checkpoints import MODEL_META, MODEL_WEIGHTS
from .inputs import EvalInputs


def code_digest() -> str:
    """A digest of this package's source: a saved result is reused only if the same code computed it."""
    h = hashlib.sha256()
    for path in sorted(Path(__file__).resolve().parents[1].rglob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()


def inputs_digest(inputs: EvalInputs) -> str:
    """A digest of every world's key, episode lengths, buffer episode and query poses and embeddings, and of
    the tuned settings (and forgetting factors) read from an earlier evaluation."""
    h = hashlib.sha256(json.dumps([inputs.tuned_from, inputs.forgetting_from], sort_keys=True).encode())
    for w in inputs.worlds + [None] + inputs.tuning_worlds:
        if w is not None:
            h.update(json.dumps([w.key, [len(e.control) for e in w.episodes], w.buffer_episode]).encode())
            h.update(w.queries.pose.numpy().tobytes())
            h.update(w.queries.embedding.numpy().tobytes())
    return h.hexdigest()


def saved_path(folder: Path, name: str, run: Path | None, *parts: str) -> Path:
    """``folder/NAME-DIGEST.json``: the digest of ``parts`` (the code's :func:`code_digest`, the inputs', the
    configuration's) and of the run's weights and config (``run``; None for a method without a run, the
    bicycle), so that a saved result is reused only for exactly this computation."""
    h = hashlib.sha256("".join(parts).encode())
    if run is not None:
        for file in (MODEL_META, MODEL_WEIGHTS):
            h.update((run / file).read_bytes())
    return folder / f"{name}-{h.hexdigest()[:16]}.json"


def read_saved(path: Path) -> list[dict] | None:
    """The entries saved at ``path``; None when absent or unreadable (the run is evaluated again)."""
    try:
        return json.loads(path.read_text())["entries"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
