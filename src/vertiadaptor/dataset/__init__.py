"""Dataset stage: poses and controls on disk; terrain patches cut on demand."""

from .patches import PatchConfig, PatchCutter, cut_patches, plot_patches, sample_points

__all__ = ["PatchConfig", "PatchCutter", "cut_patches", "plot_patches", "sample_points"]
