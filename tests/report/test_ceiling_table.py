"""The adaptation ceiling in the report: DIR/ceiling.json and each compared evaluation's, every number against
the file, a malformed file one error naming it."""

from __future__ import annotations

import json

import pytest

from test_report import close, md_tables, report

from vertiadaptor import cli
from vertiadaptor.evaluate.ceiling import CEILING_FILE, SCHEMA, summarise

HEADER = ["level", "prior", "buffer (VA*)", "buffer, rollout fit", "whole buffer drive", "last 281 before each query",
          "RLS along the drive (VA‡)", "one-step fit on the queries", "rollout fit on the queries", "ceiling",
          "gap closed [%]", "in-sample rollout fit [%]", "buffer − prior [95% CI]", "buffer − midpoint [95% CI]", "RLS − buffer [95% CI]", "worlds", "units"]
DOF_HEADER = ["coefficients", "x [m²]", "y [m²]", "z [m²]", "roll [rad²]", "pitch [rad²]", "yaw [rad²]", "MSE"]


def _ceiling(scale: float) -> dict:
    rows = []
    for k, (world, level) in enumerate((("a", "low"), ("b", "low"), ("c", "high"))):
        for run in ("s0", "s1"):
            prior, ceiling = scale * (3 + k), scale * (1 + 0.1 * k)
            mse = {"prior": prior, "ceiling": ceiling, "buffer": prior - scale * (0.5 + 0.4 * k + (run == "s1") * 0.3),
                   "episode": scale * 2.5, "recent-281": scale * 2.0, "rls": scale * (1.8 + 0.2 * k),
                   "queries-one-step": scale * 1.5, "buffer-rollout": prior - scale * 0.6,
                   "queries-rollout": scale * (1.2 + 0.1 * k)}
            rows.append({"run": run, "world": world, "level": level, **mse,
                         "dof": {s: [v * (1 + 0.1 * d) for d in range(6)] for s, v in mse.items()}})
    return {"schema": SCHEMA, "runs": ["s0", "s1"], "protocol": "other-drive", "examples": 281, "horizon": 8,
            "sources": ["prior", "buffer", "buffer-rollout", "episode", "recent-281", "rls", "queries-one-step",
                        "queries-rollout", "ceiling"],
            **summarise(rows, recent=(281,)), "per_world": rows}


def _rows(md: str, title: str) -> tuple[list[str], list[list[str]]]:
    tables = md_tables(md)
    titles = [block.split("\n", 1)[0] for block in md.split("### ")[1:]]
    return tables[titles.index(title)]


def test_the_ceiling_tables_show_every_number_of_their_files(results_dir, results):
    main, target = _ceiling(0.01), _ceiling(0.03)
    (results_dir / CEILING_FILE).write_text(json.dumps(main))
    (results_dir / "target").mkdir()
    (results_dir / "target" / "results.json").write_text(json.dumps(results))
    (results_dir / "target" / CEILING_FILE).write_text(json.dumps(target))
    summary = report(results_dir, "--compare", f"target={results_dir / 'target'}")
    assert {"ceiling", "ceiling_dof", "ceiling-target", "ceiling_dof-target"} <= set(summary["tables"])
    md = (results_dir / "report.md").read_text()
    assert f"From {results_dir / CEILING_FILE}." in md
    for prefix, study in (("", main), ("target: ", target)):
        header, rows = _rows(md, f"{prefix}Adaptation ceiling: VA's MSE per coefficient source")
        assert header == HEADER and [r[0] for r in rows] == ["low", "high", "all"]
        for row in rows:
            lv = row[0]
            for cell, source in zip(row[1:10], study["sources"]):
                close(cell, study["mse"][lv][source])
            close(row[10], 100 * study["buffer_gap_closed"][lv])
            close(row[11], 100 * study["queries_gap_closed"][lv]["queries-rollout"])
            for cell, key in zip(row[12:15], ("buffer_minus_prior", "buffer_minus_midpoint", "rls_minus_buffer")):
                d = study["paired"][lv][key]
                mean, _, interval = cell.partition(" [")
                close(mean, d["mean"])
                lo, hi = interval.rstrip("]").split(", ")
                for c, v in zip((lo, hi), d["ci95"]):
                    close(c, v)
            assert row[15:] == [str(study["worlds"][lv]), str(study["units"][lv])]
        assert rows[1][12].endswith("[–, –]")  # one high world: no interval
        header, rows = _rows(md, f"{prefix}Adaptation ceiling per DoF (all test worlds)")
        assert header == DOF_HEADER and len(rows) == len(study["sources"])
        for row, source in zip(rows, study["sources"]):
            for cell, v in zip(row[1:7], study["mse_dof"]["all"][source]):
                close(cell, v)
            close(row[7], sum(study["mse_dof"]["all"][source]) / 6)


@pytest.mark.parametrize("case", ["schema", "no paired"])
def test_a_malformed_ceiling_file_is_one_error_naming_it(case, results_dir, capsys):
    study = _ceiling(0.01)
    if case == "schema":
        study["schema"] = "vertiadaptor.ceiling/0"
    else:
        del study["paired"]
    (results_dir / CEILING_FILE).write_text(json.dumps(study))
    assert cli.main(["report", str(results_dir)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {results_dir / CEILING_FILE}: ") and err.count("\n") == 1, err
    assert not (results_dir / "report.html").exists()


def test_the_coefficient_spread_table_shows_the_file(results_dir):
    study = _ceiling(0.01)
    for i, row in enumerate(study["per_world"]):  # two drives of world a, one of b and c for run s0 and s1 alike
        row["world"] = "a" if i < 4 else row["world"]
        row["alpha"] = {"buffer": [0.1 * i, 1.0 - 0.05 * i], "ceiling": [0.0, 0.0]}
    study = {**study, **summarise(study["per_world"], recent=(281,))}
    spread = study["coefficient_spread"]
    assert spread is not None and set(spread["per_run"]) == {"s0", "s1"}
    (results_dir / CEILING_FILE).write_text(json.dumps(study))
    summary = report(results_dir)
    assert "coefficient_spread" in summary["tables"]
    header, rows = _rows((results_dir / "report.md").read_text(),
                         "Where the adapted coefficients vary: between drives against between worlds")
    assert header == ["run", "between drives of a world", "between worlds", "ratio", "worlds", "drives"]
    assert [r[0] for r in rows] == ["s0", "s1", "mean over runs"]
    for row, run in zip(rows, ("s0", "s1")):
        close(row[1], spread["per_run"][run]["between_drives"]), close(row[2], spread["per_run"][run]["between_worlds"])
    close(rows[-1][3], spread["ratio"])
