"""Make a run folder look as an older version left it: the configuration its trainer state recorded replaced."""

from __future__ import annotations

import json
from pathlib import Path

from safetensors import safe_open

from vertiadaptor import checkpoints
from vertiadaptor.files import read_tensors, write_tensors


def rewrite_recorded_config(run: Path, record: dict) -> None:
    """Replace the configuration the latest trainer state of ``run`` recorded by ``record``."""
    ckpt = checkpoints.load_latest(run)
    path = checkpoints.trainer_file(run, ckpt.step)
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
    write_tensors(path, read_tensors(path, ckpt.step), {**meta, "state": json.dumps({**ckpt.trainer_state,
                                                                                      "config": record})})
