"""The paper's baselines and the physical reference: the MLP, neural-ODE and first-order MAML networks
(``networks``, ``config``, ``maml``) and the calibrated kinematic bicycle (``bicycle``)."""

from .bicycle import AdaptedBicycle, KinematicBicycle
from .config import BaselineConfig, MAMLConfig, MLPConfig, NODEConfig
from .networks import AdaptedBaseline, Baseline

__all__ = ["AdaptedBicycle", "KinematicBicycle", "BaselineConfig", "MAMLConfig", "MLPConfig", "NODEConfig",
           "AdaptedBaseline", "Baseline"]
