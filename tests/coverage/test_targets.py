"""Targets: construction checks, sampling laws, file round trips and file errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.coverage import (
    Target,
    load_target,
    save_target,
    uniform_target,
    wrapped_gaussian_mixture,
)
from rd2oc_swarm.errors import (
    NonFiniteError,
    PointNotOnManifoldError,
    ShapeError,
    TargetFileError,
)
from rd2oc_swarm.manifolds import Euclidean, Sphere


# ------------------------------------------------------------------ Target
def test_target_normalizes_and_freezes():
    t = Target(np.eye(3), np.array([0.5, 0.25, 0.25]), "t")
    assert t.n_samples == 3 and t.beta0 is t.weights
    assert t.weights.sum() == pytest.approx(1.0, abs=1e-15)
    with pytest.raises(ValueError):
        t.samples[0, 0] = 2.0


@pytest.mark.parametrize(
    "samples, weights, error, match",
    [
        (np.eye(3), np.array([0.5, 0.5, 0.5]), ValueError, "summing to 1"),
        (np.eye(3), np.array([1.5, -0.25, -0.25]), ValueError, "weights >= 0"),
        (np.eye(3), np.array([0.5, 0.5]), ShapeError, r"weights: expected shape \(3,\)"),
        (np.zeros((0, 3)), np.zeros(0), ShapeError, "N >= 1"),
        (np.ones(3), np.ones(3) / 3, ShapeError, r"samples: expected shape \(N, n\)"),
        (np.array([[np.nan, 0, 1]]), np.ones(1), NonFiniteError, "samples"),
    ],
)
def test_target_rejects_bad_input(samples, weights, error, match):
    with pytest.raises(error, match=match):
        Target(samples, weights)


def test_target_checks_points_on_its_manifold():
    with pytest.raises(PointNotOnManifoldError, match="samples"):
        Target(np.array([[0.0, 0.0, 1.1]]), np.ones(1), manifold=Sphere(1.0))


# ----------------------------------------------------------------- sampling
def test_uniform_target_on_the_sphere_is_uniform_in_height():
    # Archimedes: area-uniform on the sphere <=> z uniform on [-r, r].
    r, n = 2.0, 4000
    t = uniform_target(Sphere(r), n, np.random.default_rng(1))
    assert t.samples.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(t.samples, axis=1), r, rtol=1e-12)
    np.testing.assert_allclose(t.weights, 1.0 / n)
    z = np.sort(t.samples[:, 2] / r)
    ks = np.max(np.abs((z + 1) / 2 - np.arange(1, n + 1) / n))
    assert ks < 1.63 / np.sqrt(n)  # the 1 % critical value of the KS statistic


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), sigma=st.floats(0.05, 2.0))
def test_wrapped_gaussian_in_the_plane_is_the_gaussian(seed, sigma):
    n = 4000
    c = np.array([[1.0, -2.0]])
    t = wrapped_gaussian_mixture(Euclidean(2), c, [sigma], np.random.default_rng(seed), counts=[n])
    x = t.samples - c
    # Mean within 5 standard errors, covariance within 10 % (n = 4000).
    assert np.all(np.abs(x.mean(axis=0)) < 5 * sigma / np.sqrt(n))
    np.testing.assert_allclose(np.cov(x.T), sigma**2 * np.eye(2), atol=0.1 * sigma**2)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), sigma=st.floats(0.01, 0.3), r=st.floats(0.5, 3.0))
def test_wrapped_gaussian_on_the_sphere_has_chi_square_geodesic_radii(seed, sigma, r):
    rng = np.random.default_rng(seed)
    S = Sphere(r)
    c = S.random_uniform(1, rng)
    n = 3000
    t = wrapped_gaussian_mixture(S, c, [sigma * r], rng, counts=[n])
    assert np.all(S.contains(t.samples))
    cos = np.clip(t.samples @ c[0] / r**2, -1, 1)
    d2 = (r * np.arccos(cos)) ** 2 / (sigma * r) ** 2
    # |z|^2 / sigma^2 ~ chi^2(2): mean 2, variance 4.
    assert abs(d2.mean() - 2.0) < 5 * 2.0 / np.sqrt(n)


def test_mixture_counts_and_weights():
    S = Sphere(1.0)
    rng = np.random.default_rng(0)
    c = S.random_uniform(3, rng)
    t = wrapped_gaussian_mixture(S, c, [0.1, 0.2, 0.05], rng, counts=[5, 0, 7])
    assert t.n_samples == 12
    near = np.argmax(t.samples @ c.T, axis=1)
    assert np.count_nonzero(near == 0) == 5 and np.count_nonzero(near == 2) == 7
    t = wrapped_gaussian_mixture(S, c, [0.1, 0.1, 0.1], rng, weights=[1, 1, 1], n=100)
    assert t.n_samples == 100
    np.testing.assert_allclose(t.weights, 0.01)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(counts=[1, 2], weights=[1, 1], n=3), "exactly one of"),
        (dict(), "exactly one of"),
        (dict(counts=[1, 2], n=3), "give n only with weights"),
        (dict(counts=[-1, 2]), "counts: expected non-negative integers"),
        (dict(counts=[0, 0]), "positive sum"),
        (dict(counts=[1.5, 2]), "counts: expected non-negative integers"),
        (dict(weights=[1, 1]), "n: expected a positive integer"),
        (dict(weights=[0, 0], n=4), "weights: expected non-negative mixture weights"),
        (dict(counts=[1, 2, 3]), r"counts: expected shape \(2,\)"),
    ],
)
def test_mixture_rejects_bad_counts(kwargs, match):
    S = Sphere(1.0)
    c = np.array([[0, 0, 1.0], [1.0, 0, 0]])
    with pytest.raises(ValueError, match=match):
        wrapped_gaussian_mixture(S, c, [0.1, 0.1], np.random.default_rng(0), **kwargs)


def test_mixture_rejects_bad_sigmas_and_centres():
    S = Sphere(1.0)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="sigmas: expected standard deviations > 0"):
        wrapped_gaussian_mixture(S, [[0, 0, 1.0]], [0.0], rng, counts=[3])
    with pytest.raises(PointNotOnManifoldError, match="centres"):
        wrapped_gaussian_mixture(S, [[0, 0, 2.0]], [0.1], rng, counts=[3])


# ------------------------------------------------------------------- files
@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 40),
    suffix=st.sampled_from([".npy", ".csv"]),
    r=st.floats(0.1, 50.0),
)
def test_save_then_load_round_trip(tmp_path_factory, seed, n, suffix, r):
    rng = np.random.default_rng(seed)
    S = Sphere(r)
    w = rng.random(n) + 0.01
    t = Target(S.random_uniform(n, rng), w / w.sum(), "t", manifold=S)
    path = tmp_path_factory.mktemp("t") / f"target{suffix}"
    save_target(path, t)
    back = load_target(path, S)
    # load_target projects the points back onto the surface: equal up to a few ulps of r.
    np.testing.assert_allclose(back.samples, t.samples, rtol=0, atol=8 * np.finfo(float).eps * r)
    np.testing.assert_allclose(back.weights, t.weights, rtol=1e-15)
    assert back.name == "target"
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left behind


def test_save_replaces_an_existing_file(tmp_path):
    E = Euclidean(2)
    path = tmp_path / "t.csv"
    save_target(path, Target(np.zeros((3, 2)), np.ones(3) / 3))
    save_target(path, Target(np.ones((2, 2)), np.ones(2) / 2))
    np.testing.assert_array_equal(load_target(path, E).samples, np.ones((2, 2)))


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_with_and_without_header_in_any_column_order(tmp_path):
    S = Sphere(1.0)
    plain = load_target(write(tmp_path, "a.csv", "0,0,1\n1,0,0\n"), S)
    np.testing.assert_allclose(plain.weights, [0.5, 0.5])
    shuffled = load_target(write(tmp_path, "b.csv", "weight,z,x,y\n3,1,0,0\n1,0,1,0\n"), S)
    np.testing.assert_allclose(shuffled.samples, [[0, 0, 1], [1, 0, 0]])
    np.testing.assert_allclose(shuffled.weights, [0.75, 0.25])


def test_points_within_tolerance_are_projected(tmp_path):
    S = Sphere(1.0)
    t = load_target(write(tmp_path, "a.csv", "0,0,1.0000001\n"), S, atol=1e-6)
    np.testing.assert_allclose(t.samples, [[0, 0, 1]], atol=1e-16)


@pytest.mark.parametrize(
    "name, text, match",
    [
        (
            "off.csv",
            "0,0,1\n0,0,1.01\n",
            r"off.csv: row 1: point .* is 0.01 off Sphere\(radius=1\) \(tolerance 1e-06\)",
        ),
        ("nan.csv", "0,0,1\nnan,0,1\n", r"nan.csv: row 1: NaN or infinity"),
        ("inf.csv", "x,y,z\n0,0,1\n0,inf,1\n", r"inf.csv: row 1: NaN or infinity"),
        ("neg.csv", "0,0,1,0.5\n1,0,0,-0.5\n", r"neg.csv: row 1: negative weight"),
        ("zero.csv", "0,0,1,0\n1,0,0,0\n", r"zero.csv: weights sum to 0.0"),
        ("cols.csv", "0,0\n1,0\n", r"cols.csv: 2 columns, expected 3 \(points\) or 4"),
        ("ragged.csv", "0,0,1\n1,0\n", r"ragged.csv: row 1 \(line 2\): 2 columns, expected 3"),
        ("empty.csv", "\n\n", r"empty.csv: no samples \(empty file\)"),
        ("head.csv", "x,y,z\n", r"head.csv: no samples \(header only\)"),
        ("badhead.csv", "a,b,c\n0,0,1\n", r"badhead.csv: line 1: header"),
        ("word.csv", "0,0,1\n0,zero,1\n", r"word.csv: row 1 \(line 2\): not a number"),
        ("t.txt", "0,0,1\n", r"unknown target format '.txt'"),
    ],
)
def test_bad_csv_files(tmp_path, name, text, match):
    with pytest.raises(TargetFileError, match=match):
        load_target(write(tmp_path, name, text), Sphere(1.0))


@pytest.mark.parametrize(
    "array, match",
    [
        (np.zeros(3), "expected a 2-D array"),
        (np.zeros((0, 3)), "no samples"),
        (np.array([["a", "b", "c"]]), "expected a numeric array"),
        (np.array([[0, 0, 1, 1, 1]], dtype=float), "5 columns"),
        (np.array([[0, 0, 1.0], [0, np.inf, 1.0]]), "row 1: NaN or infinity"),
        (np.array([[0, 0, 1.0], [0, 0, 1.5]]), "row 1: point .* is 0.5 off"),
    ],
)
def test_bad_npy_files(tmp_path, array, match):
    path = tmp_path / "t.npy"
    np.save(path, array)
    with pytest.raises(TargetFileError, match=match):
        load_target(path, Sphere(1.0))


def test_unreadable_files(tmp_path):
    with pytest.raises(TargetFileError, match="cannot read"):
        load_target(tmp_path / "missing.csv", Sphere(1.0))
    (tmp_path / "junk.npy").write_bytes(b"\x00not numpy")
    with pytest.raises(TargetFileError, match="cannot read as .npy"):
        load_target(tmp_path / "junk.npy", Sphere(1.0))
    np.save(tmp_path / "obj.npy", np.array([[{}, 1, 2]], dtype=object), allow_pickle=True)
    with pytest.raises(TargetFileError, match="obj.npy"):
        load_target(tmp_path / "obj.npy", Sphere(1.0))
