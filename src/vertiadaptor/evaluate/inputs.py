"""What every run is evaluated on: the test worlds, the validation worlds that tune, the shown query."""

from __future__ import annotations

import dataclasses

from ..dataset.splits import held_out_worlds
from ..dataset.store import DatasetStore
from ..errors import InputError
from .config import EvaluateConfig
from .protocol import EvalWorld, load_eval_worlds
from .trajectories import shown_query


@dataclasses.dataclass
class EvalInputs:
    """What every run is evaluated on: the test worlds, the validation worlds that choose the tuned settings
    (empty when nothing is tuned), the skipped test worlds (name -> reason) and the trajectory figure's query."""

    worlds: list[EvalWorld]
    tuning_worlds: list[EvalWorld]
    skipped: dict[str, str]
    shown: tuple[str, int]


def load_inputs(store: DatasetStore, cfg: EvaluateConfig, key: str | None, tuning: bool) -> EvalInputs:
    """The :class:`EvalInputs` of ``cfg`` (``tuning``: load the validation worlds too); the dataset must hold
    both splits (``dataset.splits.held_out_worlds``, never a train world instead)."""
    worlds, skipped = load_eval_worlds(store, held_out_worlds(store, (cfg.split,)).held, key, cfg.protocol)
    if not worlds:
        raise InputError(f"no world of split {cfg.split!r} fits the protocol: {skipped}", store.path)
    tuning_worlds = []
    if tuning:
        tuning_worlds, _ = load_eval_worlds(store, held_out_worlds(store, (cfg.tuning_split,)).held, key,
                                            cfg.protocol)
        if not tuning_worlds:
            raise InputError(f"no world of split {cfg.tuning_split!r} fits the protocol to tune the baselines on "
                             "(or pass --no-tuned)", store.path)
    return EvalInputs(worlds, tuning_worlds, skipped, shown_query(worlds))
