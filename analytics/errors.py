"""The project's one small error hierarchy.

Every error a user can cause carries, where it is known, the ``file`` and the ``field`` at fault
and says what was expected; ``str(err)`` is a single line fit for a terminal.
"""
from __future__ import annotations


class BoreError(Exception):
    """Base of all errors raised on purpose by this project."""

    def __init__(self, message: str, *, file: str | None = None, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.file = file
        self.field = field

    def __str__(self) -> str:
        where = []
        if self.file:
            where.append(str(self.file))
        if self.field:
            where.append(f"field '{self.field}'")
        prefix = ": ".join(where)
        return f"{prefix}: {self.message}" if prefix else self.message

    def with_file(self, file: str) -> "BoreError":
        """Return the same error, naming ``file`` when it names none yet."""
        if self.file is None:
            self.file = str(file)
        return self


class ProfileError(BoreError, ValueError):
    """A design profile (``bore-profile/1``) is malformed or geometrically invalid."""


class RunFormatError(BoreError, ValueError):
    """An inspection run directory does not satisfy ``bore-run/1`` and cannot be trusted."""


class DegenerateFitError(BoreError, ArithmeticError):
    """A fit has too few points, or a singular system, to give a trustworthy answer."""


class StoreError(BoreError):
    """The store cannot be read or written as asked."""


class ConfigError(BoreError, ValueError):
    """A configuration value is out of its allowed range."""
