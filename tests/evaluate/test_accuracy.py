"""Accuracy of a trained run on held-out worlds, per level."""

import json

from vertiadaptor import cli


def test_evaluate_run_per_level(recorded_dataset, tmp_path, capsys):
    cli.main(["dataset", "split", str(recorded_dataset.path), "--test-fraction", "0.34", "--val-fraction", "0.17"])
    run = tmp_path / "run"
    assert cli.main(["train", "--data", str(recorded_dataset.path), "--embeddings", "none", "--out", str(run),
                     "--preset", "tiny", "--steps", "2", "--no-progress"]) == 0
    capsys.readouterr()
    assert cli.main(["evaluate", "--run", str(run), "--data", str(recorded_dataset.path), "--embeddings", "none",
                     "--batches", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    levels = [lv for lv in ("low", "medium", "high") if lv in res]
    assert res["worlds"] == 2 and sum(res[lv]["worlds"] for lv in levels) == 2
    for part in [res["all"]] + [res[lv] for lv in levels]:
        assert part["pos_err_m"] > 0 and part["pos_err_m_prior"] > 0
