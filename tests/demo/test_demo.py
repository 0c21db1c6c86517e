import dataclasses
import functools
import json
import os
from pathlib import Path

import pytest

from vertiadaptor.collect import commands as collect_commands
from vertiadaptor.dataset import commands as dataset_commands
from vertiadaptor.demo import pipeline
from vertiadaptor.demo.commands import DemoCommand, preset_stages, run_demo
from vertiadaptor.demo.pipeline import Stage, run_batch
from vertiadaptor.demo.presets import PRESETS, RunSpec, overrides, procedural_name, split_worlds
from vertiadaptor.demo.stages import PresetStages
from vertiadaptor.embed import commands as embed_commands
from vertiadaptor.errors import VertiAdaptorError
from vertiadaptor.evaluate import ceiling_command
from vertiadaptor.evaluate import commands as evaluate_commands
from vertiadaptor.models import commands as models_commands
from vertiadaptor.models.baselines.config import MAMLConfig
from vertiadaptor.models.config import TrainConfig
from vertiadaptor.models.registry import get_method
from vertiadaptor.models.va.model import VAConfig
from vertiadaptor.navigate import commands as navigate_commands
from vertiadaptor.navigate.benchmark import SCHEMA as NAVIGATION_SCHEMA
from vertiadaptor.navigate.methods import AdaptMode
from vertiadaptor.parallel import LocalExecutor
from vertiadaptor.report import commands as report_commands
from vertiadaptor.worlds import commands as worlds_commands
from vertiadaptor.worlds.classes import NUM_CLASSES
from vertiadaptor.worlds.generate import world_classes
from vertiadaptor.worlds.hidden import DEFAULT_RANGES
from vertiadaptor.worlds.verti_bench import PACKAGED, find_worlds
from vertiadaptor.worlds.world import LEVELS

STAGE_FUNCTIONS = {
    "worlds generate": (worlds_commands, "run_generate"), "worlds import": (worlds_commands, "run_import"),
    "collect": (collect_commands, "run_collect"), "split": (dataset_commands, "run_split"),
    "embed train": (embed_commands, "run_swae_train"), "embed encode": (embed_commands, "run_encode"),
    "embed probe": (embed_commands, "run_probe"), "embed show": (embed_commands, "run_show"),
    "train": (models_commands, "run_train"), "evaluate": (evaluate_commands, "run_evaluate"),
    "ceiling": (ceiling_command, "run_ceiling"),
    "navigate": (navigate_commands, "run_navigate"), "report": (report_commands, "run_report"),
}
"""every stage function the demo calls"""


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_trains_on_every_class_and_tests_every_level(name):
    preset = PRESETS[name]
    imported = [f"vb-{i:03d}-level" for i in preset.verti_bench_test + preset.verti_bench_train]
    test, val = split_worlds(preset, imported)
    assert sorted(w for w in test if w.startswith("vb-")) == sorted(imported[:len(preset.verti_bench_test)])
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


RUN_CHANGES = {
    "va": ({"precision": "auto"}, {}), "va-fixed": ({"precision": "auto"}, {"adaptive": False}),
    "va-vel": ({"precision": "auto"}, {}), "va-hist": ({"precision": "auto"}, {}), "va-nosem": ({"precision": "auto"}, {"use_semantic": False}),
    "va-noelev": ({"precision": "auto"}, {"use_elevation": False}),
    "va-noelev-nosem": ({"precision": "auto"}, {"use_semantic": False, "use_elevation": False}),
    "va-unweighted": ({"precision": "auto", "loss_weighting": "unweighted"}, {}),
    "va-normreg": ({"precision": "auto"}, {"basis_norm_reg": 1e-3}),
    "va-posels": ({"precision": "auto"}, {"ls_weighting": "pose"}),
    "va-anydrive": ({"precision": "auto", "example_source": "any"}, {}),
    **{name: ({}, {}) for name in ("maml", "node", "mlp", "maml-vel", "node-vel", "mlp-vel", "maml-hist", "node-hist",
                                   "mlp-hist")}}
