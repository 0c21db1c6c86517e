"""Shared fixtures: tiny worlds built once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

VERTI_BENCH = Path(__file__).resolve().parents[2] / "shared" / "verti_bench"


@pytest.fixture(scope="session")
def verti_bench_dir() -> Path:
    """The shared Verti-Bench folder (skips when this checkout has none beside it)."""
    if not (VERTI_BENCH / "Configs" / "Final").is_dir():
        pytest.skip("no ../shared/verti_bench beside this checkout")
    return VERTI_BENCH
