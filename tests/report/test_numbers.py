"""The report's number format (report/numbers.py) against hand-written strings."""

from __future__ import annotations

import math

import pytest

from vertiadaptor.report.numbers import Bold, Diff, Stat, format_column, format_value, setting, summary


@pytest.mark.parametrize("cells, expected", [
    # 3 significant digits on every value, in fixed-point notation
    ([0.0185, 0.000937, 0.01848], ["0.0185", "0.000937", "0.0185"]),
    ([1.438, 0.4306, 212.1, 0.02777], ["1.44", "0.431", "212", "0.0278"]),
    ([0.0380, 35.0, 31.25], ["0.0380", "35.0", "31.2"]),  # trailing zeros kept; 31.25 rounds half to even
    ([0.09996, 9.996, 0.0001], ["0.100", "10.0", "0.000100"]),  # rounding up to the next decade
    ([2130.7, 12345.6, 0.5], ["2131", "12346", "0.500"]),  # from 1000 up: the integer part
    ([0.0, 0.5], ["0", "0.500"]),
    # spreads and intervals at the decimals of the cell's largest number
    ([Stat(0.04337, 0.003443), Stat(0.006505, 0.0009237)], ["0.0434 ± 0.0034", "0.00651 ± 0.00092"]),
    ([Stat(212.1, 7.811), Stat(0.4306, 0.2063), Stat(135.1, 88.99)], ["212 ± 8", "0.431 ± 0.206", "135 ± 89"]),
    ([Stat(0.001568, 2.037e-05), Stat(0.01288, 4.367e-05)], ["0.00157 ± 0.00002", "0.0129 ± 0.0000"]),
    ([Stat(0.001, 0.05), Stat(0.0302, None)], ["0.0010 ± 0.0500", "0.0302"]),
    ([Diff(-5.876e-05, -0.01006, 0.01994), Diff(0.02346, 0.01346, 0.04346)],
     ["-0.0001 [-0.0101, +0.0199]", "+0.0235 [+0.0135, +0.0435]"]),
    ([Diff(-0.001965, -0.007836, 0.003905), Diff(-0.01739, math.nan, math.nan)],
     ["-0.00197 [-0.00784, +0.00391]", "-0.0174 [–, –]"]),
    # a column of counts (ints) stays integers; a float is a measurement, even when integral
    ([4, 2, 0, None], ["4", "2", "0", "–"]),
    ([2130.0, 0.0, 3.0], ["2130", "0", "3.00"]),
    ([1.0, 0.0, 0.25], ["1.00", "0", "0.250"]),
    ([Stat(5.0, 1.0), 3], ["5.00 ± 1.00", "3.00"]),
    ([2130.5, 0, 340], ["2130", "0", "340"]),
    ([35.0, 31.2, 44.4], ["35.0", "31.2", "44.4"]),
    # a magnitude below 1e-4 or from 1e6 up: the whole column in scientific notation, 3 significant digits
    ([1.41e-05, 0.02, Stat(0.001568, 2.037e-05)], ["1.41e-05", "2.00e-02", "1.57e-03 ± 2.04e-05"]),
    ([2.5e6, 0.5], ["2.50e+06", "5.00e-01"]),
    ([Diff(-5.876e-06, -1e-05, 2e-06)], ["-5.88e-06 [-1.00e-05, +2.00e-06]"]),
    # missing values, text, bold
    ([None, math.nan, 0.0123, "skipped: no buffer"], ["–", "–", "0.0123", "skipped: no buffer"]),
    ([Bold(Stat(0.01794, None)), Bold(None), 0.0509], ["**0.0179**", "–", "0.0509"]),
    ([True, False], ["true", "false"]),
])
def test_a_column_has_one_format(cells, expected):
    assert format_column(cells) == expected


def test_a_column_never_mixes_notations():
    column = format_column([0.0185, 0.000937, 3.2e-05, Stat(0.5, 0.1)])
    assert all("e" in c for c in column), column


def test_one_value_summaries_and_settings():
    assert format_value(0.0644) == "0.0644" and format_value(None) == "–" and format_value(12) == "12"
    assert format_value(123.4) == "123" and format_value(2.0) == "2.00"
    assert summary({"mean": 0.5, "std": 0.1, "n": 4}) == Stat(0.5, 0.1)
    assert summary({"mean": 0.5, "std": 0.1, "n": 1}) == Stat(0.5, None)
    assert summary({"mean": 0.5, "std": math.nan, "n": 3}) == Stat(0.5, None)
    assert summary({"mean": math.nan, "std": 0.1, "n": 3}) is None and summary(None) is None
    assert [setting(v) for v in (1e-4, 100.0, 0.2, 1e-05, True, 500, "ridge")] == [
        "0.0001", "100", "0.2", "1e-05", "true", "500", "ridge"]