"""(training, model) fields each run changes from its training preset's configs, as the presets have always set
them"""


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_run_trains_its_training_preset_s_configs_with_its_listed_changes(name):
    p = PRESETS[name]
    stages = PresetStages(p, Path("out"), PACKAGED, 1, 1)
    preset = TrainConfig.preset(p.train_preset)
    for spec, seed, folder in stages.run_dirs().values():
        train, model = RUN_CHANGES[spec.name]
        c = stages.train_command(spec, seed, folder)
        assert c.train == dataclasses.replace(preset, seed=seed, steps=p.train_steps or preset.steps, **train)
        assert c.model == dataclasses.replace(get_method(spec.method).preset(p.train_preset), **model)


def test_a_misspelt_or_misplaced_override_fails_where_it_is_defined():
    with pytest.raises(TypeError, match="VAConfig has no field adaptve"):
        overrides(VAConfig, adaptve=False)
    with pytest.raises(TypeError, match="method maml's config is MAMLConfig, not VAConfig"):
        RunSpec("maml-k4", "maml", model=overrides(VAConfig, k=4))
    with pytest.raises(TypeError, match="train overrides of MAMLConfig"):
        RunSpec("maml-x", "maml", overrides(MAMLConfig, hidden=8))
    with pytest.raises(TypeError, match="applied to a TrainConfig"):
        overrides(VAConfig, k=4).apply(TrainConfig())


def test_the_packaged_verti_bench_worlds_hold_every_preset_s_imported_worlds():
    assert {i for p in PRESETS.values() for i in p.verti_bench_test} <= set(find_worlds(PACKAGED))


def _stage_names(preset: str) -> list[str]:
    return [s.name for s in preset_stages(DemoCommand(preset=preset, out=None)).stages()]


def test_the_stage_list_of_every_preset():
    head = ["worlds", "collect", "split", "swae-elevation", "swae-semantic", "embed"]
    main = ["train-va-s0", "train-va-fixed-s0", "train-maml-s0", "train-node-s0", "train-mlp-s0"]
    tail = ["embed-probe", "embed-show", "evaluate"]
    assert _stage_names("tiny") == head + main + tail + ["report"]
    demo = [name for name in main if name != "train-va-fixed-s0"]  # the capacity-matched model is the study's
    assert _stage_names("demo") == head + demo + tail + ["navigate", "report"]
    for name in ("study", "paper"):
        p = PRESETS[name]
        runs = {f"train-{r.name}-s{s}" for r in p.runs for s in p.seeds} | {f"train-{r.name}-s{p.seeds[0]}"
                                                                           for r in p.first_seed_runs}
        names = _stage_names(name)
        assert names[:6] == head and names[-5:] == tail + ["navigate", "report"]
        assert sorted(names[6:-5]) == sorted(runs)
    stages = {s.name: s for s in preset_stages(DemoCommand(preset="demo")).stages()}
    assert [n for n, s in stages.items() if s.concurrent] == ["swae-elevation", "swae-semantic", *demo,
                                                              "embed-probe", "embed-show"]
    assert [n for n, s in stages.items() if s.aggregate] == ["evaluate", "navigate", "report"]


@pytest.fixture(autouse=True)
def _stages_in_this_process(monkeypatch):
    """The fakes below replace the stage functions in this process, so the stages must run here too."""
    monkeypatch.setattr(pipeline, "LocalExecutor", lambda workers, *args, **kwargs: LocalExecutor(1))


class StageCalls(list):
    """(label, command) of every stage function called; ``fail_on``: the label whose call raises."""

    fail_on = None

    def labels(self) -> list[str]:
        return [label for label, _ in self]

    def of(self, label: str) -> list:
        return [command for lb, command in self if lb == label]

    def fake(self, label: str, command) -> dict:
        self.append((label, command))
        if label == self.fail_on:
            raise VertiAdaptorError("boom")
        if label == "worlds import":
            return {"worlds": [{"name": f"vb-{i}"} for i in command.import_.world_ids(())]}
        if label == "navigate":
            (command.out / "navigation.json").parent.mkdir(parents=True, exist_ok=True)
            (command.out / "navigation.json").write_text(json.dumps(
                {"schema": NAVIGATION_SCHEMA, "settings": {"robot": command.robot.spec}, "methods": {}, "worlds": [],
                 "trials": [], "trials_run": 0, "trials_reused": 0}))
        return {"ok": True}


