"""``evaluate --split all``: a store without a split evaluated whole, tuned settings from another evaluation's
results or from the runs' own validation worlds, never from the evaluated worlds."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

import tiny_adapt_runs

from vertiadaptor import cli
from vertiadaptor.dataset.store import DatasetStore

PROTOCOL = ["--examples", "12", "--horizon", "4", "--max-horizon", "8", "--query-stride", "3"]


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="session")
def unsplit(tiny_runs, tmp_path_factory) -> Path:
    """New worlds (none of the runs' store) in a store with no split, with the runs' codes."""
    data = tiny_adapt_runs.collect_store(tmp_path_factory.mktemp("unsplit"), ("medium", "high"), 40)
    tiny_adapt_runs.encode(data, tiny_runs)
    return data


def _evaluate(capsys, *args) -> tuple[int, dict | None, str]:
    code = cli.main(["evaluate", *args, *PROTOCOL, "--no-progress", "--json"])
    out = capsys.readouterr()
    return code, json.loads(out.out.strip().splitlines()[-1]) if code == 0 else None, out.err


def test_a_store_without_a_split_is_evaluated_whole(tiny_runs, unsplit, tmp_path, capsys):
    runs = [str(tiny_runs / "va"), str(tiny_runs / "node")]
    code, _, err = _evaluate(capsys, "--runs", *runs, "--data", str(unsplit), "--out", str(tmp_path / "e0"))
    assert code == 2 and "no test worlds" in err, err
    code, summary, _ = _evaluate(capsys, "--runs", *runs, "--data", str(unsplit), "--out", str(tmp_path / "own"),
                                 "--split", "all")
    assert code == 0 and summary["split"] == "all" and summary["worlds"] == 2
    assert summary["tuning_source"] == {"from": "validation", "data": str(tiny_runs / "data.zarr"), "split": "val"}
    own = json.loads((tmp_path / "own" / "results.json").read_text())
    names = {DatasetStore(unsplit).world_meta(k)["name"] for k in DatasetStore(unsplit).world_hashes()}
    assert {w["name"] for w in own["worlds"]} == names and own["tuning_source"] == summary["tuning_source"]
    val = DatasetStore(tiny_runs / "data.zarr").splits()["val"]
    table = own["tuning"]["node-tuned"]["0"]["table"]
    assert table and all(set(row["mse_worlds"]) == {DatasetStore(tiny_runs / "data.zarr").world_meta(k)["name"]
                                                    for k in val} for row in table)

    results = tmp_path / "own" / "results.json"  # the same choice read back: the same numbers
    code, summary, _ = _evaluate(capsys, "--runs", *runs, "--data", str(unsplit), "--out", str(tmp_path / "from"),
                                 "--split", "all", "--tuned-from", str(results))
    assert code == 0 and summary["tuning_source"] == {"from": "results", "path": str(results)}
    again = json.loads((tmp_path / "from" / "results.json").read_text())
    for label in ("va-tuned", "node-tuned"):
        assert again["tuning"][label]["0"]["overrides"] == own["tuning"][label]["0"]["overrides"]
        assert again["tuning"][label]["0"]["table"] == []
        assert again["mse"][label]["all"]["mean"] == pytest.approx(own["mse"][label]["all"]["mean"], rel=1e-6)


def test_tuning_never_comes_from_the_evaluated_worlds(tiny_runs, tmp_path, capsys):
    code, _, err = _evaluate(capsys, "--runs", str(tiny_runs / "node"), "--data", str(tiny_runs / "data.zarr"),
                             "--out", str(tmp_path / "e"), "--split", "all")
    assert code == 2 and err.count("\n") == 1 and "are among the evaluated worlds" in err
    assert f"{tiny_runs / 'data.zarr'}:" in err and "--tuned-from" in err
    bad = tmp_path / "results.json"
    bad.write_text(json.dumps({"tuning": {"mlp-tuned": {"0": {"overrides": {}}}}}))
    code, _, err = _evaluate(capsys, "--runs", str(tiny_runs / "node"), "--data", str(tiny_runs / "data.zarr"),
                             "--out", str(tmp_path / "f"), "--split", "all", "--tuned-from", str(bad))
    assert code == 2 and err.count("\n") == 1 and f"{bad}: no tuned settings of node-tuned seed 0" in err
