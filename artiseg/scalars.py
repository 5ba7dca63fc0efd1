"""Checks of plain numbers (counts, seeds, finite bounds), needing numpy but not torch.

Kept apart from :mod:`artiseg.checks` so that the options (:mod:`artiseg.config`) and the command line's parser can
be imported without torch (``artiseg --help`` in a fraction of a second); :mod:`artiseg.checks` re-exports them.
"""

from __future__ import annotations

import math
import operator

import numpy as np

from .errors import InputError

__all__ = ["SEED_LIMIT", "whole_number", "check_seed", "check_number"]


def whole_number(value: object) -> int | None:
    """``value`` as an int if it is a whole number (any integer, or a float such as 3.0; not a bool, not 1.5 or
    NaN), else None."""
    if isinstance(value, (bool, np.bool_)):
        return None
    try:
        return operator.index(value)  # type: ignore[call-overload]
    except TypeError:
        pass
    if isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer():
        return int(value)
    return None


SEED_LIMIT = 2**63  # seeds lie in [0, SEED_LIMIT): both torch's and numpy's generators take these


def check_seed(value: object, name: str = "seed") -> int:
    """A random seed: a whole number in ``[0, 2^63)`` (:data:`SEED_LIMIT`)."""
    seed = whole_number(value)
    if seed is None or not 0 <= seed < SEED_LIMIT:
        raise InputError(f"{name} must be a whole number in [0, 2^63), got {value!r}")
    return seed


def check_number(value: float, name: str, *, low: float | None = None, strict: bool = False, unit: str = "") -> float:
    """Check a finite number, at least ``low`` (above it with ``strict``); ``unit`` names it in the message."""
    bound = "" if low is None else f" {'>' if strict else '>='} {low:g}"
    try:  # any real scalar: Python, numpy or a one-element tensor; not a bool, not a string
        number = math.nan if isinstance(value, (bool, np.bool_, str, bytes)) else float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError, RuntimeError):
        number = math.nan
    ok = math.isfinite(number)
    if ok and low is not None:
        ok = number > low if strict else number >= low
    if not ok:
        raise InputError(f"{name} must be a finite number{' of ' + unit if unit else ''}{bound}, got {value!r}")
    return number