@pytest.fixture
def stage_calls(monkeypatch) -> StageCalls:
    """Every stage function replaced by :meth:`StageCalls.fake`."""
    calls = StageCalls()
    for label, (module, name) in STAGE_FUNCTIONS.items():
        monkeypatch.setattr(module, name, functools.partial(calls.fake, label))
    return calls


def _with(monkeypatch, preset: str, **fields) -> None:
    monkeypatch.setitem(PRESETS, preset, dataclasses.replace(PRESETS[preset], **fields))


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_preset_builds_every_stage_s_typed_command(tmp_path, stage_calls, name):
    p = PRESETS[name]
    result = run_demo(DemoCommand(preset=name, out=tmp_path / "out", train_workers=1))
    assert set(result["stage_wall_s"]) == set(_stage_names(name))
    imports = stage_calls.of("worlds import")
    assert [c.src for c in imports] == ([PACKAGED] if p.verti_bench_test else [])  # the packaged copy by default
    swae = {c.train.swae.modality: c.train for c in stage_calls.of("embed train")}
    assert (swae["elevation"].steps, swae["semantic"].steps) == p.swae_steps
    assert {c.precision for c in swae.values()} == {p.swae_precision}
    trained = {c.out.name: c for c in stage_calls.of("train")}
    reference = trained.pop(f"va-{p.transfer_robot.spec}-s{p.seeds[0]}", None) if p.transfer_robot else None
    assert (reference is None) == (p.transfer_robot is None)
    assert len(trained) == len(p.runs) * len(p.seeds) + len(p.first_seed_runs)
    specs = {s.name: s for s in p.runs + p.first_seed_runs}
    for run, c in trained.items():
        spec = specs[run.rsplit("-s", 1)[0]]
        assert (c.method, c.preset, c.train.seed) == (spec.method, p.train_preset, int(run.rsplit("-s", 1)[1]))
        assert c.train.steps == (p.train_steps or TrainConfig.preset(p.train_preset).steps)
        assert c.train.precision == dict(spec.train.changes).get("precision", "fp32") and not c.progress
        assert all(getattr(c.model, k) == v for k, v in spec.model.changes)
        assert all(getattr(c.train, k) == v for k, v in spec.train.changes)
    if "va-fixed-s0" in trained:
        assert trained["va-fixed-s0"].model.adaptive is False and trained["va-s0"].model.adaptive is True
    evaluate = stage_calls.of("evaluate")[0]
    assert len(stage_calls.of("evaluate")) == (3 if p.transfer_robot else 1) * (1 + len(p.variants)) + (
        1 if p.transfer_identification else 0)
    assert evaluate.evaluate.protocol == p.protocol and evaluate.evaluate.examples_sweep == p.examples_sweep
    assert sorted(r.name for r in evaluate.runs) == sorted(trained)
    navigate = stage_calls.of("navigate")
    velocity = any(spec.name == "va-vel" for spec in p.runs + p.first_seed_runs)
    assert len(navigate) == ((3 if velocity else 2) * len(p.navigation_robots) if p.navigation_trials else 0)
    for c in navigate:
        assert (c.mppi, c.trial, c.routes, c.guidance) == (p.navigation.mppi, p.navigation.trial,
                                                           p.navigation.routes, p.navigation.guidance)


