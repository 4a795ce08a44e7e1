"""ctypes bindings of the compiled ellipsoid geodesic kernel (``_geodesic.c``).

The kernel is plain C built as the extension module
``rd2oc_swarm.manifolds._geodesic`` (so setuptools compiles and installs it);
this module only locates that file and calls its C functions. No numba, no
compile at import: loading costs a ``dlopen``.

Every wrapper takes C-contiguous float64 arrays of shape ``(N, 3)`` (the caller
broadcasts and flattens) and returns new arrays of the same leading length.
"""

from __future__ import annotations

import ctypes

import numpy as np

from .._clib import load

#: Status codes of :func:`log`, as set by the C kernel.
LOG_OK = 0
LOG_CHORD_FAR = 1
LOG_DEGENERATE = 2
LOG_NO_CONVERGENCE = 3
LOG_NOT_MINIMIZING = 4
LOG_TOO_LONG = 5
LOG_FAR = 6  # a lower bound of the distance (:func:`lower_bound`) is already >= log_radius


class GeoParams(ctypes.Structure):
    """Parameters of one ellipsoid, mirroring ``rd2oc_geo_t`` in ``_geodesic.c``.

    Fields
    ------
    A : 3 doubles
        ``1/a^2, 1/b^2, 1/c^2``.
    kappa : double
        Largest principal curvature, ``max(axes) / min(axes)^2``.
    rate : double
        Integration steps per unit of geodesic length.
    log_radius : double
        ``log`` fails for ``|v| >= log_radius`` (and for chords that long).
    tol_rel, tol_abs : double
        Newton accepts ``|Exp(v) - y| <= tol_rel * |y - x| + tol_abs``.
    switch_rel : double
        Quarter-step iterations until ``|Exp(v) - y| <= switch_rel * |y - x|``.
    max_iter : int64
        Newton iterations in all.
    """

    _fields_ = [
        ("A", ctypes.c_double * 3),
        ("kappa", ctypes.c_double),
        ("rate", ctypes.c_double),
        ("log_radius", ctypes.c_double),
        ("tol_rel", ctypes.c_double),
        ("tol_abs", ctypes.c_double),
        ("switch_rel", ctypes.c_double),
        ("max_iter", ctypes.c_int64),
    ]


_PD = ctypes.POINTER(ctypes.c_double)
_PI = ctypes.POINTER(ctypes.c_int32)
_double_at = ctypes.c_double.from_buffer
_int_at = ctypes.c_int32.from_buffer


def _load() -> ctypes.CDLL:
    lib = load("rd2oc_swarm.manifolds._geodesic", "the compiled geodesic kernel")
    P, n, d, i = ctypes.POINTER(GeoParams), ctypes.c_int64, _PD, _PI
    signatures = {
        "rd2oc_geo_steps": ([P, ctypes.c_double], ctypes.c_int64),
        "rd2oc_geo_exp": ([P, n, d, d, d, d], None),
        "rd2oc_geo_exp_transport": ([P, n, d, d, d, d, d], None),
        "rd2oc_geo_exp_jacobi": ([P, n, d, d, d, d, d], None),
        "rd2oc_geo_log": ([P, n, d, d, d, i, i, d], ctypes.c_int64),
        "rd2oc_geo_lower_bound": ([P, n, d, d, d], None),
    }
    for name, (args, res) in signatures.items():
        fn = getattr(lib, name)
        fn.argtypes = args
        fn.restype = res
    return lib


_lib = _load()
_steps = _lib.rd2oc_geo_steps
_exp = _lib.rd2oc_geo_exp
_exp_transport = _lib.rd2oc_geo_exp_transport
_exp_jacobi = _lib.rd2oc_geo_exp_jacobi
_log = _lib.rd2oc_geo_log
_lower_bound = _lib.rd2oc_geo_lower_bound


def _d(a: np.ndarray):
    """Pointer to the first double of ``a`` (C-contiguous float64, non-empty)."""
    try:
        return _double_at(a)  # type: ignore[arg-type]  # fast path: ctypes takes the array's buffer
    except TypeError:  # read-only buffer
        return a.ctypes.data_as(_PD)


def _i(a: np.ndarray):
    return _int_at(a)  # type: ignore[arg-type]  # the array's buffer


