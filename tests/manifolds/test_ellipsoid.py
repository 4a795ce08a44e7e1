"""Ellipsoid: exact Riemannian geometry checked against independent references.

References (tests/manifolds/references.py, checked themselves in
test_references.py): Karney's geodesics on spheroids (geographiclib for
``|f| <= 0.02``, pygeodesy's GeodesicExact beyond), an adaptive DOP853 solve
of the ambient geodesic and transport equations (rtol 1e-13) on any
ellipsoid, and closed forms (sphere, principal ellipses, closest point,
curvature, area).

Tolerance: ``TOL * size`` with ``size`` the largest semi-axis, widened by
``|v| / log_radius`` for geodesics longer than ``log_radius`` (errors grow
with the length of the geodesic, in the class and in the reference alike).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from rd2oc_swarm.errors import (
    LogUnavailableError,
    ManifoldError,
    NonFiniteError,
    NotTangentError,
    PointNotOnManifoldError,
    ShapeError,
)
from rd2oc_swarm.manifolds.ellipsoid import Ellipsoid

from . import references as ref

TOL = 1e-10

OBLATE, PROLATE = (1.0, 1.0, 0.99), (1.0, 1.0, 1.01)
SPHEROIDS = [OBLATE, PROLATE]
FLAT_SPHEROIDS = [(1.0, 1.0, 0.7), (1.0, 1.0, 1.3)]
TRIAXIAL = [(3.0, 2.0, 1.0), (1.2, 1.0, 0.8)]
SPHERES = [(1.0, 1.0, 1.0), (2.0, 2.0, 2.0)]
#: Axes not sorted along x, y, z: the class must not assume a >= b >= c.
PERMUTED = [(1.0, 3.0, 2.0), (0.8, 1.0, 1.2)]
SHAPES = SPHEROIDS + FLAT_SPHEROIDS + TRIAXIAL + SPHERES + PERMUTED

seeds = st.integers(0, 2**32 - 1)


def size(axes) -> float:
    return float(max(axes))


def tol(axes, v=None) -> float:
    """``TOL * size``, times ``max(1, |v| / log_radius)`` for long geodesics."""
    stretch = 1.0 if v is None else max(1.0, float(np.max(np.linalg.norm(v, axis=-1))) / ref.log_radius(axes))
    return TOL * size(axes) * stretch


def cases(axes, n, seed, max_frac=0.95, min_frac=0.0):
    """Random points, tangent vectors with lengths uniform in [min, max] * log_radius, and unit tangents."""
    rng = np.random.default_rng(seed)
    x = ref.random_points(axes, n, rng)
    lr = ref.log_radius(axes)
    v = ref.random_tangents(axes, x, rng.uniform(min_frac * lr, max_frac * lr, n), rng)
    w = ref.random_tangents(axes, x, rng.uniform(0.5, 2.0, n), rng)
    return x, v, w


def manifold(axes) -> Ellipsoid:
    return Ellipsoid(*axes)


def shape_id(axes) -> str:
    return "x".join(f"{t:g}" for t in axes)


shapes = pytest.mark.parametrize("axes", SHAPES, ids=shape_id)


# ====================================================================== 1
# Spheroids against Karney's geodesics.
def _spheroid_reference(axes, x, v, w, exact=False):
    a, c = axes[0], axes[2]
    ys, wys = [], []
    for xi, vi, wi in zip(x, v, w):
        y, _, wy = ref.spheroid_exp_transport(a, c, xi, vi, wi[None], exact=exact)
        ys.append(y)
        wys.append(wy[0])
    return np.array(ys), np.array(wys)


@pytest.mark.parametrize("axes", SPHEROIDS, ids=shape_id)
def test_spheroid_exp_and_transport_match_geographiclib(axes):
    M = manifold(axes)
    x, v, w = cases(axes, 40, 1, max_frac=0.95)
    # Also geodesics longer than log_radius: Exp has no length limit.
    xl, vl, wl = cases(axes, 10, 2, min_frac=1.0, max_frac=4.0)
    x, v, w = np.vstack([x, xl]), np.vstack([v, vl]), np.vstack([w, wl])
    y_ref, wy_ref = _spheroid_reference(axes, x, v, w)
    np.testing.assert_allclose(M.exp(x, v), y_ref, rtol=0, atol=tol(axes, v))
    np.testing.assert_allclose(M.transport_along(x, v, w), wy_ref, rtol=0, atol=tol(axes, v) * 2)
    y, wy = M.exp_transport(x, v, w)
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=tol(axes, v))
    np.testing.assert_allclose(wy, wy_ref, rtol=0, atol=tol(axes, v) * 2)


@pytest.mark.parametrize("axes", SPHEROIDS, ids=shape_id)
def test_spheroid_log_dist_and_transport_match_geographiclib(axes):
    M = manifold(axes)
    a, c = axes[0], axes[2]
    x, v, w = cases(axes, 40, 3, max_frac=0.95)
    q = np.array([ref.spheroid_exp_transport(a, c, xi, vi)[0] for xi, vi in zip(x, v)])
    v_ref = np.array([ref.spheroid_log(a, c, xi, qi) for xi, qi in zip(x, q)])
    s_ref = np.linalg.norm(v_ref, axis=-1)
    assert np.all(s_ref < ref.log_radius(axes))
    np.testing.assert_allclose(M.log(x, q), v_ref, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.dist(x, q), s_ref, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.dist(q, x), s_ref, rtol=0, atol=tol(axes))
    _, wq_ref = _spheroid_reference(axes, x, v_ref, w)
    np.testing.assert_allclose(M.transport(x, q, w), wq_ref, rtol=0, atol=2 * tol(axes))


@pytest.mark.parametrize("axes", SPHEROIDS, ids=shape_id)
@pytest.mark.parametrize("pole", [1.0, -1.0], ids=["north", "south"])
def test_spheroid_geodesics_through_the_poles_match_geographiclib(axes, pole):
    M = manifold(axes)
    a, c = axes[0], axes[2]
    rng = np.random.default_rng(4)
    p = np.array([0.0, 0.0, pole * c])
    lr = ref.log_radius(axes)
    v = ref.random_tangents(axes, np.tile(p, (8, 1)), rng.uniform(0.01 * lr, 0.95 * lr, 8), rng)
    w = ref.random_tangents(axes, np.tile(p, (8, 1)), 1.0, rng)
    y_ref, wy_ref = _spheroid_reference(axes, np.tile(p, (8, 1)), v, w)
    np.testing.assert_allclose(M.exp(p, v), y_ref, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.transport_along(p, v, w), wy_ref, rtol=0, atol=2 * tol(axes))
    v_ref = np.array([ref.spheroid_log(a, c, p, yi) for yi in y_ref])
    np.testing.assert_allclose(M.log(p, y_ref), v_ref, rtol=0, atol=tol(axes))
    back_ref = np.array([ref.spheroid_log(a, c, yi, p) for yi in y_ref])
    np.testing.assert_allclose(M.log(y_ref, p), back_ref, rtol=0, atol=tol(axes))


@pytest.mark.parametrize("axes", FLAT_SPHEROIDS, ids=shape_id)
def test_flat_spheroid_geometry_matches_geodesic_exact(axes):
    """|f| = 0.3: geographiclib's series is off by ~4e-7 there, so the exact solver (slow: few cases)."""
    M = manifold(axes)
    a, c = axes[0], axes[2]
    x, v, w = cases(axes, 3, 5, min_frac=0.3, max_frac=0.95)
    y_ref, wy_ref = _spheroid_reference(axes, x, v, w, exact=True)
    np.testing.assert_allclose(M.exp(x, v), y_ref, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.transport_along(x, v, w), wy_ref, rtol=0, atol=2 * tol(axes))
    v_ref = np.array([ref.spheroid_log(a, c, xi, yi, exact=True) for xi, yi in zip(x, y_ref)])
    np.testing.assert_allclose(M.log(x, y_ref), v_ref, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.dist(x, y_ref), np.linalg.norm(v_ref, axis=-1), rtol=0, atol=tol(axes))
    # One geodesic 3x longer than log_radius.
    xl, vl, wl = cases(axes, 1, 6, min_frac=3.0, max_frac=3.0)
    yl_ref, wyl_ref = _spheroid_reference(axes, xl, vl, wl, exact=True)
    y, wy = M.exp_transport(xl, vl, wl)
    np.testing.assert_allclose(y, yl_ref, rtol=0, atol=tol(axes, vl))
    np.testing.assert_allclose(wy, wyl_ref, rtol=0, atol=2 * tol(axes, vl))


