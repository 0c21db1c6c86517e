"""The benchmark loop (resume, settings check), the table against hand-computed values, the CLI's user errors."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import numpy as np
import pytest

from vertiadaptor import cli
from vertiadaptor.commandline import parse
from vertiadaptor.dataset.store import DatasetStore, episode_policy
from vertiadaptor.errors import ConfigError, InputError
from vertiadaptor.models.baselines.bicycle import KinematicBicycle
from vertiadaptor.navigate import benchmark as bench
from vertiadaptor.navigate.benchmark import BenchmarkConfig, run_benchmark, run_route, trial_path
from vertiadaptor.navigate.commands import COMMANDS
from vertiadaptor.navigate.methods import AdaptMode, NavMethod, bicycle_method
from vertiadaptor.navigate.table import navigation_table, pooled
from vertiadaptor.navigate.terrain import FieldSettings, RouteTerrain
from vertiadaptor.navigate.trial import TrialConfig
from vertiadaptor.ranges import format_ranges
from vertiadaptor.sim.robots import draw_robot
from vertiadaptor.worlds import generate_world


@pytest.fixture
def small_benchmark(flat_world, stand_in, tmp_path):
    worlds = [flat_world(24.0, name="flat-low", level="low"), flat_world(24.0, name="flat-high", level="high")]
    methods = [bicycle_method(), NavMethod("bicycle-prior", KinematicBicycle(), AdaptMode("none"), uses_terrain=False)]
    config = BenchmarkConfig(levels=("low",), trials=2, trial=TrialConfig(timeout_s=15.0, explore_s=1.0,
                                                                                timing="wait"))

    def run(settings=None, methods=methods, resume=True):
        return run_benchmark(worlds, methods, lambda predictor, terrain, bounds: stand_in(2.0),
                             RouteTerrain(None, FieldSettings()), tmp_path, config,
                             settings or {"case": 1, "noise": (0.5, 1.0)},  # a tuple: JSON gives it back as a list
                             resume=resume)
    run.route = lambda k: run_route(worlds[0], k, methods, lambda predictor, terrain, bounds: stand_in(2.0),
                                    RouteTerrain(None, FieldSettings()), tmp_path, config, {"case": 1})
    return run, tmp_path


def test_a_workers_route_is_its_trials_alone_and_the_benchmark_reads_them_back(small_benchmark):
    run, out = small_benchmark
    assert run.route(1) == 2 and run.route(1) == 0  # driven once, then found finished
    assert sorted(p.relative_to(out).as_posix() for p in (out / "trials").rglob("*.json")) == [
        "trials/flat-low/bicycle-prior/trial-01.json", "trials/flat-low/bicycle/trial-01.json"]
    assert not (out / "navigation.json").exists()
    table = run({"case": 1})
    assert table["trials_run"] == 2 and table["trials_reused"] == 2


def test_resume_never_redoes_a_finished_trial(small_benchmark, monkeypatch):
    run, out = small_benchmark
    first = run()
    assert first["trials_run"] == 4 and first["trials_reused"] == 0
    assert [t["world"] for t in first["trials"]] == ["flat-low"] * 4  # --levels low: the high world is left out
    assert all(t["success"] for t in first["trials"])
    files = {p: p.stat().st_mtime_ns for p in (out / "trials").rglob("*.json")}
    assert len(files) == 4 and trial_path(out, "flat-low", "bicycle*", 1).name == "trial-01.json"

    def no_trial(*args, **kwargs):
        raise AssertionError("a finished trial was run again")

    monkeypatch.setattr(bench, "run_trial", no_trial)
    again = run()
    assert again["trials_run"] == 0 and again["trials_reused"] == 4
    assert {p: p.stat().st_mtime_ns for p in files} == files
    assert again["table"] == first["table"]
    assert json.loads((out / "navigation.json").read_text())["table"] == json.loads(json.dumps(first["table"]))
    monkeypatch.undo()
    trial_path(out, "flat-low", "bicycle", 1).unlink()
    assert run()["trials_run"] == 1
    with pytest.raises(InputError, match=r"case: 1 there, 2 here; noise: \[0.5, 1.0\] there, unset here"):
        run({"case": 2})
    # a later invocation with another method: the table holds it and the earlier methods' trials
    only_prior = run(methods=[NavMethod("bicycle-again", KinematicBicycle(), AdaptMode("none"), uses_terrain=False)])
    assert only_prior["trials_run"] == 2 and only_prior["trials_reused"] == 4
    assert list(only_prior["table"]["low"]) == ["bicycle-again", "bicycle", "bicycle-prior"]
    before, now = first["table"]["low"]["bicycle-prior"], only_prior["table"]["low"]["bicycle-prior"]
    assert now == before  # read back, not driven again (plan_ms included)
    assert only_prior["methods"]["bicycle-prior"]["mode"] == "none"
    afresh = run({"case": 2}, methods=[bicycle_method()], resume=False)  # from scratch: nothing else is kept
    assert afresh["trials_run"] == 2 and afresh["trials_reused"] == 0 and list(afresh["table"]["low"]) == ["bicycle"]


def _trial(method, level, success, time_s, roll, pitch, failure=None, steps=10, plan_ms=2.0):
    roll, pitch = np.abs(np.asarray(roll, float)), np.abs(np.asarray(pitch, float))
    return {"method": method, "level": level, "success": success, "time_s": time_s, "failure": failure,
            "abs_roll_rad": {"mean": roll.mean(), "std": roll.std(), "n": roll.size},
            "abs_pitch_rad": {"mean": pitch.mean(), "std": pitch.std(), "n": pitch.size},
            "plan_ms": {"mean": plan_ms, "steps": steps}}


def test_the_table_against_hand_computed_values():
    r1, r2, r3 = [0.1, -0.2, 0.3], [0.0, 0.4], [0.05, 0.05, -0.05, 0.05]
    trials = [_trial("va*", "medium", True, 20.0, r1, [0.1, 0.1, 0.1], plan_ms=2.0, steps=10),
              _trial("va*", "medium", True, 26.0, r2, [0.2, 0.0], plan_ms=5.0, steps=30),
              _trial("va*", "medium", False, None, r3, [0.0] * 4, failure="rollover"),
              _trial("maml*", "medium", False, None, [0.5], [0.5], failure="stuck"),
              _trial("va*", "low", True, 10.0, [0.0], [0.0])]
    table = navigation_table(trials)
    assert list(table) == ["low", "medium"] and list(table["medium"]) == ["va*", "maml*"]
    va = table["medium"]["va*"]
    assert va["success"] == 2 and va["trials"] == 3 and va["success_of"] == "2/3"
    assert va["time_s"]["mean"] == pytest.approx(23.0) and va["time_s"]["std"] == pytest.approx(math.sqrt(18.0))
    every_roll = np.degrees(np.abs(np.array(r1 + r2 + r3)))  # all 9 poses of the three trials
    assert va["roll_deg"]["mean"] == pytest.approx(every_roll.mean())
    assert va["roll_deg"]["std"] == pytest.approx(every_roll.std())
    assert va["pitch_deg"]["mean"] == pytest.approx(math.degrees(0.5 / 9))
    assert va["plan_ms"] == pytest.approx((2.0 * 10 + 5.0 * 30 + 2.0 * 10) / 50)
    assert va["failures"] == {"rollover": 1}
    maml = table["medium"]["maml*"]
    assert maml["success_of"] == "0/1" and maml["time_s"] is None and maml["failures"] == {"stuck": 1}
    assert pooled([]) == {"mean": None, "std": None, "n": 0}


USER_ERRORS = {
    "missing worlds": ["navigate", "--worlds", "{missing}", "--out", "{out}"],
    "bad --adapt": ["navigate", "--worlds", "{missing}", "--out", "{out}", "--adapt", "sometimes"],
    "bad --levels": ["navigate", "--worlds", "{missing}", "--out", "{out}", "--levels", "low,steep"],
    "missing run": ["navigate", "--run", "{missing}", "--worlds", "{worlds}", "--out", "{out}"],
    "half the SWAEs": ["navigate", "--worlds", "{worlds}", "--out", "{out}", "--elevation", "{missing}"],
}


@pytest.mark.parametrize("case", list(USER_ERRORS))
def test_cli_user_errors_are_one_line_and_exit_2(case, flat_world, tmp_path, capsys):
    flat_world(20.0).save(tmp_path / "worlds" / "flat")
    argv = [a.format(missing=tmp_path / "nope", out=tmp_path / "out", worlds=tmp_path / "worlds")
            for a in USER_ERRORS[case]]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1, err
    assert not (tmp_path / "out" / "navigation.json").exists()


def test_the_robot_is_parsed_once_a_command_and_drawn_from_the_worlds_seed(tmp_path, parse_robot_calls):
    """``navigate --robot`` is parsed where the flag is read, however often the benchmark settings are built; the
    seed recipe of the benchmark (and of certified route sets): ``f"{world seed}/{world content hash}"``."""
    cmd = parse(COMMANDS["navigate"], ["--worlds", str(tmp_path), "--out", str(tmp_path / "out"), "--robot",
                                       "random:latency=1"], "vertiadaptor navigate")
    world = generate_world("low", "rigid", 9, size_m=20.0)
    configs = [cmd.benchmark, cmd.benchmark, dataclasses.replace(cmd, workers=1).benchmark]
    vehicles = [c.sim_for(world).vehicle for c in configs]
    assert parse_robot_calls == ["random:latency=1"]
    choice = configs[0].robot
    digest = hashlib.sha256(f"robot/{format_ranges(choice.ranges)}/{world.seed}/{world.content_hash()}"
                            .encode()).digest()
    assert vehicles == 3 * [draw_robot(choice.ranges, int.from_bytes(digest[:8], "little") >> 1)]


def test_the_route_set_is_read_once_a_command(tmp_path, monkeypatch):
    from vertiadaptor.navigate import commands as navigate_commands
    from vertiadaptor.navigate.route_set import load_route_set

    shipped = navigate_commands.__file__.replace("commands.py", "route_sets/verti-bench-test-nominal.json")
    reads = []

    def counting(path):
        reads.append(path)
        return load_route_set(path)

    monkeypatch.setattr(navigate_commands, "load_route_set", counting)
    cmd = parse(COMMANDS["navigate"], ["--worlds", str(tmp_path), "--out", str(tmp_path / "out"), "--route-set",
                                       shipped], "vertiadaptor navigate")
    configs = [cmd.benchmark, cmd.benchmark, cmd.benchmark]
    assert len(reads) == 1 and all(c is configs[0] for c in configs)
    assert configs[0].route_set == load_route_set(shipped)


def test_a_config_error_names_the_field_and_the_command_line_its_flag(tmp_path, capsys):
    with pytest.raises(ConfigError) as e:
        BenchmarkConfig(trials=0)
    assert str(e.value) == "trials must be >= 1, got 0" and e.value.field == "trials"
    assert cli.main(["navigate", "--worlds", str(tmp_path), "--out", str(tmp_path / "out"), "--trials", "0"]) == 2
    assert capsys.readouterr().err == "error: --trials must be >= 1, got 0\n"


def test_the_command_drives_the_bicycle_with_mppi(flat_world, tmp_path, capsys, cpu_bf16):
    flat_world(20.0, name="flat-20").save(tmp_path / "worlds" / "flat-20")
    out = tmp_path / "out"
    cpu_bf16(False)
    argv = ["navigate", "--worlds", str(tmp_path / "worlds"), "--out", str(out), "--levels", "low", "--trials", "1",
            "--explore-s", "2", "--timeout-s", "20", "--timing", "wait", "--mppi.samples", "32", "--mppi.horizon", "10",
            "--mppi.precision", "auto", "--no-figures", "--json", "--guidance.slope-limits-deg", "20",
            "--record", str(tmp_path / "drives.zarr")]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    line = json.loads(captured.out.strip().splitlines()[-1])
    assert "navigate: flat-20 trial 0 bicycle: reached" in captured.err  # --json never silences stderr
    nav = json.loads((out / "navigation.json").read_text())
    (trial,) = nav["trials"]
    record = json.loads((out / trial["file"]).read_text())
    assert trial["method"] == "bicycle" and record["route"]["source"] == "hardest-region"
    assert record["route"]["start"] != record["route"]["goal"]
    # on flat ground the calibrated bicycle reaches the goal, no faster than the 3 m/s speed limit allows
    assert record["success"] and line["table"]["low"]["bicycle"]["success"] == "1/1"
    # --record: the trial is a drive of policy planner in the store it names (tests/navigate/test_record.py)
    assert line["record"]["new"] == 1
    (attrs,) = DatasetStore(tmp_path / "drives.zarr").episode_attrs().values()
    assert episode_policy(attrs) == "planner" and attrs["steps"] == len(record["control"])
    assert nav["table"]["low"]["bicycle"]["success_of"] == "1/1"
    assert nav["robots"] == ["nominal"] and nav["by_robot"]["nominal"] == nav["table"]
    assert trial["robot"] == record["settings"]["robot"] and nav["planning"]["bicycle"]["steps"] > 0
    assert record["time_s"] >= (math.dist(record["route"]["start"], record["route"]["goal"]) - 1.5) / 3.0
    assert record["settings"]["mppi"]["samples"] == 32 and record["exploration"]["transitions"] == 20
    assert record["settings"]["mppi"]["precision"] == "fp32"  # auto, resolved on a CPU without bf16 hardware
    assert record["settings"]["recovery"]["window_s"] == 2.0  # recovery on by default, its config recorded
    assert record["plan_ms"]["steps"] == len(record["control"]) and record["route"]["world"] == "flat-20"
    # flat ground: the global path is found under the first limit and runs from the start to the goal
    guidance = record["guidance"]
    assert record["settings"]["guidance"]["slope_limits_deg"] == [20.0] and guidance["limit_deg"] == 20.0
    assert guidance["points"][0] == pytest.approx(record["route"]["start"], abs=1e-3)
    assert guidance["points"][-1] == pytest.approx(record["route"]["goal"], abs=1e-3)
    assert guidance["straight_m"] <= guidance["length_m"] <= 1.09 * guidance["straight_m"] + 1.0
    assert "guidance" not in trial  # the path stays in the trial's file
