"""Euclidean space: the flat special case of the contract."""

import numpy as np
import pytest

from rd2oc_swarm.errors import ManifoldError
from rd2oc_swarm.manifolds import Euclidean


def test_flat_maps_are_vector_arithmetic():
    rng = np.random.default_rng(0)
    E = Euclidean(3)
    x, y, w = rng.standard_normal((3, 5, 3))
    np.testing.assert_array_equal(E.log(x, y), y - x)
    np.testing.assert_array_equal(E.exp(x, y - x), x + (y - x))
    np.testing.assert_array_equal(E.transport(x, y, w), w)
    np.testing.assert_allclose(E.dist(x, y), np.linalg.norm(y - x, axis=-1))
    assert E.curvature_bound() == 0.0 and np.all(E.gaussian_curvature(x) == 0)
    assert E.log_radius == np.inf
    np.testing.assert_array_equal(E.tangent_basis(x[0]), np.eye(3))


def test_dim_is_validated():
    with pytest.raises(ManifoldError, match="dim"):
        Euclidean(0)
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 2\)"):
        Euclidean(2).exp([0, 0, 0], [1, 0, 0])
