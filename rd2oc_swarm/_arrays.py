"""Argument checks for arrays: shape, dtype and finiteness, with clear messages."""

from __future__ import annotations

import math
import numbers

import numpy as np

from .errors import ConfigError, NonFiniteError, ShapeError


def check_positive_real(value: object, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a float if it is a finite real number > 0 (>= 0 with ``allow_zero``).

    Raises
    ------
    ConfigError
        Naming ``name``, the bound and the value found.
    """
    bound = ">= 0" if allow_zero else "> 0"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ConfigError(f"{name}: expected a finite real number {bound}, got {value!r} ({type(value).__name__})")
    out = float(value)
    if not math.isfinite(out) or out < 0.0 or (out == 0.0 and not allow_zero):
        raise ConfigError(f"{name}: expected a finite real number {bound}, got {out!r}")
    return out


def check_positive_int(value: object, name: str) -> int:
    """Return ``value`` as an int if it is an integer >= 1 (bools refused).

    Raises
    ------
    ConfigError
        Naming ``name`` and the value found.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ConfigError(f"{name}: expected an integer >= 1, got {value!r} ({type(value).__name__})")
    out = int(value)
    if out < 1:
        raise ConfigError(f"{name}: expected an integer >= 1, got {out}")
    return out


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
