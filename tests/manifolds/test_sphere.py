"""Sphere: closed forms checked against independent constructions (rotations)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.errors import (
    LogUnavailableError,
    ManifoldError,
    NotTangentError,
    PointNotOnManifoldError,
)
from rd2oc_swarm.manifolds import Sphere


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation matrix about a unit axis."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


seeds = st.integers(0, 2**32 - 1)
radii = st.floats(0.1, 10.0)


@settings(max_examples=50, deadline=None)
@given(seed=seeds, r=radii, frac=st.floats(1e-6, 0.99))
def test_log_is_the_rotation_taking_x_to_y(seed, r, frac):
    rng = np.random.default_rng(seed)
    S = Sphere(r)
    x = S.random_uniform(1, rng)[0]
    axis = np.cross(x, rng.standard_normal(3))
    axis /= np.linalg.norm(axis)
    angle = frac * np.pi
    y = rotation(axis, angle) @ x
    v = S.log(x, y)
    # The initial velocity of the rotation: angle * (axis x x).
    np.testing.assert_allclose(v, angle * np.cross(axis, x), atol=1e-9 * r)
    np.testing.assert_allclose(S.dist(x, y), r * angle, rtol=1e-10)
    np.testing.assert_allclose(S.exp(x, v), y, atol=1e-10 * r)


@settings(max_examples=50, deadline=None)
@given(seed=seeds, r=radii, frac=st.floats(0.0, 0.99))
def test_transport_is_the_rotation_along_the_great_circle(seed, r, frac):
    rng = np.random.default_rng(seed)
    S = Sphere(r)
    x = S.random_uniform(1, rng)[0]
    axis = np.cross(x, rng.standard_normal(3))
    axis /= np.linalg.norm(axis)
    rot = rotation(axis, frac * np.pi)
    w = S.to_tangent(x, rng.standard_normal(3))
    v = frac * np.pi * np.cross(axis, x)
    np.testing.assert_allclose(S.transport_along(x, v, w), rot @ w, atol=1e-10 * max(1, np.linalg.norm(w)))
    y, wy = S.exp_transport(x, v, w)
    np.testing.assert_allclose(y, rot @ x, atol=1e-10 * r)
    np.testing.assert_allclose(wy, rot @ w, atol=1e-10 * max(1, np.linalg.norm(w)))


def test_broadcasting_one_against_many_and_many_against_many():
    rng = np.random.default_rng(1)
    S = Sphere(1.5)
    x = S.random_uniform(1, rng)[0]
    ys = S.random_uniform(12, rng).reshape(3, 4, 3)
    one_many = S.log(x, ys)
    assert one_many.shape == (3, 4, 3)
    for idx in np.ndindex(3, 4):
        np.testing.assert_array_equal(one_many[idx], S.log(x, ys[idx]))
    xs = S.random_uniform(12, rng).reshape(3, 4, 3)
    many = S.dist(xs, ys)
    assert many.shape == (3, 4)
    np.testing.assert_allclose(many, S.dist(ys, xs), rtol=1e-12)


def test_zero_vector_and_equal_points_have_no_nan():
    S = Sphere(2.0)
    x = np.array([0.0, 0.0, 2.0])
    np.testing.assert_array_equal(S.exp(x, np.zeros(3)), x)
    np.testing.assert_array_equal(S.log(x, x), np.zeros(3))
    w = np.array([1.0, 0.5, 0.0])
    np.testing.assert_array_equal(S.transport_along(x, np.zeros(3), w), w)
    tiny = np.array([1e-14, 0.0, 0.0])
    np.testing.assert_allclose(S.log(x, S.exp(x, tiny)), tiny, atol=1e-20)


def test_antipode_raises_instead_of_guessing():
    S = Sphere()
    with pytest.raises(LogUnavailableError, match="antipodal"):
        S.log([0, 0, 1.0], [0, 0, -1.0])
    assert S.log_radius == pytest.approx(np.pi)


def test_basis_is_orthonormal_right_handed_and_deterministic():
    rng = np.random.default_rng(2)
    S = Sphere(3.0)
    x = S.random_uniform(50, rng)
    E = S.tangent_basis(x)
    assert E.shape == (50, 2, 3)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", E, E), np.broadcast_to(np.eye(2), (50, 2, 2)), atol=1e-14)
    np.testing.assert_allclose(np.cross(E[:, 0], E[:, 1]), x / 3.0, atol=1e-14)
    np.testing.assert_array_equal(E, S.tangent_basis(x))


def test_uniform_samples_lie_on_the_sphere_and_are_balanced():
    S = Sphere(2.0)
    x = S.random_uniform(20000, np.random.default_rng(3))
    assert S.contains(x).all()
    # Archimedes: the band z in [-r/2, r/2] holds exactly half the area.
    frac = np.mean(np.abs(x[:, 2]) < 1.0)
    assert abs(frac - 0.5) < 4 * np.sqrt(0.25 / 20000)


def test_bad_input_is_named():
    S = Sphere()
    with pytest.raises(ManifoldError, match="radius"):
        Sphere(-1.0)
    with pytest.raises(ManifoldError, match="radius"):
        Sphere(float("nan"))
    with pytest.raises(PointNotOnManifoldError, match="x: point is off"):
        S.exp([0, 0, 1.1], [1, 0, 0])
    with pytest.raises(NotTangentError, match="v: vector is not tangent"):
        S.exp([0, 0, 1.0], [0, 0, 1.0])
    with pytest.raises(ValueError, match="y: holds NaN"):
        S.log([0, 0, 1.0], [np.nan, 0, 1.0])
    with pytest.raises(ValueError, match=r"x: expected shape \(\.\.\., 3\)"):
        S.log([0, 1.0], [0, 0, 1.0])
    with pytest.raises(ManifoldError, match="centre"):
        S.project([0, 0, 0])


def test_non_strict_log_marks_unsolvable_pairs_with_nan():
    S = Sphere()
    x = np.array([0.0, 0.0, 1.0])
    ys = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    out = S.log(x, ys, strict=False)
    assert np.isnan(out[0]).all()
    np.testing.assert_allclose(out[1], S.log(x, ys[1]))
    d = S.dist(x, ys, strict=False)
    assert np.isnan(d[0]) and d[1] == pytest.approx(np.pi / 2)
    with pytest.raises(LogUnavailableError):
        S.dist(x, ys)


def test_shapes_that_do_not_broadcast_are_named():
    from rd2oc_swarm.errors import ShapeError

    S = Sphere()
    x = S.random_uniform(2, np.random.default_rng(0))
    y = S.random_uniform(3, np.random.default_rng(1))
    with pytest.raises(ShapeError, match=r"x, y: shapes do not broadcast together: x \(2, 3\), y \(3, 3\)"):
        S.log(x, y)
