"""Argument checks for arrays: shape, dtype and finiteness, with clear messages."""

from __future__ import annotations

import numpy as np

from .errors import NonFiniteError, ShapeError


def as_float_array(value: object, name: str) -> np.ndarray:
    """Return ``value`` as a float64 array, or raise naming ``name``.

    Raises
    ------
    TypeError
        If ``value`` cannot be read as an array of real numbers.
    NonFiniteError
        If it holds NaN or infinity.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected an array of real numbers, got {type(value).__name__} ({exc})") from None
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise NonFiniteError(f"{name}: holds NaN or infinity (first at index {tuple(int(i) for i in bad)})")
    return arr


def check_last_axis(arr: np.ndarray, size: int, name: str) -> np.ndarray:
    """Check that ``arr`` has shape ``(..., size)``."""
    if arr.ndim == 0 or arr.shape[-1] != size:
        raise ShapeError(f"{name}: expected shape (..., {size}), got {arr.shape}")
    return arr


def check_shape(arr: np.ndarray, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    """Check ``arr.shape`` against ``shape``, where ``None`` matches any length."""
    ok = arr.ndim == len(shape) and all(s is None or s == t for s, t in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {arr.shape}")
    return arr