@pytest.mark.parametrize("axes", SPHEROIDS, ids=shape_id)
def test_spheroid_log_is_the_shortest_geodesic_or_raises(axes):
    """Pairs with chord < log_radius but possibly dist > log_radius: never a wrong vector."""
    M = manifold(axes)
    a, c = axes[0], axes[2]
    rng = np.random.default_rng(7)
    lr = ref.log_radius(axes)
    x = ref.random_points(axes, 60, rng)
    y = ref.random_points(axes, 60, rng)
    # Half of them near the antipode, where dist crosses log_radius.
    minus = -x[30:]
    y[30:] = ref.ode_exp(axes, minus, ref.random_tangents(axes, minus, rng.uniform(1e-3, 0.1, 30), rng))
    assert np.all(np.linalg.norm(x - y, axis=-1) < lr)
    s_ref = np.array([ref.spheroid_dist(a, c, xi, yi) for xi, yi in zip(x, y)])
    assert np.count_nonzero(s_ref > lr) >= 5 and np.count_nonzero(s_ref < lr) >= 5
    for xi, yi, si in zip(x, y, s_ref):
        try:
            vi = M.log(xi, yi)
        except LogUnavailableError:
            assert si > 0.99 * lr, f"log raised for dist {si:.6f} inside log_radius {lr:.6f}: x={xi!r}, y={yi!r}"
            continue
        assert np.linalg.norm(vi) == pytest.approx(si, abs=tol(axes)), f"x={xi!r}, y={yi!r}"
        np.testing.assert_allclose(ref.spheroid_exp_transport(a, c, xi, vi)[0], yi, atol=tol(axes, vi))


# ====================================================================== 2
# Any ellipsoid against the reference ODE.
ODE_SHAPES = TRIAXIAL + SPHERES + PERMUTED + SPHEROIDS


@pytest.mark.parametrize("axes", ODE_SHAPES, ids=shape_id)
def test_exp_and_transport_match_the_reference_ode(axes):
    M = manifold(axes)
    x, v, w = cases(axes, 25, 11)
    y_ref, wy_ref = ref.ode_exp_transport(axes, x, v, w)
    np.testing.assert_allclose(M.exp(x, v), y_ref, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.transport_along(x, v, w), wy_ref, rtol=0, atol=2 * tol(axes))
    y, wy = M.exp_transport(x, v, w)
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(wy, wy_ref, rtol=0, atol=2 * tol(axes))


@pytest.mark.parametrize("axes", TRIAXIAL + PERMUTED, ids=shape_id)
def test_long_geodesics_stay_accurate(axes):
    """Several times log_radius, up to length 10 on (3, 2, 1)."""
    M = manifold(axes)
    x, v, w = cases(axes, 6, 12, min_frac=1.0, max_frac=4.0)
    x10, v10, w10 = cases(axes, 2, 13)
    v10 *= (10.0 / np.linalg.norm(v10, axis=-1))[:, None]
    x, v, w = np.vstack([x, x10]), np.vstack([v, v10]), np.vstack([w, w10])
    y_ref, wy_ref = ref.ode_exp_transport(axes, x, v, w)
    for i in range(len(x)):
        np.testing.assert_allclose(
            M.exp(x[i], v[i]), y_ref[i], rtol=0, atol=tol(axes, v[i]), err_msg=f"|v|={np.linalg.norm(v[i])}"
        )
        np.testing.assert_allclose(M.transport_along(x[i], v[i], w[i]), wy_ref[i], rtol=0, atol=2 * tol(axes, v[i]))


@pytest.mark.parametrize("axes", ODE_SHAPES, ids=shape_id)
def test_log_recovers_the_velocity_of_short_geodesics(axes):
    """A geodesic shorter than pi/sqrt(K_max) (<= injectivity radius) is the minimizing one."""
    M = manifold(axes)
    x, v, w = cases(axes, 25, 14)
    q, wq_ref = ref.ode_exp_transport(axes, x, v, w)
    np.testing.assert_allclose(M.log(x, q), v, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.dist(x, q), np.linalg.norm(v, axis=-1), rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.dist(q, x), np.linalg.norm(v, axis=-1), rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.transport(x, q, w), wq_ref, rtol=0, atol=2 * tol(axes))


