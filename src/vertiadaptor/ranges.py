"""Parameter ranges given as text (``mass=2.7-5.1,friction=0.6-1.4``) and seeded draws from them.

One syntax for every randomised family: the robot family (``--robot random:RANGES``) and a world's
hidden terrain multipliers (``worlds generate --hidden RANGES``). ``RANGES`` is a comma-separated list
of ``NAME=LOW-HIGH`` (a uniform draw) or ``NAME=VALUE`` (fixed); names not given keep their default
range. Numbers may be negative (``offset=-2-2``): the separator is the ``-`` that follows a number.
"""

from __future__ import annotations

import math
import re

import numpy as np

from .errors import InputError

Ranges = dict[str, tuple[float, float]]

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_ITEM = re.compile(rf"^\s*([a-z_][a-z0-9_]*)\s*=\s*({_NUMBER})(?:\s*-\s*({_NUMBER}))?\s*$")


def parse_ranges(text: str, defaults: Ranges, what: str, field: str | None = None) -> Ranges:
    """``defaults`` with the ranges ``text`` names replaced; InputError naming ``what`` (of the config field
    ``field``, when given: ``errors.InputError``) on an unknown name, a malformed item, a non-finite bound or
    LOW > HIGH."""
    out = dict(defaults)
    if not text.strip():
        return out
    seen = set()
    for item in text.split(","):
        m = _ITEM.match(item)
        if m is None:
            raise InputError(f"{what}: {item.strip()!r} is not NAME=LOW-HIGH or NAME=VALUE", field=field)
        name, low, high = m.group(1), float(m.group(2)), float(m.group(3) if m.group(3) else m.group(2))
        if name not in defaults:
            raise InputError(f"{what}: unknown parameter {name!r}; known: {', '.join(sorted(defaults))}", field=field)
        if name in seen:
            raise InputError(f"{what}: {name!r} is given twice", field=field)
        if not (math.isfinite(low) and math.isfinite(high)) or low > high:
            raise InputError(f"{what}: {name} range {low:g}-{high:g} must be finite with LOW <= HIGH", field=field)
        seen.add(name)
        out[name] = (low, high)
    return out


def format_ranges(ranges: Ranges) -> str:
    """The text :func:`parse_ranges` reads back to exactly ``ranges`` (sorted by name; shortest round-trip
    floats)."""
    return ",".join(f"{k}={_exact(lo)}" if lo == hi else f"{k}={_exact(lo)}-{_exact(hi)}"
                    for k, (lo, hi) in sorted(ranges.items()))


def _exact(x: float) -> str:
    """``x`` in the shortest text that reads back to it exactly (``2.7``, ``60``, ``2.7123456``)."""
    short = f"{x:g}"
    return short if float(short) == x else repr(float(x))


def draw(ranges: Ranges, rng: np.random.Generator) -> dict[str, float]:
    """One uniform draw per name, in sorted name order (a given seed gives the same draw whatever the order
    ``ranges`` was built in)."""
    return {k: float(rng.uniform(lo, hi)) if hi > lo else float(lo) for k, (lo, hi) in sorted(ranges.items())}
