"""Checks on what the shield is handed: numbers it can solve with, or a hold."""

from __future__ import annotations

import numpy as np


def as_floats(value) -> np.ndarray | None:
    """A float array, or None where the value is not numeric at all (strings, ragged lists)."""
    try:
        return np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):  # OverflowError: a Python int past float range
        return None


def bounds_pair(bounds) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(lower, upper) from a target-bounds argument, or (None, None) when it is not a pair."""
    try:
        lo, hi = bounds
    except (TypeError, ValueError):
        return None, None
    return as_floats(lo), as_floats(hi)


def finite_rows(values, shape: tuple[int, ...], bound: float) -> bool:
    """An optional per-hazard input: absent, or of `shape`, finite and below `bound` in size."""
    if values is None:
        return True
    arr = as_floats(values)
    return arr is not None and arr.shape == shape and bool(np.all(np.abs(arr) < bound))