@pytest.mark.parametrize("axes", TRIAXIAL + PERMUTED, ids=shape_id)
def test_triaxial_log_returns_only_geodesics_without_conjugate_points(axes):
    """Random pairs with chord < log_radius, many farther apart than log_radius.

    Where log answers, the reference ODE from ``x`` along the answer ends at
    ``y`` and its Jacobi field ``m`` stays positive on ``(0, 1]`` (a
    minimizing geodesic has no interior conjugate point); if ``|v| <
    log_radius`` that also makes it the minimizer (Klingenberg: the
    injectivity radius is at least ``min(pi/sqrt(K_max), half the shortest
    closed geodesic)``, here ``pi/sqrt(K_max)``).
    """
    M = manifold(axes)
    rng = np.random.default_rng(37)
    lr = ref.log_radius(axes)
    x = ref.random_points(axes, 600, rng)
    y = ref.random_points(axes, 600, rng)
    keep = np.linalg.norm(x - y, axis=-1) < lr
    x, y = x[keep][:40], y[keep][:40]
    answered = 0
    for xi, yi in zip(x, y):
        try:
            vi = M.log(xi, yi)
        except LogUnavailableError:
            continue
        answered += 1
        o = ref.ode_geodesic(axes, xi, vi, jacobi=True)
        np.testing.assert_allclose(o["y"], yi, rtol=0, atol=tol(axes, vi), err_msg=f"x={xi!r}, y={yi!r}")
        assert np.all(o["m"][1:] > 0), f"log returned a geodesic past a conjugate point: x={xi!r}, y={yi!r}, v={vi!r}"
        assert M.dist(yi, xi) == pytest.approx(np.linalg.norm(vi), abs=tol(axes))
    assert answered >= 10


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=seeds, frac=st.floats(0.0, 0.95), k=st.sampled_from(range(len(TRIAXIAL + PERMUTED))))
def test_log_exp_round_trip_and_symmetry(seed, frac, k):
    axes = (TRIAXIAL + PERMUTED)[k]
    M = manifold(axes)
    rng = np.random.default_rng(seed)
    x = ref.random_points(axes, 1, rng)[0]
    v = ref.random_tangents(axes, x, frac * ref.log_radius(axes), rng)
    q = ref.ode_exp(axes, x, v)
    lv = M.log(x, q)
    back = M.log(q, x)
    np.testing.assert_allclose(M.exp(x, lv), q, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(np.linalg.norm(lv), M.dist(x, q), rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.dist(x, q), M.dist(q, x), rtol=0, atol=tol(axes))
    # Log_q(x) is minus the transported Log_x(q) (the geodesic run backwards).
    np.testing.assert_allclose(back, -M.transport(x, q, lv), rtol=0, atol=2 * tol(axes))


@settings(max_examples=25, deadline=None, derandomize=True)
@given(seed=seeds, frac=st.floats(0.0, 0.95), k=st.sampled_from(range(len(ODE_SHAPES))))
def test_transport_is_an_isometry_and_its_inverse_goes_back(seed, frac, k):
    axes = ODE_SHAPES[k]
    M = manifold(axes)
    rng = np.random.default_rng(seed)
    x = ref.random_points(axes, 1, rng)[0]
    v = ref.random_tangents(axes, x, frac * ref.log_radius(axes), rng)
    u, w = ref.random_tangents(axes, np.tile(x, (2, 1)), rng.uniform(0.1, 3.0, 2), rng)
    y = M.exp(x, v)
    tu, tw = M.transport(x, y, np.stack([u, w]))
    np.testing.assert_allclose(tu @ tw, u @ w, rtol=0, atol=1e-10 * max(1.0, np.linalg.norm(u) * np.linalg.norm(w)))
    np.testing.assert_allclose(np.linalg.norm(tw), np.linalg.norm(w), rtol=1e-10)
    assert abs(ref.unit_normal(axes, y) @ tw) < 1e-10 * np.linalg.norm(w)
    np.testing.assert_allclose(M.transport(y, x, tw), w, rtol=0, atol=2e-10 * np.linalg.norm(w))
    # transport_along the geodesic's own velocity gives its end velocity.
    np.testing.assert_allclose(
        M.transport_along(x, v, v), ref.ode_geodesic(axes, x, v)["velocity"], rtol=0, atol=2 * tol(axes)
    )


@pytest.mark.parametrize("axes", [(3.0, 2.0, 1.0), (1.0, 3.0, 2.0)], ids=shape_id)
def test_geodesic_curve_has_length_v_and_restarts_from_any_point(axes):
    M = manifold(axes)
    x, v, _ = cases(axes, 3, 15, min_frac=0.5, max_frac=2.0)
    for xi, vi in zip(x, v):
        # Length of the class's curve t -> Exp(t v), from chords with Richardson extrapolation
        # (truncation ~1e-12 here; the rest is round-off of 800 chords).
        lengths = []
        for n in (400, 800):
            pts = M.exp(xi, np.linspace(0.0, 1.0, n + 1)[:, None] * vi)
            lengths.append(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=-1)))
        assert (4 * lengths[1] - lengths[0]) / 3 == pytest.approx(np.linalg.norm(vi), rel=1e-9)
        # Exp_x((s + t) v) = Exp_{Exp_x(s v)}(t P(s v) v): the velocity is parallel along the geodesic.
        s, t = 0.3, 0.7
        mid = M.exp(xi, s * vi)
        vel = M.transport_along(xi, s * vi, vi)
        np.testing.assert_allclose(M.exp(mid, t * vel), M.exp(xi, vi), rtol=0, atol=tol(axes, vi))


@pytest.mark.parametrize("r", [1.0, 2.0])
def test_sphere_matches_the_closed_forms(r):
    axes = (r, r, r)
    M = manifold(axes)
    assert M.log_radius == pytest.approx(math.pi * r, rel=1e-15)
    x, v, w = cases(axes, 30, 16, max_frac=0.99)
    y = ref.sphere_exp(r, x, v)
    np.testing.assert_allclose(M.exp(x, v), y, rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.log(x, y), ref.sphere_log(r, x, y), rtol=0, atol=tol(axes))
    np.testing.assert_allclose(M.transport_along(x, v, w), ref.sphere_transport(r, x, v, w), rtol=0, atol=2 * tol(axes))
    np.testing.assert_allclose(M.transport(x, y, w), ref.sphere_transport(r, x, v, w), rtol=0, atol=2 * tol(axes))
    np.testing.assert_allclose(M.gaussian_curvature(x), 1 / r**2, rtol=1e-13)
    # A full turn around a great circle comes back.
    vt = v * (2 * math.pi * r / np.linalg.norm(v, axis=-1))[:, None]
    np.testing.assert_allclose(M.exp(x, vt), x, rtol=0, atol=tol(axes, vt))


