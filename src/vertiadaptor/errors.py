"""Exceptions the CLI turns into one line and a non-zero exit."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable


class VertiAdaptorError(Exception):
    """Base class for errors caused by user input or files, not by bugs."""


class InputError(VertiAdaptorError):
    """Bad input file or value: the message names the file (if any) and the problem. A problem with config
    fields' values names each of the fields (``field``: one name or several) by its name
    (``steer_scale must be > 0``), and so does a remedy that changes a field (``resume=False starts the run
    again``, ``choose another out folder``): the command line names each one's flag at its first mention
    instead (:meth:`naming`), so a message never names a flag."""

    def __init__(self, problem: str, path: str | Path | None = None, field: str | tuple[str, ...] | None = None):
        self.path = None if path is None else Path(path)
        self.problem = problem
        self.fields = () if field is None else (field,) if isinstance(field, str) else tuple(field)
        super().__init__(self._line(problem))

    @property
    def field(self) -> str | None:
        """The (first) config field the problem is of; None for a problem of no field."""
        return self.fields[0] if self.fields else None

    def _line(self, problem: str) -> str:
        return f"{self.path}: {problem}" if self.path is not None else problem

    def naming(self, name_of: Callable[[str], str]) -> str:
        """The message with each field's first mention (a whole word) called ``name_of(field)`` (its flag,
        ``--steer-scale``); a switch's ``FIELD=False`` (``resume=False``), its mention wherever it is, is called
        ``name_of("no_FIELD")`` (``--no-resume``), and ``FIELD=True`` ``name_of(FIELD)``."""
        problem = self.problem
        for field in self.fields:
            word = rf"(?<![\w.-]){re.escape(field)}"
            problem, switched = re.subn(rf"{word}=(True|False)(?![\w'-])", lambda m: name_of(
                f"no_{field}" if m.group(1) == "False" else field), problem, count=1)
            if not switched:
                problem = re.sub(rf"{word}(?![\w'-])", lambda _: name_of(field), problem, count=1)
        return self._line(problem)


class ConfigError(InputError, ValueError):
    """A config whose values cannot work together (raised by ``__post_init__`` validation)."""


class DivergedError(VertiAdaptorError, FloatingPointError):
    """A training or adaptation loss stopped being finite (usually bad data or a too large step size)."""


class DegenerateDataError(InputError):
    """Data too few or too uniform for a fit (a least-squares Gram matrix that is not positive definite, an empty
    buffer): the message says what was degenerate and what to change."""
