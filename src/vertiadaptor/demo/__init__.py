"""The demo stage: every stage end to end at one scale (``vertiadaptor demo``), resumable stage by stage.

``PRESETS`` (presets.py) are the scales, ``PresetStages(...).stages()`` (stages.py) the stages of one preset,
each calling its stage's Python entry point with typed commands, and ``run_stages`` (pipeline.py) runs them,
each in a new process, skipping the finished ones.
"""

from .pipeline import run_stages
from .presets import PRESETS, Preset, RunSpec
from .stages import PresetStages, Stage

__all__ = ["PRESETS", "Preset", "PresetStages", "RunSpec", "Stage", "run_stages"]
