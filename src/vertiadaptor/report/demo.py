"""``vertiadaptor demo --preset tiny|demo|study|paper``: every stage end to end at one scale.

Stages, in order: worlds (procedural + imported Verti-Bench), collect, split,
the two SWAEs, embed (encode), train (every run x seed) with the embedding
checks beside it (quality probe, reconstructions), evaluate, navigate (VA*,
VA-dagger, VA-double-dagger, the VA prior, MAML* and the bicycle on the test
worlds of some levels), report. Each stage runs the
stage's own CLI command (``cli.invoke``), so a preset is nothing but the
arguments those commands get. Every stage runs in a new process, which
imports the code as it is when the stage starts (an edit during a long preset
reaches the stages after it, never half a stage) and gives its memory back at
its end; consecutive training stages (the SWAEs, the runs) run
``--train-workers`` at once.
A finished stage writes ``OUT/stages/NAME.json`` (the results of its
commands, wall and CPU seconds); a rerun skips finished stages and resumes
the unfinished one (collect, encode and train resume internally), so a preset
finishes across interruptions. The stages that read everything before them
(evaluate, navigate, report) are redone whenever an earlier stage ran, so a
run added to a preset is trained and then evaluated; a finished stage whose
flags changed is not redone (delete its file under ``stages/``).

Worlds and split: ``procedural_per_level`` mixed worlds per level with seeds
0..n-1; seed n-1 of every level and every imported Verti-Bench world are test
worlds, seed n-2 of each ``val_levels`` level a validation world (the tuned
baselines choose their settings there), the rest train. The generator's class
cycle (worlds/generate.py) makes every 3 consecutive seeds of a level cover
all ten classes, so the training worlds do.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import multiprocessing
import resource
import shutil
import sys
import time
from pathlib import Path
from typing import Callable, Iterator, Literal

from ..cli import invoke
from ..commandline import Command, OutputOptions
from ..errors import ConfigError, InputError, VertiAdaptorError
from ..files import write_json
from ..parallel import single_torch_thread
from ..worlds.world import LEVELS

PresetName = Literal["tiny", "demo", "study", "paper"]


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """A trained run: folder ``runs/NAME-sSEED``, the method, its extra ``train`` flags and its training cost
    relative to fp32 VA's (the demo's measured seconds), which orders the runs longest first so that the
    ``--train-workers`` finish together."""

    name: str
    method: str
    flags: tuple[str, ...] = ()
    cost: float = 1.0


BF16 = ("--precision", "auto")
"""VA's k stacked bases are large matrix products: bf16 where the hardware has it (AMX CPU: a training step
1.65x faster alone, demo test MSE .0211 against .0229 in fp32; VA fixed, whose rollouts are small batches, neither
gains nor loses). The baselines' small networks are slower in bf16 (cast overhead: MAML 370 s against 243 s in the
demo), so they train in fp32."""
MAIN_RUNS = (RunSpec("va", "va", BF16, 0.8), RunSpec("va-fixed", "va", ("--no-adaptive", *BF16), 0.63),
             RunSpec("maml", "maml", cost=0.33), RunSpec("node", "node", cost=0.15), RunSpec("mlp", "mlp", cost=0.08))
"""VA, the three baselines of the paper and the capacity-matched neural ODE (the bicycle needs no training)"""
VELOCITY_RUNS = (RunSpec("va-vel", "va-vel", BF16, 0.8), RunSpec("node-vel", "node-vel", cost=0.17))
ABLATION_RUNS = (RunSpec("va-nosem", "va", ("--no-use-semantic", *BF16), 0.8),
                 RunSpec("va-noelev", "va", ("--no-use-elevation", *BF16), 0.8),
                 RunSpec("va-noelev-nosem", "va", ("--no-use-semantic", "--no-use-elevation", *BF16), 0.8),
                 RunSpec("va-unweighted", "va", ("--loss-weighting", "unweighted", *BF16), 0.8),
                 RunSpec("va-normreg", "va", ("--basis-norm-reg", "1e-3", *BF16), 0.8))


@dataclasses.dataclass(frozen=True)
class Preset:
    """One scale of the whole pipeline (see the module docstring for the split)."""

    procedural_per_level: int
    size_m: float
    episodes_per_world: int
    episode_s: float
    verti_bench_test: tuple[int, ...]
    """Verti-Bench world ids imported as test worlds (used when --verti-bench is given)"""
    val_levels: tuple[str, ...]
    swae_steps: tuple[int, int]
    """(elevation, semantic) SWAE optimizer steps"""
    swae_precision: str
    """``embed train --precision`` of both SWAEs"""
    train_preset: str
    seeds: tuple[int, ...]
    runs: tuple[RunSpec, ...]
    first_seed_runs: tuple[RunSpec, ...]
    """trained with the first seed only (the ablations, the velocity-aware models in the study)"""
    examples_sweep: tuple[int, ...]
    tuned: bool
    protocol: tuple[str, ...]
    """``evaluate`` protocol flags (default: the 281-transition buffer, 64-step queries)"""
    navigation_trials: int
    """trials per navigation world (0: no navigation stage)"""
    navigation_levels: tuple[str, ...]
    """levels whose test worlds are driven"""
    navigation_imported: bool
    """drive the imported Verti-Bench test worlds of those levels too (not only the procedural ones)"""
    navigation_flags: tuple[str, ...]
    """``navigate`` route, trial and MPPI flags"""
    cost: str
    """measured or estimated wall time, and on what"""


# MPPI and routes shrunk to what 2 CPU cores plan in about 0.1 s a step (docs/navigation.md); the paper preset
# keeps the planner's defaults (K = 512, H = 20, 40 m routes, 60 s), for a GPU.
CPU_NAVIGATION = ("--separation-m", "12", "--timeout-s", "25", "--mppi.samples", "64", "--mppi.horizon", "10")

# Verti-Bench ids by level and kind (terrain_type of Configs/Final/configN_LEVEL.yaml).
VB_ONE_OF_EACH_KIND = (11, 74, 93, 14, 62, 91, 10, 61, 92)  # low r/d/m, medium r/d/m, high r/d/m

PRESETS: dict[str, Preset] = {
    "tiny": Preset(procedural_per_level=4, size_m=24.0, episodes_per_world=3, episode_s=30.0, verti_bench_test=(),
                   val_levels=("medium",), swae_steps=(40, 40), swae_precision="fp32", train_preset="tiny", seeds=(0,),
                   runs=MAIN_RUNS,
                   first_seed_runs=(), examples_sweep=(), tuned=True, navigation_trials=0,
                   navigation_levels=(), navigation_imported=False, navigation_flags=(),
                   protocol=("--examples", "64", "--max-horizon", "32"),
                   cost="CI end-to-end test: under 3 min on 2 cores"),
    "demo": Preset(procedural_per_level=4, size_m=129.0, episodes_per_world=4, episode_s=60.0,
                   verti_bench_test=(11, 62, 92), val_levels=("medium",), swae_steps=(800, 2000),
                   swae_precision="auto",
                   train_preset="demo", seeds=(0,), runs=MAIN_RUNS, first_seed_runs=(),
                   examples_sweep=(), tuned=True, navigation_trials=1, protocol=(),
                   navigation_levels=("medium",), navigation_imported=False, navigation_flags=CPU_NAVIGATION,
                   cost="`make demo`: measured 18 min 47 s on 2 idle cores (2026-12-15)"),
    "study": Preset(procedural_per_level=9, size_m=129.0, episodes_per_world=4, episode_s=60.0,
                    verti_bench_test=VB_ONE_OF_EACH_KIND, val_levels=LEVELS, swae_steps=(800, 2000),
                    swae_precision="fp32",
                    train_preset="demo", seeds=(0, 1, 2), runs=MAIN_RUNS,
                    first_seed_runs=ABLATION_RUNS + VELOCITY_RUNS, examples_sweep=(16, 32, 64, 128, 281, 0),
                    tuned=True, navigation_trials=1, protocol=(), navigation_levels=LEVELS,
                    navigation_imported=False, navigation_flags=CPU_NAVIGATION,
                    cost="README main result: measured stage by stage 1 h 53 min on 2 cores (training in fp32 with "
                         "validation every 100 steps; the current preset estimated 1 h 26 min)"),
    "paper": Preset(procedural_per_level=30, size_m=129.0, episodes_per_world=10, episode_s=60.0,
                    verti_bench_test=VB_ONE_OF_EACH_KIND, val_levels=LEVELS, swae_steps=(4000, 4000),
                    swae_precision="fp32",
                    train_preset="paper", seeds=(0, 1, 2), runs=MAIN_RUNS + VELOCITY_RUNS,
                    first_seed_runs=ABLATION_RUNS, examples_sweep=(16, 32, 64, 128, 281, 0), tuned=True,
                    navigation_trials=5, protocol=(), navigation_levels=LEVELS, navigation_imported=True,
                    navigation_flags=(),
                    cost="Table I (k = 24, h = 313), 99 worlds: for a GPU; estimated ~1 day on 2 CPU cores"),
}


@dataclasses.dataclass
class DemoCommand(OutputOptions):
    """Every stage (worlds, collect, embed, train every method, evaluate, navigate, report) at one scale,
    resumable stage by stage."""

    preset: PresetName = "demo"
    """tiny (CI), demo (`make demo`), study (the README's result), paper (Table I, for a GPU)"""
    out: Path | None = None
    """output folder (default out/PRESET)"""
    verti_bench: Path | None = None
    """Verti-Bench folder (Worlds/, Configs/Final/) for the imported test worlds; without it only procedural worlds"""
    workers: int = 2
    """collection worker processes"""
    train_workers: int = 2
    """runs (and SWAEs) trained at once, each in its own process with one torch thread"""

    def __post_init__(self):
        if self.workers < 1 or self.train_workers < 1:
            raise ConfigError(f"--workers and --train-workers must be >= 1 (got {self.workers}, {self.train_workers})")


def procedural_name(level: str, seed: int) -> str:
    return f"{level}-mixed-{seed:04d}"


def split_worlds(preset: Preset, imported: list[str]) -> tuple[list[str], list[str]]:
    """(test, validation) world names of a preset given the imported worlds' names."""
    n = preset.procedural_per_level
    test = [procedural_name(level, n - 1) for level in LEVELS] + imported
    val = [procedural_name(level, n - 2) for level in preset.val_levels]
    return test, val


AGGREGATES = ("evaluate", "navigate", "report")
"""stages that read every earlier stage's output: redone when any stage before them ran (e.g. a run added)"""


@dataclasses.dataclass(frozen=True)
class WorkerStage:
    """A stage that is one command (training a run or an SWAE): its arguments, so that consecutive ones can
    run in worker processes at once."""

    argv: list[str]

    def __call__(self) -> dict:
        return invoke(self.argv)


def _timed(stage: Callable[[], dict]) -> dict:
    """A stage's results, wall and CPU seconds (this process and its finished children)."""
    start, cpu = time.monotonic(), _cpu_s()
    results = stage()
    return {"results": results, "wall_s": round(time.monotonic() - start, 1), "cpu_s": round(_cpu_s() - cpu, 1)}


def timed_in_new_processes(stages: list[tuple[str, Callable[[], dict]]], workers: int,
                           initializer: Callable[[], None] | None = None) -> Iterator[tuple[str, dict]]:
    """(name, :func:`_timed` result) of each stage as it finishes, the stages run in ``workers`` new (spawned)
    processes; a process that dies is one error naming its stage."""
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=initializer) as pool:
        futures = {pool.submit(_timed, stage): name for name, stage in stages}
        for future in concurrent.futures.as_completed(futures):
            name = futures[future]
            try:
                yield name, future.result()
            except concurrent.futures.process.BrokenProcessPool:
                raise VertiAdaptorError(f"the process running stage {name} died (out of memory or killed); "
                                        f"run the demo again to resume") from None


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the collection workers)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


