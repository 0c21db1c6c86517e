"""The demo stage: every stage end to end at one scale (``vertiadaptor demo``), resumable stage by stage.

``presets.PRESETS`` are the scales; ``stages.PresetStages(...).stages()`` the stages of one preset, each calling
its stage's Python entry point with typed commands; ``pipeline.run_stages`` runs them, each in a new process,
skipping the finished ones; ``commands.run_demo`` puts the three together.
"""
