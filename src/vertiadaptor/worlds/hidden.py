"""Hidden terrain multipliers: per-world variation of the contact physics that no model input shows.

A world's ``HiddenTerrain`` scales the surface parameters the simulator derives from its patches
(``sim.surfaces.patch_surfaces``): the patch grid, the RGB patches and every other model input stay
as they are, so only adaptation can find them (docs/design.md section 4b). They are recorded in the world
file (``meta["hidden"]``) and in a dataset store's copy of the world for analysis, never given to a
model. All ones (the default) is the plain world.

Ranges are texts of :mod:`vertiadaptor.ranges` (``friction=0.6-1.4,sinkage=0.5-2``): ``worlds generate
--hidden`` and ``worlds import-verti-bench --hidden`` draw one set a world, seeded per world.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from .. import validate
from ..errors import InputError
from ..ranges import Ranges, draw, parse_ranges

NONE = "none"
"""the ``--hidden`` text for no hidden variation (every multiplier 1)"""
DEFAULT = "default"
"""the ``--hidden`` text for :data:`DEFAULT_RANGES`"""
HIDDEN_STREAM = 0x41DE
"""the last seed word of a world's hidden-multiplier generator, so that it is not its terrain generator"""
DEFAULT_RANGES: Ranges = {"friction": (0.6, 1.4), "sinkage": (0.5, 2.0), "drag": (0.5, 2.0),
                          "rolling": (0.5, 2.0)}
"""the ranges ``--hidden default`` draws from, uniformly and independently:

- friction 0.6-1.4 scales the sliding friction of every patch, rigid and deformable (rigid patches'
  drawn friction, deformable patches' class value), e.g. concrete's mean 0.85 becomes 0.51-1.19;
- sinkage 0.5-2 scales the wheel-radius reduction ``SurfaceConfig.sink_m`` on deformable patches;
- drag 0.5-2 scales the horizontal drag per wheel ``SurfaceConfig.drag_nspm`` on deformable patches;
- rolling 0.5-2 scales the rolling friction ``SurfaceConfig.rolling_m`` on deformable patches.

Rigid patches have no sinkage, drag or rolling friction, so only ``friction`` acts on them."""
MAX_MULTIPLIERS = {"friction": 10.0, "sinkage": 2.5, "drag": 10.0, "rolling": 10.0}
"""the largest multiplier of each name (every one is > 0): a tenfold grip, drag or rolling friction, and the
sinkage that leaves a 0.06 m wheel 1 cm on the softest class (snow sinks 0.02 m; x2.5 = 0.05 m)"""


@dataclass(frozen=True)
class HiddenTerrain:
    """Multipliers (dimensionless, in (0, :data:`MAX_MULTIPLIERS`]) of a world's surface parameters; 1 leaves one
    unchanged."""

    friction: float = 1.0
    """sliding friction of every patch"""
    sinkage: float = 1.0
    """wheel-radius reduction (sink_m) on deformable patches"""
    drag: float = 1.0
    """horizontal drag per wheel (drag_nspm) on deformable patches"""
    rolling: float = 1.0
    """rolling friction (rolling_m) on deformable patches"""

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, validate.number(getattr(self, f.name), f"hidden.{f.name}", above=0,
                                                             at_most=MAX_MULTIPLIERS[f.name]))

    def is_default(self) -> bool:
        """Whether every multiplier is exactly 1 (the plain world)."""
        return self == HiddenTerrain()

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, value, path: str | Path | None = None) -> "HiddenTerrain":
        """The multipliers of a ``{"friction": ..., ...}`` mapping (missing keys are 1); InputError naming
        ``path`` on an unknown key or a value that is not a finite number > 0."""
        value = validate.mapping(value, "hidden", path)
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise InputError(f"hidden: unknown multiplier(s) {unknown}; known: {', '.join(names)}", path)
        with validate.naming(path):
            return cls(**value)


def parse_hidden(text: str, what: str = "hidden") -> Ranges | None:
    """The ranges of a ``--hidden`` text: None for ``none``, :data:`DEFAULT_RANGES` for ``default``, else
    ``DEFAULT_RANGES`` with the named ranges replaced; InputError of the config field ``what`` on a malformed
    text or a bound outside (0, :data:`MAX_MULTIPLIERS`]."""
    if not isinstance(text, str) or not text.strip():
        raise InputError(f"{what} is empty; give {NONE}, {DEFAULT} or NAME=LOW-HIGH,... "
                         f"(names: {', '.join(DEFAULT_RANGES)})", field=what)
    text = text.strip()
    if text == NONE:
        return None
    ranges = DEFAULT_RANGES if text == DEFAULT else parse_ranges(text, DEFAULT_RANGES, what, field=what)
    for name, (low, high) in ranges.items():
        if not low > 0:
            raise InputError(f"{what}: {name} range {low:g}-{high:g} must be positive (a multiplier)", field=what)
        if high > MAX_MULTIPLIERS[name]:
            raise InputError(f"{what}: {name} range {low:g}-{high:g} must be at most {MAX_MULTIPLIERS[name]:g}",
                             field=what)
    return dict(ranges)


@dataclass(frozen=True)
class HiddenChoice:
    """What ``--hidden`` asked for (:func:`parse_hidden`): no variation (``ranges`` None) or the ranges one set of
    multipliers a world is drawn from. The command line parses a config field of this type from its flag's text
    (``vertiadaptor.commandline``: :meth:`from_flag`, ``spec``)."""

    spec: str
    """the text it was parsed from"""
    ranges: Ranges | None = None

    @classmethod
    def from_flag(cls, text: str, what: str = "hidden") -> "HiddenChoice":
        """The choice of a ``--hidden`` text; InputError of the field ``what`` (:func:`parse_hidden`)."""
        return cls(text.strip() if isinstance(text, str) else text, parse_hidden(text, what))

    def draw(self, rng: np.random.Generator) -> HiddenTerrain:
        """One set of multipliers drawn from the ranges with ``rng``; no variation gives all ones and leaves
        ``rng`` untouched."""
        return HiddenTerrain() if self.ranges is None else HiddenTerrain(**draw(self.ranges, rng))


NO_HIDDEN = HiddenChoice(NONE)
"""``--hidden none``: the default of every config's ``hidden``"""
DEFAULT_HIDDEN = HiddenChoice(DEFAULT, dict(DEFAULT_RANGES))
"""``--hidden default``: :data:`DEFAULT_RANGES`"""
