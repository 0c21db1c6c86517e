import functools
import json
import os

import pytest

from vertiadaptor.errors import VertiAdaptorError
from vertiadaptor.report import demo
from vertiadaptor.report.demo import timed_in_new_processes as _real_timed_in_new_processes
from vertiadaptor.report.demo import PRESETS, DemoCommand, Pipeline, procedural_name, split_worlds
from vertiadaptor.worlds.classes import NUM_CLASSES
from vertiadaptor.worlds.generate import world_classes
from vertiadaptor.worlds.world import LEVELS


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_trains_on_every_class_and_tests_every_level(name):
    preset = PRESETS[name]
    imported = [f"vb-{i:03d}" for i in preset.verti_bench_test]
    test, val = split_worlds(preset, imported)
    train_classes = set()
    for level in LEVELS:
        for seed in range(preset.procedural_per_level):
            if procedural_name(level, seed) not in test + val:
                train_classes |= set(world_classes("mixed", seed, level))
    assert train_classes == set(range(NUM_CLASSES))
    assert not set(test) & set(val)
    for level in LEVELS:
        assert procedural_name(level, preset.procedural_per_level - 1) in test
    if name in ("study", "paper"):
        assert len(preset.verti_bench_test) == 9 and len(preset.seeds) >= 3  # 1 procedural + 3 imported per level


@pytest.fixture(autouse=True)
def _stages_in_this_process(monkeypatch):
    """The fakes below replace ``demo.invoke`` in this process, so the stages must run here too."""
    monkeypatch.setattr(demo, "timed_in_new_processes",
                        lambda stages, workers, initializer=None: ((n, demo._timed(st)) for n, st in stages))


def test_a_stage_runs_in_a_new_process_whose_death_is_one_clear_error():
    with pytest.raises(VertiAdaptorError, match="stage collect died"):
        list(_real_timed_in_new_processes([("collect", functools.partial(os._exit, 3))], 1))


def _fake_invoke(calls, fail_on=None):
    def invoke(argv):
        calls.append(argv[:2])
        if fail_on is not None and argv[:2] == fail_on:
            raise VertiAdaptorError("boom")
        if argv[:2] == ["worlds", "import-verti-bench"]:
            return {"worlds": [{"name": "vb-011-low"}]}
        return {"ok": True}
    return invoke


def test_a_rerun_resumes_at_the_stage_that_failed_and_skips_finished_ones(tmp_path, monkeypatch):
    (tmp_path / "vb").mkdir()
    cmd = DemoCommand(preset="tiny", out=tmp_path / "out", verti_bench=tmp_path / "vb", train_workers=1)
    calls = []
    monkeypatch.setattr(demo, "invoke", _fake_invoke(calls, fail_on=["dataset", "split"]))
    with pytest.raises(VertiAdaptorError):
        Pipeline(cmd).run()
    assert calls == [["worlds", "generate"], ["collect", "--worlds"], ["dataset", "split"]]
    assert sorted(p.stem for p in (tmp_path / "out" / "stages").iterdir()) == ["collect", "worlds"]

    calls.clear()
    monkeypatch.setattr(demo, "invoke", _fake_invoke(calls))
    result = Pipeline(cmd).run()
    assert calls[0] == ["dataset", "split"] and calls[-1] == ["report", str(tmp_path / "out" / "evaluation")]
    trained = [c for c in calls if c[0] == "train"]
    assert len(trained) == len(PRESETS["tiny"].runs) * len(PRESETS["tiny"].seeds)
    assert set(result["stage_wall_s"]) == {name for name, _ in Pipeline(cmd).stages()}

    calls.clear()
    Pipeline(cmd).run()
    assert calls == []


def test_the_split_names_the_imported_worlds_as_test_worlds(tmp_path, monkeypatch):
    (tmp_path / "vb").mkdir()
    seen = {}

    def invoke(argv):
        if argv[:2] == ["dataset", "split"]:
            seen["test"] = argv[argv.index("--test-worlds") + 1].split(",")
            raise VertiAdaptorError("stop here")
        return _fake_invoke([])(argv)

    monkeypatch.setattr(demo, "invoke", invoke)
    preset = PRESETS["tiny"]
    monkeypatch.setitem(PRESETS, "tiny", type(preset)(**{**preset.__dict__, "verti_bench_test": (11,)}))
    with pytest.raises(VertiAdaptorError):
        Pipeline(DemoCommand(preset="tiny", out=tmp_path / "out", verti_bench=tmp_path / "vb", train_workers=1)).run()
    assert seen["test"] == [procedural_name(level, 3) for level in LEVELS] + ["vb-011-low"]
    stage = json.loads((tmp_path / "out" / "stages" / "worlds.json").read_text())
    assert stage["results"]["verti_bench"]["worlds"][0]["name"] == "vb-011-low"


