"""The one place that picks a compute device (training, encoding): CUDA when present, else the CPU; and the
precision of training's matrix products on it."""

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


def has_fast_bf16(device: torch.device) -> bool:
    """Whether ``device`` multiplies bfloat16 matrices in hardware: a CUDA GPU with bf16 support, or a CPU with
    AMX tiles or AVX512-BF16 (without them CPU bf16 matmul is emulated and slower than fp32)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    return any(probe is not None and probe() for probe in probes)


def resolve_precision(preference: str, device: torch.device) -> str:
    """``fp32`` or ``bf16``; ``auto`` is bf16 where :func:`has_fast_bf16`, else fp32."""
    if preference == "auto":
        return "bf16" if has_fast_bf16(device) else "fp32"
    if preference not in ("fp32", "bf16"):
        raise InputError(f"unknown precision {preference!r} (auto, fp32, bf16)")
    return preference
