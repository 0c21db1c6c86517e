"""The demo's presets: one scale of the whole pipeline each (worlds, collection, training runs, evaluation,
navigation), and the split of its worlds.

Worlds and split: ``procedural_per_level`` mixed worlds per level with seeds
0..n-1; seed n-1 of every level and every imported Verti-Bench world are test
worlds, seed n-2 of each ``val_levels`` level a validation world (the tuned
baselines choose their settings there), the rest train. The generator's class
cycle (worlds/generate.py) makes every 3 consecutive seeds of a level cover
all ten classes, so the training worlds do.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ..devices import Precision
from ..evaluate.protocol import EvalProtocol
from ..models.config import TrainConfig
from ..models.registry import get_method
from ..models.va.model import VAConfig
from ..navigate.guidance import GuidanceConfig
from ..navigate.routes import RouteConfig
from ..navigate.trial import TrialConfig
from ..plan import MPPIConfig
from ..sim.robots import NOMINAL, RobotChoice, parse_robot
from ..worlds.hidden import DEFAULT_HIDDEN, NO_HIDDEN, HiddenChoice
from ..worlds.world import LEVELS


@dataclasses.dataclass(frozen=True)
class Overrides:
    """Fields of a ``config`` dataclass changed from a preset's (:func:`overrides`); every name is checked against
    the config's fields when the overrides are defined, so a misspelt one fails at import."""

    config: type
    changes: tuple[tuple[str, Any], ...] = ()
    """(field, value) pairs"""

    def __post_init__(self) -> None:
        known = {f.name for f in dataclasses.fields(self.config)}
        unknown = [name for name, _ in self.changes if name not in known]
        if unknown:
            raise TypeError(f"{self.config.__name__} has no field {', '.join(unknown)}")

    def also(self, **changes: Any) -> Overrides:
        """These overrides and ``changes`` (which win)."""
        return overrides(self.config, **{**dict(self.changes), **changes})

    def apply(self, config: Any) -> Any:
        """``config`` (of the overridden type) with the changed fields, validated as its constructor validates."""
        if type(config) is not self.config:
            raise TypeError(f"overrides of {self.config.__name__} applied to a {type(config).__name__}")
        return dataclasses.replace(config, **dict(self.changes))


def overrides(config: type, **changes: Any) -> Overrides:
    """The fields ``changes`` of ``config``: ``overrides(TrainConfig, precision="auto")``."""
    return Overrides(config, tuple(changes.items()))


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """A trained run: folder ``runs/NAME-sSEED``, the method, the fields its training and model configs change
    from the training preset's, and its training cost relative to fp32 VA's, which orders the runs longest
    first so that the ``--train-workers`` finish together."""

    name: str
    method: str
    train: Overrides = overrides(TrainConfig)
    """``models.config.TrainConfig`` fields"""
    model: Overrides | None = None
    """fields of the method's model config (its ``registry.Method.config``; None: none)"""
    cost: float = 1.0

    def __post_init__(self) -> None:
        if self.train.config is not TrainConfig:
            raise TypeError(f"run {self.name}: train overrides of {self.train.config.__name__}, not TrainConfig")
        if self.model is None:
            object.__setattr__(self, "model", overrides(get_method(self.method).config))
        elif self.model.config is not get_method(self.method).config:
            raise TypeError(f"run {self.name}: method {self.method}'s config is "
                            f"{get_method(self.method).config.__name__}, not {self.model.config.__name__}")


BF16 = overrides(TrainConfig, precision="auto")
"""VA's k stacked bases are large matrix products: bf16 where the hardware has it (faster at the same accuracy,
docs/models.md). The baselines' small networks are slower in bf16 (cast overhead), so they train in fp32."""
MAIN_RUNS = (RunSpec("va", "va", BF16, cost=0.8), RunSpec("va-fixed", "va", BF16, overrides(VAConfig, adaptive=False),
                                                           0.63),
             RunSpec("maml", "maml", cost=0.33), RunSpec("node", "node", cost=0.15), RunSpec("mlp", "mlp", cost=0.08))