# ====================================================================== 3
# Special places.
@pytest.mark.parametrize("axes", TRIAXIAL + PERMUTED, ids=shape_id)
def test_poles_and_axis_points(axes):
    M = manifold(axes)
    rng = np.random.default_rng(17)
    lr = ref.log_radius(axes)
    for p in np.vstack([np.diag(axes), -np.diag(axes)]):
        v = ref.random_tangents(axes, np.tile(p, (6, 1)), rng.uniform(0.01 * lr, 0.95 * lr, 6), rng)
        w = ref.random_tangents(axes, np.tile(p, (6, 1)), 1.0, rng)
        q, wq = ref.ode_exp_transport(axes, p, v, w)
        np.testing.assert_allclose(M.exp(p, v), q, rtol=0, atol=tol(axes), err_msg=f"from {p}")
        np.testing.assert_allclose(M.transport_along(p, v, w), wq, rtol=0, atol=2 * tol(axes), err_msg=f"from {p}")
        np.testing.assert_allclose(M.log(p, q), v, rtol=0, atol=tol(axes), err_msg=f"from {p}")
        back = M.log(q, p)
        np.testing.assert_allclose(
            ref.ode_exp(axes, q, back), np.broadcast_to(p, q.shape), rtol=0, atol=tol(axes), err_msg=f"to {p}"
        )
        np.testing.assert_allclose(np.linalg.norm(back, axis=-1), np.linalg.norm(v, axis=-1), rtol=0, atol=tol(axes))


PRINCIPAL = [
    # (start point index i, direction index j, plane normal index k): the ellipse in the plane x_k = 0.
    (0, 2, 1),
    (0, 1, 2),
    (1, 2, 0),
]


@pytest.mark.parametrize("axes", TRIAXIAL + PERMUTED, ids=shape_id)
@pytest.mark.parametrize("i, j, k", PRINCIPAL)
def test_principal_ellipses_are_geodesics(axes, i, j, k):
    """Exp along a principal ellipse by arc length (quadrature); transport keeps the plane normal."""
    M = manifold(axes)
    start = np.zeros(3)
    start[i] = axes[i]
    e_j, e_k = np.eye(3)[j], np.eye(3)[k]
    lr = ref.log_radius(axes)
    s = np.array([0.1, 0.5 * lr, 0.95 * lr, 3.0, 10.0])
    want = np.zeros((len(s), 3))
    for n, si in enumerate(s):
        want[n, i], want[n, j] = ref.ellipse_arc_point(axes[i], axes[j], si)
    v = s[:, None] * e_j
    np.testing.assert_allclose(M.exp(start, v), want, rtol=0, atol=tol(axes, v))
    np.testing.assert_allclose(
        M.transport_along(start, v, e_k), np.broadcast_to(e_k, want.shape), rtol=0, atol=2 * tol(axes, v)
    )
    # Log along the ellipse, from points on it (not only axis points).
    short = s < lr
    mid = np.zeros(3)
    mid[i], mid[j] = ref.ellipse_arc_point(axes[i], axes[j], 0.2)
    # Unit tangent of (p cos t, q sin t) at mid: along (-p sin t, q cos t).
    tangent = np.zeros(3)
    tangent[i], tangent[j] = -axes[i] * mid[j] / axes[j], axes[j] * mid[i] / axes[i]
    tangent /= np.linalg.norm(tangent)
    np.testing.assert_allclose(M.log(mid, start), -0.2 * tangent, rtol=0, atol=tol(axes))
    ahead = np.zeros((len(s), 3))
    for n, si in enumerate(s):
        ahead[n, i], ahead[n, j] = ref.ellipse_arc_point(axes[i], axes[j], 0.2 + si)
    np.testing.assert_allclose(M.log(mid, ahead[short]), s[short, None] * tangent, rtol=0, atol=tol(axes))


@pytest.mark.parametrize("axes", TRIAXIAL, ids=shape_id)
def test_log_from_and_to_umbilics(axes):
    M = manifold(axes)
    rng = np.random.default_rng(18)
    lr = ref.log_radius(axes)
    for u in ref.umbilics(axes):
        lengths = np.concatenate([[1e-6, 1e-3], rng.uniform(0.01 * lr, 0.95 * lr, 8)])
        v = ref.random_tangents(axes, np.tile(u, (10, 1)), lengths, rng)
        q = ref.ode_exp(axes, u, v)
        np.testing.assert_allclose(M.exp(u, v), q, rtol=0, atol=tol(axes))
        np.testing.assert_allclose(M.log(u, q), v, rtol=0, atol=tol(axes))
        back = M.log(q, u)
        np.testing.assert_allclose(np.linalg.norm(back, axis=-1), lengths, rtol=0, atol=tol(axes))
        np.testing.assert_allclose(ref.ode_exp(axes, q, back), np.broadcast_to(u, q.shape), rtol=0, atol=tol(axes))


@pytest.mark.parametrize("axes", TRIAXIAL, ids=shape_id)
def test_log_to_the_opposite_umbilic_raises(axes):
    """Every geodesic from an umbilic meets again at the opposite one: no unique Log.

    On (1.2, 1, 0.8) the chord between them (2.08) is below log_radius (2.09),
    so a chord test alone does not catch it.
    """
    M = manifold(axes)
    u = ref.umbilics(axes)
    for p, q in [(u[0], u[3]), (u[3], u[0]), (u[1], u[2]), (u[2], u[1])]:
        with pytest.raises(LogUnavailableError):
            M.log(p, q)
        with pytest.raises(LogUnavailableError):
            M.dist(p, q)
        with pytest.raises(LogUnavailableError):
            M.transport(p, q, ref.tangent_part(axes, p, np.array([0.0, 1.0, 0.0])))


def test_log_to_the_opposite_pole_of_a_spheroid_raises():
    for axes in SPHEROIDS + FLAT_SPHEROIDS:
        M = manifold(axes)
        with pytest.raises(LogUnavailableError):
            M.log([0.0, 0.0, axes[2]], [0.0, 0.0, -axes[2]])


@shapes
def test_log_between_antipodes_raises(axes):
    """x and -x: the central symmetry maps a minimizing geodesic to a second one."""
    M = manifold(axes)
    x = ref.random_points(axes, 5, np.random.default_rng(19))
    x = np.vstack([x, np.diag(axes)])
    for xi in x:
        with pytest.raises(LogUnavailableError):
            M.log(xi, -xi)


@pytest.mark.parametrize("axes", TRIAXIAL + PERMUTED + [(1.0, 1.0, 1.3)], ids=shape_id)
def test_log_beyond_the_chord_radius_raises(axes):
    M = manifold(axes)
    rng = np.random.default_rng(20)
    x = ref.random_points(axes, 2000, rng)
    y = ref.random_points(axes, 2000, rng)
    far = np.linalg.norm(x - y, axis=-1) >= ref.log_radius(axes)
    assert np.count_nonzero(far) >= 5
    for xi, yi in zip(x[far][:20], y[far][:20]):
        with pytest.raises(LogUnavailableError):
            M.log(xi, yi)
    # One bad pair spoils a batch: no partial result.
    near_y = M.exp(x[:3], ref.random_tangents(axes, x[:3], 0.1, rng))
    with pytest.raises(LogUnavailableError):
        M.log(np.vstack([x[:3], x[far][:1]]), np.vstack([near_y, y[far][:1]]))


