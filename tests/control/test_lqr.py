"""Tests of rd2oc_swarm.control.lqr against independent constructions.

References used here and not taken from the module: the exact ZOH via
``scipy.linalg.expm``, the stationary solution of ``solve_discrete_are``, a
batch least-squares solution of the finite-horizon problem, and a full-matrix
Riccati recursion in Joseph form written in this file.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.control import lqr
from rd2oc_swarm.control.lqr import (
    LQRSolution,
    bench,
    cached_solution,
    solve_finite_horizon,
    zoh_double_integrator,
)
from rd2oc_swarm.errors import ConfigError

SETTINGS = settings(max_examples=15, deadline=None, database=None)

alphas = st.floats(0.2, 5.0)
dts = st.floats(0.02, 0.5)
w_fs = st.floats(0.0, 10.0)
dims = st.integers(1, 3)


# ------------------------------------------------------------ independent references
def reference_zoh(dt: float, d: int) -> tuple[np.ndarray, np.ndarray]:
    """ZOH by the matrix exponential of ``[[A, B], [0, 0]] dt`` (Van Loan)."""
    n = 2 * d
    a = np.zeros((n, n))
    a[:d, d:] = np.eye(d)
    b = np.zeros((n, d))
    b[d:] = np.eye(d)
    aug = np.zeros((n + d, n + d))
    aug[:n, :n] = a
    aug[:n, n:] = b
    e = scipy.linalg.expm(aug * dt)
    return e[:n, :n], e[:n, n:]


def reference_weights(alpha: float, dt: float, w_f: float, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Qbar``, ``Rbar``, ``Q_f`` of the paper, written out block by block."""
    n = 2 * d
    qbar = np.zeros((n, n))
    qbar[:d, :d] = dt * alpha * np.eye(d)
    qf = np.zeros((n, n))
    qf[:d, :d] = w_f * alpha * np.eye(d)
    return qbar, dt * np.eye(d), qf


def joseph_recursion(alpha: float, dt: float, horizon: int, w_f: float, d: int) -> tuple[np.ndarray, np.ndarray]:
    """Full 2d x 2d recursion, with ``P = Q + K^T R K + (A - B K)^T P (A - B K)``."""
    a, b = reference_zoh(dt, d)
    qbar, rbar, qf = reference_weights(alpha, dt, w_f, d)
    ks, ps = [], [qf]
    for _ in range(horizon):
        p = ps[0]
        k = np.linalg.inv(rbar + b.T @ p @ b) @ (b.T @ p @ a)
        acl = a - b @ k
        ps.insert(0, qbar + k.T @ rbar @ k + acl.T @ p @ acl)
        ks.insert(0, k)
    return np.array(ks), np.array(ps)


def batch_least_squares(alpha: float, dt: float, horizon: int, w_f: float, d: int) -> tuple[np.ndarray, np.ndarray]:
    """First-input gain and optimal-cost matrix of the problem as one quadratic program.

    ``Y = Phi y0 + Gamma U`` stacks ``y_0 .. y_T``; the cost is
    ``1/2 Y^T Qblk Y + 1/2 U^T Rblk U``. Its minimizer is ``U = -M y0`` with
    ``M = H^{-1} Gamma^T Qblk Phi``, ``H = Gamma^T Qblk Gamma + Rblk``, and the
    minimum is ``1/2 y0^T (Phi^T Qblk Phi - Phi^T Qblk Gamma M) y0``.
    """
    a, b = reference_zoh(dt, d)
    qbar, rbar, qf = reference_weights(alpha, dt, w_f, d)
    n, t = 2 * d, horizon
    phi = np.zeros(((t + 1) * n, n))
    gamma = np.zeros(((t + 1) * n, t * d))
    for m in range(t + 1):
        phi[m * n : (m + 1) * n] = np.linalg.matrix_power(a, m)
        for j in range(m):
            gamma[m * n : (m + 1) * n, j * d : (j + 1) * d] = np.linalg.matrix_power(a, m - 1 - j) @ b
    qblk = scipy.linalg.block_diag(*([qbar] * t + [qf]))
    rblk = scipy.linalg.block_diag(*([rbar] * t))
    h = gamma.T @ qblk @ gamma + rblk
    m_gain = np.linalg.solve(h, gamma.T @ qblk @ phi)
    p0 = phi.T @ qblk @ phi - phi.T @ qblk @ gamma @ m_gain
    return m_gain[:d], p0


