"""The one place that picks a compute device (training, encoding): CUDA when present, else the CPU; the
precision of the matrix products on it (training, encoding, rollouts, planning); and what a benchmark reports
of the machine it ran on.

Every config and function that chooses a precision takes ``precision=`` a :data:`Precision` (``auto``,
``fp32``, ``bf16``; e.g. ``LoopConfig(precision="auto")``, ``TerrainEncoder(..., precision="bf16")``,
``MPPIConfig(precision="auto")``, ``api.rollout(..., precision="auto")``), resolves it once where its device is
known and records the resolved one::

    precision = resolve_precision(config.precision, device)      # "fp32" or "bf16"
    with precision_autocast(precision, device):                  # bfloat16 autocast for bf16
        out = model(x)
"""

from __future__ import annotations

import os
import platform
from typing import Literal

import torch

from .errors import InputError

Precision = Literal["auto", "fp32", "bf16"]
"""a precision choice: fp32; bf16 (the matrix products and convolutions under bfloat16 autocast, the weights
float32); auto: bf16 where the device multiplies bf16 in hardware (:func:`has_fast_bf16`), else fp32"""
ResolvedPrecision = Literal["fp32", "bf16"]
"""what :func:`resolve_precision` makes of a :data:`Precision` on a device: what a run records"""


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


def has_fast_bf16(device: torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 matrices in hardware: a CUDA GPU with bf16 support, or a CPU with
    AMX tiles or AVX512-BF16 (without them CPU bf16 matmul is emulated and slower than fp32)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(probe is not None and probe() for probe in probes)


def emulated_bf16_reason(device: torch.device) -> str | None:
    """One line saying why bf16 is not worth running on ``device`` (None where :func:`has_fast_bf16`)."""
    if has_fast_bf16(device):
        return None
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)} has no bf16 support"
    return (f"{cpu_model()} has neither AMX tiles nor AVX512-BF16: bf16 matrix products are emulated "
            f"(tens of times slower than fp32)")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    try:
        for line in open("/proc/cpuinfo", encoding="utf-8"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe_machine(device: torch.device) -> dict:
    """What a benchmark's numbers depend on: CPU model and cores, torch threads and version, the device and
    whether it multiplies bf16 in hardware."""
    return {"cpu": cpu_model(), "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "device": str(device),
            "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_model(),
            "fast_bf16": has_fast_bf16(device)}


def resolve_precision(precision: Precision, device: torch.device) -> ResolvedPrecision:
    """``fp32`` or ``bf16``; ``auto`` is bf16 where :func:`has_fast_bf16`, else fp32."""
    if precision == "auto":
        return "bf16" if has_fast_bf16(device) else "fp32"
    if precision not in ("fp32", "bf16"):
        raise InputError(f"unknown precision {precision!r} (auto, fp32, bf16)")
    return precision


def precision_autocast(precision: ResolvedPrecision, device: torch.device) -> torch.autocast:
    """The autocast of a resolved ``precision`` on ``device``: bfloat16 for ``bf16``; for ``fp32`` autocast off,
    also inside a caller's (fp32 codes must be fp32 under a bf16 planner). ValueError for a precision not
    resolved (:func:`resolve_precision`)."""
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision_autocast takes a resolved precision (fp32, bf16), got {precision!r}")
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16")
