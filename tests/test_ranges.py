"""Range text: parsing against hand-written expectations, refusals, and draws inside their bounds."""

import numpy as np
import pytest

from vertiadaptor.errors import InputError
from vertiadaptor.ranges import draw, format_ranges, parse_ranges

DEFAULTS = {"mass": (2.7, 5.1), "offset": (-2.0, 2.0), "latency": (0.0, 1.0)}


def test_given_names_replace_defaults_and_negative_bounds_parse():
    got = parse_ranges("mass=3-4, offset=-1.5--0.5,latency=1", DEFAULTS, "--robot")
    assert got == {"mass": (3.0, 4.0), "offset": (-1.5, -0.5), "latency": (1.0, 1.0)}
    assert parse_ranges("", DEFAULTS, "--robot") == DEFAULTS
    assert parse_ranges(format_ranges(got), DEFAULTS, "x") == got
    precise = {"mass": (2.7123456789, 5.1), "offset": (-2.0, 2.0), "latency": (1.0, 1.0)}
    assert format_ranges(precise) == "latency=1,mass=2.7123456789-5.1,offset=-2-2"
    assert parse_ranges(format_ranges(precise), DEFAULTS, "x") == precise


@pytest.mark.parametrize("text, message", [
    ("weight=1-2", "unknown parameter 'weight'"), ("mass=2-1", "LOW <= HIGH"), ("mass", "NAME=LOW-HIGH"),
    ("mass=1-2,mass=2-3", "given twice"), ("mass=inf", "NAME=LOW-HIGH")])
def test_bad_text_is_refused_naming_the_field(text, message):
    with pytest.raises(InputError, match=message) as e:
        parse_ranges(text, DEFAULTS, "robot random", field="robot")
    assert str(e.value).startswith("robot random: ") and e.value.field == "robot"
    assert e.value.naming(lambda field: "--" + field).startswith("--robot random: ")


def test_draws_lie_in_their_ranges_and_repeat_with_the_seed():
    ranges = parse_ranges("latency=1", DEFAULTS, "x")
    draws = [draw(ranges, np.random.default_rng(s)) for s in range(200)]
    masses = np.array([d["mass"] for d in draws])
    assert masses.min() >= 2.7 and masses.max() <= 5.1 and masses.std() > 0.5
    assert all(d["latency"] == 1.0 for d in draws)
    assert draw(ranges, np.random.default_rng(3)) == draw(dict(reversed(ranges.items())), np.random.default_rng(3))
