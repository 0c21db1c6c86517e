"""How results.json names a trained run: its label (method plus ablation flags) and its seed.

Runs of one label are seeds of one method; a run whose label is its bare
method also gets a tuned configuration (``<label>-tuned``).
"""

from __future__ import annotations

from ..models import Run
from ..models.conditioning import HISTORY_COMMANDS
from ..models.tuning_grids import TUNED_GRIDS
from ..models.va.model import VAConfig


def label_of(run: Run) -> str:
    """The method plus its ablation flags: ``va``, ``va-fixed`` (adaptive=False), ``-nN`` (a ``-hist`` method with
    a command history of N other than its presets' ``HISTORY_COMMANDS``), ``-noelev``, ``-nosem``, ``-normreg``
    (basis-norm regulariser), ``-posels`` (least squares in pose units), ``-unweighted`` (the paper's loss),
    ``-clip`` (gradient clipping), ``-anydrive`` / ``-samedrive`` (example windows not from another drive).
    Every method's config is a ``ConditioningConfig`` (the terrain and history flags); the others are VA's
    (``VAConfig``)."""
    c, t = run.model.config, run.training
    va = isinstance(c, VAConfig)
    parts = [run.method] + (["fixed"] if va and not c.adaptive else [])
    parts += [f"n{c.command_history}"] if c.command_history not in (0, HISTORY_COMMANDS) else []
    parts += [] if c.use_elevation else ["noelev"]
    parts += [] if c.use_semantic else ["nosem"]
    parts += ["normreg"] if va and c.basis_norm_reg else []
    parts += ["posels"] if va and c.ls_weighting == "pose" else []
    if t is not None:
        parts += ["unweighted"] if t.loss_weighting == "unweighted" else []
        parts += ["clip"] if t.grad_clip else []
        parts += [] if t.example_source == "other-drive" else [t.example_source.replace("-", "")]
    return "-".join(parts)


def seed_of(run: Run) -> str:
    """The run's training seed (0 for a run without a training config), as results.json keys it."""
    return str(run.training.seed if run.training is not None else 0)


def gets_tuned(run: Run) -> bool:
    """A run has a tuned configuration too when its method has a grid and its label is the bare method (not
    an ablation such as ``va-nosem`` or ``va-fixed``)."""
    return run.method in TUNED_GRIDS and label_of(run) == run.method
