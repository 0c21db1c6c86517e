"""--adapt rls (VA-double-dagger): the mode, its refusal for baselines, RLS after every driven step against an
RLSAdapter fed the same transitions by hand, and the update count and settings in the trial file."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from vertiadaptor import cli
from vertiadaptor.errors import InputError
from vertiadaptor.models import VA, VAConfig
from vertiadaptor.models.baselines.config import MLPConfig
from vertiadaptor.models.baselines.networks import Baseline
from vertiadaptor.models.checkpoint import save_model
from vertiadaptor.models.normalization import NormalizerStats
from vertiadaptor.models.va.rls import RLSAdapter, RLSConfig
from vertiadaptor.navigate.benchmark import BenchmarkConfig, run_benchmark
from vertiadaptor.navigate.methods import AdaptMode, NavMethod
from vertiadaptor.navigate.routes import Route
from vertiadaptor.navigate.terrain import FieldSettings, RouteTerrain
from vertiadaptor.navigate.trial import TrialConfig, explore, run_trial
from vertiadaptor.sim import Simulator


def _small_va(velocity_aware: bool = False) -> VA:
    """A freshly initialised (untrained) small VA or va-vel, k = 4: its bases are fixed functions for the fit."""
    torch.manual_seed(4)
    return VA(VAConfig(k=4, hidden=16, embed_hidden=16, motion_input=velocity_aware), NormalizerStats.identity())


def test_the_mode_parses_and_names_the_method():
    mode = AdaptMode.from_flag("rls")
    assert mode == AdaptMode("rls") and mode.suffix == "-ddagger"
    method = NavMethod("va" + mode.suffix, _small_va(), mode, rls=RLSConfig(forgetting=0.97, detect_changes=True))
    described = method.describe()
    assert described["mode"] == "rls" and described["rls"]["forgetting"] == 0.97
    assert described["rls"]["detect_changes"] is True
    assert "rls" not in NavMethod("va*", method.model, AdaptMode("once")).describe()  # older trials still resume


def test_rls_is_refused_for_a_model_without_least_squares_coefficients():
    mlp = Baseline(MLPConfig(hidden=16, embed_hidden=8), NormalizerStats.identity())
    with pytest.raises(InputError, match="adaptive VA or va-vel"):
        NavMethod("mlp-ddagger", mlp, AdaptMode("rls"))
    fixed = VA(VAConfig(k=4, hidden=16, embed_hidden=16, adaptive=False), NormalizerStats.identity())
    with pytest.raises(InputError, match=r"va-fixed-ddagger: its coefficients are fixed \(trained with adaptive=Fal"):
        NavMethod("va-fixed-ddagger", fixed, AdaptMode("rls"))


def test_the_command_refuses_rls_for_a_baseline_run_in_one_line(flat_world, tmp_path, capsys):
    flat_world(20.0).save(tmp_path / "worlds" / "flat")
    save_model(Baseline(MLPConfig(hidden=16, embed_hidden=8), NormalizerStats.identity()), tmp_path / "mlp")
    argv = ["navigate", "--run", str(tmp_path / "mlp"), "--worlds", str(tmp_path / "worlds"), "--out",
            str(tmp_path / "out"), "--adapt", "once", "rls"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {tmp_path / 'mlp'}: --adapt rls") and err.count("\n") == 1, err
    assert "mlp-ddagger: it is a mlp run" in err and not (tmp_path / "out").exists()
    assert cli.main(argv[:-2] + ["--rls.forgetting", "1.5"]) == 2  # 0 < f <= 1, at parse time
    assert capsys.readouterr().err.count("\n") == 1


@pytest.mark.parametrize("velocity_aware", [False, True], ids=["va", "va-vel"])
def test_every_driven_step_updates_the_coefficients_as_rls_by_hand(velocity_aware, flat_world, stand_in):
    world = flat_world(24.0)
    sim = Simulator(world)
    route = Route(world.name, 0, (-6.0, 0.0), (6.0, 3.0), "test")
    model, rls = _small_va(velocity_aware), RLSConfig(forgetting=0.95)
    method = NavMethod("va-ddagger", model, AdaptMode("rls"), uses_terrain=False, rls=rls)
    exploration = explore(sim, route, 1.5, [3, 0])
    predictor, online = method.start(exploration.examples, 0.1)
    planner = stand_in(speed_mps=1.0, gain=0.5)
    result = run_trial(sim, route, planner, predictor, TrialConfig(timeout_s=2.5, timing="wait"), online)
    steps = len(result.trajectory.control)
    assert result.record["failure"] == "timeout" and steps == 25
    assert result.record["adaptations"] == steps and len(planner.predictors) == steps + 1
    # it starts at VA* on the exploration drive
    torch.testing.assert_close(planner.predictors[0].alpha, model.adapt(exploration.examples).alpha,
                               rtol=1e-5, atol=1e-6)
    # the oracle: the same drive's transitions, with the pose before each (the start pose first), fed by hand
    oracle = RLSAdapter(model, rls, exploration.examples)
    pose, control = torch.from_numpy(result.trajectory.pose), torch.from_numpy(result.trajectory.control)
    for t in range(steps):
        oracle.observe(pose[t], control[t], torch.zeros(128), pose[t + 1], previous_pose=pose[max(t - 1, 0)])
        torch.testing.assert_close(planner.predictors[t + 1].alpha, oracle.predictor.alpha, rtol=0, atol=1e-7)
    moved = (planner.predictors[-1].alpha - planner.predictors[0].alpha).abs().max()
    assert moved > 1e-3  # the updates did move the coefficients
    remembering = RLSAdapter(model, dataclasses.replace(rls, forgetting=0.999), exploration.examples)
    for t in range(steps):
        remembering.observe(pose[t], control[t], torch.zeros(128), pose[t + 1], previous_pose=pose[max(t - 1, 0)])
    assert (remembering.predictor.alpha - planner.predictors[-1].alpha).abs().max() > 1e-4  # the setting counts


def test_the_trial_file_records_the_updates_and_resume_checks_the_rls_settings(flat_world, stand_in, tmp_path):
    worlds = [flat_world(24.0, name="flat-low", level="low")]
    config = BenchmarkConfig(levels=("low",), trials=1, trial=TrialConfig(timeout_s=2.0, explore_s=1.0,
                                                                                timing="wait"))
    model = _small_va()

    def run(rls: RLSConfig):
        method = NavMethod("va-ddagger", model, AdaptMode("rls"), uses_terrain=False, rls=rls)
        return run_benchmark(worlds, [method], lambda predictor, terrain, bounds: stand_in(1.0),
                             RouteTerrain(None, FieldSettings()), tmp_path, config, {"case": "rls"})

    result = run(RLSConfig(detect_changes=True))
    (trial,) = result["trials"]
    steps = trial["plan_ms"]["steps"]
    assert trial["method"] == "va-ddagger" and trial["failure"] == "timeout" and steps == 20
    assert trial["rls"]["updates"] == steps == trial["adaptations"] and trial["rls"]["skipped"] == 0
    record = json.loads((tmp_path / trial["file"]).read_text())
    assert trial["rls"]["update_ms_mean"] == pytest.approx(sum(record["adapt_ms"]) / steps)
    assert record["settings"]["method"]["rls"] == dataclasses.asdict(RLSConfig(detect_changes=True))
    assert run(RLSConfig(detect_changes=True))["trials_run"] == 0  # the same settings: read back
    with pytest.raises(InputError, match="method.rls.detect_changes: True there, False here"):
        run(RLSConfig())  # change detection off: not mixed with the trial run with it on


def test_the_command_drives_va_ddagger_with_mppi_and_records_the_rls_flags(flat_world, tmp_path, capsys):
    flat_world(20.0, name="flat-20").save(tmp_path / "worlds" / "flat-20")
    save_model(_small_va(), tmp_path / "va")
    out = tmp_path / "out"
    argv = ["navigate", "--run", str(tmp_path / "va"), "--worlds", str(tmp_path / "worlds"), "--out", str(out),
            "--levels", "low", "--trials", "1", "--adapt", "rls", "--no-reference", "--explore-s", "1",
            "--timeout-s", "1", "--timing", "wait", "--mppi.samples", "8", "--mppi.horizon", "3", "--rls.forgetting",
            "0.97", "--rls.detect-changes", "--no-figures", "--json"]
    assert cli.main(argv) == 0, capsys.readouterr().err
    (trial,) = json.loads((out / "navigation.json").read_text())["trials"]
    record = json.loads((out / trial["file"]).read_text())
    assert trial["method"] == "va-ddagger" and trial["file"].startswith("trials/flat-20/va-ddagger/")
    assert record["settings"]["method"]["rls"] == dataclasses.asdict(RLSConfig(forgetting=0.97, detect_changes=True))
    assert record["rls"]["updates"] == len(record["control"]) == record["plan_ms"]["steps"] > 0
