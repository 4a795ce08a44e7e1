"""Internals of the compiled ellipsoid kernel (rd2oc_swarm/manifolds/_kernel.py, _geodesic.c).

The public contract of Ellipsoid is tested in test_ellipsoid.py; here: the
integrator's order, the step-count rule, batch independence, the settling
onto the surface, and the status codes and iteration counts of Newton
shooting.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.errors import LogUnavailableError
from rd2oc_swarm.manifolds import _kernel as K
from rd2oc_swarm.manifolds.ellipsoid import STEP_ANGLE, Ellipsoid

SHAPES = [(3.0, 2.0, 1.0), (1.0, 1.0, 0.99), (1.0, 3.0, 2.0), (1.0, 1.0, 1.0)]


def shape_id(axes) -> str:
    return "x".join(f"{t:g}" for t in axes)


shapes = pytest.mark.parametrize("axes", SHAPES, ids=shape_id)


def tangent(M: Ellipsoid, x: np.ndarray, lengths, rng: np.random.Generator) -> np.ndarray:
    """Random tangent vectors at ``x`` (N, 3) with the given lengths."""
    w = M.to_tangent(x, rng.standard_normal(x.shape))
    return w * (np.asarray(lengths, float) / np.linalg.norm(w, axis=-1))[:, None]


def params_with(axes, step_angle: float) -> K.GeoParams:
    M = Ellipsoid(*axes)
    return K.params(axes, step_angle, M.log_radius, 1e-13, 1e-14, 1e-7, 40)


def sphere_reference(L: float):
    """Unit sphere, x = e_x, v = L (0, 0.6, 0.8), w = e_z: exact end point, transported w, m(1)."""
    u = np.array([0.0, 0.6, 0.8])
    y = np.array([math.cos(L), 0.0, 0.0]) + math.sin(L) * u
    vel = u * math.cos(L) - np.array([math.sin(L), 0.0, 0.0])
    w = np.array([0.0, 0.0, 1.0])
    wy = w + 0.8 * (vel - u)  # the part of w along the geodesic turns with it
    return y, wy, math.sin(L) / L


def test_the_tableau_gives_an_eighth_order_method():
    """Error against the closed forms on the unit sphere falls like n^-8 with the step count n.

    A mistyped tableau coefficient drops the order (to 7 or less) and fails this.
    """
    L = 20.0
    x = np.array([[1.0, 0.0, 0.0]])
    v = L * np.array([[0.0, 0.6, 0.8]])
    w = np.array([[0.0, 0.0, 1.0]])
    y_ref, wy_ref, m_ref = sphere_reference(L)
    steps, errors = [], {"y": [], "w": [], "m": []}
    for angle in (1.0, 0.7, 0.5, 0.35, 0.25):
        p = params_with((1.0, 1.0, 1.0), angle)
        y, wy = K.exp_transport(p, x, v, w)
        _, _, m1 = K.exp_jacobi(p, x, v)
        steps.append(K.steps(p, L))
        errors["y"].append(np.linalg.norm(y[0] - y_ref))
        errors["w"].append(np.linalg.norm(wy[0] - wy_ref))
        errors["m"].append(abs(m1[0] - m_ref))
    for name, e in errors.items():
        slope = np.polyfit(np.log(steps), np.log(e), 1)[0]
        assert -8.7 < slope < -7.4, f"{name}: error ~ n^{slope:.2f}"


@settings(max_examples=40, deadline=None, derandomize=True)
@given(length=st.floats(0.0, 50.0), k=st.sampled_from(range(len(SHAPES))), scale=st.floats(0.1, 10.0))
def test_step_count_grows_with_length_and_principal_curvature(length, k, scale):
    axes = tuple(scale * a for a in SHAPES[k])
    M = Ellipsoid(*axes)
    kappa = max(axes) / min(axes) ** 2
    rate = M._params.rate
    assert rate == pytest.approx(kappa / STEP_ANGLE, rel=1e-15)
    n = K.steps(M._params, length)
    assert n == max(1, math.ceil(rate * length))
    assert K.steps(M._params, 2 * length + 1.0) > n
    # The same shape, more eccentric: more steps for the same length.
    sharper = Ellipsoid(axes[0], axes[1], axes[2] * 0.5)
    assert K.steps(sharper._params, length) >= n


def test_step_count_is_capped_and_garbage_is_quick():
    M = Ellipsoid(3.0, 2.0, 1.0)
    p = M._params
    assert K.steps(p, 1e300) == K.steps(p, 1e10) == 100_000_000
    assert K.steps(p, math.inf) == K.steps(p, math.nan) == K.steps(p, 0.0) == 1
    # check=False lets NaN through: it comes back as NaN, at once.
    y = M.exp([3.0, 0.0, 0.0], [0.0, math.nan, 0.0], check=False)
    assert np.all(np.isnan(y[1:]))
    assert np.all(np.isnan(M.log([3.0, 0.0, 0.0], [math.nan, 0.0, 0.0], check=False, strict=False)))


@shapes
def test_a_result_does_not_depend_on_its_batch(axes):
    """Bit for bit: single calls (scalar path), batches (lanes) in any order."""
    M = Ellipsoid(*axes)
    rng = np.random.default_rng(1)
    n = 11
    x = M.random_uniform(n, rng)
    v = tangent(M, x, rng.uniform(0, 2 * M.log_radius, n), rng)
    v[3] = 0.0
    w = tangent(M, x, np.ones(n), rng)
    y = M.exp(x, v)
    q = M.exp(x, tangent(M, x, rng.uniform(0, 0.9 * M.log_radius, n), rng))
    q[5] = x[5]
    perm = rng.permutation(n)
    batch = {
        "exp": K.exp(M._params, x, v),
        "exp_transport": np.hstack(K.exp_transport(M._params, x, v, w)),
        "jacobi": np.hstack([a.reshape(n, -1) for a in K.exp_jacobi(M._params, x, v)]),
        "log": K.log(M._params, x, q)[0],
    }
    calls = {
        "exp": lambda s: K.exp(M._params, x[s], v[s]),
        "exp_transport": lambda s: np.hstack(K.exp_transport(M._params, x[s], v[s], w[s])),
        "jacobi": lambda s: np.hstack([a.reshape(len(x[s]), -1) for a in K.exp_jacobi(M._params, x[s], v[s])]),
        "log": lambda s: K.log(M._params, x[s], q[s])[0],
    }
    for name, call in calls.items():
        singles = np.vstack([call(slice(i, i + 1)) for i in range(n)])
        assert np.array_equal(singles, batch[name]), name
        assert np.array_equal(call(perm), batch[name][perm]), name
    assert np.array_equal(K.exp(M._params, x, v), y)


def test_read_only_and_empty_arrays_are_accepted():
    M = Ellipsoid(3.0, 2.0, 1.0)
    rng = np.random.default_rng(2)
    x = M.random_uniform(4, rng)
    v = tangent(M, x, [0.1, 0.5, 1.0, 2.0], rng)
    want = K.exp(M._params, x, v)
    x.flags.writeable = False
    v.flags.writeable = False
    assert np.array_equal(K.exp(M._params, x, v), want)
    empty = np.empty((0, 3))
    assert K.exp(M._params, empty, empty).shape == (0, 3)
    v0, status, bad = K.log(M._params, empty, empty)
    assert v0.shape == (0, 3) and status.shape == (0,) and bad == 0


@shapes
def test_the_end_state_is_settled_onto_the_surface(axes):
    M = Ellipsoid(*axes)
    rng = np.random.default_rng(3)
    x = M.random_uniform(50, rng)
    v = tangent(M, x, rng.uniform(0, 10 * max(axes), 50), rng)
    w = tangent(M, x, np.ones(50), rng)
    y, vel = K.exp_velocity(M._params, x, v)
    _, wy = K.exp_transport(M._params, x, v, w)
    assert np.all(M._distance_off(y) <= 2e-16 * max(axes))
    assert np.all(np.abs(M._normal_component(y, vel)) <= 1e-15 * np.linalg.norm(v, axis=-1))
    assert np.all(np.abs(M._normal_component(y, wy)) <= 1e-15)
    # The speed and the transported length are conserved by the flow itself.
    np.testing.assert_allclose(np.linalg.norm(vel, axis=-1), np.linalg.norm(v, axis=-1), rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(wy, axis=-1), 1.0, rtol=1e-12)


@pytest.mark.parametrize("r", [0.5, 1.0, 3.0])
def test_reduced_length_on_a_sphere(r):
    """m(1) = sin(L / r) / (L / r): positive before the antipode, negative after."""
    M = Ellipsoid(r, r, r)
    rng = np.random.default_rng(4)
    lengths = r * np.array([1e-6, 0.5, 2.0, 3.0, 4.0, 6.0])
    x = M.random_uniform(len(lengths), rng)
    v = tangent(M, x, lengths, rng)
    _, _, m1 = K.exp_jacobi(M._params, x, v)
    np.testing.assert_allclose(m1, np.sin(lengths / r) / (lengths / r), rtol=0, atol=1e-12)


def test_log_status_codes():
    M = Ellipsoid(3.0, 2.0, 1.0)
    rng = np.random.default_rng(5)
    x = M.random_uniform(3, rng)
    near = M.exp(x, tangent(M, x, [0.3, 1.0, 1.9], rng))
    # x == y; chord beyond log_radius; the two poles of the shortest axis (chord 2 <
    # log_radius 2.09, normal to the surface); far side of the c-pole (chord < log_radius,
    # distance at least pi c > log_radius: x / axes and y / axes are opposite); three
    # solvable pairs.
    pole = np.array([0.0, 0.0, 1.0])
    off_pole = M.project(np.array([0.2, 0.1, 1.0]))
    xs = np.vstack([x[0], [3.0, 0.0, 0.0], pole, off_pole, x])
    ys = np.vstack([x[0], [-3.0, 0.0, 0.0], -pole, -off_pole, near])
    assert np.linalg.norm(off_pole * 2) < M.log_radius
    v, status, iters, m1 = K.log_details(M._params, xs, ys)
    assert status[0] == K.LOG_OK and iters[0] == 0 and np.array_equal(v[0], np.zeros(3))
    assert status[1] == K.LOG_CHORD_FAR and iters[1] == 0
    assert status[2] == K.LOG_DEGENERATE and iters[2] == 0
    assert status[3] == K.LOG_FAR and iters[3] == 0
    assert np.all(status[4:] == K.LOG_OK)
    assert np.all((iters[4:] >= 1) & (iters[4:] <= 8))
    assert np.all(m1[4:] > 0) and np.all(np.linalg.norm(v[4:], axis=-1) < M.log_radius)
    _, status2, bad = K.log(M._params, xs, ys)
    assert np.array_equal(status2, status) and bad == 3


@pytest.mark.parametrize(
    "x, y, reason",
    [
        ([3.0, 0.0, 0.0], [-3.0, 0.0, 0.0], r"the chord \|y - x\| = 6 is already at least log_radius"),
        ([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], r"y - x \(chord 2\) is normal to the surface at x"),
        # (0, 2 sin t, cos t) and its mirror through the xy-plane, t = 0.1: chord 2 cos t = 1.99
        # < 2.09, and x / axes, y / axes are pi - 2t apart, so the distance is at least 2.94.
        (
            [0.0, 2 * math.sin(0.1), math.cos(0.1)],
            [0.0, 2 * math.sin(0.1), -math.cos(0.1)],
            r"the distance is at least 2\.94\d* \(a lower bound from the inscribed sphere\)",
        ),
    ],
)
def test_log_errors_say_why_and_where(x, y, reason):
    M = Ellipsoid(3.0, 2.0, 1.0)
    ok = np.array([3.0, 0.0, 0.0])
    with pytest.raises(
        LogUnavailableError, match=r"^y: no exact log on Ellipsoid\(a=3, b=2, c=1\) at index \(1,\): " + reason
    ):
        M.log(np.stack([ok, x]), np.stack([ok, y]))
    with pytest.raises(LogUnavailableError, match=r"at index \(\): " + reason):
        M.log(x, y)


def test_log_error_counts_the_failed_pairs():
    M = Ellipsoid(3.0, 2.0, 1.0)
    x = np.array([[3.0, 0.0, 0.0]] * 3)
    with pytest.raises(LogUnavailableError, match=r"\(3 of 3 pairs failed\)"):
        M.log(x, -x)


@pytest.mark.parametrize("axes", [(3.0, 2.0, 1.0), (1.0, 1.0, 0.99), (1.2, 1.0, 0.8)], ids=shape_id)
def test_newton_converges_in_a_few_iterations_inside_the_radius(axes):
    M = Ellipsoid(*axes)
    rng = np.random.default_rng(6)
    n = 300
    x = M.random_uniform(n, rng)
    v = tangent(M, x, rng.uniform(0.0, 0.9 * M.log_radius, n), rng)
    y = M.exp(x, v)
    got, status, iters, m1 = K.log_details(M._params, x, y)
    assert np.all(status == K.LOG_OK)
    assert np.all(m1 > 0)
    np.testing.assert_allclose(got, v, rtol=0, atol=1e-11 * max(axes))
    assert np.mean(iters) <= 6.0 and np.median(iters) <= 5


@pytest.mark.parametrize(
    "axes, rel",
    [
        pytest.param(a, r, id=shape_id(a))
        for a, r in [((1.0, 1.0, 0.99), 1e-12), ((1.0, 1.0, 0.7), 1e-5), ((1.0, 1.0, 1.3), 1e-5)]
    ],
)
def test_the_far_test_uses_a_true_lower_bound_of_the_distance(axes, rel):
    """Against Karney's distances: chord <= bound <= dist, and LOG_FAR only beyond log_radius.

    Pairs with chord < log_radius, half of them near antipodal, where the bound matters.
    geographiclib's series (``rel``: about 4e-7 off at |f| = 0.3) is close enough for a bound;
    pygeodesy's GeodesicExact returns distances below the chord for some near-antipodal
    pairs on the prolate (1, 1, 1.3), so it is not used here.
    """
    from . import references as ref

    M = Ellipsoid(*axes)
    rng = np.random.default_rng(41)
    x = M.random_uniform(400, rng)
    y = M.random_uniform(400, rng)
    y[200:] = M.project(-x[200:] + 0.4 * rng.standard_normal((200, 3)))
    keep = np.linalg.norm(x - y, axis=1) < M.log_radius
    x, y = x[keep], y[keep]
    dist = np.array([ref.spheroid_dist(axes[0], axes[2], p, q) for p, q in zip(x, y)])
    bound = K.lower_bound(M._params, x, y)
    chord = np.linalg.norm(x - y, axis=1)
    assert np.all(bound >= chord - 1e-15)
    assert np.all(bound <= dist * (1 + rel) + 1e-12)
    _, status, bad = K.log(M._params, x, y)
    far = status == K.LOG_FAR
    assert np.all(dist[far] >= M.log_radius * (1 - rel))
    assert np.all(status[dist < M.log_radius * (1 - max(rel, 1e-9))] == K.LOG_OK)
    if axes != (1.0, 1.0, 0.99):  # near a sphere the bound is close to the distance: no far pairs
        assert np.count_nonzero(far) >= 5
        # and it does not catch every pair beyond the radius: those still go through Newton
        assert np.count_nonzero(~far & (status != K.LOG_OK)) >= 1


@pytest.mark.parametrize("axes", [(3.0, 2.0, 1.0), (1.2, 1.0, 0.8), (1.0, 3.0, 2.0)], ids=shape_id)
def test_the_lower_bound_is_below_every_solved_distance(axes):
    M = Ellipsoid(*axes)
    rng = np.random.default_rng(42)
    x = M.random_uniform(600, rng)
    y = M.random_uniform(600, rng)
    keep = np.linalg.norm(x - y, axis=1) < M.log_radius
    x, y = x[keep], y[keep]
    v, status, bad = K.log(M._params, x, y)
    ok = status == K.LOG_OK
    assert 0 < bad < len(x) and np.count_nonzero(status == K.LOG_FAR) >= 5
    np.testing.assert_allclose(M.exp(x[ok], v[ok]), y[ok], rtol=0, atol=1e-10 * max(axes))
    bound = K.lower_bound(M._params, x[ok], y[ok])
    assert np.all(bound <= np.linalg.norm(v[ok], axis=1) * (1 + 1e-12))
