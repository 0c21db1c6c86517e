"""The paper's sinusoidal exploration policy: distributions and the speed envelope."""

import math

import numpy as np
import pytest
from scipy import stats

from vertiadaptor.sim import ConstantPolicy, SinusoidExploration


@pytest.fixture(scope="module")
def samples():
    rng = np.random.default_rng(1234)
    return [SinusoidExploration.sample(rng) for _ in range(3000)]


@pytest.mark.parametrize("field,lo,hi", [
    ("steer_freq_hz", 0.1, 0.5), ("speed_freq_hz", 0.1, 2.5), ("min_speed_mps", 0.0, 2.0),
    ("steer_phase_rad", 0.0, 2 * math.pi), ("speed_phase_rad", 0.0, 2 * math.pi)])
def test_parameters_are_uniform(samples, field, lo, hi):
    x = np.array([getattr(s, field) for s in samples])
    assert x.min() >= lo and x.max() <= hi
    assert stats.kstest(x, stats.uniform(loc=lo, scale=hi - lo).cdf).pvalue > 0.01
    # and not some other range: a KS test against a shifted uniform rejects
    assert stats.kstest(x, stats.uniform(loc=lo, scale=(hi - lo) * 0.8).cdf).pvalue < 1e-6


def test_speed_envelope_of_a_long_rollout():
    pol = SinusoidExploration.sample(np.random.default_rng(7))
    u = np.array([pol(t) for t in np.arange(0.0, 200.0, 0.01)])
    assert u.shape == (20000, 2)
    assert u[:, 1].min() == pytest.approx(pol.min_speed_mps, abs=1e-3)
    assert u[:, 1].max() == pytest.approx(3.0, abs=1e-3)
    assert u[:, 0].min() == pytest.approx(-1.0, abs=1e-3) and u[:, 0].max() == pytest.approx(1.0, abs=1e-3)
    assert pol.speed_centre_mps == pytest.approx((3.0 + pol.min_speed_mps) / 2)
    assert pol.speed_amplitude_mps == pytest.approx((3.0 - pol.min_speed_mps) / 2)


def test_frequency_is_in_hz():
    pol = SinusoidExploration(steer_freq_hz=0.25, speed_freq_hz=2.0, min_speed_mps=1.0)
    # period 1 / f: steering repeats after 4 s, speed after 0.5 s
    for t in (0.3, 1.7, 2.9):
        np.testing.assert_allclose(pol(t + 4.0), pol(t), atol=1e-9)
        assert pol(t + 0.5)[1] == pytest.approx(pol(t)[1])
    assert pol(1.0)[0] == pytest.approx(1.0)  # sin(2 pi * 0.25 * 1) = 1
    assert pol(0.0)[1] == pytest.approx(2.0)  # centre speed at phase 0


def test_sampling_is_reproducible():
    a = SinusoidExploration.sample(np.random.default_rng(3))
    b = SinusoidExploration.sample(np.random.default_rng(3))
    assert a == b and a.to_dict()["type"] == "sinusoid"


def test_constant_policy():
    p = ConstantPolicy(steer=-0.3, speed_mps=2.0)
    np.testing.assert_array_equal(p(0.0), [-0.3, 2.0])
    np.testing.assert_array_equal(p(17.3), [-0.3, 2.0])
