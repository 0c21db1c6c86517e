"""Kinodynamic models: VertiAdaptor (VA), its baselines and the interface every method shares.

Public surface::

    VA, VAConfig                  the model (k neural-ODE bases + embedding compressors)
    model.adapt(examples)         -> AdaptedVA: predict / predict_delta / rollout (VA*)
    OnlineAdapter                 periodic re-adaptation from the last 5 s (VA-dagger)
    Predictor, Adaptable, DeltaPredictor   the method-agnostic interface
    Transitions, TrajectoryBatch, TrajectorySampler, SamplerSplits, open_sampler   data contract
    TrainConfig, preset, train, evaluate, select_device   Algorithm 1
    save_model, load_model        safetensors + JSON checkpoints
    SyntheticFamily               a synthetic family of dynamics for development and tests
    Baseline, BaselineConfig      the paper's baselines (mlp, node, maml): adapt(examples) -> AdaptedBaseline

Implementation modules (``rk4``, ``basis``, ``least_squares``, ...) are importable
but not part of the stable surface.
"""

from .baselines import AdaptedBaseline, Baseline, BaselineConfig
from .checkpoint import load_model, save_model
from .data import SamplerSplits, TrajectoryBatch, TrajectorySampler, Transitions, open_sampler
from .least_squares import NonFiniteDataError
from .normalization import NormalizerStats
from .predictor import Adaptable, DeltaPredictor, Predictor
from .synthetic import SyntheticFamily
from .training import TrainConfig, evaluate, preset, select_device, train
from .va import VA, AdaptedVA, OnlineAdapter, VAConfig

__all__ = [
    "VA", "VAConfig", "AdaptedVA", "OnlineAdapter", "Predictor", "Adaptable", "DeltaPredictor",
    "Transitions", "TrajectoryBatch", "TrajectorySampler", "SamplerSplits", "open_sampler",
    "TrainConfig", "preset", "train", "evaluate", "select_device", "save_model", "load_model",
    "SyntheticFamily", "NormalizerStats", "NonFiniteDataError", "Baseline", "BaselineConfig", "AdaptedBaseline",
]