@pytest.mark.parametrize("axes", [(3.0, 2.0, 1.0), (1.2, 1.0, 0.8), OBLATE, (1.0, 1.0, 1.0)], ids=shape_id)
def test_non_strict_log_gives_nan_rows_only_where_strict_log_raises(axes):
    M = manifold(axes)
    x, v, _ = cases(axes, 6, 38)
    y = ref.ode_exp(axes, x, v)
    bad = [1, 4]
    y[bad] = -x[bad]  # antipodes: never solvable
    if axes[0] > axes[1] > axes[2]:
        u = ref.umbilics(axes)
        x[2], y[2] = u[0], u[3]
        bad.append(2)
    good = np.setdiff1d(np.arange(6), bad)
    lg = M.log(x, y, strict=False)
    assert lg.shape == (6, 3)
    assert np.all(np.isnan(lg[bad]))
    np.testing.assert_allclose(lg[good], v[good], rtol=0, atol=tol(axes))
    np.testing.assert_allclose(lg[good], M.log(x[good], y[good]), rtol=0, atol=1e-12 * size(axes))
    d = M.dist(x, y, strict=False)
    assert np.all(np.isnan(d[bad]))
    np.testing.assert_allclose(d[good], np.linalg.norm(v[good], axis=-1), rtol=0, atol=tol(axes))
    with pytest.raises(LogUnavailableError):
        M.log(x, y)
    with pytest.raises(LogUnavailableError):
        M.dist(x, y)


@shapes
def test_zero_vectors_and_equal_points_are_exact(axes):
    M = manifold(axes)
    x, v, w = cases(axes, 6, 21)
    v[::2] = 0.0
    y = M.exp(x, v)
    assert np.array_equal(y[::2], x[::2])
    assert np.array_equal(M.exp(x, np.zeros_like(x)), x)
    same = x.copy()
    same[1::2] = y[1::2]
    lg = M.log(x, same)
    assert np.array_equal(lg[::2], np.zeros_like(x[::2]))
    assert np.all(np.isfinite(lg))
    assert np.array_equal(M.dist(x, x), np.zeros(len(x)))
    np.testing.assert_allclose(M.transport(x, x, w), w, rtol=0, atol=1e-15 * size(axes))
    np.testing.assert_allclose(M.transport_along(x, np.zeros_like(x), w), w, rtol=0, atol=1e-15 * size(axes))
    yt, wt = M.exp_transport(x, np.zeros_like(x), w)
    assert np.array_equal(yt, x)
    np.testing.assert_allclose(wt, w, rtol=0, atol=1e-15 * size(axes))


@pytest.mark.parametrize("axes", TRIAXIAL + SPHEROIDS + SPHERES, ids=shape_id)
@pytest.mark.parametrize("length", [1e-30, 1e-12, 1e-8])
def test_tiny_vectors(axes, length):
    M = manifold(axes)
    x, v, w = cases(axes, 8, 22)
    v *= (length / np.linalg.norm(v, axis=-1))[:, None]
    y = M.exp(x, v)
    # Exp_x(v) = x + v + O(K |v|^2).
    np.testing.assert_allclose(y, x + v, rtol=0, atol=1e-15 * size(axes) + 10 * length**2 / size(axes))
    np.testing.assert_allclose(
        M.transport_along(x, v, w), w, rtol=0, atol=1e-14 * size(axes) + 10 * length / size(axes)
    )
    lg = M.log(x, y)
    assert np.all(np.isfinite(lg))
    # y - x carries round-off of order eps |x|: Log can be no better than that.
    np.testing.assert_allclose(lg, v, rtol=0, atol=2e-15 * size(axes) + 10 * length**2 / size(axes))
    np.testing.assert_allclose(
        M.dist(x, y), np.linalg.norm(v, axis=-1), rtol=0, atol=2e-15 * size(axes) + 10 * length**2
    )


@pytest.mark.parametrize("axes", [(3.0, 2.0, 1.0), OBLATE, (1.0, 3.0, 2.0)], ids=shape_id)
def test_a_batch_of_mixed_lengths_equals_the_single_calls(axes):
    M = manifold(axes)
    lr = ref.log_radius(axes)
    lengths = np.array([0.0, 1e-12, 1e-6, 0.01, 0.3 * lr, 0.9 * lr, 2.5 * lr, 10.0])
    rng = np.random.default_rng(23)
    x = ref.random_points(axes, len(lengths), rng)
    v = ref.random_tangents(axes, x, lengths, rng)
    v[0] = 0.0
    w = ref.random_tangents(axes, x, 1.0, rng)
    y, wy = M.exp_transport(x, v, w)
    for i in range(len(x)):
        yi, wyi = M.exp_transport(x[i], v[i], w[i])
        np.testing.assert_allclose(y[i], yi, rtol=0, atol=1e-12 * size(axes), err_msg=f"|v|={lengths[i]}")
        np.testing.assert_allclose(wy[i], wyi, rtol=0, atol=1e-12 * size(axes), err_msg=f"|v|={lengths[i]}")
    y_ref, wy_ref = ref.ode_exp_transport(axes, x, v, w)
    for i in range(len(x)):
        np.testing.assert_allclose(y[i], y_ref[i], rtol=0, atol=tol(axes, v[i]), err_msg=f"|v|={lengths[i]}")
        np.testing.assert_allclose(wy[i], wy_ref[i], rtol=0, atol=2 * tol(axes, v[i]), err_msg=f"|v|={lengths[i]}")
    short = lengths < lr
    q = y_ref[short]
    lg = M.log(x[short], q)
    for i, qi in enumerate(q):
        np.testing.assert_allclose(lg[i], M.log(x[short][i], qi), rtol=0, atol=1e-12 * size(axes))
    np.testing.assert_allclose(lg, v[short], rtol=0, atol=tol(axes))


# ====================================================================== 4
# Broadcasting.
def _loop(f, *args):
    """Apply ``f`` elementwise over the broadcast leading axes of 3-vector arguments."""
    arrs = np.broadcast_arrays(*[np.asarray(a, float) for a in args])
    lead = arrs[0].shape[:-1]
    out = [f(*[a[idx] for a in arrs]) for idx in np.ndindex(*lead)]
    out = np.asarray(out)
    return out.reshape(lead + out.shape[1:])


