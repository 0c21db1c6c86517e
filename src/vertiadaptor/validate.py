"""Checks of values read at a file boundary or from a flag: types, finiteness, ranges, lengths, sizes.

Every reader of a file a user can hand in (world files, Verti-Bench configs,
``model.json``, trainer states, a dataset store's attributes, SWAE configs)
and every config's ``__post_init__`` checks its values with these functions.
Each returns the checked value or raises an ``InputError`` whose problem
starts with the field's name (``terrain.length``, ``stats.control_mean``,
``--seed``) and names the file when one is given, so the CLI prints one
``error: FILE: FIELD ...`` line. :func:`size` bounds an array a file
describes (its header, the grid it asks for, the model its config builds)
before anything is allocated.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import numbers
import types
import typing
from pathlib import Path
from typing import Any, Iterator, Sequence

from .errors import InputError

MAX_SEED = 2**32 - 1
"""the largest seed a flag takes (numpy and torch generators both accept [0, 2^32))"""

MAX_PARAMETERS = 100_000_000
"""the most parameters a model may have (400 MB as float32; the paper's VA has 7.3 M, its baselines 0.3 M, the
SWAEs 0.5 M): a config asking for more, from flags or a file, is refused before anything is allocated"""

FilePath = str | Path | None


def _range_text(above: float | None, at_least: float | None, at_most: float | None) -> str:
    low = f"> {above}" if above is not None else f">= {at_least}" if at_least is not None else ""
    if at_most is None:
        return "positive" if above == 0 else low
    return f"in ({above}, {at_most}]" if above is not None else \
        f"in [{at_least}, {at_most}]" if at_least is not None else f"<= {at_most}"


def _in_range(value: float, field: str, path: FilePath, above: float | None, at_least: float | None,
              at_most: float | None) -> None:
    if (above is not None and not value > above) or (at_least is not None and not value >= at_least) \
            or (at_most is not None and not value <= at_most):
        raise InputError(f"{field} must be {_range_text(above, at_least, at_most)}, got {value!r}", path)


def number(value: Any, field: str, path: FilePath = None, *, above: float | None = None,
           at_least: float | None = None, at_most: float | None = None) -> float:
    """``value`` as a finite float in the given range (``above``: strictly greater)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"{field} must be a number, got {value!r}", path)
    value = float(value)
    if not math.isfinite(value):
        raise InputError(f"{field} must be finite, got {value!r}", path)
    _in_range(value, field, path, above, at_least, at_most)
    return value


def integer(value: Any, field: str, path: FilePath = None, *, at_least: int | None = None,
            at_most: int | None = None) -> int:
    """``value`` as an int in ``[at_least, at_most]`` (a float, even an integral one, is refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InputError(f"{field} must be an integer, got {value!r}", path)
    value = int(value)
    _in_range(value, field, path, None, at_least, at_most)
    return value


def size(shape: Sequence[int], field: str, path: FilePath = None, *, at_most: int, item_bytes: int = 4,
         what: str = "values") -> tuple[int, ...]:
    """``shape`` of an array about to be read or allocated (a file's header, a grid to resample, a model's
    parameters) if it holds at most ``at_most`` items, else an InputError naming ``field``, the shape and the
    memory it would take (``item_bytes`` an item)."""
    shape = tuple(int(d) for d in shape)
    count = math.prod(shape)
    if count > at_most:
        raise InputError(f"{field} has {' x '.join(str(d) for d in shape)} {what} "
                         f"({count * item_bytes / 2**30:.3g} GiB); at most {at_most:,} are allowed", path)
    return shape


def seed(value: Any, field: str, path: FilePath = None) -> int:
    """A seed: an integer in ``[0, MAX_SEED]``."""
    return integer(value, field, path, at_least=0, at_most=MAX_SEED)


def text(value: Any, field: str, path: FilePath = None) -> str:
    if not isinstance(value, str):
        raise InputError(f"{field} must be a string, got {value!r}", path)
    return value


def mapping(value: Any, field: str, path: FilePath = None) -> dict:
    if not isinstance(value, dict):
        raise InputError(f"{field} must be a mapping (JSON object), got {type(value).__name__}", path)
    return value


def has_keys(values: dict, keys: Sequence[str], field: str, path: FilePath = None) -> dict:
    """``values`` if it holds every one of ``keys``, else an InputError listing the missing ones."""
    missing = [k for k in keys if k not in values]
    if missing:
        raise InputError(f"{field} lacks {', '.join(repr(k) for k in missing)}", path)
    return values


def vector(value: Any, field: str, path: FilePath = None, *, length: int | None = None,
           above: float | None = None, at_least: float | None = None, at_most: float | None = None) -> list[float]:
    """``value`` as a list of finite floats, each in the given range, of ``length`` entries when given."""
    if not isinstance(value, (list, tuple)):
        raise InputError(f"{field} must be a list of numbers, got {value!r}", path)
    if length is not None and len(value) != length:
        raise InputError(f"{field} must have {length} entries, got {len(value)}", path)
    return [number(v, f"{field}[{i}]", path, above=above, at_least=at_least, at_most=at_most)
            for i, v in enumerate(value)]


@contextlib.contextmanager
def of_field(field: str) -> Iterator[None]:
    """Make an ``InputError`` raised inside the block that names no file and no field one of the config field
    ``field`` (``errors.InputError``: the command line names its flag), e.g. ``validate.seed(self.seed, "seed")``
    in a config's ``__post_init__``."""
    try:
        yield
    except InputError as e:
        if e.path is not None or e.fields:
            raise
        raise InputError(e.problem, field=field) from None


