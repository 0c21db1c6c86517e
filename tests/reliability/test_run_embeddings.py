"""`evaluate` uses the embedding cache a run was trained with and refuses another."""

from __future__ import annotations

import json

import pytest

from vertiadaptor.cli import main
from vertiadaptor.evaluate import commands
from vertiadaptor.models.checkpoint import FORMAT, VERSION


@pytest.fixture
def runs(tmp_path):
    """``runs(*keys)``: run directories whose model.json (of the current format, nothing else in it that
    ``evaluate`` reads first) records those embedding keys (None: none)."""
    def make(*keys):
        out = []
        for k, key in enumerate(keys):
            run = tmp_path / f"run{k}"
            run.mkdir()
            (run / "model.json").write_text(json.dumps({"format": FORMAT, "version": VERSION, "method": "va", "step": 0,
                                                        "model": {}, "stats": {}, "sha256": "0" * 64,
                                                        "data": {"source": "dataset", "embeddings": key}}))
            out.append(run)
        return out
    return make


@pytest.fixture
def evaluated(monkeypatch):
    """The EvaluateConfig ``evaluate`` hands to ``evaluate_runs`` (which is stubbed out)."""
    seen = {}

    def stub(runs, data, cfg, **execution):
        seen["cfg"] = cfg
        return {"mse": {}, "worlds": [], "skipped_worlds": [], "adapt_s": {}, "split": cfg.split, "tuning_source": None,
                "methods": {}, "data": str(data)}
    monkeypatch.setattr(commands, "evaluate_runs", stub)
    return seen


def _evaluate(runs, tmp_path, *flags) -> int:
    return main(["evaluate", "--runs", *map(str, runs), "--data", str(tmp_path / "data"), "--out",
                 str(tmp_path / "ev"), "--json", *flags])


def test_the_runs_key_is_the_default(runs, evaluated, tmp_path):
    assert _evaluate(runs("0123abcd", "0123abcd"), tmp_path) == 0
    assert evaluated["cfg"].embeddings == "0123abcd"


def test_a_run_trained_without_terrain_input_is_evaluated_without(runs, evaluated, tmp_path):
    assert _evaluate(runs(None), tmp_path) == 0 and evaluated["cfg"].embeddings == "none"


def test_a_mismatch_is_refused_naming_the_run(runs, evaluated, tmp_path, capsys):
    (run,) = runs("0123abcd")
    assert _evaluate([run], tmp_path, "--embeddings", "ffff0000") == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"error: {run / 'model.json'}: the run was trained with embeddings '0123abcd', not --embeddings "
                   "'ffff0000': its numbers would be meaningless (leave --embeddings out to use the run's)")
    assert "cfg" not in evaluated


def test_runs_of_different_caches_are_refused(runs, evaluated, tmp_path, capsys):
    assert _evaluate(runs("0123abcd", None), tmp_path) == 2
    assert "trained with different embedding caches" in capsys.readouterr().err and "cfg" not in evaluated
