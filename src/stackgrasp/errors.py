"""Exceptions with enough context for a user to fix their input."""

from __future__ import annotations

from os import PathLike


class StackgraspError(Exception):
    """Base class of the errors this package raises on bad input."""


class FormatError(StackgraspError, ValueError):
    """A file does not follow its format.

    The message names the file, the 1-based line (when there is one) and what was expected,
    e.g. ``pcd0100cpos.txt:7: expected two numbers 'x y', got 'abc'``.
    """

    def __init__(self, path: str | PathLike[str], message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        self.reason = message
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {message}")

    def __reduce__(self):  # its own arguments: an error raised in a worker process unpickles in the parent
        return type(self), (self.path, self.reason, self.line)


class MissingFileError(StackgraspError, FileNotFoundError):
    """A file the user pointed to (weights, data) does not exist."""
