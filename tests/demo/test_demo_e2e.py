"""`vertiadaptor demo --preset tiny` end to end: every stage on real (small) worlds, as CI runs it."""

import json
import math

import pytest

from vertiadaptor import cli
from vertiadaptor.demo.presets import PRESETS
from vertiadaptor.models.tuning_grids import TUNED_GRIDS


@pytest.mark.slow
def test_tiny_preset_runs_every_stage_and_gives_finite_results(tmp_path, capsys):
    out = tmp_path / "tiny"
    assert cli.main(["demo", "--preset", "tiny", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["report"] == str(out / "report.html") and (out / "report.html").stat().st_size > 0
    res = json.loads((out / "evaluation" / "results.json").read_text())
    assert {w["level"] for w in res["worlds"]} == {"low", "medium", "high"}
    tuned = {f"{r.name}-tuned" for r in PRESETS["tiny"].runs if r.method in TUNED_GRIDS and r.name == r.method}
    assert set(res["mse"]) == {r.name for r in PRESETS["tiny"].runs} | tuned | {"bicycle"}
    for label, levels in res["mse"].items():
        assert all(math.isfinite(v["mean"]) for v in levels.values()), label
    for label in tuned:  # never worse than unadapted on the held-out part
        for rows in res["per_world"][label].values():
            for world, row in rows.items():
                if "holdout" in row:
                    assert row["holdout"]["adapted"] <= row["holdout"]["prior"] + 1e-9, (label, world)
    assert sum("holdout" in row for rows in res["per_world"]["node-tuned"].values() for row in rows.values()) == 3
