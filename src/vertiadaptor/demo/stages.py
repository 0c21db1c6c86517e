"""The stages of one preset: each one calls its stage's Python entry points (the ``run_*`` functions of the
stages' ``commands.py``) with typed commands built from the preset.

Stages, in order: worlds (procedural + imported Verti-Bench), collect, split,
the two SWAEs, embed (encode), train (every run x seed) with the embedding
checks beside it (quality probe, reconstructions), evaluate, the adaptation
ceiling (where the preset asks for it), navigate (VA*,
VA-dagger, VA-double-dagger, the VA prior, MAML* and the bicycle on the test
worlds of some levels), report. A stage's work builds its commands when it
starts, so it runs the code as it is then.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
from pathlib import Path

from ..collect import commands as collect
from ..collect.collector import CollectConfig
from ..dataset import commands as dataset
from ..embed import commands as embed
from ..embed.swae import SWAEConfig
from ..embed.training import SWAETrainConfig
from ..evaluate import ceiling_command as ceiling
from ..evaluate import commands as evaluate
from ..evaluate.config import EvaluateConfig
from ..models import commands as models
from ..models.config import TrainConfig
from ..models.registry import get_method
from ..navigate import commands as navigate
from ..navigate.benchmark import merge_navigation
from ..navigate.methods import AdaptMode
from ..report import commands as report
from ..sim.robots import RobotChoice
from ..worlds import commands as worlds
from ..worlds.world import LEVELS
from .pipeline import Stage
from .presets import Preset, RunSpec, split_worlds

CEILING_RECENT = (50, 281)
"""the ceiling stage's recent-N sources: the last 5 s (VA-dagger's window) and the buffer's 28.1 s before each
query"""
NAVIGATION_MODES = (AdaptMode("once"), AdaptMode("every", 5.0), AdaptMode("rls"), AdaptMode("none"))
"""the navigation stage's modes of VA: VA*, VA-dagger (every 5 s), VA-double-dagger and the prior"""