"""VA, the three baselines of the paper and the capacity-matched neural ODE (the bicycle needs no training)"""
DEMO_RUNS = tuple(run for run in MAIN_RUNS if run.name != "va-fixed")
"""the demo's: VA and the three baselines (the capacity-matched neural ODE is the study's)"""
VELOCITY_RUNS = (RunSpec("va-vel", "va-vel", BF16, cost=0.8), RunSpec("maml-vel", "maml-vel", cost=0.35),
                 RunSpec("node-vel", "node-vel", cost=0.17), RunSpec("mlp-vel", "mlp-vel", cost=0.09))
"""VA and the three baselines with the same history input (the previous step's motion): no gain is credited to
VA that belongs to its input"""
HISTORY_RUNS = (RunSpec("va-hist", "va-hist", BF16, cost=0.8), RunSpec("maml-hist", "maml-hist", cost=0.35),
                RunSpec("node-hist", "node-hist", cost=0.17), RunSpec("mlp-hist", "mlp-hist", cost=0.09))
"""VA and the three baselines with the command history in their state (the previous step's motion and the last
commands, ``ConditioningConfig.command_history``): the state that can carry latency and servo lag"""
ABLATION_RUNS = (RunSpec("va-nosem", "va", BF16, overrides(VAConfig, use_semantic=False), 0.8),
                 RunSpec("va-noelev", "va", BF16, overrides(VAConfig, use_elevation=False), 0.8),
                 RunSpec("va-noelev-nosem", "va", BF16, overrides(VAConfig, use_semantic=False, use_elevation=False),
                         0.8),
                 RunSpec("va-unweighted", "va", BF16.also(loss_weighting="unweighted"), cost=0.8),
                 RunSpec("va-normreg", "va", BF16, overrides(VAConfig, basis_norm_reg=1e-3), 0.8),
                 RunSpec("va-posels", "va", BF16, overrides(VAConfig, ls_weighting="pose"), 0.8),
                 RunSpec("va-anydrive", "va", BF16.also(example_source="any"), cost=0.8))
ANYDRIVE_RUNS = tuple(run for run in ABLATION_RUNS if run.name == "va-anydrive")
"""VA whose training examples come from any drive of the world (the query's own included), not another drive"""
WEIGHTING_RUNS = tuple(run for run in ABLATION_RUNS if run.name == "va-posels")
"""VA whose least squares weighs every DoF in pose units (m, rad: the metric's weighting) instead of sigma's"""


@dataclasses.dataclass(frozen=True)
class Navigation:
    """``navigate``'s trial, route and MPPI settings."""

    trial: TrialConfig = dataclasses.field(default_factory=TrialConfig)
    routes: RouteConfig = dataclasses.field(default_factory=RouteConfig)
    mppi: MPPIConfig = dataclasses.field(default_factory=MPPIConfig)
    guidance: GuidanceConfig = dataclasses.field(default_factory=GuidanceConfig)


CPU_NAVIGATION = Navigation(TrialConfig(timeout_s=25.0), RouteConfig(separation_m=12.0),
                            MPPIConfig(samples=64, horizon=10))
"""MPPI and routes shrunk to what 2 CPU cores plan in about 0.1 s a step (docs/navigation.md); the paper preset
keeps the planner's defaults (K = 512, H = 20, 40 m routes, 60 s), for a GPU."""


