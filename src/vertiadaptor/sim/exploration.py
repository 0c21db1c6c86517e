"""Driving policies: the paper's sinusoidal exploration (data collection) and a constant command.

Steering ``sin(2 pi f_s t + phi_s)`` with ``f_s ~ U(0.1, 0.5)`` Hz; speed
``v_c + A sin(2 pi f_v t + phi_v)`` with ``f_v ~ U(0.1, 2.5)`` Hz, the minimum
speed ``v_min ~ U(0, 2)`` m/s and the maximum ``v_max = 3`` m/s, so
``A = (v_max - v_min) / 2`` and ``v_c = (v_max + v_min) / 2``; phases
``phi ~ U(0, 2 pi)``.

The paper writes ``sin(w t)`` with ``w`` "in Hz"; we read ``w`` as a frequency
``f`` in cycles per second, i.e. ``sin(2 pi f t)`` (a period of 2-10 s for the
steering, 0.4-10 s for the speed). Reading it as an angular frequency in rad/s
would make the slowest steering period 63 s, longer than most episodes.

A policy is a callable ``policy(t_s) -> np.ndarray (2,)`` ``[steer, speed]``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

STEER_FREQ_HZ = (0.1, 0.5)
SPEED_FREQ_HZ = (0.1, 2.5)
MIN_SPEED_MPS = (0.0, 2.0)
MAX_SPEED_MPS = 3.0


@dataclass(frozen=True)
class SinusoidExploration:
    """Sinusoidal steering and speed; see the module docstring for the distributions."""

    steer_freq_hz: float
    speed_freq_hz: float
    min_speed_mps: float
    max_speed_mps: float = MAX_SPEED_MPS
    steer_phase_rad: float = 0.0
    speed_phase_rad: float = 0.0
    steer_amplitude: float = 1.0

    @classmethod
    def sample(cls, rng: np.random.Generator, max_speed_mps: float = MAX_SPEED_MPS) -> "SinusoidExploration":
        """Draw one policy: frequencies, minimum speed and phases uniform as in the paper."""
        fs = rng.uniform(*STEER_FREQ_HZ)
        fv = rng.uniform(*SPEED_FREQ_HZ)
        vmin = rng.uniform(*MIN_SPEED_MPS)
        ps, pv = rng.uniform(0.0, 2 * math.pi, size=2)
        return cls(steer_freq_hz=float(fs), speed_freq_hz=float(fv), min_speed_mps=float(vmin),
                   max_speed_mps=float(max_speed_mps), steer_phase_rad=float(ps), speed_phase_rad=float(pv))

    @property
    def speed_centre_mps(self) -> float:
        return 0.5 * (self.max_speed_mps + self.min_speed_mps)

    @property
    def speed_amplitude_mps(self) -> float:
        return 0.5 * (self.max_speed_mps - self.min_speed_mps)

    def __call__(self, t_s: float) -> np.ndarray:
        steer = self.steer_amplitude * math.sin(2 * math.pi * self.steer_freq_hz * t_s + self.steer_phase_rad)
        speed = self.speed_centre_mps + self.speed_amplitude_mps * math.sin(
            2 * math.pi * self.speed_freq_hz * t_s + self.speed_phase_rad)
        return np.array([steer, speed])

    def to_dict(self) -> dict:
        return {"type": "sinusoid", **asdict(self)}


@dataclass(frozen=True)
class ConstantPolicy:
    """Constant command ``[steer, speed_mps]``."""

    steer: float = 0.0
    speed_mps: float = 1.5

    def __call__(self, t_s: float) -> np.ndarray:
        return np.array([self.steer, self.speed_mps])

    def to_dict(self) -> dict:
        return {"type": "constant", **asdict(self)}
