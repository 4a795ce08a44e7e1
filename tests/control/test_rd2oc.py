"""R-D²OC per agent: exact selection against brute force, flat-space and sphere
checks of the update against independent constructions, closed loop, controller."""

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.control import rd2oc
from rd2oc_swarm.control.lqr import cached_solution, solve_finite_horizon
from rd2oc_swarm.control.rd2oc import (
    DEFAULT_ALPHA_CONVENTION,
    MASS_RTOL,
    AgentController,
    alpha_for,
    bench_step,
    select_local_mass,
    stage_a,
    stage_b,
    update,
)
from rd2oc_swarm.errors import (
    ConfigError,
    LogUnavailableError,
    NotTangentError,
    PointNotOnManifoldError,
    ProtocolError,
    ShapeError,
)
from rd2oc_swarm.manifolds import Ellipsoid, Euclidean, Sphere

MANIFOLDS = {
    "euclidean": lambda: Euclidean(2),
    "sphere": lambda: Sphere(1.7),
    "ellipsoid": lambda: Ellipsoid(3.0, 2.0, 1.0),
}


# ----------------------------------------------------------------- reference
def reference_dist2(manifold, x, samples):
    """Squared distance by the documented rule, pair by pair: exact where the Log
    exists (chord < log_radius and no LogUnavailableError), else the squared chord."""
    out = np.empty(samples.shape[0])
    for j, q in enumerate(samples):
        chord2 = float(np.sum((q - x) ** 2))
        out[j] = chord2
        if np.sqrt(chord2) >= manifold.log_radius:
            continue
        try:
            out[j] = float(manifold.dist(x, q)) ** 2
        except LogUnavailableError:
            pass
    return out


def reference_selection(manifold, x, samples, beta, alpha, weighted):
    """All candidates' distances, a full sort by (score, index), then the greedy loop."""
    d2 = reference_dist2(manifold, x, samples)
    cand = [j for j in range(len(beta)) if beta[j] > 0]
    score = {j: d2[j] / beta[j] ** 2 if weighted else d2[j] for j in cand}
    ranked = sorted(cand, key=lambda j: (score[j], j))
    remaining, tol = alpha, alpha * MASS_RTOL
    idx, amounts = [], []
    for j in ranked:
        if remaining <= tol:
            break
        take = min(beta[j], remaining)
        remaining -= take
        idx.append(j)
        amounts.append(take)
    return np.array(idx, dtype=np.int64), np.array(amounts)


def assert_same_selection(got, want, alpha):
    (gi, gp), (wi, wp) = got, want
    np.testing.assert_array_equal(gi, wi)
    np.testing.assert_allclose(gp, wp, rtol=0, atol=1e-12 * alpha)