def test_the_transfer_preset_trains_on_the_family_and_tests_the_target_robot(tmp_path, stage_calls):
    out = tmp_path / "out"
    run_demo(DemoCommand(preset="transfer", out=out, train_workers=1))
    generate, = stage_calls.of("worlds generate")
    imported, = stage_calls.of("worlds import")
    assert generate.generate.hidden.spec == imported.import_.hidden.spec == "default"
    assert generate.generate.hidden.ranges == DEFAULT_RANGES
    collected = {(c.out.name, c.collect.robot.spec, c.collect.policy, c.collect.episodes_per_world)
                 for c in stage_calls.of("collect")}
    assert collected == {("data.zarr", "random", "sinusoid", 4), ("data-target.zarr", "target", "sinusoid", 4),
                         ("data-target.zarr", "target", "identification", 2)}
    assert {c.collect.seconds for c in stage_calls.of("collect")} == {70.3}
    assert {c.dataset.name for c in stage_calls.of("split")} == {"data.zarr", "data-target.zarr"}
    assert {c.data.name for c in stage_calls.of("embed encode")} == {"data.zarr", "data-target.zarr"}
    trained = {c.out.name: c for c in stage_calls.of("train")}
    assert trained["va-target-s0"].data.name == "data-target.zarr"
    assert {c.data.name for n, c in trained.items() if n != "va-target-s0"} == {"data.zarr"}
    main, transfer, reference, *variants, identification = stage_calls.of("evaluate")
    protocols = dict(PRESETS["transfer"].variants)
    for k, name in enumerate(protocols):
        for c, folder in zip(variants[3 * k:3 * k + 3], ("evaluation", "evaluation-target",
                                                         "evaluation-target-reference")):
            # on the target's store, beside its identification drives, only the exploration drives are used
            only = {} if folder == "evaluation" else {"buffer_policy": "sinusoid", "query_policy": None if
                                                      protocols[name].same_drive else "sinusoid"}
            assert c.out.name == f"{folder}-{name}"
            assert c.evaluate.protocol == dataclasses.replace(protocols[name], **only)
        assert variants[3 * k + 1].evaluate.tuned_from == out / f"evaluation-{name}" / "results.json"
    sinusoid = dataclasses.replace(PRESETS["transfer"].protocol, buffer_policy="sinusoid", query_policy="sinusoid")
    assert main.evaluate.protocol == PRESETS["transfer"].protocol
    assert transfer.evaluate.protocol == reference.evaluate.protocol == sinusoid
    assert identification.out.name == "evaluation-target-identification"
    assert identification.data.name == "data-target.zarr"
    assert identification.evaluate.protocol == dataclasses.replace(sinusoid, buffer_policy="identification")
    assert identification.evaluate.tuned_from == out / "evaluation" / "results.json"
    assert sorted(r.name for r in identification.runs) == sorted(r.name for r in main.runs)
    assert (main.data.name, transfer.data.name, reference.data.name) == ("data.zarr",) + ("data-target.zarr",) * 2
    assert transfer.evaluate.tuned_from == out / "evaluation" / "results.json" and main.evaluate.tuned_from is None
    assert sorted(r.name for r in transfer.runs) == sorted(r.name for r in main.runs)
    ceilings = {c.out.name: c for c in stage_calls.of("ceiling")}
    assert set(ceilings) == {"evaluation", "evaluation-target"}
    assert (ceilings["evaluation"].data.name, ceilings["evaluation-target"].data.name) == ("data.zarr",
                                                                                          "data-target.zarr")
    for c in ceilings.values():
        assert [r.name for r in c.runs] == [f"va-s{s}" for s in PRESETS["transfer"].seeds]
    assert ceilings["evaluation"].protocol == PRESETS["transfer"].protocol
    assert ceilings["evaluation-target"].protocol == sinusoid
    names = [s.name for s in preset_stages(DemoCommand(preset="transfer", out=out)).stages()]
    at = names.index("evaluate-transfer-reference")  # the main protocol's ceiling comes before the variants
    assert names[at + 1:at + 4] == ["ceiling", "ceiling-transfer", "evaluate-same-drive"]
    assert names[-2:] == ["evaluate-transfer-identification", "report"]
    assert names[names.index("collect-transfer") + 1] == "collect-transfer-identification"
    assert [r.name for r in reference.runs] == ["va-target-s0"] and reference.evaluate.tuned_from is None
    report, = stage_calls.of("report")
    names = ["target", "target-reference", "same-drive", "target-same-drive", "target-reference-same-drive",
             "predicted", "target-predicted", "target-reference-predicted", "target-identification"]
    assert report.directory.name == "evaluation"
    assert list(report.compare.items()) == [(name, out / f"evaluation-{name}") for name in names]


