"""``experiment bias --quick``: Theorem 1's cubic bias, on real files."""

import math

import numpy as np
import pytest

from rd2oc_swarm.experiments import bias
from rd2oc_swarm.manifolds import Euclidean, Sphere

from .helpers import all_finite, run_quick


def test_quick_run_writes_a_cubic_fit(tmp_path):
    r, out = run_quick("bias", tmp_path)
    assert (out / "bias.png").is_file() and r["figures"] == ["bias.png"]
    for key in ("slope", "intercept", "slope_ci95", "fitted_range", "n"):
        assert key in r
    assert not all_finite({k: r[k] for k in ("slope", "intercept", "slope_ci95", "fitted_range", "n")})
    # The acceptance range of the issue, on the default ellipsoid and on the sphere.
    assert 2.8 <= r["slope"] <= 3.2
    assert 2.8 <= r["sphere"]["slope"] <= 3.2
    lo, hi = r["slope_ci95"]
    assert lo <= r["slope"] <= hi
    # The fit stays inside kappa rho^2 <= 0.1 and spans more than a decade.
    e = r["ellipsoid"]
    assert e["fitted_range"][1] <= math.sqrt(bias.KAPPA_RHO2_MAX / e["kappa"]) * (1 + 1e-9)
    assert e["fitted_range"][1] / e["fitted_range"][0] >= 10
    assert r["n"] == e["n"] >= 3
    assert np.all(np.array(e["median_bias"]) > 0)


def test_refuses_a_non_empty_out_folder(tmp_path, capsys):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert bias.main(["--quick", "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_bias_vanishes_in_flat_space():
    rng = np.random.default_rng(3)
    m = Euclidean(2)
    w, pi = bias._cluster_shape(rng)
    b = bias.bias_curve(m, np.zeros(2), w, pi, np.array([0.1, 1.0, 5.0]))
    np.testing.assert_allclose(b, 0.0, atol=1e-12)


def test_bias_grows_with_spread_on_the_sphere():
    rng = np.random.default_rng(4)
    m = Sphere(1.0)
    w, pi = bias._cluster_shape(rng)
    x0 = m.random_uniform(1, rng)[0]
    b = bias.bias_curve(m, x0, w, pi, np.array([0.02, 0.04, 0.08]))
    assert np.all(np.diff(b) > 0)
    # Cubic: doubling the spread multiplies the bias by about 8.
    np.testing.assert_allclose(b[1:] / b[:-1], 8.0, rtol=0.02)


def test_rejects_too_small_a_design(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        bias.main(["--quick", "--out", str(tmp_path / "o"), "--trials", "0"])
    assert exc.value.code == 2 and "expected a positive integer" in capsys.readouterr().err
    assert bias.main(["--quick", "--out", str(tmp_path / "o"), "--grid", "2"]) == 2
    assert "at least 4 grid points" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
