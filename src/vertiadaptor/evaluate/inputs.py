"""What every run is evaluated on: the test worlds, the tuned settings' source (validation worlds that tune, or
an earlier evaluation's choices), the shown query."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from .. import validate
from ..dataset.splits import held_out_worlds
from ..dataset.store import DatasetStore
from ..errors import InputError
from ..files import read_json
from ..models.adaptation.settings import from_flat_names
from .config import EvaluateConfig
from .protocol import EvalWorld, load_eval_worlds
from .trajectories import shown_query
from .tuning import tuned_adaptation

ALL = "all"
"""``--split all``: every world of the store"""


@dataclasses.dataclass
class EvalInputs:
    """What every run is evaluated on: the test worlds, the validation worlds that choose the tuned settings
    (empty when nothing is tuned here), the skipped test worlds (name -> reason), the trajectory figure's query,
    the tuned settings read from an earlier evaluation (tuned label -> seed -> overrides; None: tuned here) and
    where the tuned settings come from (``tuning_source``); ``data``: the evaluated store (where a worker reads the
worlds' maps for ``--terrain-at predicted``)."""

    worlds: list[EvalWorld]
    tuning_worlds: list[EvalWorld]
    skipped: dict[str, str]
    shown: tuple[str, int]
    tuned_from: dict[str, dict[str, dict]] | None = None
    tuning_source: dict | None = None
    data: str | None = None
    forgetting_from: dict[str, dict[str, float]] | None = None
    """the streaming rls forgetting factors an earlier evaluation chose (tuned label -> seed -> factor; only those
    it recorded)"""


def tuned_settings(path: Path) -> dict[str, dict[str, dict]]:
    """Tuned label -> seed -> adaptation overrides of an earlier evaluation's results.json (``tuning``), under
    the names of the adaptation settings (a file of before they were one field names them ``adapt_*``:
    ``adaptation_config.from_flat_names``); InputError naming the file when it holds none."""
    tuning = validate.mapping(validate.mapping(read_json(path), "results.json", path).get("tuning"), "tuning", path)
    out = {}
    for label, seeds in tuning.items():
        for seed, choice in validate.mapping(seeds, f"tuning.{label}", path).items():
            choice = validate.mapping(choice, f"tuning.{label}.{seed}", path)
            overrides = validate.mapping(choice.get("overrides"), f"tuning.{label}.{seed}.overrides", path)
            out.setdefault(label, {})[seed] = from_flat_names(overrides)
    if not out:
        raise InputError("holds no tuned settings (evaluated with tuned=False?)", path, field="tuned")
    return out


def tuned_forgetting(path: Path) -> dict[str, dict[str, float]]:
    """Tuned label -> seed -> the streaming rls forgetting factor an earlier evaluation's results.json chose on
    its validation drives (``tuning.LABEL.SEED.stream_forgetting.choice``), for the labels that record one;
    InputError naming the file and the field for a factor that is not a number in (0, 1]."""
    out = {}
    for label, seeds in read_json(path)["tuning"].items():
        for seed, choice in seeds.items():
            chosen = choice.get("stream_forgetting")
            if chosen is not None:
                where = f"tuning.{label}.{seed}.stream_forgetting.choice"
                chosen = validate.mapping(chosen, where.rsplit(".", 1)[0], path)
                out.setdefault(label, {})[seed] = validate.number(chosen.get("choice"), where, path, above=0,
                                                                  at_most=1)
    return out


def earlier_choice(tuned_from: dict[str, dict[str, dict]], label: str, seed: str, path: Path) -> dict:
    """The overrides an earlier evaluation chose for ``label`` and ``seed``; InputError naming its results
    file when it has none for them."""
    seeds = tuned_from.get(label)
    if seeds is None or seed not in seeds:
        have = ", ".join(f"{lb} seeds {','.join(sorted(s))}" for lb, s in sorted(tuned_from.items()))
        raise InputError(f"no tuned settings of {label} seed {seed} (has {have}); evaluate that run with its "
                         "validation worlds first", path)
    return dict(seeds[seed])


def earlier_adaptation(tuned_from: dict[str, dict[str, dict]], label: str, seed: str, path: Path,
                       model_config: Any) -> tuple[dict, Any]:
    """The overrides an earlier evaluation chose for ``label`` and ``seed`` (:func:`earlier_choice`) and
    the adaptation settings of ``model_config`` with them, each checked for type, finiteness and range;
    InputError naming the results file and the field (``tuning.LABEL.SEED.overrides.NAME``)."""
    overrides = earlier_choice(tuned_from, label, seed, path)
    return overrides, tuned_adaptation(model_config, overrides, f"tuning.{label}.{seed}.overrides", path)


def evaluated_worlds(store: DatasetStore, split: str) -> list[str]:
    """The keys of the worlds ``split`` scores (``all``: every world of the store)."""
    return store.world_hashes() if split == ALL else held_out_worlds(store, (split,)).held


def load_inputs(store: DatasetStore, cfg: EvaluateConfig, key: str | None, tuning: bool,
                tuning_store: DatasetStore | None = None) -> EvalInputs:
    """The :class:`EvalInputs` of ``cfg``; ``tuning``: also the tuned settings' source, in this order:
    ``cfg.tuned_from`` (an earlier evaluation's choices), else the ``cfg.tuning_split`` worlds of
    ``tuning_store`` (with ``--split all``: the store the runs were trained on) or of ``store``. Held-out
    worlds come from the dataset's own splits (``dataset.splits.held_out_worlds``, never a train world
    instead), and tuning worlds are never evaluated worlds."""
    evaluated = evaluated_worlds(store, cfg.split)
    worlds, skipped = load_eval_worlds(store, evaluated, key, cfg.protocol)
    if not worlds:
        raise InputError(f"no world of split {cfg.split!r} fits the protocol: {skipped}", store.path)
    inputs = EvalInputs(worlds, [], skipped, shown_query(worlds), data=str(store.path))
    if not tuning:
        return inputs
    if cfg.tuned_from is not None:
        inputs.tuned_from = tuned_settings(cfg.tuned_from)
        inputs.forgetting_from = tuned_forgetting(cfg.tuned_from)
        inputs.tuning_source = {"from": "results", "path": str(cfg.tuned_from)}
        return inputs
    source = tuning_store or store
    held = held_out_worlds(source, (cfg.tuning_split,)).held
    if set(held) & set(evaluated):  # world keys are content hashes: the same world in two stores too
        raise InputError(f"the {cfg.tuning_split!r} worlds that would choose the tuned settings are among the "
                         "evaluated worlds; pass tuned_from (an earlier results.json) or tuned=False", source.path,
                         field=("tuned_from", "tuned"))
    inputs.tuning_worlds, _ = load_eval_worlds(source, held, key, cfg.protocol)
    if not inputs.tuning_worlds:
        raise InputError(f"no world of split {cfg.tuning_split!r} fits the protocol to tune the baselines on "
                         "(or pass tuned=False)", source.path, field="tuned")
    inputs.tuning_source = {"from": "validation", "data": str(source.path), "split": cfg.tuning_split}
    return inputs