def test_navigation_drives_va_four_ways_and_maml_once_on_copies_of_the_test_worlds(tmp_path, monkeypatch):
    preset = PRESETS["tiny"]
    monkeypatch.setitem(PRESETS, "tiny", type(preset)(**{**preset.__dict__, "navigation_trials": 2,
                                                           "navigation_levels": ("medium",)}))
    out = tmp_path / "out"
    (out / "worlds").mkdir(parents=True)
    for level in LEVELS:
        for seed in range(preset.procedural_per_level):
            (out / "worlds" / f"{procedural_name(level, seed)}.world.npz").write_bytes(b"w")
    calls = []

    def invoke(argv):
        calls.append(argv)
        if argv[0] == "navigate":
            (out / "navigation").mkdir(exist_ok=True)
            (out / "navigation" / "navigation.json").write_text("{}")
        return {}

    monkeypatch.setattr(demo, "invoke", invoke)
    Pipeline(DemoCommand(preset="tiny", out=out, train_workers=1)).run()
    navigate = [c for c in calls if c[0] == "navigate"]
    assert len(navigate) == 2
    va, maml = navigate
    assert va[va.index("--run") + 1].endswith("runs/va-s0") and maml[maml.index("--run") + 1].endswith("runs/maml-s0")
    assert va[va.index("--adapt") + 1:va.index("--adapt") + 5] == ["once", "every:5s", "rls", "none"]
    assert "--no-reference" in maml and "--no-reference" not in va
    assert va[va.index("--trials") + 1] == "2" and va[va.index("--levels") + 1] == "medium"
    copied = sorted(p.name for p in (out / "worlds_navigation").iterdir())
    assert copied == sorted(f"{procedural_name(level, 3)}.world.npz" for level in LEVELS)  # test worlds only
    report = calls[-1]
    assert report[0] == "report"
    assert report[report.index("--navigation") + 1] == str(out / "navigation" / "navigation.json")


def test_a_new_run_is_trained_and_everything_after_it_redone(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(demo, "invoke", _fake_invoke(calls))
    cmd = DemoCommand(preset="tiny", out=tmp_path / "out", train_workers=1)
    Pipeline(cmd).run()
    preset = PRESETS["tiny"]
    monkeypatch.setitem(PRESETS, "tiny", type(preset)(**{**preset.__dict__, "runs": preset.runs + (
        demo.RunSpec("va-k4", "va", ("--k", "4")),)}))
    calls.clear()
    Pipeline(cmd).run()
    assert calls == [["train", "--method"], ["evaluate", "--runs"], ["report", str(tmp_path / "out" / "evaluation")]]


def test_runs_are_trained_costliest_first_and_first_seed_runs_once(tmp_path):
    pipeline = Pipeline(DemoCommand(preset="study", out=tmp_path / "out"))
    runs = pipeline.run_dirs()
    costs = [spec.cost for spec, _, _ in runs.values()]
    assert costs == sorted(costs, reverse=True)
    preset = PRESETS["study"]
    assert len(runs) == len(preset.runs) * len(preset.seeds) + len(preset.first_seed_runs)
    assert all(seed == preset.seeds[0] for spec, seed, _ in runs.values() if spec in preset.first_seed_runs)
    assert {"va-vel-s0", "va-nosem-s0", "va-s2", "mlp-s2"} <= set(runs) and "va-vel-s1" not in runs


@pytest.mark.parametrize("imported", [False, True])
def test_navigation_drives_imported_test_worlds_only_when_the_preset_says_so(tmp_path, monkeypatch, imported):
    preset = PRESETS["tiny"]
    monkeypatch.setitem(PRESETS, "tiny", type(preset)(**{**preset.__dict__, "navigation_trials": 1,
                                                           "navigation_levels": ("low",), "verti_bench_test": (11,),
                                                           "navigation_imported": imported}))
    out, vb = tmp_path / "out", tmp_path / "vb"
    vb.mkdir()
    for folder, name in [("worlds", procedural_name(level, seed)) for level in LEVELS
                         for seed in range(preset.procedural_per_level)] + [("worlds_vb", "vb-011-low")]:
        (out / folder).mkdir(parents=True, exist_ok=True)
        (out / folder / f"{name}.world.npz").write_bytes(b"w")
    monkeypatch.setattr(demo, "invoke", _fake_invoke([]))
    Pipeline(DemoCommand(preset="tiny", out=out, verti_bench=vb, train_workers=1)).run()
    driven = sorted(p.name for p in (out / "worlds_navigation").iterdir())
    expected = [f"{procedural_name(level, 3)}.world.npz" for level in LEVELS] + ["vb-011-low.world.npz"] * imported
    assert driven == sorted(expected)
