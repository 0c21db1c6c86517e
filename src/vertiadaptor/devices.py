"""The one place that picks a compute device (training, encoding): CUDA when present, else the CPU."""

from __future__ import annotations

import torch

from .errors import InputError


def select_device(preference: str = "auto") -> torch.device:
    """``auto`` (CUDA when available, else CPU), ``cpu``, ``cuda`` or ``cuda:N``."""
    if preference == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(preference)
    except RuntimeError as e:
        raise InputError(f"unknown device {preference!r} (auto, cpu, cuda, cuda:N)") from e
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {preference!r} requested but CUDA is not available")
    return dev
