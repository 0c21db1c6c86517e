"""Data collection: exploration policies driving the simulator (DESIGN.md section 5)."""

from .exploration import ConstantPolicy, SinusoidExploration

__all__ = ["ConstantPolicy", "SinusoidExploration"]