def test_the_navigation_preset_drives_every_method_with_both_robots_on_imported_worlds(tmp_path, stage_calls):
    out = tmp_path / "out"
    (out / "worlds").mkdir(parents=True)
    (out / "worlds_vb").mkdir()
    for folder, name in (("worlds", "high-mixed-0003"), ("worlds_vb", "vb-11")):
        (out / folder / f"{name}.world.npz").write_bytes(b"")
    run_demo(DemoCommand(preset="navigation", out=out, train_workers=2))
    p = PRESETS["navigation"]
    assert sorted(p.name for p in (out / "worlds_navigation").iterdir()) == ["vb-11.world.npz"]  # imported only
    calls = stage_calls.of("navigate")
    assert [(c.robot.spec, [r.name for r in c.run]) for c in calls] == [
        (robot, [f"{name}-s0"]) for robot in ("target", "nominal") for name in ("va", "va-vel", "maml")]
    for c in calls:
        assert c.out == out / f"navigation-{c.robot.spec}" and c.workers == 2
        assert (c.levels, c.trials) == (LEVELS, p.navigation_trials)
        assert c.guidance.slope_limits_deg == (20, 25, 30, 35)  # every method follows the same global path
        maml = c.run[0].name == "maml-s0"
        assert c.tuned_from == (out / "evaluation" / "results.json" if maml else None)
        assert c.reference == (c.run[0].name == "va-s0")
        assert [m.spec for m in c.adapt] == (["once", "every:5s", "rls", "none"] if c.reference else ["once"])
    merged = json.loads((out / "navigation" / "navigation.json").read_text())
    assert [part["navigation"] for part in merged["parts"]] == [f"../navigation-{r}/navigation.json"
                                                                 for r in ("target", "nominal")]
    assert [part["settings"] for part in merged["parts"]] == [{"robot": "target"}, {"robot": "nominal"}]
    report, = stage_calls.of("report")
    assert report.navigation == out / "navigation" / "navigation.json"


def test_a_rerun_resumes_at_the_stage_that_failed_and_skips_finished_ones(tmp_path, stage_calls):
    cmd = DemoCommand(preset="tiny", out=tmp_path / "out", train_workers=1)
    stage_calls.fail_on = "split"
    with pytest.raises(VertiAdaptorError):
        run_demo(cmd)
    assert stage_calls.labels() == ["worlds generate", "collect", "split"]
    assert sorted(p.stem for p in (tmp_path / "out" / "stages").iterdir()) == ["collect", "worlds"]

    stage_calls.clear()
    stage_calls.fail_on = None
    result = run_demo(cmd)
    assert stage_calls.labels()[0] == "split" and stage_calls.labels()[-1] == "report"
    assert stage_calls.of("report")[0].directory == tmp_path / "out" / "evaluation"
    assert len(stage_calls.of("train")) == len(PRESETS["tiny"].runs) * len(PRESETS["tiny"].seeds)
    assert set(result["stage_wall_s"]) == set(_stage_names("tiny"))

    stage_calls.clear()
    run_demo(cmd)
    assert stage_calls == []


def test_the_split_names_the_imported_worlds_as_test_worlds(tmp_path, stage_calls, monkeypatch):
    _with(monkeypatch, "tiny", verti_bench_test=(11,))
    stage_calls.fail_on = "split"
    with pytest.raises(VertiAdaptorError):
        run_demo(DemoCommand(preset="tiny", out=tmp_path / "out", train_workers=1))
    split, = stage_calls.of("split")
    assert split.split.test_worlds == tuple(procedural_name(level, 3) for level in LEVELS) + ("vb-11",)
    stage = json.loads((tmp_path / "out" / "stages" / "worlds.json").read_text())
    assert stage["results"]["verti_bench"]["worlds"][0]["name"] == "vb-11"
    assert [c.out.name for c in stage_calls.of("collect")] == ["data.zarr", "data.zarr"]  # both world folders


def _fake_worlds(out, preset, imported=()):
    for folder, name in [("worlds", procedural_name(level, seed)) for level in LEVELS
                         for seed in range(preset.procedural_per_level)] + [("worlds_vb", n) for n in imported]:
        (out / folder).mkdir(parents=True, exist_ok=True)
        (out / folder / f"{name}.world.npz").write_bytes(b"w")