@dataclasses.dataclass(frozen=True)
class PresetStages:
    """The stages of ``preset`` writing into ``out``; Verti-Bench worlds are imported from ``verti_bench``."""

    preset: Preset
    out: Path
    verti_bench: Path
    workers: int
    """collection worker processes"""
    train_workers: int
    """runs evaluated at once"""

    @property
    def data(self) -> Path:
        return self.out / "data.zarr"

    @property
    def evaluation(self) -> Path:
        return self.out / "evaluation"

    @property
    def navigation(self) -> Path:
        return self.out / "navigation"

    @property
    def report_html(self) -> Path:
        return self.out / "report.html"

    @property
    def transfer_data(self) -> Path:
        return self.out / f"data-{self.preset.transfer_robot.spec}.zarr"

    @property
    def transfer_evaluation(self) -> Path:
        return self.out / f"evaluation-{self.preset.transfer_robot.spec}"

    @property
    def reference_run(self) -> Path:
        return self.out / "runs" / f"va-{self.preset.transfer_robot.spec}-s{self.preset.seeds[0]}"

    def stages(self) -> list[Stage]:
        transfer = self.preset.transfer_robot
        stages = [Stage("worlds", self.worlds), Stage("collect", self.collect)]
        stages += [Stage("collect-transfer", self.collect_transfer)] if transfer else []
        identification = transfer is not None and self.preset.transfer_identification > 0
        stages += [Stage("collect-transfer-identification", self.collect_transfer_identification)] \
            if identification else []
        stages.append(Stage("split", self.split))
        stages += [Stage("split-transfer", self.split_transfer)] if transfer else []
        stages += [Stage(f"swae-{m}", functools.partial(self.swae, m, steps), concurrent=True)
                   for m, steps in zip(("elevation", "semantic"), self.preset.swae_steps)]
        stages.append(Stage("embed", self.embed))
        stages += [Stage("embed-transfer", self.embed_transfer)] if transfer else []
        runs = [Stage(f"train-{name}", functools.partial(self.train, *run), concurrent=True)
                for name, run in self.run_dirs().items()]
        if transfer:  # the reference trains beside the runs, at VA's cost
            runs.insert(1, Stage(f"train-{self.reference_run.name}", self.train_reference, concurrent=True))
        stages += runs
        stages += [Stage("embed-probe", self.embed_probe, concurrent=True),
                   Stage("embed-show", self.embed_show, concurrent=True)]
        for variant in ("",) + tuple(name for name, _ in self.preset.variants):
            suffix = f"-{variant}" if variant else ""
            stages.append(Stage(f"evaluate{suffix}", functools.partial(self.evaluate, variant), aggregate=True))
            if transfer:
                stages += [Stage(f"evaluate-transfer{suffix}", functools.partial(self.evaluate_transfer, variant),
                                 aggregate=True),
                           Stage(f"evaluate-transfer-reference{suffix}",
                                 functools.partial(self.evaluate_transfer_reference, variant), aggregate=True)]
            if self.preset.ceiling and not variant:  # the main protocol's ceiling before the variants
                stages.append(Stage("ceiling", self.ceiling, concurrent=True))
                stages += [Stage("ceiling-transfer", self.ceiling_transfer, concurrent=True)] if transfer else []
        if identification:
            stages.append(Stage("evaluate-transfer-identification", self.evaluate_transfer_identification,
                                aggregate=True))
        if self.preset.navigation_trials:
            stages.append(Stage("navigate", self.navigate, aggregate=True))
        stages.append(Stage("report", self.report, aggregate=True))
        return stages

    def _imported_names(self) -> list[str]:
        """Names of the imported worlds, from the finished worlds stage's record."""
        results = json.loads((self.out / "stages" / "worlds.json").read_text())["results"]
        return [w["name"] for w in results.get("verti_bench", {}).get("worlds", [])]

    def worlds(self) -> dict:
        p = self.preset
        generate = worlds.GenerateConfig(count=p.procedural_per_level, levels=LEVELS, kind="mixed", seed=0,
                                         size_m=p.size_m, hidden=p.hidden)
        result = {"procedural": worlds.run_generate(worlds.GenerateCommand(out=self.out / "worlds",
                                                                           generate=generate))}
        if p.verti_bench_test or p.verti_bench_train:
            ids = worlds.WorldImportConfig(ids=p.verti_bench_test + p.verti_bench_train, hidden=p.hidden)
            result["verti_bench"] = worlds.run_import(worlds.ImportCommand(src=self.verti_bench,
                                                                           out=self.out / "worlds_vb", import_=ids))
        return result

    def collect(self, data: Path | None = None, robot: RobotChoice | None = None, policy: str = "sinusoid",
                episodes: int | None = None) -> dict:
        """Exploration of every world into ``data`` (default the dataset) by ``robot`` (default the preset's) with
        ``policy``, ``episodes`` drives a world (default the preset's)."""
        folders = [self.out / "worlds"] + ([self.out / "worlds_vb"] if self._imported_names() else [])
        plan = CollectConfig(episodes_per_world=episodes or self.preset.episodes_per_world,
                             seconds=self.preset.episode_s, robot=robot or self.preset.robot, policy=policy)
        return {f.name: collect.run_collect(collect.CollectCommand(worlds=f, out=data or self.data, collect=plan,
                                                                   workers=self.workers, progress=False))
                for f in folders}

    def collect_transfer(self) -> dict:
        return self.collect(self.transfer_data, self.preset.transfer_robot)

    def collect_transfer_identification(self) -> dict:
        return self.collect(self.transfer_data, self.preset.transfer_robot, "identification",
                            self.preset.transfer_identification)

    def split(self, data: Path | None = None) -> dict:
        test, val = split_worlds(self.preset, self._imported_names())
        split = dataset.SplitConfig(test_worlds=tuple(test), val_worlds=tuple(val))
        return dataset.run_split(dataset.SplitCommand(dataset=data or self.data, split=split))

    def split_transfer(self) -> dict:
        return self.split(self.transfer_data)

    def swae_dir(self, modality: str) -> Path:
        return self.out / f"swae-{modality}"

    def swae(self, modality: str, steps: int) -> dict:
        config = SWAETrainConfig(swae=SWAEConfig(modality=modality), steps=steps, precision=self.preset.swae_precision)
        return embed.run_swae_train(embed.SWAETrainCommand(data=self.data, out=self.swae_dir(modality), train=config,
                                                           progress=False))

    def embed(self, data: Path | None = None) -> dict:
        return {"encode": embed.run_encode(embed.EncodeCommand(data=data or self.data,
                                                               elevation=self.swae_dir("elevation"),
                                                               semantic=self.swae_dir("semantic"), progress=False))}

    def embed_transfer(self) -> dict:
        return self.embed(self.transfer_data)

    def embed_probe(self) -> dict:
        """The embedding quality probe: nothing but the report reads it, so it runs beside the training runs
        (last, filling the workers' tail), as does the reconstruction figure."""
        return embed.run_probe(embed.ProbeCommand(data=self.data, elevation=self.swae_dir("elevation"),
                                                  semantic=self.swae_dir("semantic"),
                                                  out=self.evaluation / "probe.json"))

    def embed_show(self) -> dict:
        return embed.run_show(embed.ShowCommand(data=self.data, elevation=self.swae_dir("elevation"),
                                                semantic=self.swae_dir("semantic"),
                                                out=self.evaluation / "embeddings.png"))

    def run_dirs(self) -> dict[str, tuple[RunSpec, int, Path]]:
        """Run name -> (spec, seed, folder) for every run of the preset, the costliest first."""
        p = self.preset
        runs = [(spec, seed) for spec in p.runs for seed in p.seeds] + [(spec, p.seeds[0]) for spec in p.first_seed_runs]
        runs.sort(key=lambda run: -run[0].cost)
        return {f"{spec.name}-s{seed}": (spec, seed, self.out / "runs" / f"{spec.name}-s{seed}") for spec, seed in runs}

    def train_command(self, spec: RunSpec, seed: int, folder: Path, data: Path | None = None) -> models.TrainCommand:
        """``train`` of one run on ``data`` (default the dataset): the training preset's configs with the run's
        fields and seed (a run begun before resumes)."""
        preset = self.preset.train_preset
        train = TrainConfig.preset(preset)
        steps = self.preset.train_steps or train.steps
        train = spec.train.apply(dataclasses.replace(train, seed=seed, steps=steps))
        model = spec.model.apply(get_method(spec.method).preset(preset))
        return models.TrainCommand(out=folder, method=spec.method, preset=preset, data=data or self.data,
                                   progress=False, train=train, model=model)

    def train(self, spec: RunSpec, seed: int, folder: Path) -> dict:
        return models.run_train(self.train_command(spec, seed, folder))

    def train_reference(self) -> dict:
        """VA trained on the transfer robot's own drives of the training worlds (its identification drives
        included, when the preset collects them): what a user with unlimited data of that robot would reach."""
        spec = next(s for s in self.preset.runs if s.name == "va")
        return models.run_train(self.train_command(spec, self.preset.seeds[0], self.reference_run,
                                                   self.transfer_data))

    def _protocol(self, variant: str):
        return dict(self.preset.variants)[variant] if variant else self.preset.protocol

    def _transfer_protocol(self, variant: str = ""):
        """The protocol of ``variant`` on the transfer robot's dataset: with its identification drives beside the
        exploration drives, buffers (and other-drive queries) from the exploration drives only, as on the main
        dataset."""
        protocol = self._protocol(variant)
        if not self.preset.transfer_identification:
            return protocol
        return dataclasses.replace(protocol, buffer_policy="sinusoid",
                                   query_policy=None if protocol.same_drive else "sinusoid")

    def _folder(self, base: Path, variant: str) -> Path:
        return base.with_name(f"{base.name}-{variant}") if variant else base

    def evaluate(self, variant: str = "") -> dict:
        """Every run on the dataset's test worlds, under the preset's protocol or its ``variant``'s."""
        p = self.preset
        config = EvaluateConfig(protocol=self._protocol(variant), examples_sweep=() if variant else p.examples_sweep,
                                tuned=p.tuned)
        runs = [folder for _, _, folder in self.run_dirs().values()]
        return evaluate.run_evaluate(evaluate.EvaluateCommand(runs=runs, data=self.data,
                                                              out=self._folder(self.evaluation, variant),
                                                              evaluate=config, workers=self.train_workers))

    def evaluate_transfer(self, variant: str = "") -> dict:
        """Every run on the transfer robot's drives of the test worlds, tuned as chosen on the dataset's
        validation worlds under the same protocol (the transfer robot's data never chooses a setting)."""
        p = self.preset
        config = EvaluateConfig(protocol=self._transfer_protocol(variant), tuned=p.tuned,
                                tuned_from=self._folder(self.evaluation, variant) / "results.json")
        runs = [folder for _, _, folder in self.run_dirs().values()]
        return evaluate.run_evaluate(evaluate.EvaluateCommand(runs=runs, data=self.transfer_data,
                                                              out=self._folder(self.transfer_evaluation, variant),
                                                              evaluate=config, workers=self.train_workers))

    @property
    def identification_evaluation(self) -> Path:
        return self._folder(self.transfer_evaluation, "identification")

    def evaluate_transfer_identification(self) -> dict:
        """Every run on the transfer robot's test worlds adapting on its identification drives (each once the
        buffer) and scored on its exploration drives, tuned as the main evaluation chose (sinusoid buffers)."""
        p = self.preset
        protocol = dataclasses.replace(p.protocol, buffer_policy="identification", query_policy="sinusoid")
        config = EvaluateConfig(protocol=protocol, tuned=p.tuned, tuned_from=self.evaluation / "results.json")
        runs = [folder for _, _, folder in self.run_dirs().values()]
        return evaluate.run_evaluate(evaluate.EvaluateCommand(runs=runs, data=self.transfer_data,
                                                              out=self.identification_evaluation, evaluate=config,
                                                              workers=self.train_workers))

    def evaluate_transfer_reference(self, variant: str = "") -> dict:
        """The reference VA on the same test drives, tuned on the transfer robot's validation world."""
        config = EvaluateConfig(protocol=self._transfer_protocol(variant), tuned=self.preset.tuned)
        out = self._folder(self.transfer_evaluation.with_name(f"{self.transfer_evaluation.name}-reference"), variant)
        return evaluate.run_evaluate(evaluate.EvaluateCommand(runs=[self.reference_run], data=self.transfer_data,
                                                              out=out, evaluate=config, workers=1))

    def ceiling(self, data: Path | None = None, folder: Path | None = None, protocol=None) -> dict:
        """Every VA seed on the test worlds of ``data`` (default the dataset) with coefficients from every source
        up to the ceiling, under ``protocol`` (default the preset's), into ``folder`` (default the evaluation's)
        ceiling.json."""
        runs = [run for spec, _, run in self.run_dirs().values() if spec.name == "va"]
        return ceiling.run_ceiling(ceiling.CeilingCommand(runs=runs, data=data or self.data,
                                                          out=folder or self.evaluation,
                                                          protocol=protocol or self.preset.protocol,
                                                          recent=CEILING_RECENT, progress=False))

    def ceiling_transfer(self) -> dict:
        return self.ceiling(self.transfer_data, self.transfer_evaluation, self._transfer_protocol())

    def main_run(self, name: str) -> Path:
        return self.out / "runs" / f"{name}-s{self.preset.seeds[0]}"

    def navigate(self) -> dict:
        """VA adapted once (VA*), every 5 s (VA-dagger), by recursive least squares (VA-double-dagger) and not at
        all, VA-vel adapted once where the preset trains it, MAML adapted once with its tuned settings (MAML*) and
        the calibrated bicycle, on the test worlds of the navigation levels, by every navigation robot (each into
        ``navigation-ROBOT`` when there are several), into one navigation.json."""
        p = self.preset
        drive = self.out / "worlds_navigation"
        drive.mkdir(parents=True, exist_ok=True)
        test, _ = split_worlds(p, self._imported_names() if p.navigation_imported else [])
        folders = ((self.out / "worlds",) if p.navigation_procedural else ()) + (self.out / "worlds_vb",)
        for folder in folders:
            for name in test:
                source = folder / f"{name}.world.npz"
                if source.is_file():
                    shutil.copyfile(source, drive / source.name)
        velocity = [self.main_run("va-vel")] if "va-vel" in {spec.name for spec in p.first_seed_runs + p.runs} else []
        tuned = self.evaluation / "results.json" if p.tuned else None
        results, files = {}, []
        for robot in p.navigation_robots:
            out = self.navigation if len(p.navigation_robots) == 1 else self.out / f"navigation-{robot.spec}"
            common = dict(worlds=drive, levels=p.navigation_levels, trials=p.navigation_trials,
                          elevation=self.swae_dir("elevation"), semantic=self.swae_dir("semantic"), out=out,
                          trial=p.navigation.trial, routes=p.navigation.routes, mppi=p.navigation.mppi,
                          guidance=p.navigation.guidance, robot=robot,
                          workers=self.train_workers, progress=False, fields=self.navigation / "fields")
            results[robot.spec] = {
                "va": navigate.run_navigate(navigate.NavigateCommand(
                    run=[self.main_run("va")], adapt=NAVIGATION_MODES, **common)),
                "others": navigate.run_navigate(navigate.NavigateCommand(
                    run=velocity, adapt=(AdaptMode("once"),), reference=False, figures=False, **common))
                if velocity else None,
                "maml": navigate.run_navigate(navigate.NavigateCommand(
                    run=[self.main_run("maml")], adapt=(AdaptMode("once"),), reference=False, tuned_from=tuned,
                    **common))}
            files.append(out / "navigation.json")
        if len(files) > 1:
            merged = merge_navigation(files, self.navigation / "navigation.json")
            results["merged"] = {"navigation": str(self.navigation / "navigation.json"), "robots": merged.get("robots", [])}
        return results

    def compared(self) -> dict[str, Path]:
        """Name -> folder of every evaluation beside the main one: the variants, and on the transfer robot its runs
        and its reference, under each protocol, and its runs on identification buffers."""
        out = {}
        for variant in ("",) + tuple(name for name, _ in self.preset.variants):
            suffix = f"-{variant}" if variant else ""
            if variant:
                out[variant] = self._folder(self.evaluation, variant)
            if self.preset.transfer_robot:
                robot = self.preset.transfer_robot.spec
                reference = self.transfer_evaluation.with_name(f"{self.transfer_evaluation.name}-reference")
                out[f"{robot}{suffix}"] = self._folder(self.transfer_evaluation, variant)
                out[f"{robot}-reference{suffix}"] = self._folder(reference, variant)
        if self.preset.transfer_robot and self.preset.transfer_identification:
            out[f"{self.preset.transfer_robot.spec}-identification"] = self.identification_evaluation
        return out

    def report(self) -> dict:
        navigation = self.navigation / "navigation.json"
        return report.run_report(report.ReportCommand(directory=self.evaluation, out=self.out,
                                                      navigation=navigation if navigation.is_file() else None,
                                                      compare=self.compared()))
