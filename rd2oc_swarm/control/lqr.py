"""Finite-horizon LQR of the tangent-space double integrator (paper Section IV).

The local problem at replanning step ``k`` lives on the error state
``y = [e, zeta]`` in ``R^{2d}`` (``e = xi - eta_lin``, ``zeta`` the velocity),
with the exact zero-order-hold dynamics of eq. ``AdBd`` and the discrete cost of
eq. ``discrete_cost``::

    y_{m+1} = A_d y_m + B_d u_m,
    J_d = 1/2 y_T^T Q_f y_T + sum_{m<T} 1/2 (y_m^T Qbar y_m + u_m^T Rbar u_m),
    Qbar = dt diag(alpha I, 0),  Rbar = dt I,  Q_f = diag(w_f alpha I, 0).

Every matrix is ``M_1 kron I_d`` for a 1-D matrix ``M_1``, so the problem is
``d`` identical decoupled 1-D problems: the backward Riccati recursion (eq.
``riccati``) is run on the 2x2 scalar problem and expanded with
:func:`numpy.kron`. The gains depend only on ``(alpha, dt, T, w_f, d)``;
:func:`cached_solution` solves each such key once.

Only numpy is used: agent processes import this module, and ``scipy.linalg``
would cost them about 25 MB of resident memory.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from .._arrays import check_positive_int, check_positive_real
from ..errors import ConfigError

__all__ = [
    "LQRSolution",
    "bench",
    "cached_solution",
    "solve_finite_horizon",
    "zoh_double_integrator",
]

#: Number of distinct ``(alpha, dt, T, w_f, d)`` keys kept by :func:`cached_solution`.
CACHE_SIZE = 128


# ------------------------------------------------------------------ validation
def _validate(
    alpha: object, dt: object, horizon: object, w_f: object, d: object
) -> tuple[float, float, int, float, int]:
    return (
        check_positive_real(alpha, "alpha"),
        check_positive_real(dt, "dt"),
        check_positive_int(horizon, "horizon"),
        check_positive_real(w_f, "w_f", allow_zero=True),
        check_positive_int(d, "d"),
    )


# ------------------------------------------------------------------ model
def zoh_double_integrator(dt: float, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization of the double integrator in ``R^d``.

    Parameters
    ----------
    dt : float
        Sampling step, ``> 0``.
    d : int
        Dimension of position and velocity, ``>= 1``.

    Returns
    -------
    A_d : numpy.ndarray, shape=[2d, 2d]
        ``[[I, dt I], [0, I]]``.
    B_d : numpy.ndarray, shape=[2d, d]
        ``[[dt^2/2 I], [dt I]]``.

    Raises
    ------
    ConfigError
        If ``dt`` is not a finite number ``> 0`` or ``d`` not an integer ``>= 1``.
    """
    dt = check_positive_real(dt, "dt")
    d = check_positive_int(d, "d")
    a1, b1 = _zoh_1d(dt)
    eye = np.eye(d)
    return np.kron(a1, eye), np.kron(b1, eye)


