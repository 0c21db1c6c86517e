"""Kinodynamic models: VertiAdaptor (VA), its baselines and the interface every method shares.

Public surface::

    METHODS, get_method           the method registry (name -> config, model, objective)
    VA, VAConfig                  the model (k neural-ODE bases + the shared conditioning)
    model.adapt(examples)         -> Predictor: predict / rollout (VA*: one least-squares solve)
    model.prior()                 -> Predictor before any adaptation data
    VAAdaptation, FineTuneAdaptation, MLPAdaptation   test-time adaptation settings (``config.adaptation``;
                                  ``model.with_adaptation(settings)``: the same weights adapting otherwise)
    OnlineAdapter                 periodic re-adaptation from the last 5 s (VA-dagger), any method
    RLSAdapter, RLSConfig         recursive least squares on VA's coefficients per transition (VA-double-dagger)
    Predictor, Adaptable, DeltaPredictor, PerProblem   the method-agnostic interface
    Baseline, MLPConfig, NODEConfig, MAMLConfig        the paper's baselines
    TrainConfig, train            the one training loop (per-method objectives)
    RolloutProtocol, protocol_metrics   adapt-then-roll-out accuracy on held-out worlds
    save_model, load_model, load_run   safetensors + JSON model files

The data contract (``Transitions``, ``TrajectoryBatch``, samplers) lives in
``vertiadaptor.dataset``. Implementation modules (``rk4``, ``basis``,
``least_squares``, ``losses``, ...) are importable but not part of the
stable surface.
"""

from .adaptation.settings import FineTuneAdaptation, MLPAdaptation, VAAdaptation
from .baselines.networks import AdaptedBaseline, Baseline
from .baselines.config import BaselineConfig, MAMLConfig, MLPConfig, NODEConfig
from .baselines.bicycle import AdaptedBicycle, KinematicBicycle
from .checkpoint import Run, load_model, load_run, save_model
from .conditioning import Conditioning
from .config import TrainConfig
from .rollout_protocol import RolloutProtocol, protocol_metrics
from .normalization import NormalizerStats
from .adaptation.online import OnlineAdapter
from .predictor import Adaptable, DeltaPredictor, PerProblem, Predictor
from .registry import METHODS, Method, get_method
from .va.rls import RecursiveLeastSquares, RLSAdapter, RLSConfig
from .training import train
from .va.model import VA, AdaptedVA, VAConfig

__all__ = [
    "METHODS", "Method", "get_method", "VA", "VAConfig", "AdaptedVA", "OnlineAdapter", "Predictor", "Adaptable",
    "DeltaPredictor", "PerProblem", "Baseline", "BaselineConfig", "MLPConfig", "NODEConfig", "MAMLConfig",
    "AdaptedBaseline", "Conditioning", "NormalizerStats", "TrainConfig", "train", "RolloutProtocol", "protocol_metrics",
    "Run", "save_model", "load_model", "load_run", "KinematicBicycle", "AdaptedBicycle", "RLSAdapter", "RLSConfig",
    "RecursiveLeastSquares", "VAAdaptation", "FineTuneAdaptation", "MLPAdaptation",
]
