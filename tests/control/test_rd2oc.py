"""R-D²OC per agent: exact selection against brute force, flat-space and sphere
checks of the update against independent constructions, closed loop. The
controller (one agent's state, its caches and Stage C) is in test_controller.py."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.control import rd2oc, selection
from rd2oc_swarm.control.lqr import cached_solution, solve_finite_horizon
from rd2oc_swarm.control.rd2oc import (
    DEFAULT_ALPHA_CONVENTION,
    alpha_for,
    stage_a,
    stage_b,
    update,
)
from rd2oc_swarm.control.selection import select_local_mass
from rd2oc_swarm.errors import (
    ConfigError,
    NotTangentError,
    PointNotOnManifoldError,
    ShapeError,
)
from rd2oc_swarm.experiments.timing import bench_step
from rd2oc_swarm.manifolds import Ellipsoid, Euclidean, Sphere

from .helpers import MANIFOLDS, assert_same_selection, random_state, reference_selection

cases = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**32 - 1),
        "n": st.integers(1, 150),
        "pattern": st.sampled_from(["uniform", "sparse", "ties", "partial"]),
        "budget": st.sampled_from(["one", "few", "many", "more_than_all", "tiny"]),
    }
)


def budget_for(kind, n, rng):
    return {"one": 1.0 / n, "few": 5.0 / n, "many": 0.3, "more_than_all": 2.0, "tiny": 1e-4 * rng.random() + 1e-9}[kind]


# ----------------------------------------------------------- exact selection
@pytest.mark.parametrize("name", ["euclidean", "sphere", "ellipsoid"])
@pytest.mark.parametrize("patch", [True, False], ids=["in_radius", "whole_surface"])
@settings(max_examples=25, deadline=None)
@given(case=cases)
def test_selection_equals_brute_force(name, patch, case):
    manifold = MANIFOLDS[name]()
    rng = np.random.default_rng(case["seed"])
    x, samples, beta = random_state(manifold, rng, case["n"], case["pattern"], patch)
    alpha = budget_for(case["budget"], case["n"], rng)
    got_a = select_local_mass(manifold, x, samples, beta, alpha)
    assert_same_selection(got_a, reference_selection(manifold, x, samples, beta, alpha, True), alpha)
    got_b = stage_b(manifold, x, samples, beta, alpha)
    assert_same_selection(got_b, reference_selection(manifold, x, samples, beta, alpha, False), alpha)
    for idx, pi in (got_a, got_b):
        assert np.all(pi > 0) and np.all(pi <= beta[idx])
        np.testing.assert_allclose(pi.sum(), min(alpha, beta.sum()), rtol=1e-11, atol=0)
        assert len(set(idx.tolist())) == idx.size


def test_selection_prefers_heavy_over_near():
    """Score d^2/beta^2: a sample twice as far but with three times the weight goes first."""
    m = Euclidean(2)
    samples = np.array([[1.0, 0.0], [2.0, 0.0], [0.5, 0.0]])
    beta = np.array([0.1, 0.3, 0.0])
    idx, pi = select_local_mass(m, np.zeros(2), samples, beta, 0.35)
    np.testing.assert_array_equal(idx, [1, 0])
    np.testing.assert_allclose(pi, [0.3, 0.05])
    idx, pi = stage_b(m, np.zeros(2), samples, beta, 0.35)  # distance only; beta = 0 is no candidate
    np.testing.assert_array_equal(idx, [0, 1])
    np.testing.assert_allclose(pi, [0.1, 0.25])


def test_selection_edge_cases():
    m = Sphere(1.0)
    rng = np.random.default_rng(3)
    samples = m.random_uniform(5, rng)
    x = samples[2]
    # beta all zero: nothing to take
    for fn in (select_local_mass, stage_b):
        idx, pi = fn(m, x, samples, np.zeros(5), 0.1)
        assert idx.shape == (0,) and pi.shape == (0,)
    # one candidate, budget larger than its mass: all of it
    beta = np.array([0.0, 0.0, 0.0, 0.02, 0.0])
    for fn in (select_local_mass, stage_b):
        idx, pi = fn(m, x, samples, beta, 0.5)
        np.testing.assert_array_equal(idx, [3])
        np.testing.assert_allclose(pi, [0.02])
    # a budget of k equal weights takes exactly k samples, not a speck of one more
    beta = np.full(5, 0.2)
    idx, pi = stage_b(m, x, samples, beta, 0.6)
    assert idx.size == 3 and idx[0] == 2
    np.testing.assert_allclose(pi, [0.2, 0.2, 0.2])


def test_bad_arguments_are_refused():
    m = Sphere(1.0)
    rng = np.random.default_rng(0)
    q = m.random_uniform(4, rng)
    b = np.full(4, 0.25)
    with pytest.raises(ConfigError, match="alpha"):
        select_local_mass(m, q[0], q, b, 0.0)
    with pytest.raises(ValueError, match="beta: weights must be >= 0"):
        stage_b(m, q[0], q, -b, 0.1)
    with pytest.raises(ShapeError, match="beta"):
        select_local_mass(m, q[0], q, b[:3], 0.1)
    with pytest.raises(PointNotOnManifoldError, match="samples"):
        select_local_mass(m, q[0], 2 * q, b, 0.1)
    with pytest.raises(ShapeError, match="x"):
        stage_b(m, q[:2], q, b, 0.1)
    lqr = cached_solution(0.1, 0.1, 5, 1.0, 3)
    with pytest.raises(ConfigError, match="lqr: solved for d = 3"):
        stage_a(m, q[0], np.zeros(3), q, b, 0.1, lqr)
    with pytest.raises(NotTangentError, match="v"):
        stage_a(m, q[0], q[0], q, b, 0.1, cached_solution(0.1, 0.1, 5, 1.0, 2))


# ------------------------------------------------------------------ far rule
def test_far_samples_on_the_ellipsoid_do_not_raise_and_use_the_chord():
    m = Ellipsoid(3.0, 2.0, 1.0)
    x = np.array([0.0, 0.0, 1.0])
    # Everything near x consumed: the mass left is on the other side.
    far = np.array([[0.0, 0.0, -1.0], [3.0, 0.0, 0.0], [0.0, -2.0, 0.0]])
    near = m.exp(x, np.array([0.1, 0.05, 0.0]))
    samples = np.vstack([near, far])
    beta = np.array([0.0, 0.2, 0.3, 0.5])
    lqr = cached_solution(0.4, 0.1, 10, 1.0, 2)
    res = stage_a(m, x, np.zeros(3), samples, beta, 0.4, lqr)
    want = reference_selection(m, x, samples, beta, 0.4, True)
    assert_same_selection((res.indices, res.pi), want, 0.4)
    assert res.far.all()
    chord = np.linalg.norm(samples[res.indices] - x, axis=1)
    eta_norm = np.linalg.norm(res.eta, axis=1)
    # Length = chord, except (0,0,-1), whose chord is normal at x: no direction, zero vector.
    for j, i in enumerate(res.indices):
        if i == 1:
            assert eta_norm[j] == 0.0
        else:
            np.testing.assert_allclose(eta_norm[j], chord[j], rtol=1e-12)
    np.testing.assert_allclose(m.to_tangent(x, res.eta), res.eta, atol=1e-12)
    assert np.all(np.isfinite(res.u))
    idx, taken = stage_b(m, x, samples, beta, 0.4)
    assert_same_selection((idx, taken), reference_selection(m, x, samples, beta, 0.4, False), 0.4)


def test_far_samples_below_the_cut_are_visited_a_few_at_a_time(monkeypatch):
    """Near samples whose geodesics are much longer than their chords, then many far samples
    (no Log) with chords between: the first far one visited scores its chord and ends the
    search, so the far ones are not all shot at (each failing Log is the kernel's costliest
    case). The selection is the brute-force one either way; the count is of Log rows."""
    m = Ellipsoid(3.0, 2.0, 1.5)
    x = np.array([3.0, 0.0, 0.0])
    pool = m.random_uniform(20000, np.random.default_rng(0))
    eta = m.log(np.broadcast_to(x, pool.shape), pool, check=False, strict=False)
    chord = np.linalg.norm(pool - x, axis=1)
    dist = np.linalg.norm(eta, axis=1)  # NaN where far
    has_log = ~np.isnan(dist)
    near = np.flatnonzero(has_log & (chord > 2.8) & (chord < 2.9) & (dist > 3.05))[:12]
    far = np.flatnonzero(~has_log & (chord > chord[near].max()) & (chord < dist[near].min()))[:200]
    assert near.size == 12 and far.size == 200
    samples = pool[np.concatenate([near, far])]
    beta = np.full(samples.shape[0], 1.0 / samples.shape[0])
    alpha = 0.5 / samples.shape[0]
    rows = []
    log = m.log

    def counting_log(a, b, **kw):
        rows.append(len(b))
        return log(a, b, **kw)

    monkeypatch.setattr(m, "log", counting_log)
    for weighted, select in ((True, select_local_mass), (False, stage_b)):
        rows.clear()
        got = select(m, x, samples, beta, alpha)
        assert_same_selection(got, reference_selection(m, x, samples, beta, alpha, weighted), alpha)
        assert got[0].tolist() == [near.size + int(np.argmin(chord[far]))]
        assert sum(rows) <= near.size + 2 * selection.CUT_BLOCK, rows


def test_in_radius_logs_are_exact_on_the_ellipsoid():
    m = Ellipsoid(3.0, 2.0, 1.0)
    rng = np.random.default_rng(11)
    x, samples, beta = random_state(m, rng, 60, "sparse", patch=True)
    res = stage_a(m, x, np.zeros(3), samples, beta, 0.2, cached_solution(0.2, 0.1, 10, 1.0, 2))
    assert not res.far.any()
    np.testing.assert_allclose(res.eta, m.log(x, samples[res.indices]), atol=1e-12)


# --------------------------------------------------------------- flat space
@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), alpha=st.floats(1e-3, 1.0), dt=st.floats(0.01, 0.5))
def test_flat_space_is_euclidean_d2oc_with_a_double_integrator(seed, alpha, dt):
    rng = np.random.default_rng(seed)
    m = Euclidean(2)
    samples = rng.random((40, 2)) * 10
    beta = rng.random(40) / 40
    x, v = rng.random(2) * 10, rng.standard_normal(2)
    lqr = solve_finite_horizon(alpha, dt, 8, 2.0, 2)
    res = stage_a(m, x, v, samples, beta, alpha, lqr)
    mass = res.pi.sum()
    np.testing.assert_allclose(res.eta_lin, (res.pi[:, None] * (samples[res.indices] - x)).sum(0) / mass, atol=1e-12)
    np.testing.assert_allclose(res.u, -lqr.first_gain @ np.concatenate([-res.eta_lin, v]), atol=1e-12)
    np.testing.assert_allclose(res.q_tilde, x + res.eta_lin, atol=1e-12)
    x1, v1 = update(m, x, v, res.u, dt)
    np.testing.assert_allclose(x1, x + dt * v + 0.5 * dt**2 * res.u, atol=1e-12)
    np.testing.assert_allclose(v1, v + dt * res.u, atol=1e-12)


def test_no_mass_left_brakes():
    m = Sphere(1.0)
    rng = np.random.default_rng(2)
    q = m.random_uniform(6, rng)
    x = q[0]
    v = m.to_tangent(x, rng.standard_normal(3))
    lqr = cached_solution(0.1, 0.1, 5, 1.0, 2)
    res = stage_a(m, x, v, q, np.zeros(6), 0.1, lqr)
    k_v = lqr.first_gain_scalars[1]
    assert res.braking and res.indices.size == 0 and res.rho_max == 0.0
    np.testing.assert_allclose(res.u, -k_v * v)
    np.testing.assert_allclose(res.eta_lin, 0.0)
    np.testing.assert_allclose(res.q_tilde, x)


# -------------------------------------------------------------------- sphere
def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), r=st.floats(0.2, 5.0), dt=st.floats(0.01, 0.5))
def test_update_on_the_sphere_is_the_rotation_about_x_cross_step(seed, r, dt):
    rng = np.random.default_rng(seed)
    m = Sphere(r)
    x = m.random_uniform(4, rng)
    v = m.to_tangent(x, rng.standard_normal((4, 3)))
    u = m.to_tangent(x, rng.standard_normal((4, 3)))
    x1, v1 = update(m, x, v, u, dt)
    for i in range(4):
        w = dt * v[i] + 0.5 * dt**2 * u[i]
        axis = np.cross(x[i], w)
        rot = rotation(axis / np.linalg.norm(axis), np.linalg.norm(w) / r)
        np.testing.assert_allclose(x1[i], rot @ x[i], atol=1e-10 * r)
        np.testing.assert_allclose(v1[i], rot @ (v[i] + dt * u[i]), atol=1e-10 * max(1.0, np.linalg.norm(v[i])))


def test_update_checks_its_arguments():
    m = Sphere(1.0)
    x = np.array([1.0, 0.0, 0.0])
    with pytest.raises(NotTangentError, match="u"):
        update(m, x, np.zeros(3), x, 0.1)
    with pytest.raises(ConfigError, match="dt"):
        update(m, x, np.zeros(3), np.zeros(3), -0.1)


# --------------------------------------------------------------- closed loop
@pytest.mark.parametrize("name", ["euclidean", "sphere", "ellipsoid"])
def test_one_agent_converges_to_one_sample(name):
    m = MANIFOLDS[name]()
    rng = np.random.default_rng(5)
    x = m.random_uniform(1, rng)[0]
    e = m.to_tangent(x, np.eye(m.ambient_dim)[0])
    q = m.exp(x, 0.8 * e / np.linalg.norm(e))
    samples, beta = q[None, :], np.ones(1)
    dt, lqr = 0.1, cached_solution(1.0, 0.1, 15, 1.0, m.dim)
    v = np.zeros(m.ambient_dim)
    start = float(m.dist(x, q))
    for _ in range(400):
        res = stage_a(m, x, v, samples, beta, 1.0, lqr, check=False)
        x, v = update(m, x, v, res.u, dt, check=False)
    assert start > 0.5
    assert float(m.dist(x, q)) < 1e-3 * start
    assert float(np.linalg.norm(v)) < 1e-3


# --------------------------------------------------------------------- alpha
def test_alpha_conventions():
    caps = [100, 300, 200]
    assert alpha_for("agent", caps, 1) == 1.0 / 300
    assert alpha_for("team", caps, 1) == 1.0 / 600
    assert DEFAULT_ALPHA_CONVENTION in rd2oc.ALPHA_CONVENTIONS
    assert alpha_for(DEFAULT_ALPHA_CONVENTION, [50], 0) == 1.0 / 50
    with pytest.raises(ConfigError, match="convention: expected one of"):
        alpha_for("swarm", caps, 0)
    with pytest.raises(ConfigError, match=r"capacities\[1\]: expected a positive integer"):
        alpha_for("team", [10, 0], 0)
    with pytest.raises(ConfigError, match=r"capacities\[0\]"):
        alpha_for("agent", [2.5], 0)
    with pytest.raises(ConfigError, match="i: expected an agent index"):
        alpha_for("agent", caps, 3)
    with pytest.raises(ConfigError, match="capacities"):
        alpha_for("agent", [], 0)


# ----------------------------------------------------------------- benchmark
def test_bench_step_reports_figures():
    out = bench_step(Sphere(1.0), 300, 5, 0.1, 20)
    for key in ("step_us", "plan_us", "update_us", "consume_us"):
        assert out[key] > 0
    assert out["n_samples"] == 300 and out["repeats"] == 20
