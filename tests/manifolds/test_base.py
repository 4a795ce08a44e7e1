"""The shared plumbing of Manifold (base.py): argument checks and the generic non-strict log.

The checks have fast paths (float64 arrays taken as they are, single points
in Python floats, the relative normal component computed only where the
absolute one exceeds the tolerance); these tests hold them to the plain checks
written out here: ``np.asarray``, ``np.isfinite``, the distance off the
manifold and the relative normal component computed with numpy for the whole
batch.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.errors import (
    LogUnavailableError,
    NonFiniteError,
    NotTangentError,
    PointNotOnManifoldError,
    ShapeError,
)
from rd2oc_swarm.manifolds import Ellipsoid, Euclidean, Sphere
from rd2oc_swarm.manifolds.base import POINT_ATOL, TANGENT_ATOL

MANIFOLDS = [Euclidean(3), Sphere(1.5), Ellipsoid(3.0, 2.0, 1.0), Ellipsoid(1.0, 1.0, 0.7)]
seeds = st.integers(0, 2**32 - 1)


def distance_off(M, x):
    """Distance off the manifold, plainly (first order for the ellipsoid)."""
    x = np.asarray(x, float)
    if isinstance(M, Euclidean):
        return np.zeros(x.shape[:-1])
    if isinstance(M, Sphere):
        return np.abs(np.linalg.norm(x, axis=-1) - M.radius)
    A = 1.0 / M.axes**2
    return np.abs(np.sum(A * x * x, axis=-1) - 1.0) / (2.0 * np.linalg.norm(A * x, axis=-1))


def relative_normal(M, x, w):
    """|normal component of w| / max(1, |w|), plainly."""
    x, w = np.asarray(x, float), np.asarray(w, float)
    if isinstance(M, Euclidean):
        n = np.zeros(np.broadcast_shapes(x.shape, w.shape))
    elif isinstance(M, Sphere):
        n = x / np.linalg.norm(x, axis=-1, keepdims=True)
    else:
        g = x / M.axes**2
        n = g / np.linalg.norm(g, axis=-1, keepdims=True)
    return np.abs(np.sum(n * w, axis=-1)) / np.maximum(1.0, np.linalg.norm(w, axis=-1))


def plain_point_check(M, value):
    """The error class the checks of a point must raise for ``value``, or None."""
    arr = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(arr)):
        return NonFiniteError
    if arr.ndim == 0 or arr.shape[-1] != 3:
        return ShapeError
    if np.any(distance_off(M, arr) > POINT_ATOL):
        return PointNotOnManifoldError
    return None


def spoiled(M, rng, n, kind):
    """n points of M, spoiled by ``kind``."""
    x = M.random_uniform(n, rng)
    i = rng.integers(n)
    if kind == "off":
        x[i] *= 1.0 + rng.choice([1e-9, 1e-5])
    elif kind == "nearly":  # off by less than the tolerance
        x *= 1.0 + 1e-10
    elif kind in ("nan", "inf"):
        x[i, rng.integers(3)] = np.nan if kind == "nan" else -np.inf
    return x


def as_input(x, form):
    """``x`` as a list, float32, a strided view or itself."""
    if form == "list":
        return x.tolist()
    if form == "float32":
        return x.astype(np.float32)
    if form == "strided":
        wide = np.zeros(x.shape[:-1] + (6,))
        wide[..., ::2] = x
        return wide[..., ::2]
    return x


forms = st.sampled_from(["array", "list", "float32", "strided"])
kinds = st.sampled_from(["good", "off", "nearly", "nan", "inf"])


@settings(max_examples=80, deadline=None)
@given(
    seed=seeds, k=st.integers(0, len(MANIFOLDS) - 1), n=st.integers(1, 5), form=forms, kind=kinds, single=st.booleans()
)
def test_check_point_accepts_and_rejects_what_the_plain_check_does(seed, k, n, form, kind, single):
    M = MANIFOLDS[k]
    x = spoiled(M, np.random.default_rng(seed), n, kind)
    arg = as_input(x[0] if single else x, form)
    error = plain_point_check(M, arg)
    if error is None:
        got = M.check_point(arg, "q")
        assert got.dtype == np.float64 and np.array_equal(got, np.asarray(arg, dtype=np.float64))
    else:
        with pytest.raises(error, match="^q: "):
            M.check_point(arg, "q")


@settings(max_examples=60, deadline=None)
@given(
    seed=seeds,
    k=st.integers(1, len(MANIFOLDS) - 1),
    n=st.integers(1, 4),
    scale=st.sampled_from([1e-9, 1e-7, 1e-3]),
    length=st.sampled_from([1e-3, 1.0, 1e4]),
    single=st.booleans(),
)
def test_check_tangent_accepts_and_rejects_what_the_plain_check_does(seed, k, n, scale, length, single):
    """Vectors with a normal part of ``scale`` (absolute) and a tangent part of ``length``:
    the test is relative to ``max(1, |w|)``, so long vectors may carry more."""
    M = MANIFOLDS[k]
    rng = np.random.default_rng(seed)
    x = M.random_uniform(n, rng)
    t = M.to_tangent(x, rng.standard_normal((n, 3)))
    t *= (length / np.linalg.norm(t, axis=-1))[:, None]
    basis = M.tangent_basis(x)
    normal = np.cross(basis[:, 0], basis[:, 1])
    w = t + scale * normal
    if single:
        x, w = x[0], w[0]
    rel = relative_normal(M, x, w)
    if np.any(rel > TANGENT_ATOL):
        with pytest.raises(NotTangentError, match=r"^u: vector is not tangent .* relative to max\(1, \|u\|\)"):
            M.check_tangent(x, w, "u")
    else:
        assert np.array_equal(M.check_tangent(x, w, "u"), w)
    # the same with the vectors as lists
    if not np.any(rel > TANGENT_ATOL):
        assert np.array_equal(M.check_tangent(x, w.tolist(), "u"), w)


def test_huge_finite_values_are_accepted():
    E = Euclidean(2)
    big = np.array([[1e308, 1e308], [1e308, -1.0]])
    assert np.array_equal(E.check_point(big), big)
    assert np.array_equal(E.check_tangent(big, big), big)
    with pytest.raises(NonFiniteError, match=r"x: holds NaN or infinity \(first at index \(1, 0\)\)"):
        E.check_point(np.array([[1e308, 1.0], [np.inf, 1.0]]))


@pytest.mark.parametrize("M", MANIFOLDS, ids=repr)
def test_a_single_point_is_checked_like_a_batch_of_one(M):
    """The single-point path (Python floats on the ellipsoid) agrees with the batched one."""
    rng = np.random.default_rng(3)
    x = M.random_uniform(200, rng)
    w = M.to_tangent(x, rng.standard_normal(x.shape))
    x *= 1.0 + rng.choice([0.0, 1e-9, -1e-8, 3e-8], size=(200, 1))
    w += rng.choice([0.0, 5e-9, 3e-8], size=(200, 1)) * rng.standard_normal(x.shape)
    for i in range(len(x)):
        for fn, args in ((M.check_point, (x[i],)), (M.check_tangent, (x[i], w[i]))):
            batch_args = tuple(a[None] for a in args)
            try:
                fn(*batch_args)
                ok = True
            except ValueError:
                ok = False
            if ok:
                fn(*args)
            else:
                with pytest.raises(ValueError):
                    fn(*args)
    np.testing.assert_allclose([M._distance_off(p) for p in x], M._distance_off(x), rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        [M._normal_component(p, q) for p, q in zip(x, w)], M._normal_component(x, w), rtol=0, atol=1e-15
    )


def test_shape_errors_keep_their_messages():
    E = Ellipsoid(3.0, 2.0, 1.0)
    with pytest.raises(ShapeError, match=r"^x: expected shape \(\.\.\., 3\), got \(2,\)"):
        E.check_point(np.ones(2))
    with pytest.raises(ShapeError, match=r"^v: expected shape \(\.\.\., 3\), got \(\)"):
        E.check_tangent(np.array([3.0, 0.0, 0.0]), 1.0)
    with pytest.raises(TypeError, match=r"^x: expected an array of real numbers, got str"):
        E.check_point("abc")
    with pytest.raises(ShapeError, match=r"x, v: shapes do not broadcast together: x \(2, 3\), v \(3, 3\)"):
        E.exp(E.random_uniform(2, np.random.default_rng(0)), np.zeros((3, 3)))


# ------------------------------------------------------------ non-strict log
class RefusingSphere(Sphere):
    """A sphere whose log refuses every batch holding a pair farther apart than ``limit``; counts calls."""

    def __init__(self, limit: float):
        super().__init__(1.0)
        self.limit = limit
        self.calls = 0

    def _log(self, x, y):
        self.calls += 1
        v = super()._log(x, y)
        if np.any(np.linalg.norm(v, axis=-1) > self.limit):
            raise LogUnavailableError("y: beyond the limit")
        return v


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(1, 300), limit=st.floats(0.5, 3.2), lead=st.booleans())
def test_non_strict_log_gives_nan_exactly_where_a_single_pair_raises(seed, n, limit, lead):
    M = RefusingSphere(limit)
    rng = np.random.default_rng(seed)
    x = M.random_uniform(n, rng)
    y = M.random_uniform(n, rng)
    shape = (n, 3)
    if lead:  # one base point against many, through broadcasting
        x = x[:1]
        shape = (n, 3)
    got = M.log(x, y, strict=False)
    assert got.shape == shape
    xb = np.broadcast_to(x, shape)
    truth = Sphere(1.0).log(xb, y)
    refused = np.linalg.norm(truth, axis=-1) > limit
    assert np.array_equal(np.isnan(got).any(axis=-1), refused)
    assert np.all(np.isnan(got[refused]))
    np.testing.assert_array_equal(got[~refused], truth[~refused])
    d = M.dist(x, y, strict=False)
    assert np.array_equal(np.isnan(d), refused)
    # halving: about 2 log2(n) calls per refused pair, not one per pair
    M.calls = 0
    M.log(x, y, strict=False)
    assert M.calls <= 1 + 2 * max(1, int(refused.sum())) * (1 + int(np.ceil(np.log2(max(n, 2)))))