def test_navigation_drives_va_four_ways_and_maml_once_on_copies_of_the_test_worlds(tmp_path, stage_calls,
                                                                                  monkeypatch):
    _with(monkeypatch, "tiny", navigation_trials=2, navigation_levels=("medium",))
    out = tmp_path / "out"
    _fake_worlds(out, PRESETS["tiny"])
    run_demo(DemoCommand(preset="tiny", out=out, train_workers=1))
    va, maml = stage_calls.of("navigate")
    assert va.run == [out / "runs" / "va-s0"] and maml.run == [out / "runs" / "maml-s0"]
    assert [m.spec for m in va.adapt] == ["once", "every:5s", "rls", "none"] and maml.adapt == (AdaptMode("once"),)
    assert va.reference and not maml.reference
    assert (va.trials, va.levels) == (2, ("medium",))
    copied = sorted(p.name for p in (out / "worlds_navigation").iterdir())
    assert copied == sorted(f"{procedural_name(level, 3)}.world.npz" for level in LEVELS)  # test worlds only
    assert stage_calls.labels()[-1] == "report"
    assert stage_calls.of("report")[0].navigation == out / "navigation" / "navigation.json"


def test_a_new_run_is_trained_and_everything_after_it_redone(tmp_path, stage_calls, monkeypatch):
    cmd = DemoCommand(preset="tiny", out=tmp_path / "out", train_workers=1)
    run_demo(cmd)
    _with(monkeypatch, "tiny", runs=PRESETS["tiny"].runs + (RunSpec("va-k4", "va", model=overrides(VAConfig, k=4)),))
    stage_calls.clear()
    run_demo(cmd)
    assert stage_calls.labels() == ["train", "evaluate", "report"]
    assert stage_calls.of("train")[0].model.k == 4


def test_runs_are_trained_costliest_first_and_first_seed_runs_once(tmp_path):
    runs = preset_stages(DemoCommand(preset="study", out=tmp_path / "out")).run_dirs()
    costs = [spec.cost for spec, _, _ in runs.values()]
    assert costs == sorted(costs, reverse=True)
    preset = PRESETS["study"]
    assert len(runs) == len(preset.runs) * len(preset.seeds) + len(preset.first_seed_runs)
    assert all(seed == preset.seeds[0] for spec, seed, _ in runs.values() if spec in preset.first_seed_runs)
    assert {"va-vel-s0", "va-nosem-s0", "va-s2", "mlp-s2"} <= set(runs) and "va-vel-s1" not in runs


@pytest.mark.parametrize("imported", [False, True])
def test_navigation_drives_imported_test_worlds_only_when_the_preset_says_so(tmp_path, stage_calls, monkeypatch,
                                                                             imported):
    _with(monkeypatch, "tiny", navigation_trials=1, navigation_levels=("low",), verti_bench_test=(11,),
          navigation_imported=imported)
    out, vb = tmp_path / "out", tmp_path / "vb"
    vb.mkdir()
    _fake_worlds(out, PRESETS["tiny"], ["vb-11"])
    run_demo(DemoCommand(preset="tiny", out=out, verti_bench=vb, train_workers=1))
    assert stage_calls.of("worlds import")[0].src == vb
    driven = sorted(p.name for p in (out / "worlds_navigation").iterdir())
    expected = [f"{procedural_name(level, 3)}.world.npz" for level in LEVELS] + ["vb-11.world.npz"] * imported
    assert driven == sorted(expected)


def test_a_missing_verti_bench_folder_is_one_error(tmp_path):
    with pytest.raises(VertiAdaptorError, match="not a folder"):
        preset_stages(DemoCommand(preset="demo", verti_bench=tmp_path / "missing"))


def test_every_stage_runs_in_a_new_process_whose_death_is_one_error_naming_it(monkeypatch):
    monkeypatch.undo()  # real processes
    pids = dict(run_batch([Stage("a", os.getpid), Stage("b", os.getpid)], 2))
    assert len({r["results"] for r in pids.values()} | {os.getpid()}) == 3
    with pytest.raises(VertiAdaptorError, match="the process running stage collect died"):
        list(run_batch([Stage("collect", functools.partial(os._exit, 3))], 1))
