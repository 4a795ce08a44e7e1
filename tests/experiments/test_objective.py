"""``experiment objective --quick``: Proposition 1's fourth-order error, on real files."""

import numpy as np

from rd2oc_swarm.experiments import objective
from rd2oc_swarm.manifolds import Euclidean, Sphere

from .helpers import all_finite, run_quick


def test_quick_run_writes_a_fourth_order_fit(tmp_path):
    r, out = run_quick("objective", tmp_path)
    assert (out / "objective.png").is_file()
    keys = ("order", "order_ci95", "intercept", "fitted_range", "n", "C4_estimate")
    assert not all_finite({k: r[k] for k in keys})
    assert 3.7 <= r["order"] <= 4.3
    assert 3.7 <= r["sphere"]["order"] <= 4.3
    assert r["C4_estimate"] > 0


def test_error_is_zero_in_flat_space():
    m = Euclidean(2)
    eta = np.array([[0.3, -0.1], [0.5, 0.4]])
    assert abs(objective.objective_error(m, np.zeros(2), np.array([0.2, 0.7]), eta, np.array([0.4, 0.6]))) < 1e-15


def test_sphere_error_matches_the_curvature_term():
    # On the unit sphere d^2(Exp xi, Exp eta) = |xi - eta|^2 - K/3 |xi ^ eta|^2 + O(5): E ~ -1/6 sum pi |xi ^ eta|^2.
    m = Sphere(1.0)
    x = np.array([0.0, 0.0, 1.0])
    s = 1e-2
    xi = s * np.array([1.0, 0.0, 0.0])
    eta = s * np.array([[0.0, 1.0, 0.0]])
    e = objective.objective_error(m, x, xi, eta, np.array([1.0]))
    np.testing.assert_allclose(e, -(s**4) / 6.0, rtol=1e-3)