def direct_cost(alpha: float, dt: float, w_f: float, d: int, y0: np.ndarray, gains: np.ndarray) -> float:
    """Roll out ``u_m = -K_m y_m`` from ``y0`` and add up eq. ``discrete_cost``."""
    a, b = reference_zoh(dt, d)
    qbar, rbar, qf = reference_weights(alpha, dt, w_f, d)
    y, cost = y0, 0.0
    for k in gains:
        u = -k @ y
        cost += 0.5 * (y @ qbar @ y + u @ rbar @ u)
        y = a @ y + b @ u
    return cost + 0.5 * y @ qf @ y


# ------------------------------------------------------------ 1. ZOH
@SETTINGS
@given(dt=dts, d=dims)
def test_zoh_equals_matrix_exponential(dt: float, d: int) -> None:
    a_d, b_d = zoh_double_integrator(dt, d)
    a_ref, b_ref = reference_zoh(dt, d)
    assert a_d.shape == (2 * d, 2 * d) and b_d.shape == (2 * d, d)
    np.testing.assert_allclose(a_d, a_ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(b_d, b_ref, rtol=1e-12, atol=1e-14)


# ------------------------------------------------------------ 2. long horizon -> DARE
@SETTINGS
@given(alpha=alphas, dt=dts, w_f=w_fs, d=dims)
def test_long_horizon_converges_to_stationary_riccati(alpha: float, dt: float, w_f: float, d: int) -> None:
    a, b = reference_zoh(dt, d)
    qbar, rbar, _ = reference_weights(alpha, dt, w_f, d)
    p_inf = scipy.linalg.solve_discrete_are(a, b, qbar, rbar)
    k_inf = np.linalg.solve(rbar + b.T @ p_inf @ b, b.T @ p_inf @ a)
    # The recursion's error contracts like rho^(2m), rho the closed-loop spectral radius.
    rho = max(abs(np.linalg.eigvals(a - b @ k_inf)))
    horizon = math.ceil(math.log(1e-14) / (2.0 * math.log(rho))) + 20
    sol = solve_finite_horizon(alpha, dt, horizon, w_f, d)
    np.testing.assert_allclose(sol.P[0], p_inf, rtol=1e-7, atol=1e-9 * np.abs(p_inf).max())
    np.testing.assert_allclose(sol.first_gain, k_inf, rtol=1e-7, atol=1e-9 * np.abs(k_inf).max())


# ------------------------------------------------------------ 3. small T -> batch least squares
@SETTINGS
@given(alpha=alphas, dt=dts, w_f=w_fs, horizon=st.integers(1, 4), d=st.integers(1, 2), seed=st.integers(0, 2**32 - 1))
def test_short_horizon_equals_batch_least_squares(
    alpha: float, dt: float, w_f: float, horizon: int, d: int, seed: int
) -> None:
    sol = solve_finite_horizon(alpha, dt, horizon, w_f, d)
    k0_ref, p0_ref = batch_least_squares(alpha, dt, horizon, w_f, d)
    np.testing.assert_allclose(sol.first_gain, k0_ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(sol.P[0], p0_ref, rtol=1e-8, atol=1e-10)

    y0 = np.random.default_rng(seed).normal(size=2 * d)
    optimal = 0.5 * y0 @ sol.P[0] @ y0
    assert optimal == pytest.approx(0.5 * y0 @ p0_ref @ y0, rel=1e-8, abs=1e-12)
    # The recursion's own gains, rolled out, achieve the cost it predicts.
    assert direct_cost(alpha, dt, w_f, d, y0, sol.K) == pytest.approx(optimal, rel=1e-8, abs=1e-12)


def test_terminal_cost_to_go_is_q_f() -> None:
    alpha, dt, w_f, d = 1.7, 0.1, 3.0, 2
    sol = solve_finite_horizon(alpha, dt, 5, w_f, d)
    np.testing.assert_array_equal(sol.P[-1], reference_weights(alpha, dt, w_f, d)[2])


# ------------------------------------------------------------ 4. d copies of the 1-D problem
@SETTINGS
@given(alpha=alphas, dt=dts, w_f=w_fs, horizon=st.integers(1, 40), d=st.integers(1, 4))
def test_d_dimensional_equals_full_matrix_recursion(alpha: float, dt: float, w_f: float, horizon: int, d: int) -> None:
    k_ref, p_ref = joseph_recursion(alpha, dt, horizon, w_f, d)
    fast = solve_finite_horizon(alpha, dt, horizon, w_f, d)
    full = lqr._solve_full_matrix(alpha, dt, horizon, w_f, d)
    for sol in (fast, full):
        assert sol.K.shape == (horizon, d, 2 * d) and sol.P.shape == (horizon + 1, 2 * d, 2 * d)
        np.testing.assert_allclose(sol.K, k_ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(sol.P, p_ref, rtol=1e-9, atol=1e-12 * np.abs(p_ref).max())

    one = solve_finite_horizon(alpha, dt, horizon, w_f, 1)
    eye = np.eye(d)
    np.testing.assert_allclose(fast.K, np.array([np.kron(k, eye) for k in one.K]), rtol=1e-13, atol=0)
    np.testing.assert_allclose(fast.P, np.array([np.kron(p, eye) for p in one.P]), rtol=1e-13, atol=0)


@SETTINGS
@given(alpha=alphas, dt=dts, w_f=w_fs, d=dims, seed=st.integers(0, 2**32 - 1))
def test_first_gain_scalars_give_the_control_law(alpha: float, dt: float, w_f: float, d: int, seed: int) -> None:
    sol = solve_finite_horizon(alpha, dt, 10, w_f, d)
    k_p, k_v = sol.first_gain_scalars
    rng = np.random.default_rng(seed)
    eta_lin, v = rng.normal(size=d), rng.normal(size=d)
    u_matrix = -sol.first_gain @ np.concatenate([-eta_lin, v])
    np.testing.assert_allclose(k_p * eta_lin - k_v * v, u_matrix, rtol=1e-12, atol=1e-14)
    assert k_p > 0 and k_v > 0


# ------------------------------------------------------------ 5. cache and immutability
def test_cache_returns_same_object_per_key() -> None:
    cached_solution.cache_clear()
    first = cached_solution(1.0, 0.1, 15, 2.0, 2)
    assert cached_solution(1.0, 0.1, 15, 2.0, 2) is first
    assert cached_solution(1, 0.1, 15, 2, 2) is first  # 1 and 1.0 are one key
    info = cached_solution.cache_info()
    assert (info.hits, info.misses) == (2, 1)
    for other in [
        (1.5, 0.1, 15, 2.0, 2),
        (1.0, 0.2, 15, 2.0, 2),
        (1.0, 0.1, 16, 2.0, 2),
        (1.0, 0.1, 15, 3.0, 2),
        (1.0, 0.1, 15, 2.0, 3),
    ]:
        sol = cached_solution(*other)
        assert sol is not first
        assert (sol.alpha, sol.dt, sol.horizon, sol.w_f, sol.d) == other
    assert cached_solution.cache_info().misses == 6
    np.testing.assert_array_equal(first.K, solve_finite_horizon(1.0, 0.1, 15, 2.0, 2).K)


def test_solution_is_read_only() -> None:
    sol = solve_finite_horizon(1.0, 0.1, 5, 1.0, 2)
    with pytest.raises(ValueError, match="read-only"):
        sol.K[0, 0, 0] = 0.0
    with pytest.raises(ValueError, match="read-only"):
        sol.P[...] = 0.0
    with pytest.raises(ValueError, match="read-only"):
        sol.first_gain[0, 0] = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        sol.alpha = 2.0  # type: ignore[misc]


def test_solution_copies_its_arrays() -> None:
    k, p = np.zeros((2, 1, 2)), np.zeros((3, 2, 2))
    sol = LQRSolution(k, p, 2, 1.0, 0.1, 1.0, 1)
    k[...] = 1.0
    assert not sol.K.any()
    assert k.flags.writeable


def test_solution_rejects_wrong_shapes() -> None:
    with pytest.raises(ConfigError, match=r"LQRSolution.K: expected shape \(2, 1, 2\), got \(3, 1, 2\)"):
        LQRSolution(np.zeros((3, 1, 2)), np.zeros((3, 2, 2)), 2, 1.0, 0.1, 1.0, 1)
    with pytest.raises(ConfigError, match=r"LQRSolution.P: expected shape \(3, 4, 4\)"):
        LQRSolution(np.zeros((2, 2, 4)), np.zeros((2, 4, 4)), 2, 1.0, 0.1, 1.0, 2)


# ------------------------------------------------------------ 6. bad input
GOOD = {"alpha": 1.0, "dt": 0.1, "horizon": 10, "w_f": 1.0, "d": 2}


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("alpha", 0.0, r"alpha: expected a finite real number > 0, got 0\.0"),
        ("alpha", -1.0, r"alpha: .*> 0, got -1\.0"),
        ("alpha", float("nan"), r"alpha: .*got nan"),
        ("alpha", float("inf"), r"alpha: .*got inf"),
        ("alpha", "1", r"alpha: .*got '1' \(str\)"),
        ("alpha", None, r"alpha: .*got None"),
        ("dt", 0.0, r"dt: expected a finite real number > 0, got 0\.0"),
        ("dt", -0.1, r"dt: .*got -0\.1"),
        ("dt", float("inf"), r"dt: .*got inf"),
        ("horizon", 0, r"horizon: expected an integer >= 1, got 0"),
        ("horizon", -3, r"horizon: .*got -3"),
        ("horizon", 2.5, r"horizon: .*got 2\.5 \(float\)"),
        ("horizon", 5.0, r"horizon: .*got 5\.0 \(float\)"),
        ("horizon", True, r"horizon: .*got True \(bool\)"),
        ("w_f", -0.5, r"w_f: expected a finite real number >= 0, got -0\.5"),
        ("w_f", float("nan"), r"w_f: .*got nan"),
        ("d", 0, r"d: expected an integer >= 1, got 0"),
        ("d", 1.5, r"d: .*got 1\.5 \(float\)"),
    ],
)
def test_bad_input_raises(name: str, value: object, match: str) -> None:
    kwargs = {**GOOD, name: value}
    for fn in (solve_finite_horizon, cached_solution, lqr._solve_full_matrix):
        with pytest.raises(ConfigError, match=match):
            fn(**kwargs)
    assert issubclass(ConfigError, ValueError)


def test_bad_input_to_zoh_raises() -> None:
    with pytest.raises(ConfigError, match=r"dt: .*got -1\.0"):
        zoh_double_integrator(-1.0, 2)
    with pytest.raises(ConfigError, match=r"d: expected an integer >= 1, got 0"):
        zoh_double_integrator(0.1, 0)


def test_numpy_scalars_are_accepted() -> None:
    sol = solve_finite_horizon(np.float64(1.0), np.float32(0.25), np.int64(3), np.float64(0.0), np.int32(2))
    assert (type(sol.alpha), type(sol.horizon), type(sol.d)) == (float, int, int)
    assert sol.K.shape == (3, 2, 4)


# ------------------------------------------------------------ import cost and benchmark
def test_import_does_not_load_scipy() -> None:
    code = "import sys, rd2oc_swarm.control.lqr; print(sorted(m for m in sys.modules if m.split('.')[0] == 'scipy'))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "[]", f"importing lqr loaded scipy modules: {out.stdout.strip()}"


def test_bench_reports_both_paths() -> None:
    result = bench(T=5, d=2, repeats=3)
    assert {"T", "d", "repeats", "full_matrix_us", "fast_us", "speedup"} <= result.keys()
    assert (result["T"], result["d"], result["repeats"]) == (5, 2, 3)
    assert result["full_matrix_us"] > 0 and result["fast_us"] > 0
