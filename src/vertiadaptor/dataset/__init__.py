"""Dataset stage: poses and controls on disk, terrain patches cut on demand, and the data contract
(``contract.py``) every model trains and adapts on."""

from .contract import (EMBED_DIM, RAW_EMBED_DIM, NonFiniteDataError, SamplerSplits, TrajectoryBatch,
                       TrajectorySampler, Transitions, check_finite)
from .patches import PatchConfig, PatchCutter, cut_patches, plot_episode, plot_patches, sample_points
from .sampler import DatasetSampler, open_sampler
from .synthetic import SyntheticFamily, SyntheticWorlds

__all__ = ["PatchConfig", "PatchCutter", "cut_patches", "plot_episode", "plot_patches", "sample_points",
           "EMBED_DIM", "RAW_EMBED_DIM", "NonFiniteDataError", "SamplerSplits", "TrajectoryBatch",
           "TrajectorySampler", "Transitions", "check_finite", "DatasetSampler", "open_sampler", "SyntheticFamily",
           "SyntheticWorlds"]
