"""Riemannian barycenter: flat closed form, first-order optimality, errors."""

import numpy as np
import pytest

from rd2oc_swarm.errors import ConvergenceError
from rd2oc_swarm.manifolds import Euclidean, Sphere, riemannian_barycenter


def test_flat_barycenter_is_the_weighted_mean():
    rng = np.random.default_rng(0)
    pts = rng.standard_normal((7, 2))
    w = rng.random(7)
    np.testing.assert_allclose(riemannian_barycenter(Euclidean(2), pts, w), w @ pts / w.sum(), atol=1e-12)


@pytest.mark.parametrize("spread", [0.05, 0.3, 0.8])
def test_sphere_barycenter_zeroes_the_gradient(spread):
    rng = np.random.default_rng(1)
    S = Sphere(2.0)
    c = S.random_uniform(1, rng)[0]
    pts = S.exp(c, spread * S.to_tangent(c, rng.standard_normal((10, 3))))
    w = rng.random(10)
    z = riemannian_barycenter(S, pts, w, tol=1e-13)
    grad = -np.einsum("j,jn->n", w, S.log(z, pts))
    assert np.linalg.norm(grad) < 1e-12 * w.sum()
    # It is a minimum: the Frechet energy grows in every direction.
    energy = lambda p: 0.5 * np.sum(w * S.dist(p, pts) ** 2)
    for d in S.tangent_basis(z):
        assert energy(S.exp(z, 1e-3 * d)) > energy(z) and energy(S.exp(z, -1e-3 * d)) > energy(z)


def test_symmetric_pair_on_the_sphere_meets_in_the_middle():
    S = Sphere()
    pts = np.array([[np.sin(0.4), 0, np.cos(0.4)], [-np.sin(0.4), 0, np.cos(0.4)]])
    np.testing.assert_allclose(riemannian_barycenter(S, pts, x0=pts[0]), [0, 0, 1], atol=1e-12)


def test_no_convergence_is_reported():
    S = Sphere()
    rng = np.random.default_rng(2)
    pts = S.random_uniform(20, rng)
    with pytest.raises(ConvergenceError, match="after 1 iterations"):
        riemannian_barycenter(S, pts, max_iter=1)


def test_bad_weights_are_named():
    with pytest.raises(ValueError, match="weights"):
        riemannian_barycenter(Euclidean(2), [[0, 0], [1, 1]], [-1, 2])
    with pytest.raises(ValueError, match=r"weights: expected shape \(2,\)"):
        riemannian_barycenter(Euclidean(2), [[0, 0], [1, 1]], [1, 2, 3])