class Pipeline:
    """The stages of one preset in OUT; ``run()`` executes the unfinished ones."""

    def __init__(self, cmd: DemoCommand):
        self.preset = PRESETS[cmd.preset]
        self.out = cmd.out or Path("out") / cmd.preset
        self.verti_bench = cmd.verti_bench
        if self.verti_bench is not None and not self.verti_bench.is_dir():
            raise InputError("not a folder (--verti-bench)", self.verti_bench)
        self.workers, self.train_workers = cmd.workers, cmd.train_workers
        self.data = self.out / "data.zarr"
        self.evaluation = self.out / "evaluation"
        self.navigation = self.out / "navigation"
        self.started = time.monotonic()

    def _stage_file(self, name: str) -> Path:
        return self.out / "stages" / f"{name}.json"

    def stages(self) -> list[tuple[str, Callable[[], dict]]]:
        stages = [("worlds", self.worlds), ("collect", self.collect), ("split", self.split)]
        stages += [(f"swae-{m}", WorkerStage(self.swae_argv(m, steps)))
                   for m, steps in zip(("elevation", "semantic"), self.preset.swae_steps)]
        stages.append(("embed", self.embed))
        stages += [(f"train-{name}", WorkerStage(self.train_argv(run))) for name, run in self.run_dirs().items()]
        stages += [(f"embed-{check}", WorkerStage(self.embed_check_argv(check))) for check in ("probe", "show")]
        stages.append(("evaluate", self.evaluate))
        if self.preset.navigation_trials:
            stages.append(("navigate", self.navigate))
        stages.append(("report", self.report))
        return stages

    def run(self) -> dict:
        self.out.mkdir(parents=True, exist_ok=True)
        stages = self.stages()
        done, ran = {}, False
        for i, (name, stage) in enumerate(stages, 1):
            path = self._stage_file(name)
            if name in done:  # trained in a batch with an earlier stage
                continue
            if path.exists() and not (ran and name in AGGREGATES):
                done[name] = json.loads(path.read_text())
                self._progress(f"[{i}/{len(stages)}] {name}: done before")
                continue
            batch, workers, at_once = [(name, stage)], 1, ""
            if isinstance(stage, WorkerStage) and self.train_workers > 1:
                batch, workers, at_once = [], self.train_workers, f" ({self.train_workers} at once)"
                for n, st in stages[i - 1:]:
                    if not isinstance(st, WorkerStage):
                        break
                    if not self._stage_file(n).exists():
                        batch.append((n, st))
            self._progress(f"[{i}/{len(stages)}] {', '.join(n for n, _ in batch)}{at_once} ...")
            done.update(self._run_batch(batch, workers))
            ran = True
        report = self.out / "report.html"
        self._progress(f"report: {report}")
        return {"out": str(self.out), "report": str(report), "results": str(self.evaluation / "results.json"),
                "stage_wall_s": {name: r["wall_s"] for name, r in done.items()},
                "stage_cpu_s": {name: r.get("cpu_s") for name, r in done.items()}}

    def _run_batch(self, batch: list[tuple[str, Callable[[], dict]]], workers: int) -> dict:
        """Run the stages of ``batch`` in ``workers`` new processes (one torch thread each when several share
        the cores); each stage file is written as its stage finishes (a failure stops the batch after the
        stages already started)."""
        done = {}
        for name, timed in timed_in_new_processes(batch, workers, single_torch_thread if workers > 1 else None):
            result = {"stage": name, **timed}
            write_json(self._stage_file(name), result)
            done[name] = result
            self._progress(f"{name}: {result['wall_s']} s")
        return done

    def _progress(self, text: str) -> None:
        print(f"== {time.monotonic() - self.started:7.1f} s  {text}", file=sys.stderr, flush=True)

    def _imported_names(self) -> list[str]:
        stage = self._stage_file("worlds")
        results = json.loads(stage.read_text())["results"]
        return [w["name"] for w in results.get("verti_bench", {}).get("worlds", [])]

    def worlds(self) -> dict:
        p = self.preset
        result = {"procedural": invoke(["worlds", "generate", "--out", str(self.out / "worlds"),
                                        "--count", str(p.procedural_per_level), "--levels", ",".join(LEVELS),
                                        "--kind", "mixed", "--seed", "0", "--size-m", str(p.size_m)])}
        if self.verti_bench is not None and p.verti_bench_test:
            result["verti_bench"] = invoke(["worlds", "import-verti-bench", str(self.verti_bench),
                                            "--out", str(self.out / "worlds_vb"),
                                            "--ids", ",".join(map(str, p.verti_bench_test))])
        return result

    def collect(self) -> dict:
        folders = [self.out / "worlds"] + ([self.out / "worlds_vb"] if self._imported_names() else [])
        return {f.name: invoke(["collect", "--worlds", str(f), "--out", str(self.data),
                                "--episodes-per-world", str(self.preset.episodes_per_world),
                                "--seconds", str(self.preset.episode_s), "--workers", str(self.workers),
                                "--no-progress"]) for f in folders}

    def split(self) -> dict:
        test, val = split_worlds(self.preset, self._imported_names())
        return invoke(["dataset", "split", str(self.data), "--test-worlds", ",".join(test),
                       "--val-worlds", ",".join(val)])

    def _swae(self, modality: str) -> Path:
        return self.out / f"swae-{modality}"

    def swae_argv(self, modality: str, steps: int) -> list[str]:
        return ["embed", "train", "--data", str(self.data), "--modality", modality, "--out", str(self._swae(modality)),
                "--steps", str(steps), "--precision", self.preset.swae_precision, "--no-progress"]

    def _codes(self) -> list[str]:
        return ["--data", str(self.data), "--elevation", str(self._swae("elevation")),
                "--semantic", str(self._swae("semantic"))]

    def embed(self) -> dict:
        return {"encode": invoke(["embed", "encode", *self._codes(), "--no-progress"])}

    def embed_check_argv(self, check: str) -> list[str]:
        """The embedding quality probe or the reconstruction figure: nothing but the report reads them, so they
        run beside the training runs (last, filling the workers' tail)."""
        out = self.evaluation / ("probe.json" if check == "probe" else "embeddings.png")
        return ["embed", check, *self._codes(), "--out", str(out)]

    def run_dirs(self) -> dict[str, tuple[RunSpec, int, Path]]:
        """Run name -> (spec, seed, folder) for every run of the preset, the costliest first."""
        p = self.preset
        runs = [(spec, seed) for spec in p.runs for seed in p.seeds] + [(spec, p.seeds[0]) for spec in p.first_seed_runs]
        runs.sort(key=lambda run: -run[0].cost)
        return {f"{spec.name}-s{seed}": (spec, seed, self.out / "runs" / f"{spec.name}-s{seed}") for spec, seed in runs}

    def train_argv(self, run: tuple[RunSpec, int, Path]) -> list[str]:
        spec, seed, folder = run
        resume = ["--resume"] if (folder / "model.safetensors").exists() else []
        return ["train", "--method", spec.method, "--data", str(self.data), "--out", str(folder),
                "--preset", self.preset.train_preset, "--seed", str(seed), "--no-progress", *resume, *spec.flags]

    def evaluate(self) -> dict:
        p = self.preset
        args = ["evaluate", "--runs", *[str(folder) for _, _, folder in self.run_dirs().values()],
                "--data", str(self.data), "--out", str(self.evaluation), "--workers", str(self.train_workers),
                *p.protocol]
        if p.examples_sweep:
            args += ["--examples-sweep", *map(str, p.examples_sweep)]
        if not p.tuned:
            args.append("--no-tuned")
        return invoke(args)

    def _main_run(self, name: str) -> Path:
        return self.out / "runs" / f"{name}-s{self.preset.seeds[0]}"

    def navigate(self) -> dict:
        """VA adapted once (VA*), every 5 s (VA-dagger), by recursive least squares (VA-double-dagger) and not at
        all, MAML adapted once (MAML*) and the calibrated bicycle, on the test worlds of the navigation levels,
        into one navigation.json."""
        p = self.preset
        worlds = self.out / "worlds_navigation"
        worlds.mkdir(parents=True, exist_ok=True)
        test, _ = split_worlds(p, self._imported_names() if p.navigation_imported else [])
        for folder in (self.out / "worlds", self.out / "worlds_vb"):
            for name in test:
                source = folder / f"{name}.world.npz"
                if source.is_file():
                    shutil.copyfile(source, worlds / source.name)
        common = ["--worlds", str(worlds), "--levels", ",".join(p.navigation_levels),
                  "--trials", str(p.navigation_trials), "--elevation", str(self._swae("elevation")),
                  "--semantic", str(self._swae("semantic")), "--out", str(self.navigation), *p.navigation_flags]
        return {"va": invoke(["navigate", "--run", str(self._main_run("va")),
                              "--adapt", "once", "every:5s", "rls", "none", *common]),
                "maml": invoke(["navigate", "--run", str(self._main_run("maml")), "--adapt", "once", "--no-reference",
                                *common])}

    def report(self) -> dict:
        navigation = self.navigation / "navigation.json"
        extra = ["--navigation", str(navigation)] if navigation.is_file() else []
        return invoke(["report", str(self.evaluation), "--out", str(self.out), *extra])


def run_demo(cmd: DemoCommand) -> dict:
    return Pipeline(cmd).run()


COMMANDS = {"demo": Command(DemoCommand, run_demo, "every stage end to end at one scale, resumable stage by stage")}
