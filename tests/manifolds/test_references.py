"""The reference geometry of tests/manifolds/references.py, checked against closed forms and each other.

A bug in a reference could hide a bug in the class under test, so each
reference is checked here against a different, independent one.
"""

import math

import numpy as np
import pytest

from . import references as ref

SEED = 20240611


def test_ode_matches_the_sphere_closed_forms():
    rng = np.random.default_rng(SEED)
    for r in (1.0, 2.0):
        axes = (r, r, r)
        x = ref.random_points(axes, 6, rng)
        v = ref.random_tangents(axes, x, rng.uniform(0.0, 3.0 * r, 6), rng)
        w = ref.random_tangents(axes, x, 1.0, rng)
        y, wy = ref.ode_exp_transport(axes, x, v, w)
        np.testing.assert_allclose(y, ref.sphere_exp(r, x, v), rtol=0, atol=1e-12 * r)
        np.testing.assert_allclose(wy, ref.sphere_transport(r, x, v, w), rtol=0, atol=1e-12)


def test_sphere_log_inverts_sphere_exp():
    rng = np.random.default_rng(SEED)
    for r in (1.0, 2.0):
        x = ref.random_points((r, r, r), 20, rng)
        v = ref.random_tangents((r, r, r), x, rng.uniform(0.0, 0.99 * math.pi * r, 20), rng)
        np.testing.assert_allclose(ref.sphere_log(r, x, ref.sphere_exp(r, x, v)), v, atol=1e-12 * r)


@pytest.mark.parametrize("a, c", [(1.0, 0.99), (1.0, 1.01)])
def test_karney_spheroid_conversions_match_the_ode(a, c):
    """geographiclib (through our conversions) against the ODE: checks both."""
    rng = np.random.default_rng(SEED)
    axes = (a, a, c)
    x = ref.random_points(axes, 5, rng)
    v = ref.random_tangents(axes, x, rng.uniform(0.0, 3.0, 5), rng)
    w = ref.random_tangents(axes, x, 1.0, rng)
    for xi, vi, wi in zip(x, v, w):
        y, vel, wy = ref.spheroid_exp_transport(a, c, xi, vi, wi[None])
        o = ref.ode_geodesic(axes, xi, vi, wi[None])
        np.testing.assert_allclose(y, o["y"], atol=1e-12)
        np.testing.assert_allclose(vel, o["velocity"], atol=1e-12)
        np.testing.assert_allclose(wy[0], o["ws"][0], atol=1e-12)


def test_karney_on_a_sphere_matches_the_closed_forms_including_poles():
    rng = np.random.default_rng(SEED)
    x = np.vstack([ref.random_points((1, 1, 1), 6, rng), [[0, 0, 1.0], [0, 0, -1.0]]])
    v = ref.random_tangents((1, 1, 1), x, rng.uniform(0.0, 3.0, 8), rng)
    for xi, vi in zip(x, v):
        y, vel, _ = ref.spheroid_exp_transport(1.0, 1.0, xi, vi)
        np.testing.assert_allclose(y, ref.sphere_exp(1.0, xi, vi), atol=1e-13)
        np.testing.assert_allclose(ref.spheroid_log(1.0, 1.0, xi, y), vi, atol=1e-12)


@pytest.mark.parametrize("a, c", [(1.0, 0.7), (1.0, 1.3)])
def test_exact_spheroid_solver_matches_the_ode(a, c):
    rng = np.random.default_rng(SEED)
    axes = (a, a, c)
    x = ref.random_points(axes, 2, rng)
    v = ref.random_tangents(axes, x, [1.0, 2.0], rng)
    w = ref.random_tangents(axes, x, 1.0, rng)
    for xi, vi, wi in zip(x, v, w):
        y, _, wy = ref.spheroid_exp_transport(a, c, xi, vi, wi[None], exact=True)
        o = ref.ode_geodesic(axes, xi, vi, wi[None])
        np.testing.assert_allclose(y, o["y"], atol=1e-12)
        np.testing.assert_allclose(wy[0], o["ws"][0], atol=1e-12)
        np.testing.assert_allclose(ref.spheroid_log(a, c, xi, y, exact=True), vi, atol=1e-11)


