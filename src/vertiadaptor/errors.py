"""Exceptions the CLI turns into one line and a non-zero exit."""

from __future__ import annotations

from pathlib import Path


class VertiAdaptorError(Exception):
    """Base class for errors caused by user input or files, not by bugs."""


class InputError(VertiAdaptorError):
    """Bad input file or value: the message names the file (if any) and the problem. A problem with a config
    field's value names the field (``field``) at its start (``steer_scale must be > 0``); the command line
    names its flag there instead (:meth:`naming`)."""

    def __init__(self, problem: str, path: str | Path | None = None, field: str | None = None):
        self.path = None if path is None else Path(path)
        self.problem = problem
        self.field = field
        super().__init__(self._line(problem))

    def _line(self, problem: str) -> str:
        return f"{self.path}: {problem}" if self.path is not None else problem

    def naming(self, name: str) -> str:
        """The message with the field at the problem's start called ``name`` (a flag, ``--steer-scale``)."""
        if self.field is None or not self.problem.startswith(self.field):
            return str(self)
        return self._line(name + self.problem[len(self.field):])


class ConfigError(InputError, ValueError):
    """A config whose values cannot work together (raised by ``__post_init__`` validation)."""


class DivergedError(VertiAdaptorError, FloatingPointError):
    """A training or adaptation loss stopped being finite (usually bad data or a too large step size)."""


class DegenerateDataError(InputError):
    """Data too few or too uniform for a fit (a least-squares Gram matrix that is not positive definite, an empty
    buffer): the message says what was degenerate and what to change."""