@dataclasses.dataclass(frozen=True)
class Preset:
    """One scale of the whole pipeline (see the module docstring for the split)."""

    procedural_per_level: int
    size_m: float
    episodes_per_world: int
    episode_s: float
    verti_bench_test: tuple[int, ...]
    """Verti-Bench world ids imported as test worlds"""
    val_levels: tuple[str, ...]
    swae_steps: tuple[int, int]
    """(elevation, semantic) SWAE optimizer steps"""
    swae_precision: Precision
    """``embed train`` precision of both SWAEs"""
    train_preset: str
    train_steps: int | None
    """optimizer steps of every run (None: the training preset's)"""
    seeds: tuple[int, ...]
    runs: tuple[RunSpec, ...]
    first_seed_runs: tuple[RunSpec, ...]
    """trained with the first seed only (the ablations, the velocity-aware models in the study)"""
    examples_sweep: tuple[int, ...]
    tuned: bool
    protocol: EvalProtocol
    """``evaluate`` protocol (default: the 281-transition buffer, 64-step queries)"""
    navigation_trials: int
    """trials per navigation world (0: no navigation stage)"""
    navigation_levels: tuple[str, ...]
    """levels whose test worlds are driven"""
    navigation_imported: bool
    """drive the imported Verti-Bench test worlds of those levels too (not only the procedural ones)"""
    navigation: Navigation
    verti_bench_train: tuple[int, ...] = ()
    """Verti-Bench world ids imported as training worlds"""
    robot: RobotChoice = NOMINAL
    """the robot that collects the dataset (``--robot``: a name, or ``random`` for the robot family, one draw a
    world)"""
    hidden: HiddenChoice = NO_HIDDEN
    """the worlds' hidden terrain multipliers (``worlds generate --hidden``)"""
    transfer_robot: RobotChoice | None = None
    """a robot no model is trained on: every world driven again by it into its own dataset, every run evaluated
    there, and a VA trained on its training worlds as the reference a user with its data would reach"""
    transfer_identification: int = 0
    """identification drives (``collect --policy identification``) the transfer robot adds to its dataset on every
    world beside its exploration drives (0: none); with them every run is also evaluated adapting on those and
    scored on the exploration drives (``evaluation-ROBOT-identification``, tuned as the main evaluation chose)"""
    navigation_procedural: bool = True
    """drive the procedural test worlds of the navigation levels"""
    navigation_robots: tuple[RobotChoice, ...] = (NOMINAL,)
    """the robots that drive the navigation benchmark (``navigate --robot``), each on every route"""
    ceiling: bool = False
    """score every VA seed on the test worlds (and on the transfer robot's) with coefficients from every source
    up to the L-BFGS ceiling (``vertiadaptor ceiling``), into the evaluation folders' ceiling.json"""
    variants: tuple[tuple[str, EvalProtocol], ...] = ()
    """further evaluations of every run (and on the transfer robot), each under another protocol, into
    ``evaluation-NAME`` folders: e.g. same-drive (adapt on the first 28.1 s of a drive, score the next 42.2 s)
    or predicted terrain (the codes looked up at the predicted poses, as a planner does)"""


NAVIGATION_ROUTES = Navigation(TrialConfig(timeout_s=60.0), RouteConfig(separation_m=24.0),
                              MPPIConfig(samples=64, horizon=10, temperature=3.0),
                              GuidanceConfig(slope_limits_deg=(20, 25, 30, 35)))
"""the navigation preset's: the CPU sizing of ``CPU_NAVIGATION`` (K = 64, H = 10) on Verti-Bench's own start/goal
pairs shrunk to 24 m (measured: mostly 8-18 s where the car gets through, at up to its 3 m/s), following a global path
through terrain flatter than the first connecting slope limit; the path and lambda = 3 chosen on the training
worlds' routes with the bicycle (docs/results.md, "Navigation")"""


VB_ONE_OF_EACH_KIND = (11, 74, 93, 14, 62, 91, 10, 61, 92)
"""Verti-Bench ids by level and kind (terrain_type of Configs/Final/configN_LEVEL.yaml): low rigid, deformable,
mixed, medium r/d/m, high r/d/m"""

FAMILY = parse_robot("random")
"""the robot family, one draw a world (``--robot random``)"""
TARGET = parse_robot("target")
"""the held-out robot no model is trained on (``sim/robots.toml``)"""

