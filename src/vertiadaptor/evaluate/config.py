"""The settings of ``vertiadaptor evaluate``: which worlds, which protocol, which extras."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import tyro

from ..devices import Precision
from ..errors import ConfigError
from .protocol import EvalProtocol


@dataclasses.dataclass
class EvaluateConfig:
    """Which worlds, which protocol, which extras."""

    split: str = "test"
    """dataset split whose worlds are evaluated (never seen in training); all: every world of the store (a store
    without a split: an imported log, new worlds), tuned settings then from --tuned-from or the runs' own
    validation worlds"""
    embeddings: str = "auto"
    """embedding cache key, auto or none (must match what the runs were trained with)"""
    protocol: Annotated[EvalProtocol, tyro.conf.arg(name="")] = dataclasses.field(default_factory=EvalProtocol)
    examples_sweep: tuple[int, ...] = ()
    """also adapt on the first M transitions of the buffer episode for each M given (0: the whole episode)"""
    reference: bool = True
    """include the calibrated kinematic bicycle"""
    tuned: bool = True
    """also evaluate every baseline in its tuned adaptation configuration (tuning.py), chosen on the
    worlds of --tuning-split"""
    tuning_split: str = "val"
    """the split whose worlds choose the tuned settings (never the evaluated split; with --split all, of the
    store the runs were trained on)"""
    tuned_from: Path | None = None
    """results.json of an earlier evaluation: its tuned settings (per label and seed) instead of tuning here"""
    adaptation_precision: Precision = "fp32"
    """the precision of every VA adaptation (its bases' products over the buffer; the sums and solves stay
    float64): fp32, bf16, or auto (bf16 where the CPU multiplies it in hardware); the baselines fine-tune in
    fp32, and every prediction scored is fp32"""
    paper: bool = True
    """also evaluate every run that gets a tuned configuration in its own (the paper's) configuration;
    --no-paper scores only their tuned one (the baselines' paper configurations fine-tune for up to 2000 steps
    an adaptation); runs without a tuned configuration (ablations) and the bicycle are scored as always"""

    def __post_init__(self) -> None:
        if self.adaptation_precision not in ("auto", "fp32", "bf16"):
            raise ConfigError(f"adaptation_precision must be auto, fp32 or bf16, got {self.adaptation_precision!r}",
                              field="adaptation_precision")
        if any(m < 0 for m in self.examples_sweep):
            raise ConfigError(f"examples_sweep values must be >= 0 (0: the whole episode), got {self.examples_sweep}",
                              field="examples_sweep")
        if not self.paper and not self.tuned:
            raise ConfigError("paper=False scores only the tuned configurations: it needs tuned=True",
                              field=("paper", "tuned"))
        if self.tuned and self.tuning_split == self.split and self.tuned_from is None:
            raise ConfigError(f"tuning_split must differ from split ({self.split!r}): settings are never "
                              "chosen on the evaluated worlds", field=("tuning_split", "split"))