def _zoh_1d(dt: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([[0.5 * dt * dt], [dt]])


def _weights_1d(alpha: float, dt: float, w_f: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Qbar``, ``Rbar``, ``Q_f`` of the 1-D problem: shapes (2, 2), (1, 1), (2, 2)."""
    return np.diag([dt * alpha, 0.0]), np.array([[dt]]), np.diag([w_f * alpha, 0.0])


# ------------------------------------------------------------------ solution
@dataclass(frozen=True, eq=False)
class LQRSolution:
    """Gains and cost-to-go of one finite-horizon LQR problem.

    ``u_m = -K[m] y_m`` is optimal, and ``1/2 y^T P[m] y`` is the optimal cost
    from state ``y`` at step ``m``. The arrays are read-only; equality is
    identity (the instance is shared through :func:`cached_solution`).

    Attributes
    ----------
    K : numpy.ndarray, shape=[T, d, 2d]
        Feedback gains ``K_0 .. K_{T-1}``.
    P : numpy.ndarray, shape=[T+1, 2d, 2d]
        Cost-to-go matrices ``P_0 .. P_T``, with ``P_T = Q_f``.
    horizon : int
        ``T``.
    alpha, dt, w_f : float
        Total target weight, sampling step and terminal weight factor.
    d : int
        Tangent-space dimension.
    """

    K: np.ndarray
    P: np.ndarray
    horizon: int
    alpha: float
    dt: float
    w_f: float
    d: int

    def __post_init__(self) -> None:
        t, d = self.horizon, self.d
        for name, want in (("K", (t, d, 2 * d)), ("P", (t + 1, 2 * d, 2 * d))):
            arr = np.array(getattr(self, name), dtype=np.float64, copy=True)
            if arr.shape != want:
                raise ConfigError(f"LQRSolution.{name}: expected shape {want}, got {arr.shape}")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    @property
    def first_gain(self) -> np.ndarray:
        """``K_0``, the gain the receding-horizon controller applies: shape=[d, 2d] (read-only)."""
        return self.K[0]

    @property
    def first_gain_scalars(self) -> tuple[float, float]:
        """``(k_p, k_v)`` with ``K_0 = [k_p I, k_v I]``.

        With ``y_k = [-eta_lin, v_k]``, ``u_k = -K_0 y_k = k_p eta_lin - k_v v_k``,
        which applies directly to ambient tangent vectors, without a basis.
        """
        return float(self.K[0, 0, 0]), float(self.K[0, 0, self.d])


# ------------------------------------------------------------------ solvers
def solve_finite_horizon(alpha: float, dt: float, horizon: int, w_f: float, d: int) -> LQRSolution:
    """Solve the backward Riccati recursion (eq. ``riccati``) from ``P_T = Q_f``.

    Runs on the 2x2 scalar problem and expands the result with ``kron(., I_d)``.

    Parameters
    ----------
    alpha : float
        Total target weight ``sum_j pi_j``, ``> 0``.
    dt : float
        Sampling step, ``> 0``.
    horizon : int
        Number of steps ``T``, ``>= 1``.
    w_f : float
        Terminal weight factor (``Q_f = diag(w_f alpha I, 0)``), ``>= 0``.
    d : int
        Tangent-space dimension, ``>= 1``.

    Returns
    -------
    LQRSolution
        ``K`` of shape [T, d, 2d] and ``P`` of shape [T+1, 2d, 2d].

    Raises
    ------
    ConfigError
        If an argument is out of range, not finite or of the wrong type.
    """
    alpha, dt, horizon, w_f, d = _validate(alpha, dt, horizon, w_f, d)
    k1, p1 = _recursion_scalar(alpha, dt, horizon, w_f)
    return LQRSolution(_kron_eye(k1, d), _kron_eye(p1, d), horizon, alpha, dt, w_f, d)


def _kron_eye(a: np.ndarray, d: int) -> np.ndarray:
    """``np.kron(a[t], I_d)`` for every ``t``: shape (T, n, m) -> (T, n d, m d).

    Entry ``(i d + p, j d + q)`` of ``kron(a, I_d)`` is ``a[i, j] delta_pq``; the
    broadcast product builds exactly that, several times faster than ``np.kron``.
    """
    t, n, m = a.shape
    eye = np.eye(d)
    return (a[:, :, None, :, None] * eye[None, None, :, None, :]).reshape(t, n * d, m * d)


def _recursion_scalar(alpha: float, dt: float, horizon: int, w_f: float) -> tuple[np.ndarray, np.ndarray]:
    """The 1-D recursion in closed form on floats: ``K`` shape (T, 1, 2), ``P`` shape (T+1, 2, 2).

    ``P = [[p, q], [q, r]]``, ``A_d = [[1, h], [0, 1]]``, ``B_d = [g, h]^T``, ``g = h^2/2``.
    """
    h = dt
    g = 0.5 * h * h
    qbar = h * alpha
    p, q, r = w_f * alpha, 0.0, 0.0
    ks = []
    ps = [(p, q, r)]
    for _ in range(horizon - 1, -1, -1):
        m1 = p * g + q * h  # P B
        m2 = q * g + r * h
        s = h + g * m1 + h * m2  # Rbar + B^T P B
        n1 = m1  # B^T P A
        n2 = m1 * h + m2
        k1, k2 = n1 / s, n2 / s
        p, q, r = (
            qbar + p - n1 * k1,
            p * h + q - n1 * k2,
            (p * h + 2.0 * q) * h + r - n2 * k2,
        )
        ks.append((k1, k2))
        ps.append((p, q, r))
    k_arr = np.array(ks[::-1]).reshape(horizon, 1, 2)
    pqr = np.array(ps[::-1])
    return k_arr, pqr[:, [0, 1, 1, 2]].reshape(horizon + 1, 2, 2)


def _solve_full_matrix(alpha: float, dt: float, horizon: int, w_f: float, d: int) -> LQRSolution:
    """Reference: eq. ``riccati`` on the full 2d x 2d matrices with ``np.linalg.solve``."""
    alpha, dt, horizon, w_f, d = _validate(alpha, dt, horizon, w_f, d)
    a, b = zoh_double_integrator(dt, d)
    qbar1, rbar1, qf1 = _weights_1d(alpha, dt, w_f)
    eye = np.eye(d)
    qbar, rbar = np.kron(qbar1, eye), np.kron(rbar1, eye)
    ks = np.empty((horizon, d, 2 * d))
    ps = np.empty((horizon + 1, 2 * d, 2 * d))
    ps[horizon] = np.kron(qf1, eye)
    for m in range(horizon - 1, -1, -1):
        p_next = ps[m + 1]
        bp = b.T @ p_next
        s = rbar + bp @ b
        k = np.linalg.solve(s, bp @ a)
        p = qbar + a.T @ p_next @ a - (a.T @ p_next @ b) @ k
        ks[m] = k
        ps[m] = 0.5 * (p + p.T)
    return LQRSolution(ks, ps, horizon, alpha, dt, w_f, d)


# ------------------------------------------------------------------ cache
@lru_cache(maxsize=CACHE_SIZE)
def _cached(alpha: float, dt: float, horizon: int, w_f: float, d: int) -> LQRSolution:
    return solve_finite_horizon(alpha, dt, horizon, w_f, d)


def cached_solution(alpha: float, dt: float, horizon: int, w_f: float, d: int) -> LQRSolution:
    """:func:`solve_finite_horizon`, solved once per ``(alpha, dt, T, w_f, d)``.

    Arguments are validated and normalized (``1`` and ``1.0`` are the same key)
    before the lookup; the cache keeps the :data:`CACHE_SIZE` most recent keys.
    ``cached_solution.cache_info()`` and ``cached_solution.cache_clear()``
    are those of :func:`functools.lru_cache`.

    Returns
    -------
    LQRSolution
        The same (immutable) instance for the same key.

    Raises
    ------
    ConfigError
        As :func:`solve_finite_horizon`.
    """
    return _cached(*_validate(alpha, dt, horizon, w_f, d))


cached_solution.cache_info = _cached.cache_info  # type: ignore[attr-defined]
cached_solution.cache_clear = _cached.cache_clear  # type: ignore[attr-defined]


# ------------------------------------------------------------------ benchmark
def bench(
    T: int = 20, d: int = 2, repeats: int = 200, alpha: float = 1.0, dt: float = 0.1, w_f: float = 1.0
) -> dict[str, Any]:
    """Time one Riccati solve, full-matrix reference against the scalar fast path.

    Prints nothing. Each figure is the median over ``repeats`` solves of the
    wall time of one call, validation and result construction included.

    Returns
    -------
    dict
        ``T, d, repeats``, ``full_matrix_us`` and ``fast_us`` (median
        microseconds per solve) and ``speedup`` (their ratio).
    """
    repeats = check_positive_int(repeats, "repeats")
    args = (alpha, dt, T, w_f, d)
    _validate(*args)

    def median_us(fn: Any) -> float:
        fn(*args)
        samples = []
        for _ in range(repeats):
            t0 = time.perf_counter_ns()
            fn(*args)
            samples.append(time.perf_counter_ns() - t0)
        return float(np.median(samples)) / 1e3

    full = median_us(_solve_full_matrix)
    fast = median_us(solve_finite_horizon)
    return {"T": T, "d": d, "repeats": repeats, "full_matrix_us": full, "fast_us": fast, "speedup": full / fast}
