"""Driving policies: the paper's sinusoidal exploration (data collection), a broad-band identification drive
(:class:`IdentificationExploration`) and a constant command.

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

import bisect
import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

STEER_FREQ_HZ = (0.1, 0.5)
SPEED_FREQ_HZ = (0.1, 2.5)
MIN_SPEED_MPS = (0.0, 2.0)
MAX_SPEED_MPS = 3.0


class SpeedBand:
    """The speed command's centre and amplitude of a policy whose speed spans [``min_speed_mps``,
    ``max_speed_mps``]."""

    min_speed_mps: float
    max_speed_mps: float

    @property
    def speed_centre_mps(self) -> float:
        return 0.5 * (self.max_speed_mps + self.min_speed_mps)

    @property
    def speed_amplitude_mps(self) -> float:
        return 0.5 * (self.max_speed_mps - self.min_speed_mps)


@dataclass(frozen=True)
class SinusoidExploration(SpeedBand):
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

    def __call__(self, t_s: float) -> np.ndarray:
        steer = self.steer_amplitude * math.sin(2 * math.pi * self.steer_freq_hz * t_s + self.steer_phase_rad)
        speed = self.speed_centre_mps + self.speed_amplitude_mps * math.sin(
            2 * math.pi * self.speed_freq_hz * t_s + self.speed_phase_rad)
        return np.array([steer, speed])

    def to_dict(self) -> dict:
        return {"type": "sinusoid", **asdict(self)}


IDENT_BAND_HZ = (0.1, 2.5)
"""the band an identification drive excites, Hz (the sinusoid's speed-frequency range)"""
IDENT_SEGMENT_S = (3.0, 6.0)
"""identification segments last ``U(3, 6)`` s"""
IDENT_HOLD_S = (0.2, 1.5)
"""a step segment holds each level ``U(0.2, 1.5)`` s"""
IDENT_SINES = 4
"""sines in a sum-of-sines segment, one in each of as many log-spaced sub-bands"""
SEGMENT_KINDS = ("chirp", "steps", "sines")
_PEAK_GRID_S = 1e-3
"""grid on which a sum of sines' peak is found (it is scaled to 1 there; commands are clipped besides)"""


@dataclass(frozen=True)
class Segment:
    """One stretch of a channel of :class:`IdentificationExploration`: a signal in [-1, 1] of the time
    ``tau = t - start_s`` since its start.

    - chirp: ``sin(phase + 2 pi (f0 tau + (f1 - f0) tau^2 / (2 T)))`` with ``freqs_hz = (f0, f1)`` and
      ``T = duration_s``, so its instantaneous frequency is ``f0 + (f1 - f0) tau / T``;
    - steps: ``levels[i]`` from ``tau = times_s[i]`` on;
    - sines: ``scale * sum_k sin(2 pi f_k tau + phase_k)``.
    """

    kind: str
    start_s: float
    duration_s: float
    freqs_hz: tuple[float, ...] = ()
    phases_rad: tuple[float, ...] = ()
    times_s: tuple[float, ...] = ()
    levels: tuple[float, ...] = ()
    scale: float = 1.0

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def value(self, t_s: float) -> float:
        tau = t_s - self.start_s
        if self.kind == "chirp":
            (f0, f1), (phase,) = self.freqs_hz, self.phases_rad
            return math.sin(phase + 2 * math.pi * (f0 * tau + (f1 - f0) * tau * tau / (2 * self.duration_s)))
        if self.kind == "steps":
            return self.levels[max(0, bisect.bisect_right(self.times_s, tau) - 1)]
        return self.scale * sum(math.sin(2 * math.pi * f * tau + p) for f, p in zip(self.freqs_hz, self.phases_rad))


def draw_segment(rng: np.random.Generator, start_s: float, band_hz: tuple[float, float],
                 segment_s: tuple[float, float]) -> Segment:
    """One segment from ``start_s``, of a kind and length drawn from ``rng`` (see
    :class:`IdentificationExploration` for the distributions)."""
    duration = float(rng.uniform(*segment_s))
    kind = SEGMENT_KINDS[int(rng.integers(len(SEGMENT_KINDS)))]
    if kind == "chirp":
        freqs = band_hz if rng.random() < 0.5 else band_hz[::-1]
        return Segment(kind, start_s, duration, freqs_hz=(float(freqs[0]), float(freqs[1])),
                       phases_rad=(float(rng.uniform(0.0, 2 * math.pi)),))
    if kind == "steps":
        times = [0.0]
        while (t := times[-1] + float(rng.uniform(*IDENT_HOLD_S))) < duration:
            times.append(t)
        return Segment(kind, start_s, duration, times_s=tuple(times),
                       levels=tuple(float(x) for x in rng.uniform(-1.0, 1.0, len(times))))
    edges = np.geomspace(band_hz[0], band_hz[1], IDENT_SINES + 1)
    freqs = np.exp(rng.uniform(np.log(edges[:-1]), np.log(edges[1:])))
    phases = rng.uniform(0.0, 2 * math.pi, IDENT_SINES)
    tau = np.linspace(0.0, duration, math.ceil(duration / _PEAK_GRID_S) + 1)
    peak = np.abs(np.sin(2 * math.pi * freqs[:, None] * tau + phases[:, None]).sum(0)).max()
    return Segment(kind, start_s, duration, freqs_hz=tuple(map(float, freqs)), phases_rad=tuple(map(float, phases)),
                   scale=float(1.0 / peak))


@dataclass(frozen=True)
class IdentificationExploration(SpeedBand):
    """A broad-band drive for system identification: steering and speed each a chain of segments.

    Every drive excites the whole band ``band_hz`` (0.1-2.5 Hz) in both channels, where a sinusoid drive
    excites one frequency a channel. Drawn independently for steering and speed from ``seed``: segments of
    ``U(3, 6)`` s (``segment_s``), each of one kind with equal chance:

    - chirp: a linear sweep over the whole band, up or down with equal chance, random phase;
    - steps: levels ``U(-1, 1)`` each held ``U(0.2, 1.5)`` s (a random telegraph signal);
    - sines: 4 sines of equal amplitude, one frequency log-uniform in each of 4 log-spaced sub-bands of the
      band, random phases, scaled so that the segment's peak is 1.

    A channel's signal ``s(t)`` lies in [-1, 1]: steering ``steer_amplitude * s`` (1, the full range, as the
    sinusoid's), speed ``v_c + A s`` with ``v_min ~ U(0, 2)`` m/s and ``v_max = 3`` m/s as the sinusoid's
    (``A = (v_max - v_min) / 2``, ``v_c = (v_max + v_min) / 2``; every kind averages about 0, so the mean
    speed is about ``v_c``, as the sinusoid's). Segments are drawn as far as the drive reaches: the commands
    are a pure function of the fields, which :meth:`to_dict` records.
    """

    seed: int
    """seeds the segments (steering from ``[seed, 0]``, speed from ``[seed, 1]``)"""
    min_speed_mps: float
    """the lowest speed command, m/s (``v_min``)"""
    max_speed_mps: float = MAX_SPEED_MPS
    """the highest speed command, m/s (``v_max``)"""
    steer_amplitude: float = 1.0
    """the steering signal's scale, a fraction of the steering limit"""
    band_hz: tuple[float, float] = IDENT_BAND_HZ
    """the frequencies chirps sweep and sines cover, Hz"""
    segment_s: tuple[float, float] = IDENT_SEGMENT_S
    """segment lengths are uniform in this range, s"""
    _chains: list = field(init=False, repr=False, compare=False,
                          default_factory=lambda: [[None, [], []] for _ in range(2)])
    """per channel: the generator, the segments drawn so far and their start times"""

    @classmethod
    def sample(cls, rng: np.random.Generator, max_speed_mps: float = MAX_SPEED_MPS) -> "IdentificationExploration":
        """Draw one policy: the segments' seed and the minimum speed (uniform as the sinusoid's)."""
        seed = int(rng.integers(2**63))
        return cls(seed=seed, min_speed_mps=float(rng.uniform(*MIN_SPEED_MPS)), max_speed_mps=float(max_speed_mps))

    def segments(self, channel: int, until_s: float) -> list[Segment]:
        """The segments of ``channel`` (0 steering, 1 speed) up to the one in force at ``until_s``, in order."""
        state = self._chains[channel]
        if state[0] is None:
            state[0] = np.random.default_rng([self.seed, channel])
        rng, chain, starts = state
        while not chain or chain[-1].end_s <= until_s:
            chain.append(draw_segment(rng, chain[-1].end_s if chain else 0.0, tuple(self.band_hz),
                                      tuple(self.segment_s)))
            starts.append(chain[-1].start_s)
        return chain[:max(1, bisect.bisect_right(starts, until_s))]

    def __call__(self, t_s: float) -> np.ndarray:
        steer, speed = (self.segments(c, t_s)[-1].value(t_s) for c in (0, 1))
        return np.array([np.clip(self.steer_amplitude * steer, -1.0, 1.0),
                         np.clip(self.speed_centre_mps + self.speed_amplitude_mps * speed,
                                 self.min_speed_mps, self.max_speed_mps)])

    def to_dict(self) -> dict:
        return {"type": "identification", **{f.name: getattr(self, f.name) for f in fields(self) if f.init}}


@dataclass(frozen=True)
class ConstantPolicy:
    """Constant command ``[steer, speed_mps]``."""

    steer: float = 0.0
    speed_mps: float = 1.5

    def __call__(self, t_s: float) -> np.ndarray:
        return np.array([self.steer, self.speed_mps])

    def to_dict(self) -> dict:
        return {"type": "constant", **asdict(self)}


EXPLORATIONS = {"sinusoid": SinusoidExploration, "identification": IdentificationExploration}
"""the exploration policies a drive or a collection chooses by name, each drawn by ``.sample(rng)``"""