@contextlib.contextmanager
def naming(path: FilePath, field: str | None = None) -> Iterator[None]:
    """Give an ``InputError`` raised inside the block that names no file ``path`` (and the prefix
    ``field: ``), e.g. a config's ``__post_init__`` check of values read from that file."""
    try:
        yield
    except InputError as e:
        if e.path is not None:
            raise
        raise InputError(f"{field}: {e.problem}" if field else e.problem, path) from None


def _typed(value: Any, hint: Any, field: str, path: FilePath) -> Any:
    """``value`` checked against the type annotation ``hint`` (converted where JSON has no such type: tuples,
    nested dataclasses)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:
            return _typed(value, options[0], field, path)
        for option in options:
            with contextlib.suppress(InputError):
                return _typed(value, option, field, path)
        raise InputError(f"{field} must be one of the types {hint}, got {value!r}", path)
    if origin is typing.Literal:
        if isinstance(value, bool) or value not in args:
            raise InputError(f"{field} must be one of {', '.join(repr(a) for a in args)}, got {value!r}", path)
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{field} must be a list, got {value!r}", path)
        item = args[0] if args else Any
        items = [_typed(v, item, f"{field}[{i}]", path) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if hint is bool:
        if not isinstance(value, bool):
            raise InputError(f"{field} must be true or false, got {value!r}", path)
        return value
    if hint is int:
        return integer(value, field, path)
    if hint is float:
        number(value, field, path)
        return value
    if hint is str:
        return text(value, field, path)
    if dataclasses.is_dataclass(hint):
        return config(hint, value, field, path)
    return value


def config(cls: type, values: Any, field: str, path: FilePath = None) -> Any:
    """The dataclass ``cls`` built from the mapping ``values`` (a config read from a file): unknown fields,
    wrong types and non-finite numbers are refused naming ``field.NAME``; the range checks of
    ``cls.__post_init__`` name ``path`` and ``field``."""
    values = mapping(values, field, path)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise InputError(f"{field} has unknown field(s) {', '.join(unknown)} (not a {cls.__name__})", path)
    hints = typing.get_type_hints(cls)
    checked = {name: _typed(v, hints[name], f"{field}.{name}", path) for name, v in values.items()}
    missing = [n for n, f in fields.items() if n not in values
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise InputError(f"{field} lacks {', '.join(repr(k) for k in missing)}", path)
    with naming(path, field):
        return cls(**checked)


def replaced(instance: Any, overrides: Any, field: str, path: FilePath = None) -> Any:
    """The dataclass ``instance`` with the fields of the mapping ``overrides`` replaced, each checked against its
    annotation like :func:`config` (unknown fields, wrong types, non-finite numbers refused naming
    ``field.NAME``); the range checks of ``__post_init__`` name ``path`` and ``field``."""
    overrides = mapping(overrides, field, path)
    fields = {f.name for f in dataclasses.fields(instance) if f.init}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise InputError(f"{field} has unknown field(s) {', '.join(unknown)} (not a {type(instance).__name__})", path)
    hints = typing.get_type_hints(type(instance))
    checked = {name: _typed(v, hints[name], f"{field}.{name}", path) for name, v in overrides.items()}
    with naming(path, field):
        return dataclasses.replace(instance, **checked)
