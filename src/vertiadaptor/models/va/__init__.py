"""The VA family: the function encoder over neural-ODE bases (``model``: VA, its configuration and the
adapted model), recursive least squares on its coefficients (``rls``, VA-double-dagger) and the ceiling, the
best constant coefficients of a scored set (``ceiling``)."""

from .model import VA, AdaptedVA, VAConfig
from .rls import RecursiveLeastSquares, RLSAdapter, RLSConfig

__all__ = ["VA", "AdaptedVA", "VAConfig", "RecursiveLeastSquares", "RLSAdapter", "RLSConfig"]