def random_state(manifold, rng, n, pattern, patch):
    """Samples, weights and a position; ``patch`` keeps every sample within half the Log radius."""
    x = manifold.random_uniform(1, rng)[0]
    if patch:
        radius = min(0.5 * manifold.log_radius, 1.0)
        w = manifold.to_tangent(x, rng.standard_normal((n, manifold.ambient_dim)))
        w *= (radius * rng.random(n) / np.maximum(np.linalg.norm(w, axis=-1), 1e-300))[:, None]
        samples = manifold.exp(x, w)
    else:
        samples = manifold.random_uniform(n, rng)
    if pattern == "uniform":
        beta = np.full(n, 1.0 / n)
    elif pattern == "sparse":
        beta = rng.random(n) * (rng.random(n) < 0.6) / n
    elif pattern == "ties":
        # Duplicated samples and weights, and a sample at the agent's own position.
        half = max(1, n // 2)
        samples = np.concatenate([samples[:half], samples[: n - half]])
        samples[0] = x
        beta = np.concatenate([np.full(half, 1.0 / n), np.full(n - half, 1.0 / n)])
    else:  # "partial": few weights, some tiny remainders
        beta = rng.random(n) / n
        beta[rng.random(n) < 0.3] *= 1e-6
    return x, samples, beta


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
        assert sum(rows) <= near.size + 2 * rd2oc.CUT_BLOCK, rows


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


# ---------------------------------------------------------------- controller
def make_target(manifold, n, rng):
    return SimpleNamespace(samples=manifold.random_uniform(n, rng), weights=np.full(n, 1.0 / n))


@pytest.mark.parametrize("name", ["sphere", "ellipsoid"])
@pytest.mark.parametrize("cache_size", [None, 8], ids=["cache", "tiny_cache"])
def test_controller_steps_equal_brute_force_along_a_trajectory(name, cache_size, monkeypatch):
    """The controller's cached bounds change the cost only: every step is the exact selection."""
    if cache_size is not None:
        monkeypatch.setattr(rd2oc._DistanceCache, "CAPACITY", cache_size)
    m = MANIFOLDS[name]()
    rng = np.random.default_rng(8)
    target = make_target(m, 120, rng)
    alpha = 1.0 / 40
    ctl = AgentController(3, m, target, alpha, 0.1, 10, 50.0, 40)
    x, v = target.samples[0].copy(), np.zeros(3)
    for _ in range(40):
        belief = ctl.belief
        res = ctl.plan(x, v)
        want_a = reference_selection(m, x, target.samples, belief, alpha, True)
        assert_same_selection((res.indices, res.pi), want_a, alpha)
        x, v = update(m, x, v, res.u, 0.1)
        want_b = reference_selection(m, x, target.samples, belief, alpha, False)
        taken = ctl.consume(x)
        np.testing.assert_allclose(taken, want_b[1].sum(), rtol=1e-12)
        after = ctl.belief
        expect = belief.copy()
        expect[want_b[0]] -= want_b[1]
        np.testing.assert_allclose(after, np.maximum(expect, 0.0), atol=1e-15)
        assert np.all(after >= 0)
    assert ctl.done and ctl.steps == 40
    np.testing.assert_allclose(ctl.belief.sum(), 0.0, atol=1e-12)


def test_cached_bound_is_not_used_where_the_log_may_fail():
    """A sample whose exact distance was cached just inside the Log radius, and whose
    Log fails after the agent moved away, is ranked by its chord, not by the old distance."""
    m = Ellipsoid(3.0, 2.0, 1.0)
    x0, e = np.array([0.0, 2.0, 0.0]), np.array([0.0, 0.0, 1.0])
    q = m.exp(x0, 0.995 * m.log_radius * e)
    x1 = m.exp(x0, -0.03 * e)
    side = m.to_tangent(x1, np.array([1.0, 0.0, 0.0]))
    chord1 = float(np.linalg.norm(q - x1))
    old_bound = float(m.dist(x0, q) - m.dist(x0, x1))
    p = m.exp(x1, 0.5 * (chord1 + old_bound) * side / np.linalg.norm(side))
    with pytest.raises(LogUnavailableError):
        m.dist(x1, q)
    assert chord1 < float(m.dist(x1, p)) < old_bound
    # Farther samples, so that the search could stop before reaching q.
    fill = [m.exp(x1, r * m.to_tangent(x1, d) / np.linalg.norm(m.to_tangent(x1, d)))
            for r, d in ((2.06, [1.0, 0.1, 0.0]), (2.07, [1.0, -0.1, 0.0]), (2.08, [1.0, 0.0, 0.2]))]
    target = SimpleNamespace(samples=np.stack([q, p, *fill]), weights=np.array([0.35, 0.35, 0.1, 0.1, 0.1]))
    ctl = AgentController(0, m, target, 0.3, 0.1, 5, 1.0, 5)
    ctl.plan(x0, np.zeros(3))
    want = reference_selection(m, x1, target.samples, target.weights, 0.3, False)
    np.testing.assert_array_equal(want[0], [0])
    ctl.consume(x1)
    np.testing.assert_allclose(ctl.belief, [0.05, 0.35, 0.1, 0.1, 0.1], atol=1e-15)


def test_a_neighbour_back_in_range_gets_what_it_missed():
    m = Sphere(1.0)
    rng = np.random.default_rng(7)
    target = make_target(m, 100, rng)
    a, b = (AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(2))
    x = target.samples[0]
    for _ in range(2):  # a consumes and broadcasts; nobody hears it
        a.plan(x, np.zeros(3))
        a.consume(x)
        a.outgoing()
    a.incoming([b.outgoing()])  # b comes in range and reports what it holds
    b.incoming([a.outgoing()])
    np.testing.assert_array_equal(b.belief, a.belief)
    assert b.belief.sum() < 1.0 - 0.09


def test_two_controllers_exchanging_deltas_agree():
    m = Sphere(1.0)
    rng = np.random.default_rng(4)
    target = make_target(m, 200, rng)
    ctls = [AgentController(i, m, target, 1.0 / 60, 0.1, 10, 20.0, 60) for i in range(2)]
    x = target.samples[[0, 100]].copy()
    v = np.zeros((2, 3))
    sizes = []
    for _ in range(25):
        u = np.stack([c.plan(x[i], v[i]).u for i, c in enumerate(ctls)])
        x, v = update(m, x, v, u, 0.1)
        for i, c in enumerate(ctls):
            c.consume(x[i])
        out = [c.outgoing() for c in ctls]
        sizes.append([d.n_entries for d in out])
        ctls[0].incoming([out[1]])
        ctls[1].incoming([out[0]])
        np.testing.assert_array_equal(ctls[0].belief, ctls[1].belief)
    # Each consumed alpha a step; the common belief lost both agents' consumption.
    own = [c.ledger.consumed(i) for i, c in enumerate(ctls)]
    for row in own:
        np.testing.assert_allclose(row.sum(), 25 / 60, rtol=1e-12)
    np.testing.assert_allclose(ctls[0].belief, np.maximum(target.weights - own[0] - own[1], 0.0), atol=1e-15)
    # Deltas carry the recent steps only (the versions travel with them), not the whole history.
    assert max(max(s) for s in sizes[5:]) <= 2 * max(s[0] for s in sizes[:2]) + 4


def test_a_silent_neighbour_is_not_resent_what_it_has():
    m = Sphere(1.0)
    rng = np.random.default_rng(6)
    target = make_target(m, 100, rng)
    a, b = (AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(2))
    x = target.samples[0]
    a.plan(x, np.zeros(3))
    a.consume(x)
    b.incoming([a.outgoing()])
    a.incoming([b.outgoing()])  # b reports what it holds of a
    d = a.outgoing()
    assert d.n_entries == 0
    np.testing.assert_array_equal(a.belief, b.belief)


def test_done_controller_brakes_and_consumes_nothing():
    m = Sphere(1.0)
    rng = np.random.default_rng(9)
    target = make_target(m, 50, rng)
    ctl = AgentController(0, m, target, 0.01, 0.1, 5, 1.0, 2)
    x, v = target.samples[1], m.to_tangent(target.samples[1], rng.standard_normal(3))
    for _ in range(2):
        assert not ctl.done
        res = ctl.plan(x, v)
        assert not res.braking
        assert ctl.consume(x) > 0
    assert ctl.done and ctl.steps == 2
    before = ctl.belief
    res = ctl.plan(x, v)
    assert res.braking
    np.testing.assert_allclose(res.u, -ctl.lqr.first_gain_scalars[1] * v)
    assert ctl.consume(x) == 0.0
    np.testing.assert_array_equal(ctl.belief, before)
    assert ctl.steps == 2


def test_controller_with_all_mass_gone_is_done():
    m = Sphere(1.0)
    target = SimpleNamespace(samples=np.array([[1.0, 0, 0], [0, 1.0, 0]]), weights=np.array([0.5, 0.5]))
    ctl = AgentController(0, m, target, 0.6, 0.1, 5, 1.0, 10)
    x = np.array([1.0, 0, 0])
    for _ in range(2):
        ctl.plan(x, np.zeros(3))
        ctl.consume(x)
    assert ctl.done and ctl.steps == 2
    assert ctl.plan(x, np.zeros(3)).braking


def test_controller_refuses_bad_configuration():
    m = Sphere(1.0)
    target = make_target(m, 10, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="capacity"):
        AgentController(0, m, target, 0.1, 0.1, 5, 1.0, 0)
    with pytest.raises(ConfigError, match="alpha"):
        AgentController(0, m, target, -1.0, 0.1, 5, 1.0, 10)
    with pytest.raises(PointNotOnManifoldError, match="samples"):
        AgentController(0, Sphere(2.0), target, 0.1, 0.1, 5, 1.0, 10)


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


def test_incoming_refuses_a_delta_for_another_target():
    m = Sphere(1.0)
    rng = np.random.default_rng(1)
    a = AgentController(0, m, make_target(m, 10, rng), 0.1, 0.1, 5, 1.0, 5)
    b = AgentController(1, m, make_target(m, 12, rng), 0.1, 0.1, 5, 1.0, 5)
    b.plan(np.array([0.0, 0.0, 1.0]), np.zeros(3))
    b.consume(np.array([0.0, 0.0, 1.0]))
    with pytest.raises(ProtocolError, match="12 samples"):
        a.incoming([b.outgoing()])


def test_deltas_and_their_held_versions_survive_the_wire():
    msgpack = pytest.importorskip("msgpack")
    from rd2oc_swarm.coverage.ledger import LedgerDelta

    m = Sphere(1.0)
    rng = np.random.default_rng(12)
    target = make_target(m, 80, rng)
    a, b = (AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(2))
    wire = lambda d: LedgerDelta.from_wire(msgpack.unpackb(msgpack.packb(d.to_wire()), raw=False), 80)  # noqa: E731
    x = target.samples[[0, 40]]
    for _ in range(4):
        for i, c in enumerate((a, b)):
            c.plan(x[i], np.zeros(3))
            c.consume(x[i])
        da, db = a.outgoing(), b.outgoing()
        a.incoming([wire(db)])
        b.incoming([wire(da)])
        np.testing.assert_array_equal(a.belief, b.belief)
    # b's delta tells what b holds of a (its held versions) without resending a's entries
    d = wire(b.outgoing())
    assert 0 not in d.agents and d.held[0] == 4 and d.origin == 1


# ------------------------------------------------------- the controller's caches
walks = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**32 - 1),
        "name": st.sampled_from(["euclidean", "sphere", "ellipsoid"]),
        "n": st.integers(30, 300),
        "per_sample": st.sampled_from([1 / 3, 1.0, 4.0]),  # alpha in units of one sample's weight
        "weights": st.sampled_from(["uniform", "random"]),
    }
)