@pytest.mark.parametrize("axes", [(3.0, 2.0, 1.0), OBLATE], ids=shape_id)
def test_broadcasting_equals_elementwise_calls(axes):
    M = manifold(axes)
    rng = np.random.default_rng(24)
    lr = ref.log_radius(axes)
    x0 = ref.random_points(axes, 1, rng)[0]
    near = lambda p, n: M.exp(
        p, ref.random_tangents(axes, np.broadcast_to(p, (n, 3)).copy(), rng.uniform(0, 0.9 * lr, n), rng)
    )
    atol = 1e-12 * size(axes)
    # One base point against many points, many against one, many against many.
    ys = near(x0, 5)
    for got, args in [(M.log(x0, ys), (x0, ys)), (M.log(ys, x0), (ys, x0))]:
        assert got.shape == (5, 3)
        np.testing.assert_allclose(got, _loop(M.log, *args), rtol=0, atol=atol)
    xs = ref.random_points(axes, 5, rng)
    ys2 = np.array([near(p, 1)[0] for p in xs])
    np.testing.assert_allclose(M.log(xs, ys2), _loop(M.log, xs, ys2), rtol=0, atol=atol)
    np.testing.assert_allclose(M.dist(x0, ys), _loop(M.dist, x0, ys), rtol=0, atol=atol)
    assert M.dist(x0, ys).shape == (5,)
    assert np.shape(M.dist(x0, ys[0])) == ()
    # Extra leading axes: (2, 3, 3), and (2, 1, 3) against (1, 3, 3).
    xa = ref.random_points(axes, 6, rng).reshape(2, 3, 3)
    va = ref.random_tangents(axes, xa, rng.uniform(0, 2 * lr, (2, 3)), rng)
    wa = ref.random_tangents(axes, xa, 1.0, rng)
    ya, wya = M.exp_transport(xa, va, wa)
    assert ya.shape == wya.shape == (2, 3, 3)
    np.testing.assert_allclose(M.exp(xa, va), _loop(M.exp, xa, va), rtol=0, atol=atol)
    np.testing.assert_allclose(ya, _loop(M.exp, xa, va), rtol=0, atol=atol)
    np.testing.assert_allclose(M.transport_along(xa, va, wa), _loop(M.transport_along, xa, va, wa), rtol=0, atol=atol)
    np.testing.assert_allclose(wya, _loop(M.transport_along, xa, va, wa), rtol=0, atol=atol)
    xb = ref.random_points(axes, 2, rng)[:, None, :]
    yb = np.stack([near(p[0], 3) for p in xb])  # (2, 3, 3), each row near xb[i]
    np.testing.assert_allclose(M.log(xb, yb), _loop(M.log, xb, yb), rtol=0, atol=atol)
    assert M.dist(xb, yb).shape == (2, 3)
    c1 = ref.random_points(axes, 1, rng)
    yc = near(c1[0], 3)[None]  # (1, 3, 3)
    xc = np.stack([c1, c1 + 0.0])  # (2, 1, 3)
    assert M.log(xc, yc).shape == (2, 3, 3)
    np.testing.assert_allclose(M.log(xc, yc), _loop(M.log, xc, yc), rtol=0, atol=atol)
    # transport: one base point, many targets, one vector; transport_along: many velocities.
    w0 = ref.random_tangents(axes, x0, 1.0, rng)
    np.testing.assert_allclose(M.transport(x0, ys, w0), _loop(M.transport, x0, ys, w0), rtol=0, atol=atol)
    vs = ref.random_tangents(axes, np.tile(x0, (4, 1)), rng.uniform(0, lr, 4), rng)
    np.testing.assert_allclose(M.transport_along(x0, vs, w0), _loop(M.transport_along, x0, vs, w0), rtol=0, atol=atol)
    np.testing.assert_allclose(M.exp(x0, vs), _loop(M.exp, x0, vs), rtol=0, atol=atol)
    # Point-only methods.
    assert M.gaussian_curvature(xa).shape == (2, 3)
    np.testing.assert_allclose(M.gaussian_curvature(xa), _loop(M.gaussian_curvature, xa), rtol=1e-14)
    assert M.tangent_basis(xa).shape == (2, 3, 2, 3)
    np.testing.assert_allclose(M.tangent_basis(xa), _loop(M.tangent_basis, xa), rtol=0, atol=1e-15)
    assert M.contains(xa).shape == (2, 3)
    assert M.norm(xa, va).shape == (2, 3) and M.inner(xa, va, wa).shape == (2, 3)
    assert M.norm(x0, vs).shape == (4,)


# ====================================================================== 5
# The rest of the contract.
@shapes
def test_contains(axes):
    M = manifold(axes)
    rng = np.random.default_rng(25)
    x = ref.random_points(axes, 10, rng)
    n = ref.unit_normal(axes, x)
    assert M.contains(x).all()
    assert M.contains(x + 1e-10 * n).all()
    assert not M.contains(x + 1e-6 * n).any()
    assert not M.contains(x - 1e-6 * n).any()
    assert M.contains(x + 1e-6 * n, atol=1e-5).all()
    assert not M.contains(np.zeros(3))
    assert not M.contains([np.nan, 0.0, 0.0]) and not M.contains([np.inf, 0.0, 0.0])
    assert M.contains(np.diag(axes)).all() and M.contains(-np.diag(axes)).all()


@shapes
def test_project_is_the_closest_point_near_the_surface(axes):
    M = manifold(axes)
    rng = np.random.default_rng(26)
    x = ref.random_points(axes, 30, rng)
    n = ref.unit_normal(axes, x)
    a, _, c = sorted(axes, reverse=True)
    # Inside, stay within the smallest radius of curvature (c^2/a) so the closest point is x.
    d = rng.uniform(-0.3 * c * c / a, 0.5 * size(axes), 30)
    p = x + d[:, None] * n
    proj = M.project(p)
    assert M.contains(proj).all()
    np.testing.assert_allclose(proj, x, rtol=0, atol=1e-12 * size(axes))
    want = np.array([ref.closest_point(axes, pi) for pi in p])
    np.testing.assert_allclose(proj, want, rtol=0, atol=1e-12 * size(axes))
    # p - proj is along the normal at proj.
    resid = p - proj
    cross = np.cross(resid, ref.unit_normal(axes, proj))
    assert np.all(np.linalg.norm(cross, axis=-1) <= 1e-12 * size(axes))
    # Surface points (including the axis points) stay put.
    on = np.vstack([x, np.diag(axes), -np.diag(axes)])
    np.testing.assert_allclose(M.project(on), on, rtol=0, atol=4e-15 * size(axes))
    # Far and deep points still land on the surface.
    far = np.vstack([1e6 * rng.standard_normal((5, 3)), 1e-3 * rng.standard_normal((5, 3)), x * 0.5])
    assert M.contains(M.project(far)).all()
    assert M.project(p.reshape(3, 10, 3)).shape == (3, 10, 3)


