"""Exceptions raised by artiseg.

Every error that a user can cause is an :class:`ArtisegError`, so a caller (the command line included) can catch
one class and print its one-line message. Each subclass also derives from the built-in type a Python user
expects (``ValueError``, ``TypeError``, ``OSError``), so ``except ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = ["ArtisegError", "InputError", "InputTypeError", "ConfigError", "ResultFileError"]


class ArtisegError(Exception):
    """Base class of every error a user of artiseg can cause."""


class InputError(ArtisegError, ValueError):
    """Input data of the wrong shape, range or content. The message says what came and how to fix it."""


class InputTypeError(ArtisegError, TypeError):
    """Input of the wrong type (e.g. a list where a tensor is expected)."""


class ConfigError(ArtisegError, ValueError):
    """An unknown or invalid option. The message lists the valid choices."""


class ResultFileError(ArtisegError, OSError):
    """A file that cannot be read, or lacks the keys artiseg needs."""