PRESETS: dict[str, Preset] = {  # what each is for and what it costs: the README's preset table
    "tiny": Preset(procedural_per_level=4, size_m=24.0, episodes_per_world=3, episode_s=30.0, verti_bench_test=(),
                   val_levels=("medium",), swae_steps=(40, 40), swae_precision="fp32", train_preset="tiny",
                   train_steps=None, seeds=(0,),
                   runs=MAIN_RUNS, first_seed_runs=(), examples_sweep=(), tuned=True,
                   protocol=EvalProtocol(examples=64, max_horizon=32, buffers=1), navigation_trials=0,
                   navigation_levels=(),
                   navigation_imported=False, navigation=Navigation()),
    "demo": Preset(procedural_per_level=4, size_m=129.0, episodes_per_world=4, episode_s=60.0,
                   verti_bench_test=(11, 62, 92), val_levels=("medium",), swae_steps=(800, 1000),
                   swae_precision="auto", train_preset="demo", train_steps=500, seeds=(0,), runs=DEMO_RUNS,
                   first_seed_runs=(),
                   examples_sweep=(), tuned=True, protocol=EvalProtocol(buffers=2), navigation_trials=1,
                   navigation_levels=("medium",), navigation_imported=False, navigation=CPU_NAVIGATION),
    "study": Preset(procedural_per_level=9, size_m=129.0, episodes_per_world=4, episode_s=60.0,
                    verti_bench_test=VB_ONE_OF_EACH_KIND, val_levels=LEVELS, swae_steps=(800, 2000),
                    swae_precision="fp32", train_preset="demo", train_steps=None, seeds=(0, 1, 2), runs=MAIN_RUNS,
                    first_seed_runs=ABLATION_RUNS + VELOCITY_RUNS, examples_sweep=(16, 32, 64, 128, 281, 0),
                    tuned=True, protocol=EvalProtocol(), navigation_trials=1, navigation_levels=LEVELS,
                    navigation_imported=False, navigation=CPU_NAVIGATION),
    "paper": Preset(procedural_per_level=30, size_m=129.0, episodes_per_world=10, episode_s=60.0,
                    verti_bench_test=VB_ONE_OF_EACH_KIND, val_levels=LEVELS, swae_steps=(4000, 4000),
                    swae_precision="fp32", train_preset="paper", train_steps=None, seeds=(0, 1, 2),
                    runs=MAIN_RUNS + VELOCITY_RUNS,
                    first_seed_runs=ABLATION_RUNS, examples_sweep=(16, 32, 64, 128, 281, 0), tuned=True,
                    protocol=EvalProtocol(), navigation_trials=5, navigation_levels=LEVELS, navigation_imported=True,
                    navigation=Navigation()),
    "transfer": Preset(procedural_per_level=4, size_m=129.0, episodes_per_world=4, episode_s=70.3,
                       verti_bench_test=(11, 62, 92), verti_bench_train=(10, 14, 61, 74, 91, 93),
                       val_levels=("medium",), swae_steps=(800, 1000), swae_precision="auto", train_preset="demo",
                       train_steps=500, seeds=(0, 1, 2), runs=DEMO_RUNS + WEIGHTING_RUNS,
                       first_seed_runs=VELOCITY_RUNS + HISTORY_RUNS + ANYDRIVE_RUNS,
                       examples_sweep=(), tuned=True, protocol=EvalProtocol(), navigation_trials=0,
                       navigation_levels=(), navigation_imported=False, navigation=CPU_NAVIGATION,
                       robot=FAMILY, hidden=DEFAULT_HIDDEN, transfer_robot=TARGET, transfer_identification=2,
                       ceiling=True,
                       variants=(("same-drive", EvalProtocol(protocol="same-drive", max_horizon=8)),
                                 ("predicted", EvalProtocol(terrain_at="predicted", max_horizon=8)))),
    "navigation": Preset(procedural_per_level=4, size_m=129.0, episodes_per_world=4, episode_s=70.3,
                         verti_bench_test=(11, 62, 92), verti_bench_train=(10, 14, 61, 74, 91, 93),
                         val_levels=("medium",), swae_steps=(800, 1000), swae_precision="auto", train_preset="demo",
                         train_steps=500, seeds=(0,), runs=tuple(r for r in DEMO_RUNS if r.name in ("va", "maml")),
                         first_seed_runs=VELOCITY_RUNS[:1], examples_sweep=(), tuned=True, protocol=EvalProtocol(),
                         navigation_trials=5, navigation_levels=LEVELS, navigation_imported=True,
                         navigation=NAVIGATION_ROUTES, robot=FAMILY, hidden=DEFAULT_HIDDEN,
                         navigation_procedural=False, navigation_robots=(TARGET, NOMINAL)),
}


def procedural_name(level: str, seed: int) -> str:
    return f"{level}-mixed-{seed:04d}"


def split_worlds(preset: Preset, imported: list[str]) -> tuple[list[str], list[str]]:
    """(test, validation) world names of a preset given the imported worlds' names (those of
    ``verti_bench_train`` ids train, the others test)."""
    n = preset.procedural_per_level
    trained = {f"vb-{i:03d}-" for i in preset.verti_bench_train}
    test = [procedural_name(level, n - 1) for level in LEVELS] + [w for w in imported if w[:7] not in trained]
    val = [procedural_name(level, n - 2) for level in preset.val_levels]
    return test, val
