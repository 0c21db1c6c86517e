"""The identification exploration: seeded, bounded, broad-band, chirps that sweep as their closed form."""

import json
import math

import numpy as np
import pytest
from scipy import stats

from vertiadaptor.control import SPEED_RANGE_MPS
from vertiadaptor.sim import IdentificationExploration, SinusoidExploration

DT = 0.1
BANDS_HZ = ((0.1, 0.5), (0.5, 1.2), (1.2, 2.5))


def commands(policy, seconds: float = 40.0, dt: float = DT) -> np.ndarray:
    """``(N, 2)`` commands at ``0, dt, ..., seconds - dt``."""
    return np.array([policy(k * dt) for k in range(int(round(seconds / dt)))])


def band_fractions(speed: np.ndarray, dt: float = DT) -> np.ndarray:
    """Share of the AC power (numpy FFT of the mean-removed signal) in each of :data:`BANDS_HZ`."""
    power = np.abs(np.fft.rfft(speed - speed.mean())) ** 2
    freq = np.fft.rfftfreq(len(speed), dt)
    return np.array([power[(freq >= lo) & (freq < hi)].sum() for lo, hi in BANDS_HZ]) / power[1:].sum()


def test_same_seed_same_commands_and_seeds_differ():
    a = commands(IdentificationExploration.sample(np.random.default_rng(3)))
    b = commands(IdentificationExploration.sample(np.random.default_rng(3)))
    c = commands(IdentificationExploration.sample(np.random.default_rng(4)))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max(0).min() > 0.3  # both channels differ
    assert np.abs(a[:, 0] - (a[:, 1] - a[:, 1].mean())).max() > 0.3  # steering is not the speed's signal


def test_commands_do_not_depend_on_the_order_they_are_asked_in():
    forward = IdentificationExploration.sample(np.random.default_rng(8))
    backward = IdentificationExploration.sample(np.random.default_rng(8))
    times = np.arange(0.0, 50.0, 0.37)
    late_first = {t: backward(t) for t in times[::-1]}
    for t in times:
        np.testing.assert_array_equal(forward(t), late_first[t])


def test_the_record_rebuilds_the_same_drive():
    policy = IdentificationExploration.sample(np.random.default_rng(5))
    record = json.loads(json.dumps(policy.to_dict()))  # as an episode's attributes hold it
    assert record.pop("type") == "identification"
    rebuilt = IdentificationExploration(**{k: tuple(v) if isinstance(v, list) else v for k, v in record.items()})
    assert rebuilt == policy
    np.testing.assert_array_equal(commands(rebuilt, 30.0), commands(policy, 30.0))


def test_bounds_hold_for_every_seed_and_the_amplitude_is_the_sinusoids():
    mean_offsets = []
    for seed in range(60):
        policy = IdentificationExploration.sample(np.random.default_rng(seed))
        u = commands(policy, 40.0)
        assert (np.abs(u[:, 0]) <= 1.0).all()
        assert (u[:, 1] >= max(SPEED_RANGE_MPS[0], policy.min_speed_mps)).all()
        assert (u[:, 1] <= min(SPEED_RANGE_MPS[1], policy.max_speed_mps)).all()
        assert np.abs(u[:, 0]).max() > 0.8  # steering uses most of the range, as the sinusoid's full swing
        for channel in (0, 1):  # every segment's own signal stays within [-1, 1] before any clipping
            for seg in policy.segments(channel, 40.0):
                assert all(-1.0 <= x <= 1.0 for x in seg.levels)
                if seg.kind == "sines":  # evaluated apart, on a grid 10x finer than the one it was scaled on
                    tau = np.linspace(0.0, seg.duration_s, math.ceil(seg.duration_s / 1e-4) + 1)
                    peak = np.abs(np.sin(2 * np.pi * np.array(seg.freqs_hz)[:, None] * tau
                                         + np.array(seg.phases_rad)[:, None]).sum(0)).max() * seg.scale
                    assert 0.99 < peak <= 1.0 + 1e-4
        mean_offsets.append((u[:, 1].mean() - policy.speed_centre_mps) / policy.speed_amplitude_mps)
    # the mean speed sits at the sinusoid's centre speed (a drive's own mean wanders with its segments)
    assert abs(np.mean(mean_offsets)) < 0.1