def test_ode_keeps_length_and_points_on_the_surface():
    rng = np.random.default_rng(SEED)
    axes = (3.0, 2.0, 1.0)
    x = ref.random_points(axes, 3, rng)
    v = ref.random_tangents(axes, x, [1.0, 4.0, 10.0], rng)
    for xi, vi in zip(x, v):
        o = ref.ode_geodesic(axes, xi, vi)
        assert abs(np.sum(o["y"] ** 2 / np.square(axes)) - 1) < 1e-12
        assert o["length"] == pytest.approx(np.linalg.norm(vi), rel=1e-12)
        assert np.linalg.norm(o["velocity"]) == pytest.approx(np.linalg.norm(vi), rel=1e-12)


def test_ode_jacobi_field_is_sin_on_the_unit_sphere():
    t = np.linspace(0, 1, 11)
    o = ref.ode_geodesic((1, 1, 1), [1.0, 0, 0], [0, 2.5, 0], jacobi=True, t_eval=t)
    # m(t) with m'(0) = 1 on t in [0, 1] for |v| = 2.5: sin(2.5 t) / 2.5.
    np.testing.assert_allclose(o["m"], np.sin(2.5 * t) / 2.5, atol=1e-12)


def test_principal_ellipse_arc_matches_the_ode():
    axes = (3.0, 2.0, 1.0)
    for s in (0.5, 2.0, 7.0, 20.0):
        px, pz = ref.ellipse_arc_point(3.0, 1.0, s)
        o = ref.ode_geodesic(axes, [3.0, 0, 0], [0, 0, s])
        np.testing.assert_allclose(o["y"], [px, 0.0, pz], atol=1e-11)


def test_closest_point_satisfies_the_normal_condition():
    rng = np.random.default_rng(SEED)
    axes = (3.0, 2.0, 1.0)
    base = ref.random_points(axes, 20, rng)
    p = base + rng.uniform(-0.3, 0.3, (20, 1)) * ref.unit_normal(axes, base)
    for pi, bi in zip(p, base):
        q = ref.closest_point(axes, pi)
        assert abs(np.sum(q**2 / np.square(axes)) - 1) < 1e-14
        np.testing.assert_allclose(q, bi, atol=1e-12)


def test_area_cells_add_up_to_the_elliptic_integral_area():
    axes = (3.0, 2.0, 1.0)
    assert ref.surface_area(axes) == pytest.approx(48.8821463025821, rel=1e-13)
    total = sum(ref.area_cell(axes, (u0, u0 + 0.5), (0, 2 * math.pi)) for u0 in (-1.0, -0.5, 0.0, 0.5))
    assert total == pytest.approx(48.8821463025821, rel=1e-10)
    # Sphere: the zone between two heights has area 2 pi r h (Archimedes).
    assert ref.area_cell((2, 2, 2), (0.1, 0.6), (0, math.pi)) == pytest.approx(0.5 * 2 * math.pi * 2 * 1.0, rel=1e-12)


def test_umbilics_have_equal_principal_curvatures():
    """At an umbilic the Weingarten map is a multiple of the identity."""
    axes = np.array([3.0, 2.0, 1.0])
    for u in ref.umbilics(axes):
        n = ref.unit_normal(axes, u)
        grad = u / axes**2
        # Second fundamental form of the level set restricted to the tangent plane.
        hess = np.diag(1 / axes**2) / np.linalg.norm(grad)
        t0 = ref.tangent_part(axes, u, np.array([0.0, 1.0, 0.0]))
        t0 /= np.linalg.norm(t0)
        t1 = np.cross(n, t0)
        ii = np.array([[t0 @ hess @ t0, t0 @ hess @ t1], [t1 @ hess @ t0, t1 @ hess @ t1]])
        np.testing.assert_allclose(ii, ii[0, 0] * np.eye(2), atol=1e-14)
        assert ii[0, 0] ** 2 == pytest.approx(ref.gaussian_curvature(axes, u), rel=1e-13)
