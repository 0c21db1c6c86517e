"""``navigate --workers`` / ``--executor``: routes spread over processes or Ray tasks give the trials of one process;
``--tuned-from``: a run drives with the adaptation settings an evaluation chose for it; ``merge_navigation``: tables
over several runs."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from vertiadaptor import cli, parallel
from vertiadaptor.errors import InputError
from vertiadaptor.navigate.benchmark import SCHEMA, merge_navigation
from vertiadaptor.navigate.table import navigation_table


def _navigate(worlds, out, *extra) -> dict:
    argv = ["navigate", "--worlds", str(worlds), "--out", str(out), "--levels", "low", "--explore-s", "2",
            "--timeout-s", "12", "--timing", "wait", "--mppi.samples", "16", "--mppi.horizon", "6", "--no-figures",
            "--json", *extra]
    assert cli.main(argv) == 0
    return json.loads((out / "navigation.json").read_text())


def test_routes_driven_by_two_workers_give_the_trials_of_one_process(flat_world, tmp_path, capsys):
    for name in ("flat-a", "flat-b"):
        flat_world(20.0, name=name).save(tmp_path / "worlds" / name)
    serial = _navigate(tmp_path / "worlds", tmp_path / "serial", "--trials", "2")
    spread = _navigate(tmp_path / "worlds", tmp_path / "spread", "--trials", "2", "--workers", "2")
    assert "navigate: flat-b route 1: 1 trials driven" in capsys.readouterr().err
    assert spread["trials_run"] == 4 and spread["trials_reused"] == 0  # driven by this command (in its workers)
    assert len(serial["trials"]) == 4
    _assert_same_trials(tmp_path / "serial", serial, tmp_path / "spread", spread)  # one torch thread there
    again = _navigate(tmp_path / "worlds", tmp_path / "spread", "--trials", "2", "--workers", "2")
    assert again["trials_run"] == 0 and again["trials_reused"] == 4 and again["table"] == spread["table"]


def _assert_same_trials(a_out, a: dict, b_out, b: dict) -> None:
    """The trials of navigation.json ``a`` (folder ``a_out``) and ``b``: same keys and outcomes, paths within 1e-4 m."""
    assert [(t["world"], t["trial"], t["method"]) for t in b["trials"]] == [(t["world"], t["trial"], t["method"])
                                                                            for t in a["trials"]]
    for ta, tb in zip(a["trials"], b["trials"]):
        path_a = np.array(json.loads((a_out / ta["file"]).read_text())["path"])
        path_b = np.array(json.loads((b_out / tb["file"]).read_text())["path"])
        assert ta["success"] == tb["success"] and path_a.shape == path_b.shape
        np.testing.assert_allclose(path_b, path_a, atol=1e-4)


class InProcessRay:
    """Stands in for ``parallel.RayExecutor``: records how it was made and runs the tasks here, last first."""

    made: list[dict] = []

    def __init__(self, **kwargs):
        self.made.append(kwargs)

    def imap_unordered(self, fn, tasks):
        return map(fn, reversed(list(tasks)))


def test_executor_ray_drives_the_routes_as_tasks_of_the_ray_executor(flat_world, tmp_path, monkeypatch, capsys):
    flat_world(20.0, name="flat").save(tmp_path / "worlds" / "flat")
    serial = _navigate(tmp_path / "worlds", tmp_path / "serial", "--trials", "2")
    monkeypatch.setattr(parallel, "RayExecutor", InProcessRay)
    InProcessRay.made.clear()
    spread = _navigate(tmp_path / "worlds", tmp_path / "ray", "--trials", "2", "--executor", "ray", "--ray-address",
                       "ray://head:10001")
    assert InProcessRay.made == [{"address": "ray://head:10001", "num_cpus": None,
                                  "initializer": parallel.single_torch_thread}]
    assert "navigate: flat route 0: 1 trials driven" in capsys.readouterr().err
    assert spread["trials_run"] == 2 and spread["trials_reused"] == 0  # the tasks of this command drove them
    _assert_same_trials(tmp_path / "serial", serial, tmp_path / "ray", spread)


def test_executor_ray_without_ray_stops_naming_the_extra(flat_world, tmp_path, monkeypatch, capsys):
    flat_world(20.0, name="flat").save(tmp_path / "worlds" / "flat")
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    argv = ["navigate", "--worlds", str(tmp_path / "worlds"), "--out", str(tmp_path / "out"), "--executor", "ray"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "pip install 'vertiadaptor[ray]'" in err and err.count("\n") == 1
    assert not (tmp_path / "out" / "trials").exists()


@pytest.mark.slow
def test_routes_driven_on_a_local_ray_give_the_trials_of_the_local_executor(flat_world, tmp_path):
    ray = pytest.importorskip("ray")
    flat_world(20.0, name="flat").save(tmp_path / "worlds" / "flat")
    local = _navigate(tmp_path / "worlds", tmp_path / "local", "--trials", "2")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        spread = _navigate(tmp_path / "worlds", tmp_path / "ray", "--trials", "2", "--executor", "ray")
    finally:
        ray.shutdown()
    assert spread["trials_run"] == 2 and spread["trials_reused"] == 0
    _assert_same_trials(tmp_path / "local", local, tmp_path / "ray", spread)


def test_tuned_from_drives_the_run_with_the_evaluation_s_choice(tiny_runs, tmp_path, capsys):
    """A results file of before the adaptation settings were one field (flat ``adapt_*`` names) is read too; a
    tuned label's rls runs with the forgetting factor the file records for it."""
    results = tmp_path / "results.json"
    results.write_text(json.dumps({"tuning": {"maml-tuned": {"0": {"overrides": {"adapt_lr": 0.0025,
                                                                                 "adapt_holdout": 0.2}}}}}))
    common = ["--run", str(tiny_runs / "maml"), "--elevation", str(tiny_runs / "elevation"), "--semantic",
              str(tiny_runs / "semantic"), "--trials", "1", "--no-reference", "--levels", "low,medium,high"]
    nav = _navigate(tiny_runs / "worlds", tmp_path / "out", *common, "--tuned-from", str(results), "--timeout-s", "2")
    assert set(nav["methods"]) == {"maml-tuned*"}
    source = nav["methods"]["maml-tuned*"]["run"]
    assert source["label"] == "maml-tuned" and source["tuned"]["overrides"] == {"lr": 0.0025, "holdout": 0.2}
    results.write_text(json.dumps({"tuning": {"maml-tuned": {"7": {"overrides": {}}}}}))
    capsys.readouterr()
    argv = ["navigate", "--worlds", str(tiny_runs / "worlds"), "--out", str(tmp_path / "other"), *common,
            "--tuned-from", str(results)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and str(results) in err and "seed 0" in err and err.count("\n") == 1
    # --adapt rls of a tuned label: the forgetting factor that evaluation chose on its validation drives
    results.write_text(json.dumps({"tuning": {"va-tuned": {"0": {"overrides": {}, "stream_forgetting": {
        "choice": 0.95, "table": []}}}}}))
    nav = _navigate(tiny_runs / "worlds", tmp_path / "rls", "--run", str(tiny_runs / "va"), "--elevation",
                    str(tiny_runs / "elevation"), "--semantic", str(tiny_runs / "semantic"), "--trials", "1",
                    "--no-reference", "--adapt", "rls", "--tuned-from", str(results), "--timeout-s", "2")
    method = nav["methods"]["va-tuned-ddagger"]
    assert method["rls"]["forgetting"] == 0.95 and method["run"]["tuned"]["stream_forgetting"] == 0.95


def _part(tmp_path, robot: str, trials: list[dict]) -> dict:
    folder = tmp_path / f"navigation-{robot}"
    folder.mkdir()
    part = {"schema": SCHEMA, "settings": {"mppi": {"samples": 64}, "robot": {"robot": {"name": robot}}},
            "methods": {"va*": {"mode": "once"}}, "worlds": [{"name": "w"}], "trials_run": len(trials),
            "trials_reused": 0, "trials": trials}
    (folder / "navigation.json").write_text(json.dumps(part))
    return part


def _trial(robot: str, success: bool, k: int) -> dict:
    stats = {"mean": 0.1, "std": 0.0, "n": 5}
    return {"method": "va*", "level": "low", "trial": k, "success": success, "time_s": 20.0 if success else None,
            "failure": None if success else "stuck", "abs_roll_rad": stats, "abs_pitch_rad": stats,
            "plan_ms": {"mean": 2.0, "steps": 5}, "robot": {"robot": {"name": robot}},
            "file": f"trials/w/va-star/trial-{k:02d}.json"}


def test_merged_navigation_tables_every_robot_of_its_parts(tmp_path):
    nominal = [_trial("nominal", True, 0), _trial("nominal", True, 1)]
    target = [_trial("target", False, 0), _trial("target", True, 1)]
    _part(tmp_path, "nominal", nominal)
    _part(tmp_path, "target", target)
    merged = merge_navigation([tmp_path / f"navigation-{r}" / "navigation.json" for r in ("nominal", "target")],
                              tmp_path / "navigation" / "navigation.json")
    assert merged["robots"] == ["nominal", "target"]
    assert merged["by_robot"]["nominal"] == navigation_table(nominal)
    assert merged["by_robot"]["target"]["low"]["va*"]["success_of"] == "1/2"
    assert merged["table"]["low"]["va*"]["success_of"] == "3/4"
    assert merged["settings"] == {"mppi": {"samples": 64}}
    assert [p["settings"] for p in merged["parts"]] == [{"robot": {"robot": {"name": r}}} for r in ("nominal", "target")]
    assert merged["trials"][2]["file"] == "../navigation-target/trials/w/va-star/trial-00.json"
    assert json.loads((tmp_path / "navigation" / "navigation.json").read_text()) == json.loads(json.dumps(merged))
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(InputError, match="bad.json"):
        merge_navigation([tmp_path / "bad.json"], tmp_path / "x.json")