def test_minimum_speed_is_drawn_as_the_sinusoids():
    rng = np.random.default_rng(1)
    vmin = np.array([IdentificationExploration.sample(rng).min_speed_mps for _ in range(2000)])
    sinusoid = np.array([SinusoidExploration.sample(rng).min_speed_mps for _ in range(2000)])
    assert stats.kstest(vmin, stats.uniform(loc=0.0, scale=2.0).cdf).pvalue > 0.01
    assert stats.ks_2samp(vmin, sinusoid).pvalue > 0.01


def test_every_drive_excites_the_whole_band_and_a_sinusoid_does_not():
    ident = np.array([band_fractions(commands(IdentificationExploration.sample(np.random.default_rng(s)))[:, 1])
                      for s in range(20)])
    sinus = np.array([band_fractions(commands(SinusoidExploration.sample(np.random.default_rng(s)))[:, 1])
                      for s in range(20)])
    assert (ident >= 0.05).all(), ident.min(0)
    assert (sinus.min(1) < 0.05).sum() >= 15  # the oracle: one frequency a drive misses two of the bands


def chirp_crossings(seg) -> np.ndarray:
    """Closed-form zero crossings of a chirp segment: ``theta(tau) = n pi`` for the phase
    ``theta = phase + 2 pi (f0 tau + (f1 - f0) tau^2 / (2 T))``, solved for ``tau`` (the root within the segment)."""
    (f0, f1), (phase,), T = seg.freqs_hz, seg.phases_rad, seg.duration_s
    a, b = math.pi * (f1 - f0) / T, 2 * math.pi * f0
    theta_end = phase + b * T + a * T * T
    roots = []
    for n in range(math.ceil(phase / math.pi), math.floor(theta_end / math.pi) + 1):
        c = phase - n * math.pi
        roots.append((-b + math.sqrt(b * b - 4 * a * c)) / (2 * a))
    return np.array(roots)


@pytest.mark.parametrize("sweep", ["up", "down"])
def test_a_chirp_sweeps_its_frequency_linearly(sweep):
    for seed in range(100):
        policy = IdentificationExploration.sample(np.random.default_rng(seed))
        chirps = [s for s in policy.segments(1, 60.0) if s.kind == "chirp"
                  and (s.freqs_hz[1] > s.freqs_hz[0]) == (sweep == "up")]
        if chirps:
            seg = chirps[0]
            break
    assert sorted(seg.freqs_hz) == [0.1, 2.5]
    dt = 1e-3
    t = seg.start_s + np.arange(2, int(seg.duration_s / dt) - 1) * dt  # inside the segment
    s = (np.array([policy(x)[1] for x in t]) - policy.speed_centre_mps) / policy.speed_amplitude_mps
    i = np.flatnonzero(np.sign(s[:-1]) != np.sign(s[1:]))
    measured = t[i] + dt * s[i] / (s[i] - s[i + 1]) - seg.start_s  # linear interpolation
    expected = chirp_crossings(seg)
    expected = expected[(expected > t[0] - seg.start_s) & (expected < t[-1] - seg.start_s)]
    assert len(measured) == len(expected) > 10
    np.testing.assert_allclose(measured, expected, atol=2e-5)
    # the instantaneous frequency of each half period is the sweep's at its middle
    (f0, f1), mid = seg.freqs_hz, 0.5 * (measured[1:] + measured[:-1])
    np.testing.assert_allclose(0.5 / np.diff(measured), f0 + (f1 - f0) * mid / seg.duration_s, rtol=1e-3)
