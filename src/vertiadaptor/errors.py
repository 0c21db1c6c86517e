"""Exceptions the CLI turns into one line and a non-zero exit."""

from __future__ import annotations

from pathlib import Path


class VertiAdaptorError(Exception):
    """Base class for errors caused by user input or files, not by bugs."""


class InputError(VertiAdaptorError):
    """Bad input file or value: the message names the file (if any) and the problem."""

    def __init__(self, problem: str, path: str | Path | None = None):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)


class ConfigError(InputError, ValueError):
    """A config whose values cannot work together (raised by ``__post_init__`` validation)."""


class DivergedError(VertiAdaptorError, FloatingPointError):
    """A training or adaptation loss stopped being finite (usually bad data or a too large step size)."""


class DegenerateDataError(InputError):
    """Data too few or too uniform for a fit (a least-squares Gram matrix that is not positive definite, an empty
    buffer): the message says what was degenerate and what to change."""