def params(
    axes: tuple[float, float, float],
    step_angle: float,
    log_radius: float,
    tol_rel: float,
    tol_abs: float,
    switch_rel: float,
    max_iter: int,
) -> GeoParams:
    """Build the :class:`GeoParams` of the ellipsoid with semi-axes ``axes``.

    ``step_angle`` is the largest ambient turn of a geodesic per integration
    step: ``rate = kappa / step_angle`` steps per unit length.
    """
    p = GeoParams()
    p.A[:] = [1.0 / float(s) ** 2 for s in axes]
    p.kappa = max(axes) / min(axes) ** 2
    p.rate = p.kappa / step_angle
    p.log_radius = log_radius
    p.tol_rel = tol_rel
    p.tol_abs = tol_abs
    p.switch_rel = switch_rel
    p.max_iter = max_iter
    return p


# In every wrapper: ``p`` is a GeoParams; x, v, w, y are C-contiguous float64 (N, 3).


def steps(p: GeoParams, length: float) -> int:
    """Integration steps the kernel takes for a geodesic of ``length``."""
    return int(_steps(ctypes.byref(p), float(length)))


def exp(p: GeoParams, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``Exp_x(v)``, shape ``(N, 3)``."""
    y = np.empty_like(x)
    if len(x):
        _exp(p, len(x), _d(x), _d(v), _d(y), None)
    return y


def exp_velocity(p: GeoParams, x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Exp_x(v), velocity at t = 1)``, each ``(N, 3)``."""
    y = np.empty_like(x)
    vel = np.empty_like(x)
    if len(x):
        _exp(p, len(x), _d(x), _d(v), _d(y), _d(vel))
    return y, vel


def exp_transport(p: GeoParams, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(Exp_x(v), w transported along t -> Exp_x(t v))``, each ``(N, 3)``."""
    y = np.empty_like(x)
    wy = np.empty_like(x)
    if len(x):
        _exp_transport(p, len(x), _d(x), _d(v), _d(w), _d(y), _d(wy))
    return y, wy


def transport(p: GeoParams, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``w`` transported along ``t -> Exp_x(t v)``, ``(N, 3)``."""
    wy = np.empty_like(x)
    if len(x):
        _exp_transport(p, len(x), _d(x), _d(v), _d(w), None, _d(wy))
    return wy


def exp_jacobi(p: GeoParams, x: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(Exp_x(v), velocity at t = 1, m(1))``: ``m(1) |v|`` is the reduced length."""
    y = np.empty_like(x)
    vel = np.empty_like(x)
    m1 = np.empty(len(x))
    if len(x):
        _exp_jacobi(p, len(x), _d(x), _d(v), _d(y), _d(vel), _d(m1))
    return y, vel, m1


def lower_bound(p: GeoParams, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The lower bound of ``dist(x, y)`` behind ``LOG_FAR``, shape ``(N,)``.

    The larger of: the shortest path from ``x`` to ``y`` outside the open
    ball of radius ``s_min`` (the smallest semi-axis) around the centre, which
    the surface never enters; and ``s_min`` times the angle between
    ``x / axes`` and ``y / axes`` (``x -> s_min x / axes`` maps the surface
    onto that sphere and shortens every curve).
    """
    out = np.empty(len(x))
    if len(x):
        _lower_bound(p, len(x), _d(x), _d(y), _d(out))
    return out


def log(p: GeoParams, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Newton shooting for ``Log_x(y)``; returns ``(v, status, n_bad)``.

    ``status`` (int32, shape ``(N,)``) holds a ``LOG_*`` code per pair and
    ``n_bad`` counts the pairs that are not ``LOG_OK``; where a pair failed,
    its row of ``v`` is the last Newton iterate (for messages, not a result).
    """
    v = np.empty_like(x)
    status = np.empty(len(x), dtype=np.int32)
    bad = _log(p, len(x), _d(x), _d(y), _d(v), _i(status), None, None) if len(x) else 0
    return v, status, int(bad)


def log_details(p: GeoParams, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """As :func:`log`, returning ``(v, status, iterations, m1)`` per pair.

    ``iterations`` counts the Newton iterations (each one geodesic solve),
    continuation included; ``m1`` is ``m(1)`` of the answer (reduced length
    over ``|v|``), 1 for ``x == y``.
    """
    v = np.empty_like(x)
    status = np.empty(len(x), dtype=np.int32)
    iters = np.empty(len(x), dtype=np.int32)
    m1 = np.empty(len(x))
    if len(x):
        _log(p, len(x), _d(x), _d(y), _d(v), _i(status), _i(iters), _d(m1))
    return v, status, iters, m1