@shapes
def test_to_tangent_is_the_orthogonal_projection(axes):
    M = manifold(axes)
    rng = np.random.default_rng(27)
    x = ref.random_points(axes, 20, rng)
    w = rng.standard_normal((20, 3)) * 3
    t = M.to_tangent(x, w)
    n = ref.unit_normal(axes, x)
    assert np.all(np.abs(np.sum(t * n, axis=-1)) <= 1e-14 * np.linalg.norm(w, axis=-1))
    np.testing.assert_allclose(w - t, np.sum(w * n, axis=-1, keepdims=True) * n, rtol=0, atol=1e-14 * 3)
    np.testing.assert_allclose(M.to_tangent(x, t), t, rtol=0, atol=1e-14 * 3)
    np.testing.assert_allclose(M.to_tangent(x, n), 0.0, atol=1e-15)
    assert M.to_tangent(x[0], w).shape == (20, 3)


@shapes
def test_tangent_basis_is_an_oriented_orthonormal_frame(axes):
    M = manifold(axes)
    rng = np.random.default_rng(28)
    x = np.vstack([ref.random_points(axes, 30, rng), np.diag(axes), -np.diag(axes)])
    if axes[0] > axes[1] > axes[2]:
        x = np.vstack([x, ref.umbilics(axes)])
    e = M.tangent_basis(x)
    assert e.shape == (len(x), 2, 3)
    gram = np.einsum("nik,njk->nij", e, e)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(2), gram.shape), rtol=0, atol=1e-14)
    n = ref.unit_normal(axes, x)
    np.testing.assert_allclose(np.einsum("nik,nk->ni", e, n), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.cross(e[:, 0], e[:, 1]), n, rtol=0, atol=1e-14)
    assert np.array_equal(M.tangent_basis(x), e)
    np.testing.assert_allclose(M.tangent_basis(x[3]), e[3], rtol=0, atol=1e-15)


