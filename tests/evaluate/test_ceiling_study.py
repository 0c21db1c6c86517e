"""``vertiadaptor ceiling``: every coefficient source scored as the evaluation scores it, the ceiling at most
every start, and the pooled and paired summaries against hand-computed values."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.stats
import torch

from vertiadaptor import cli
from vertiadaptor.dataset.splits import held_out_worlds
from vertiadaptor.dataset.store import DatasetStore
from vertiadaptor.evaluate.ceiling import (CEILING_BOUNDS, CEILING_FILE, SCHEMA, _recent_fits, _rls_predictors,
                                           summarise)
from vertiadaptor.evaluate.config import EvaluateConfig
from vertiadaptor.evaluate.protocol import EvalProtocol, load_eval_worlds
from vertiadaptor.evaluate.results import evaluate_runs
from vertiadaptor.models import RLSAdapter, RLSConfig, load_run
from vertiadaptor.models.va.ceiling import STOP_REASONS

PROTOCOL = EvalProtocol(examples=12, horizon=4, max_horizon=8, query_stride=3)
FLAGS = ["--examples", "12", "--horizon", "4", "--max-horizon", "8", "--query-stride", "3"]

pytestmark = pytest.mark.usefixtures("one_thread")


def _ceiling(capsys, *args) -> tuple[int, dict | None, str]:
    code = cli.main(["ceiling", *args, *FLAGS, "--json"])
    out = capsys.readouterr()
    return code, json.loads(out.out.strip().splitlines()[-1]) if code == 0 else None, out.err


def test_the_buffer_and_the_prior_are_what_evaluate_reports_and_the_ceiling_beats_every_start(tiny_runs, tmp_path,
                                                                                            capsys):
    runs = [tiny_runs / "va", tiny_runs / "va-vel"]
    code, summary, err = _ceiling(capsys, "--runs", *map(str, runs), "--data", str(tiny_runs / "data.zarr"),
                                  "--out", str(tmp_path), "--recent", "5", "--ceiling-iters", "10",
                                  "--path-ceiling")
    assert code == 0, err
    study = json.loads((tmp_path / CEILING_FILE).read_text())
    problems = len(study["per_world"]) // 2  # the buffer rotates over the test world's drives
    assert study["schema"] == SCHEMA and summary["units"] == len(study["per_world"]) == 2 * problems
    assert problems > 1 and [r["buffer_episode"] for r in study["per_world"][:problems]] == list(range(problems))
    assert study["sources"] == ["prior", "buffer", "buffer-rollout", "episode", "recent-5", "rls", "queries-one-step",
                                "queries-rollout", "ceiling", "path-ceiling"]
    assert study["ceiling_bounds"] == CEILING_BOUNDS and "a bound for rls and the ceiling" in CEILING_BOUNDS
    assert study["path_ceiling"] is True and summary["rls_gap_closed"] == study["rls_gap_closed"]["all"]
    assert study["ceiling_starts"] == 2 and all(len(r["ceiling_fit"]["runs"]) == 2 for r in study["per_world"])
    assert all(r["ceiling_fit"]["stopped"] in STOP_REASONS for r in study["per_world"])
    results = evaluate_runs(runs, tiny_runs / "data.zarr", EvaluateConfig(protocol=PROTOCOL, tuned=False,
                                                                           reference=False))
    for label in ("va", "va-vel"):  # evaluate's world: the mean over its problems
        rows = [r for r in study["per_world"] if r["run"].endswith(f"/{label}")]
        (evaluated,) = results["per_world"][label].values()
        assert np.mean([r["buffer"] for r in rows]) == pytest.approx(evaluated[rows[0]["world"]]["mse"], rel=1e-6)
        assert np.mean([r["prior"] for r in rows]) == pytest.approx(results["mse_prior"][label]["all"]["mean"],
                                                                    rel=1e-6)
        assert np.mean([r["dof"]["buffer"] for r in rows], 0) == pytest.approx(evaluated[rows[0]["world"]]["mse_dof"],
                                                                               rel=1e-5)
    for row in study["per_world"]:
        for start in ("prior", "buffer", "queries-one-step", "queries-rollout"):
            assert row["ceiling"] <= row[start] * (1 + 1e-6)
        assert row["queries-rollout"] <= row["queries-one-step"] * (1 + 1e-6)  # never worse than its start
        assert row["queries_gap_closed"]["queries-rollout"] == pytest.approx(
            (row["prior"] - row["queries-rollout"]) / (row["prior"] - row["ceiling"]))
        assert row["buffer_gap_closed"] == pytest.approx((row["prior"] - row["buffer"])
                                                         / (row["prior"] - row["ceiling"]))
        assert np.mean(row["dof"]["ceiling"]) == pytest.approx(row["ceiling"], rel=1e-5)
        # the path ceiling: at most rls (its start) and the ceiling, at rls's own rate of change
        assert row["path-ceiling"] <= min(row["rls"], row["ceiling"]) * (1 + 1e-6)
        assert np.mean(row["dof"]["path-ceiling"]) == pytest.approx(row["path-ceiling"], rel=1e-5)
        assert row["rls_gap_closed"] == pytest.approx((row["prior"] - row["rls"])
                                                      / (row["prior"] - row["path-ceiling"]))
        fit = row["path_ceiling_fit"]
        assert fit["stopped"] in STOP_REASONS and [r["start"] for r in fit["runs"]] == sorted(
            ["rls", "ceiling"], key=lambda s: row[s])
        assert fit["max_ratio"] <= 1 + 1e-9 and 0 <= fit["at_bound"] <= 1
        assert max(fit["rate"].values()) == pytest.approx(row["rate"]["rls"] * (1 + 1e-6), rel=1e-9)
        assert row["rate"]["rls"] > 0 and row["rate"]["recent-5"] > 0
    assert study["mse"]["all"]["path-ceiling"] == pytest.approx(np.mean([r["path-ceiling"]
                                                                        for r in study["per_world"]]))
    assert study["mse"]["all"]["ceiling"] == pytest.approx(np.mean([r["ceiling"] for r in study["per_world"]]))


def test_two_workers_give_the_rows_of_one_and_a_rerun_reuses_them(tiny_runs, tmp_path, capsys):
    """Each (run, world) is a task: two worker processes give the rows one process gives, in run order; a rerun
    of the same study reads every row back; another configuration on the same folder is refused by field."""
    runs = [str(tiny_runs / "va"), str(tiny_runs / "va-vel")]
    args = ["--runs", *runs, "--data", str(tiny_runs / "data.zarr"), "--recent", "5", "--ceiling-iters", "10"]
    one, two = tmp_path / "one", tmp_path / "two"
    assert _ceiling(capsys, *args, "--out", str(one), "--workers", "1")[0] == 0
    assert _ceiling(capsys, *args, "--out", str(two), "--workers", "2")[0] == 0
    first, second = (json.loads((d / CEILING_FILE).read_text()) for d in (one, two))
    assert list(dict.fromkeys(r["run"] for r in second["per_world"])) == runs
    for a, b in zip(first["per_world"], second["per_world"]):
        assert b["world"] == a["world"] and b["ceiling"] == pytest.approx(a["ceiling"], rel=1e-6)
        assert b["buffer"] == pytest.approx(a["buffer"], rel=1e-6) and b["rls"] == pytest.approx(a["rls"], rel=1e-6)
    assert second["execution"] == {"workers": 2, "tasks": 2, "reused": 0}
    (two / CEILING_FILE).unlink()
    assert _ceiling(capsys, *args, "--out", str(two), "--workers", "2")[0] == 0
    again = json.loads((two / CEILING_FILE).read_text())
    assert again["execution"]["reused"] == 2 and again["per_world"] == second["per_world"]
    code, _, err = _ceiling(capsys, *args[:-1], "5", "--out", str(two))
    assert code == 2 and "ceiling_iters: 10 there, 5 here" in err
    code, _, err = _ceiling(capsys, *args, "--path-ceiling", "--out", str(two))
    assert code == 2 and "path_ceiling: False there, True here" in err


def test_rls_at_each_window_has_seen_exactly_the_drive_before_it(tiny_runs):
    """VA-double-dagger at a window = RLS from VA* fed, in order, the window's episode before its start (after
    the buffer on the buffer's episode); moving the poses after the window's first one changes nothing."""
    store = DatasetStore(tiny_runs / "data.zarr")
    (world, *_), _ = load_eval_worlds(store, held_out_worlds(store, ("test",)).held, store.resolve_embedding_key("auto"),
                                   PROTOCOL)
    model = load_run(tiny_runs / "va").model.eval()
    rls = RLSConfig(forgetting=0.95)
    at = _rls_predictors(model, world, PROTOCOL.examples, rls)
    assert sorted(at) == list(range(len(world.queries)))
    va_star = model.adapt(world.buffer(PROTOCOL.examples)).alpha
    for q, (episode, start) in enumerate(world.queries.source):
        first = PROTOCOL.examples if episode == world.buffer_episode else 0
        oracle = RLSAdapter(model, rls, examples=world.buffer(PROTOCOL.examples))
        if start > first:
            seen = world.stretch(int(episode), first, int(start) - first)
            for t in range(len(seen)):
                oracle.observe(seen.pose[t], seen.control[t], seen.embedding[t], seen.next_pose[t],
                               seen.previous_pose[t])
        else:
            torch.testing.assert_close(at[q].alpha, va_star, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(at[q].alpha, oracle.predictor.alpha, atol=0, rtol=0)
    later = world.queries.source[-1]
    episode = world.episodes[int(later[0])]
    episode.pose[int(later[1]) + 1:] += 0.5  # after the window's first pose: never observed before it
    moved = _rls_predictors(model, world, PROTOCOL.examples, rls)
    last = len(world.queries) - 1
    torch.testing.assert_close(moved[last].alpha, at[last].alpha, atol=0, rtol=0)


def test_recent_n_at_each_window_is_va_star_on_the_n_transitions_before_it(tiny_runs):
    """recent-N at a window = VA* adapted on the (at most) N transitions of its episode before its start, each
    window adapted on its own (the prior at an episode's first step), for two N at once."""
    store = DatasetStore(tiny_runs / "data.zarr")
    (world, *_), _ = load_eval_worlds(store, held_out_worlds(store, ("test",)).held, store.resolve_embedding_key("auto"),
                                   PROTOCOL)
    model = load_run(tiny_runs / "va").model.eval()
    fits = _recent_fits(model, world, (5, 9))
    assert sorted(fits) == ["recent-5", "recent-9"]
    for n in (5, 9):
        assert sorted(fits[f"recent-{n}"]) == list(range(len(world.queries)))
        for q, (episode, start) in enumerate(world.queries.source.tolist()):
            m = min(n, start)
            want = model.adapt(world.stretch(episode, start - m, m)).alpha if m else model.prior().alpha
            torch.testing.assert_close(fits[f"recent-{n}"][q].alpha, want, rtol=1e-4, atol=1e-6)


def test_a_run_that_is_not_va_type_is_refused_by_name(tiny_runs, tmp_path, capsys):
    code, _, err = _ceiling(capsys, "--runs", str(tiny_runs / "mlp"), "--data", str(tiny_runs / "data.zarr"),
                            "--out", str(tmp_path))
    assert code == 2 and err.count("\n") == 1 and str(tiny_runs / "mlp") in err and "not a VA-type run" in err
    assert not (tmp_path / CEILING_FILE).exists()


def _row(run: str, world: str, level: str, prior: float, buffer: float, ceiling: float,
         path_ceiling: float | None = None) -> dict:
    mse = {"prior": prior, "buffer": buffer, "buffer-rollout": buffer, "episode": buffer, "rls": buffer,
           "queries-one-step": ceiling, "queries-rollout": ceiling, "ceiling": ceiling}
    if path_ceiling is not None:
        mse["path-ceiling"] = path_ceiling
    return {"run": run, "world": world, "level": level, **mse, "dof": {s: [v] * 6 for s, v in mse.items()}}


def test_pooled_gap_and_paired_intervals_over_worlds_by_hand():
    rows = [_row("s0", "a", "low", 4.0, 2.0, 1.0), _row("s1", "a", "low", 6.0, 5.0, 2.0),
            _row("s0", "b", "low", 3.0, 3.5, 2.0), _row("s1", "b", "low", 5.0, 4.5, 3.0),
            _row("s0", "c", "high", 2.0, 1.0, 0.5), _row("s1", "c", "high", 2.0, 1.5, 1.5)]
    s = summarise(rows, recent=())
    assert s["units"] == {"low": 4, "high": 2, "all": 6} and s["worlds"] == {"low": 2, "high": 1, "all": 3}
    assert s["mse"]["low"]["prior"] == 4.5 and s["mse"]["low"]["buffer"] == 3.75 and s["mse"]["low"]["ceiling"] == 2.0
    assert s["buffer_gap_closed"]["low"] == pytest.approx((4.5 - 3.75) / (4.5 - 2.0))
    assert s["better_than_prior"]["all"]["buffer"] == 5
    per_world = {"a": (-2.0 - 1.0) / 2, "b": (0.5 - 0.5) / 2, "c": (-1.0 - 0.5) / 2}  # buffer - prior, seed mean
    d = np.array(list(per_world.values()))
    ci = scipy.stats.ttest_1samp(d, 0.0).confidence_interval(0.95)
    got = s["paired"]["all"]["buffer_minus_prior"]
    assert got["mean"] == pytest.approx(d.mean()) and got["n"] == 3
    assert got["ci95"] == pytest.approx([ci.low, ci.high])
    midpoint = [np.mean([r["buffer"] - (r["prior"] + r["ceiling"]) / 2 for r in rows if r["world"] == w])
                for w in "abc"]
    assert s["paired"]["all"]["buffer_minus_midpoint"]["mean"] == pytest.approx(np.mean(midpoint))
    assert np.isnan(s["paired"]["high"]["buffer_minus_prior"]["ci95"]).all()  # one world: no interval
    assert s["mse_dof"]["low"]["ceiling"] == [2.0] * 6 and s["paired"]["all"]["rls_minus_buffer"]["mean"] == 0
    assert "rls_gap_closed" not in s and "path_ceiling_minus_ceiling" not in s["paired"]["all"]  # not computed


def test_rls_share_of_the_path_ceiling_gap_by_hand():
    """With the path ceiling in every row: (prior - rls) / (prior - path-ceiling) of the level means, and
    path-ceiling - ceiling over worlds."""
    rows = [_row("s0", "a", "low", 4.0, 2.0, 1.0, 0.5), _row("s0", "b", "low", 3.0, 2.5, 2.0, 1.0),
            _row("s0", "c", "high", 2.0, 1.0, 0.5, 0.5)]
    s = summarise(rows, recent=())
    assert s["mse"]["low"]["path-ceiling"] == 0.75 and "path-ceiling" in s["mse_dof"]["all"]
    assert s["rls_gap_closed"]["low"] == pytest.approx((3.5 - 2.25) / (3.5 - 0.75))
    assert s["rls_gap_closed"]["high"] == pytest.approx(1.0 / 1.5)
    assert s["paired"]["all"]["path_ceiling_minus_ceiling"]["mean"] == pytest.approx((-0.5 - 1.0 + 0.0) / 3)
    mixed = summarise(rows + [_row("s1", "a", "low", 4.0, 2.0, 1.0)], recent=())  # a row without it: none
    assert "rls_gap_closed" not in mixed and "path-ceiling" not in mixed["mse"]["all"]


def test_coefficient_spread_separates_the_drives_of_a_world_from_the_worlds():
    """Oracle: numpy on coefficients drawn with a known spread, world means far apart, drives close."""
    from vertiadaptor.evaluate.ceiling import coefficient_spread

    rng = np.random.default_rng(0)
    centres = rng.normal(0, 1.0, (5, 3))
    alphas = {(w, d): centres[w] + rng.normal(0, 0.1, 3) for w in range(5) for d in range(4)}
    rows = [{"run": "r", "world": f"w{w}", "alpha": {"buffer": a.tolist()}} for (w, _), a in alphas.items()]
    got = coefficient_spread(rows)
    within = np.mean([np.var([alphas[w, d] for d in range(4)], axis=0, ddof=1).sum() for w in range(5)])
    between = np.var([np.mean([alphas[w, d] for d in range(4)], axis=0) for w in range(5)], axis=0, ddof=1).sum()
    assert got["between_drives"] == pytest.approx(within) and got["between_worlds"] == pytest.approx(between)
    assert got["ratio"] == pytest.approx(within / between) and got["ratio"] < 0.1
    assert got["per_run"]["r"]["worlds"] == 5 and got["per_run"]["r"]["drives"] == 20
    assert coefficient_spread([r for r in rows if r["world"] == "w0"]) is None  # one world: no between-world spread