def assert_same_plan(res, want_indices, want_pi, alpha):
    assert_same_selection((res.indices, res.pi), (want_indices, want_pi), alpha)


@settings(max_examples=20, deadline=None)
@given(walk=walks, toggling=st.booleans())
def test_controller_equals_uncached_selections_along_random_moves(walk, toggling):
    """Whatever the controller reuses (Stage B's listing at the next point, Stage A's re-keying of
    it, the exact results at a point, the carried bounds, on and off), every step selects what the
    uncached selection selects on the same belief, also when neighbours' consumption arrives in
    between; and u follows eta_lin = sum pi eta / sum pi exactly."""
    if toggling:  # the carried bounds come on and go off every few calls
        saved = rd2oc._DistanceCache.HARD, rd2oc._DistanceCache.CALM
        rd2oc._DistanceCache.HARD, rd2oc._DistanceCache.CALM = 2, 2
        try:
            _walk(walk)
        finally:
            rd2oc._DistanceCache.HARD, rd2oc._DistanceCache.CALM = saved
    else:
        _walk(walk)


def _walk(walk):
    m = MANIFOLDS[walk["name"]]()
    rng = np.random.default_rng(walk["seed"])
    n = walk["n"]
    weights = np.full(n, 1.0 / n) if walk["weights"] == "uniform" else rng.random(n) + 0.05
    target = SimpleNamespace(samples=m.random_uniform(n, rng), weights=weights / weights.sum())
    alpha = walk["per_sample"] / n
    capacity = 10**6
    ctl = AgentController(0, m, target, alpha, 0.1, 5, 20.0, capacity)
    other = AgentController(1, m, target, alpha, 0.1, 5, 20.0, capacity)
    x = target.samples[0].copy()
    y = target.samples[n // 2].copy()
    step = 0.3 * min(m.log_radius, 2.0) / np.sqrt(n)
    active = False  # the last plan was not a braking one
    for _ in range(30):
        move = rng.random()
        if move < 0.1:  # a jump
            x = m.random_uniform(1, rng)[0]
        elif move < 0.9:  # a short move
            w = m.to_tangent(x, rng.standard_normal(m.ambient_dim))
            x = m.exp(x, step * rng.random() * w / max(np.linalg.norm(w), 1e-300))
        # else: stay at the same point
        belief = ctl.belief
        want = stage_b(m, x, target.samples, belief, alpha)
        taken = ctl.consume(x)
        np.testing.assert_allclose(taken, want[1].sum() if active else 0.0, rtol=1e-12)
        if rng.random() < 0.5:  # a neighbour's consumption arrives between the stages
            other.plan(y, np.zeros(m.ambient_dim))
            other.consume(y)
            ctl.incoming([other.outgoing()])
        belief = ctl.belief
        v = m.to_tangent(x, rng.standard_normal(m.ambient_dim))
        res = ctl.plan(x, v)
        active = not res.braking
        if active:
            assert_same_plan(res, *select_local_mass(m, x, target.samples, belief, alpha), alpha)
            np.testing.assert_array_equal(res.eta_lin, res.pi @ res.eta / res.pi.sum())
            k_p, k_v = ctl.lqr.first_gain_scalars
            np.testing.assert_array_equal(res.u, k_p * res.eta_lin - k_v * v)
            assert res.rho_max == float(np.sqrt(np.max(np.einsum("ij,ij->i", res.eta, res.eta))))


@pytest.mark.parametrize("name", ["sphere", "ellipsoid"])
def test_hard_searches_turn_the_carried_bounds_on_and_off(name, monkeypatch):
    """A large mass budget on a ring of remaining mass makes many exact distances: the bound
    entries come on, the selections stay exact (brute force), and they go off once it is easy."""
    monkeypatch.setattr(rd2oc._DistanceCache, "CALM", 4)
    m = MANIFOLDS[name]()
    rng = np.random.default_rng(3)
    target = make_target(m, 400, rng)
    alpha = 12.0 / 400
    ctl = AgentController(0, m, target, alpha, 0.1, 10, 50.0, 30)
    x, v = target.samples[0].copy(), np.zeros(3)
    seen = []
    for k in range(30):
        belief = ctl.belief
        res = ctl.plan(x, v)
        if k % 5 == 0:
            want = reference_selection(m, x, target.samples, belief, alpha, True)
            assert_same_selection((res.indices, res.pi), want, alpha)
        x, v = update(m, x, v, res.u, 0.1)
        want_b = stage_b(m, x, target.samples, belief, alpha)
        taken = ctl.consume(x)
        np.testing.assert_allclose(taken, want_b[1].sum(), rtol=1e-12)
        seen.append(ctl._cache.tracking)
    assert any(seen)
    # Easy searches from here on (a tiny budget at the same point): the entries are dropped.
    easy = AgentController(0, m, target, 1e-6, 0.1, 10, 50.0, 30)
    easy._cache = ctl._cache
    for _ in range(2 * rd2oc._DistanceCache.CALM):
        easy.consume(x)
        easy.plan(x, np.zeros(3))
    assert not easy._cache.tracking and easy._cache.m == 0


def test_outgoing_carries_its_versions_in_held_and_no_version_only_entries():
    m = Sphere(1.0)
    rng = np.random.default_rng(14)
    target = make_target(m, 60, rng)
    ctls = [AgentController(i, m, target, 0.02, 0.1, 5, 1.0, 20) for i in range(3)]
    x = target.samples[[0, 20, 40]]
    heard: list = [[], [], []]
    for _ in range(4):
        for i, c in enumerate(ctls):
            c.incoming(heard[i])
            c.consume(x[i])
            c.plan(x[i], np.zeros(3))
        out = [c.outgoing() for c in ctls]
        for i, d in enumerate(out):
            assert dict(d.held) == ctls[i].ledger.versions() and d.origin == i
            assert all(a.n_entries > 0 for a in d.agents.values())
        heard = [[out[j] for j in range(3) if j != i] for i in range(3)]
    for c in ctls[1:]:
        c.incoming([d for j, d in enumerate(out) if j != c.agent_id])
    ctls[0].incoming(out[1:])
    assert len({c.belief.tobytes() for c in ctls}) == 1


def test_incoming_merges_nothing_when_a_delta_fails_validation():
    from rd2oc_swarm.coverage.ledger import AgentDelta, LedgerDelta

    m = Sphere(1.0)
    rng = np.random.default_rng(2)
    target = make_target(m, 10, rng)
    a, b = (AgentController(i, m, target, 0.1, 0.1, 5, 1.0, 5) for i in range(2))
    b.plan(target.samples[0], np.zeros(3))
    b.consume(target.samples[0])
    bad = LedgerDelta(10, {2: AgentDelta(1, 0, 1, np.array([3]), np.array([np.nan]), np.array([1]))})
    before = a.belief
    with pytest.raises(ProtocolError, match="not finite"):
        a.incoming([b.outgoing(), bad])
    np.testing.assert_array_equal(a.belief, before)