@shapes
def test_inner_and_norm(axes):
    M = manifold(axes)
    rng = np.random.default_rng(29)
    x = ref.random_points(axes, 10, rng)
    u = ref.random_tangents(axes, x, rng.uniform(0, 3, 10), rng)
    w = ref.random_tangents(axes, x, rng.uniform(0, 3, 10), rng)
    np.testing.assert_allclose(M.inner(x, u, w), np.sum(u * w, axis=-1), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(M.norm(x, u), np.linalg.norm(u, axis=-1), rtol=1e-14)
    np.testing.assert_allclose(M.inner(x, u, u), M.norm(x, u) ** 2, rtol=1e-13)


@shapes
def test_gaussian_curvature_and_its_bound(axes):
    M = manifold(axes)
    rng = np.random.default_rng(30)
    x = ref.random_points(axes, 200, rng)
    k = M.gaussian_curvature(x)
    np.testing.assert_allclose(k, ref.gaussian_curvature(axes, x), rtol=1e-13)
    kmax, kmin = ref.curvature_extremes(axes)
    assert np.all(k <= kmax * (1 + 1e-13)) and np.all(k >= kmin * (1 - 1e-13))
    order = np.argsort(axes)[::-1]  # indices of the largest, middle, smallest axis
    big, small = np.zeros(3), np.zeros(3)
    big[order[0]], small[order[2]] = axes[order[0]], axes[order[2]]
    np.testing.assert_allclose(M.gaussian_curvature(np.stack([big, -big])), kmax, rtol=1e-14)
    np.testing.assert_allclose(M.gaussian_curvature(np.stack([small, -small])), kmin, rtol=1e-14)
    bound = M.curvature_bound()
    assert isinstance(bound, float)
    assert bound >= kmax * (1 - 1e-15)
    assert np.all(bound * (1 + 1e-14) >= k)  # equal on a sphere, up to round-off in K


@shapes
def test_log_radius_is_pi_over_the_root_of_the_largest_curvature(axes):
    M = manifold(axes)
    a, b, c = sorted(axes, reverse=True)
    assert M.log_radius == pytest.approx(math.pi * b * c / a, rel=1e-15)
    assert M.dim == 2 and M.ambient_dim == 3


def _band_counts(axes, pts, u_edges, phi_edges):
    """Counts per cell of ``u = z/c`` and ``phi = atan2(y/b, x/a)``."""
    a, b, c = axes
    u = np.clip(pts[:, 2] / c, -1, 1)
    phi = np.mod(np.arctan2(pts[:, 1] / b, pts[:, 0] / a), 2 * math.pi)
    counts, _, _ = np.histogram2d(u, phi, bins=[u_edges, phi_edges])
    return counts.ravel()


def _chi2(axes, pts):
    u_edges = np.linspace(-1, 1, 5)
    phi_edges = np.linspace(0, 2 * math.pi, 9)
    probs = np.array(
        [
            [ref.area_cell(axes, (u0, u1), (f0, f1)) for f0, f1 in zip(phi_edges[:-1], phi_edges[1:])]
            for u0, u1 in zip(u_edges[:-1], u_edges[1:])
        ]
    ).ravel()
    probs /= ref.surface_area(axes)
    assert probs.sum() == pytest.approx(1.0, rel=1e-9)
    counts = _band_counts(axes, pts, u_edges, phi_edges)
    expected = probs * len(pts)
    return float(np.sum((counts - expected) ** 2 / expected)), len(probs) - 1


@pytest.mark.parametrize("axes", [(3.0, 2.0, 1.0), (1.0, 1.0, 0.7), (1.0, 3.0, 2.0)], ids=shape_id)
def test_random_uniform_is_uniform_in_area(axes):
    """Chi-square over 32 cells (4 bands of z/c by 8 sectors of angle), 20000 points, fixed seed.

    Accepted below the 1e-6 upper quantile of chi-square(31) (83.6), so a
    correct sampler fails with probability 1e-6 for a random seed and never
    for this fixed one; the same test rejects sampling uniform in the sphere
    parameters, which shows it has the power to catch a wrong sampler.
    """
    M = manifold(axes)
    n = 20000
    pts = M.random_uniform(n, np.random.default_rng(31))
    assert pts.shape == (n, 3)
    assert M.contains(pts).all()
    stat, dof = _chi2(axes, pts)
    crit = chi2.isf(1e-6, dof)
    assert stat < crit, f"chi-square {stat:.1f} >= {crit:.1f}"
    rng = np.random.default_rng(32)
    d = rng.standard_normal((n, 3))
    naive = d / np.linalg.norm(d, axis=-1, keepdims=True) * np.asarray(axes)
    assert _chi2(axes, naive)[0] > crit
    # The fraction above z = c/2 against the exact area fraction.
    frac = ref.area_cell(axes, (0.5, 1.0), (0, 2 * math.pi)) / ref.surface_area(axes)
    sd = math.sqrt(frac * (1 - frac) / n)
    assert abs(np.mean(pts[:, 2] > axes[2] / 2) - frac) < 5 * sd


def test_random_uniform_area_estimate_matches_the_elliptic_integral():
    """Monte Carlo: mean of 1/|A x| ... via the divergence theorem, volume = (1/3) integral of x . n dA.

    x . n = 1/|A x| on the ellipsoid, so E[1/|A x|] = 3 V / area with V = 4/3 pi a b c.
    """
    axes = (3.0, 2.0, 1.0)
    M = manifold(axes)
    pts = M.random_uniform(20000, np.random.default_rng(33))
    h = 1.0 / np.linalg.norm(pts / np.square(axes), axis=-1)
    est = 4 * math.pi * np.prod(axes) / h.mean()
    se = est * h.std() / h.mean() / math.sqrt(len(h))
    assert abs(est - 48.8821463025821) < 5 * se


def test_random_uniform_is_reproducible_and_validates():
    M = manifold((3.0, 2.0, 1.0))
    a = M.random_uniform(50, np.random.default_rng(5))
    assert np.array_equal(a, M.random_uniform(50, np.random.default_rng(5)))
    assert M.random_uniform(0, np.random.default_rng(5)).shape == (0, 3)
    with pytest.raises(ValueError, match=names("n")):
        M.random_uniform(-1, np.random.default_rng(5))
    with pytest.raises(TypeError, match=names("rng")):
        M.random_uniform(5, 5)


@pytest.mark.parametrize("axes", [(3.0, 2.0, 1.0), OBLATE], ids=shape_id)
def test_check_false_gives_the_same_results(axes):
    M = manifold(axes)
    x, v, w = cases(axes, 5, 34)
    y = M.exp(x, v)
    assert np.array_equal(M.exp(x, v, check=False), y)
    assert np.array_equal(M.log(x, y, check=False), M.log(x, y))
    assert np.array_equal(M.dist(x, y, check=False), M.dist(x, y))
    assert np.array_equal(M.transport(x, y, w, check=False), M.transport(x, y, w))
    assert np.array_equal(M.transport_along(x, v, w, check=False), M.transport_along(x, v, w))
    for got, want in zip(M.exp_transport(x, v, w, check=False), M.exp_transport(x, v, w)):
        assert np.array_equal(got, want)


# ====================================================================== 6
# Bad input.
def names(arg: str) -> str:
    """A regex for a message that names the argument ``arg`` (``"arg: ..."`` or ``"arg = ..."``)."""
    return rf"(^|[\s(,]){arg}\s*[:=]"


@pytest.mark.parametrize(
    "args, arg",
    [
        ((0.0, 1.0, 1.0), "a"),
        ((1.0, -1.0, 1.0), "b"),
        ((1.0, 1.0, -0.5), "c"),
        ((1.0, 1.0, 0.0), "c"),
        ((math.nan, 1.0, 1.0), "a"),
        ((1.0, math.inf, 1.0), "b"),
        ((1.0, 1.0, -math.inf), "c"),
    ],
)
def test_bad_axes_are_rejected(args, arg):
    with pytest.raises((ManifoldError, NonFiniteError), match=names(arg)):
        Ellipsoid(*args)


def test_bad_points_and_vectors_are_rejected():
    axes = (3.0, 2.0, 1.0)
    M = manifold(axes)
    x, v, w = cases(axes, 4, 35)
    y = M.exp(x, v)
    n = ref.unit_normal(axes, x)
    off = x + 1e-4 * n
    with pytest.raises(PointNotOnManifoldError, match=names("x")):
        M.exp(off, v)
    with pytest.raises(PointNotOnManifoldError, match=names("x")):
        M.log(off, y)
    with pytest.raises(PointNotOnManifoldError, match=names("y")):
        M.log(x, y * 1.01)
    with pytest.raises(PointNotOnManifoldError, match=names("y")):
        M.dist(x, y * 0.99)
    with pytest.raises(PointNotOnManifoldError, match=names("y")):
        M.transport(x, y * 1.01, w)
    with pytest.raises(PointNotOnManifoldError, match=names("x")):
        M.gaussian_curvature(off)
    with pytest.raises(PointNotOnManifoldError, match=names("x")):
        M.tangent_basis(off)
    with pytest.raises(PointNotOnManifoldError, match=names("x")):
        M.exp(np.zeros(3), np.zeros(3))
    bad = x.copy()
    bad[1, 2] = np.nan
    with pytest.raises(NonFiniteError, match=names("x")):
        M.exp(bad, v)
    bad_v = v.copy()
    bad_v[0, 0] = np.inf
    with pytest.raises(NonFiniteError, match=names("v")):
        M.exp(x, bad_v)
    with pytest.raises(NonFiniteError, match=names("y")):
        M.log(x, np.full(3, np.nan))
    with pytest.raises(NonFiniteError, match=names("w")):
        M.transport_along(x, v, np.full((4, 3), -np.inf))
    with pytest.raises(NonFiniteError, match=names("p")):
        M.project([np.nan, 1.0, 1.0])
    with pytest.raises(NotTangentError, match=names("v")):
        M.exp(x, v + 1e-3 * n)
    with pytest.raises(NotTangentError, match=names("v")):
        M.exp_transport(x, n, w)
    with pytest.raises(NotTangentError, match=names("w")):
        M.transport_along(x, v, w + n)
    with pytest.raises(NotTangentError, match=names("w")):
        M.transport(x, y, n)
    with pytest.raises(NotTangentError, match=names("u")):
        M.inner(x, n, w)


@pytest.mark.parametrize(
    "bad", [np.float64(1.0), np.ones(2), np.ones((4, 2)), np.ones((3, 4))], ids=["scalar", "2", "4x2", "3x4"]
)
def test_wrong_shapes_are_rejected(bad):
    axes = (3.0, 2.0, 1.0)
    M = manifold(axes)
    x, v, _ = cases(axes, 1, 36)
    with pytest.raises(ShapeError, match=names("x")):
        M.exp(bad, v[0])
    with pytest.raises(ShapeError, match=names("v")):
        M.exp(x[0], bad)
    with pytest.raises(ShapeError, match=names("y")):
        M.log(x[0], bad)
    with pytest.raises(ShapeError, match=names("x")):
        M.gaussian_curvature(bad)
    with pytest.raises(ShapeError, match=names("p")):
        M.project(bad)
    with pytest.raises(ShapeError, match=names("p")):
        M.contains(bad)
