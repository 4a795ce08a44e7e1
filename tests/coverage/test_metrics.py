"""Coverage progress and W2: closed forms, exact sphere distances, the graph fallback."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.coverage import (
    GroundCost,
    coverage_progress,
    uniform_target,
    w2,
    w2_result,
    w2_static,
)
from rd2oc_swarm.coverage.metrics import w2_pair
from rd2oc_swarm.errors import LogUnavailableError, ShapeError
from rd2oc_swarm.manifolds import Euclidean, Sphere

seeds = st.integers(0, 2**32 - 1)


class ShortLogSphere(Sphere):
    """A sphere whose log refuses pairs at or beyond a reduced log_radius,
    so the fallback can be checked against the distance known everywhere."""

    def __init__(self, radius: float, frac: float):
        super().__init__(radius)
        self.log_radius = frac * np.pi * radius

    def _log(self, x, y):
        v = super()._log(x, y)
        if np.any(np.linalg.norm(v, axis=-1) >= self.log_radius):
            raise LogUnavailableError("beyond the reduced log_radius")
        return v


def sphere_dist(r, x, y):
    """Great-circle distance, atan2 form (accurate at every angle), shape=[len(x), len(y)]."""
    cross = np.linalg.norm(np.cross(x[:, None, :], y[None, :, :]), axis=-1)
    return r * np.arctan2(cross, x @ y.T)


def random_weights(rng, n):
    w = rng.random(n) + 0.05
    return w / w.sum()


# -------------------------------------------------------- coverage progress
@settings(max_examples=50, deadline=None)
@given(seed=seeds, n=st.integers(1, 30), agents=st.integers(1, 5))
def test_progress_uses_the_teams_combined_knowledge(seed, n, agents):
    rng = np.random.default_rng(seed)
    beta0 = random_weights(rng, n)
    beliefs = [beta0 * rng.random(n) for _ in range(agents)]
    p = coverage_progress(beliefs, beta0)
    assert 0.0 <= p <= 1.0
    # Each agent alone knows of less consumption than the team.
    for b in beliefs:
        assert coverage_progress(b, beta0) <= p + 1e-12
    covered = sum(beta0[j] - min(b[j] for b in beliefs) for j in range(n))
    assert p == pytest.approx(covered, abs=1e-12)
    assert coverage_progress(np.stack(beliefs), beta0) == p


def test_progress_edge_cases():
    beta0 = np.array([0.25, 0.75])
    assert coverage_progress(beta0, beta0) == 0.0
    assert coverage_progress(np.zeros(2), beta0) == 1.0
    assert coverage_progress([beta0, np.zeros(2)], beta0) == 1.0
    assert coverage_progress(np.array([0.25, 0.0]), beta0) == pytest.approx(0.75)
    # Unnormalized beta0: progress is still a fraction.
    assert coverage_progress(np.array([1.0, 0.0]), np.array([1.0, 1.0])) == pytest.approx(0.5)


@pytest.mark.parametrize(
    "beliefs, beta0, error, match",
    [
        ([], np.ones(2) / 2, ValueError, "empty sequence"),
        (np.ones(3) / 3, np.ones(2) / 2, ShapeError, "belief_or_beliefs: expected shape"),
        (np.array([-0.1, 0.5]), np.ones(2) / 2, ValueError, "must be >= 0"),
        (np.array([0.6, 0.5]), np.ones(2) / 2, ValueError, "exceeds beta0"),
        (np.zeros(2), np.zeros(2), ValueError, "positive sum"),
        (np.zeros(2), np.ones((2, 1)), ShapeError, "beta0"),
    ],
)
def test_progress_rejects_bad_input(beliefs, beta0, error, match):
    with pytest.raises(error, match=match):
        coverage_progress(beliefs, beta0)


# ------------------------------------------------------------ closed forms
@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(1, 20), m=st.integers(1, 20))
def test_dirac_against_anything_in_the_plane(seed, n, m):
    """W2(delta_x, nu)^2 = sum_j beta_j |x - q_j|^2, and W2 of a Dirac to many is the same."""
    rng = np.random.default_rng(seed)
    E = Euclidean(2)
    x = rng.normal(size=(1, 2))
    q = rng.normal(size=(n, 2)) * 3
    b = random_weights(rng, n)
    want = np.sqrt(np.sum(b * np.sum((q - x) ** 2, axis=1)))
    assert w2(E, x, 1.0, q, b, support="points") == pytest.approx(want, rel=1e-9)
    assert w2(E, np.repeat(x, m, axis=0), 0.01, q, b, support="points") == pytest.approx(want, rel=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(1, 30))
def test_equal_size_uniform_sets_on_the_line_match_in_sorted_order(seed, n):
    rng = np.random.default_rng(seed)
    E = Euclidean(1)
    x, y = rng.normal(size=(n, 1)), rng.normal(size=(n, 1)) * 2 + 1
    want = np.sqrt(np.mean((np.sort(x[:, 0]) - np.sort(y[:, 0])) ** 2))
    assert w2(E, x, 1.0, y, np.full(n, 1 / n), support="points") == pytest.approx(want, rel=1e-9, abs=1e-12)


def test_two_diracs_against_two_diracs():
    E = Euclidean(2)
    a, b = np.array([0.0, 0.0]), np.array([4.0, 0.0])
    c, d = np.array([1.0, 1.0]), np.array([3.0, -2.0])
    want = np.sqrt(min(np.sum((a - c) ** 2) + np.sum((b - d) ** 2), np.sum((a - d) ** 2) + np.sum((b - c) ** 2)) / 2)
    assert w2(E, np.stack([a, b]), 1.0, np.stack([c, d]), [0.5, 0.5], support="points") == pytest.approx(
        want, rel=1e-12
    )


# ---------------------------------------------------------- basic properties
@settings(max_examples=15, deadline=None)
@given(seed=seeds, r=st.floats(0.5, 3.0), support=st.sampled_from(["bins", "points"]))
def test_w2_of_the_target_with_itself_is_zero(seed, r, support):
    rng = np.random.default_rng(seed)
    S = Sphere(r)
    q = S.random_uniform(40, rng)
    b = random_weights(rng, 40)
    assert w2(S, q, b, q, b, support=support) == pytest.approx(0.0, abs=1e-7 * r)


@settings(max_examples=15, deadline=None)
@given(seed=seeds, manifold=st.sampled_from([Euclidean(2), Sphere(1.5)]))
def test_w2_is_symmetric(seed, manifold):
    rng = np.random.default_rng(seed)
    x, y = manifold.random_uniform(25, rng), manifold.random_uniform(30, rng)
    wx, wy = random_weights(rng, 25), random_weights(rng, 30)
    assert w2(manifold, x, wx, y, wy, support="points") == pytest.approx(
        w2(manifold, y, wy, x, wx, support="points"), rel=1e-9
    )


@settings(max_examples=15, deadline=None)
@given(seed=seeds, r=st.floats(0.5, 3.0))
def test_dirac_on_the_sphere_matches_great_circle_distances(seed, r):
    rng = np.random.default_rng(seed)
    S = Sphere(r)
    x, q = S.random_uniform(1, rng), S.random_uniform(60, rng)
    b = random_weights(rng, 60)
    want = np.sqrt(np.sum(b * sphere_dist(r, x, q)[0] ** 2))
    assert w2(S, x, 1.0, q, b, support="points") == pytest.approx(want, rel=1e-10)
    assert w2_static(S, x, q, b) == pytest.approx(want, rel=1e-10)


# ---------------------------------------------------------------- fallback
@pytest.fixture(scope="module")
def short_sphere_costs():
    rng = np.random.default_rng(7)
    r = 2.0
    S = ShortLogSphere(r, 0.4)
    q = Sphere(r).random_uniform(150, rng)
    g = GroundCost(S, q)
    x = Sphere(r).random_uniform(60, rng)
    return S, q, g, x, g.node_distances(np.arange(q.shape[0])), g.point_distances(x)


def test_fallback_is_exact_within_log_radius_and_an_upper_bound_beyond(short_sphere_costs):
    S, q, g, x, node_d, point_d = short_sphere_costs
    assert g.n_fallback > 0
    for got, exact in ((node_d, sphere_dist(S.radius, q, q)), (point_d, sphere_dist(S.radius, x, q))):
        near = exact < S.log_radius * (1 - 1e-9)
        np.testing.assert_allclose(got[near], exact[near], rtol=0, atol=1e-12 * S.radius)
        assert np.all(got >= exact - 1e-12 * S.radius)
        # A good bound: a few per cent at most on this graph (k = 64, 150 samples + 512 helpers).
        assert np.all(got[~near] <= 1.06 * exact[~near])


def test_w2_with_the_fallback_bounds_the_exact_w2(short_sphere_costs):
    S, q, g, x, _, _ = short_sphere_costs
    rng = np.random.default_rng(3)
    b = random_weights(rng, q.shape[0])
    wx = random_weights(rng, x.shape[0])
    got = w2(S, x, wx, q, b, support="points", ground=g)
    import ot

    exact = np.sqrt(ot.emd2(wx, b, sphere_dist(S.radius, x, q) ** 2))
    assert exact - 1e-9 <= got <= 1.03 * exact


@settings(max_examples=10, deadline=None)
@given(seed=seeds)
def test_binned_w2_is_within_its_quantization_bound(seed):
    rng = np.random.default_rng(seed)
    S = Sphere(1.0)
    q = S.random_uniform(80, rng)
    b = random_weights(rng, 80)
    g = GroundCost(S, q, n_helpers=64)
    x = S.random_uniform(300, rng)
    binned = w2_result(S, x, 0.01, q, b, ground=g)
    points = w2_result(S, x, 0.01, q, b, support="points", ground=g)
    assert binned.support == "bins" and binned.n_support <= 80 + 64
    assert binned.quantization > 0 and points.quantization == 0
    assert abs(binned.value - points.value) <= binned.quantization + 1e-9


def test_static_agents_are_farther_than_the_target_from_itself():
    rng = np.random.default_rng(11)
    S = Sphere(1.0)
    t = uniform_target(S, 200, rng)
    starts = S.exp(np.array([0, 0, 1.0]), 0.05 * np.c_[rng.normal(size=(6, 2)), np.zeros(6)])
    static = w2_static(S, starts, t.samples, t.weights)
    itself = w2(S, t.samples, t.weights, t.samples, t.weights)
    fresh = w2(S, S.random_uniform(2000, rng), 1.0, t.samples, t.weights)
    assert itself == pytest.approx(0.0, abs=1e-7)
    assert static > fresh > itself
    # Six agents near the pole against a uniform target: at least the root-mean-square distance
    # from the pole cap to the sphere, sqrt(E[theta^2]) with theta uniform-in-area, minus the cap.
    assert static > np.sqrt(np.pi**2 / 2 - 2) - 0.2


# ------------------------------------------------------------ w2 and w2_static together
@settings(max_examples=10, deadline=None)
@given(seed=seeds, support=st.sampled_from(["bins", "points"]))
def test_w2_pair_equals_the_two_calls_where_distances_are_exact(seed, support):
    rng = np.random.default_rng(seed)
    S = Sphere(1.0)
    q = S.random_uniform(60, rng)
    b = random_weights(rng, 60)
    x = S.random_uniform(200, rng)
    starts = S.random_uniform(4, rng)
    moving, static = w2_pair(S, x, 0.01, starts, q, b, support=support)
    assert moving == w2(S, x, 0.01, q, b, support=support)
    assert static == w2_static(S, starts, q, b)
    import ot

    assert static == pytest.approx(np.sqrt(ot.emd2(np.full(4, 0.25), b, sphere_dist(1.0, starts, q) ** 2)), rel=1e-9)


def test_w2_pair_shares_one_ground_and_stays_between_the_truth_and_two_grounds():
    """With one GroundCost, w2_static may use more exact distances than a fresh one: the
    cost can only drop, never below the geodesic one."""
    rng = np.random.default_rng(13)
    r = 2.0
    q = Sphere(r).random_uniform(120, rng)
    b = random_weights(rng, 120)
    x = Sphere(r).random_uniform(400, rng)
    starts = Sphere(r).exp(np.array([0.0, 0.0, r]), 0.1 * np.c_[rng.normal(size=(5, 2)), np.zeros(5)])
    S = ShortLogSphere(r, 0.4)
    g = GroundCost(S, q)
    moving, static = w2_pair(S, x, 0.0025, starts, q, b, ground=g)
    assert g.n_fallback > 0 and g._have_graph.any()
    assert moving == w2(ShortLogSphere(r, 0.4), x, 0.0025, q, b)
    alone = w2_static(ShortLogSphere(r, 0.4), starts, q, b)
    import ot

    exact = np.sqrt(ot.emd2(np.full(5, 0.2), b, sphere_dist(r, starts, q) ** 2))
    assert exact - 1e-9 <= static <= alone + 1e-12


# ------------------------------------------------------------------ errors
def test_w2_rejects_bad_arguments():
    E = Euclidean(2)
    q = np.zeros((3, 2))
    with pytest.raises(ValueError, match="support: expected 'bins' or 'points'"):
        w2(E, q, 1.0, q, np.ones(3) / 3, support="grid")
    with pytest.raises(ValueError, match="visited_weights: expected a positive mass"):
        w2(E, q, 0.0, q, np.ones(3) / 3)
    with pytest.raises(ShapeError, match="sample_weights"):
        w2(E, q, 1.0, q, np.ones(2) / 2)
    with pytest.raises(ValueError, match="sample_weights: expected weights >= 0"):
        w2(E, q, 1.0, q, np.array([1.0, -1.0, 1.0]))
    with pytest.raises(ShapeError, match="visited"):
        w2(E, np.zeros((0, 2)), 1.0, q, np.ones(3) / 3)
    with pytest.raises(ValueError, match="ground: was built for another"):
        w2(E, q, 1.0, q + 1, np.ones(3) / 3, ground=GroundCost(E, q))


def test_on_the_ellipsoid_far_pairs_fall_back_and_near_pairs_stay_exact():
    manifolds = pytest.importorskip("rd2oc_swarm.manifolds")
    if not hasattr(manifolds, "Ellipsoid"):
        pytest.skip("Ellipsoid not available yet")
    E = manifolds.Ellipsoid(3.0, 2.0, 1.0)
    rng = np.random.default_rng(5)
    t = uniform_target(E, 50, rng)
    g = GroundCost(E, t.samples, n_helpers=64, k=16)
    d = g.node_distances(np.arange(50))
    assert g.n_fallback > 0
    np.testing.assert_allclose(d, d.T, rtol=1e-9, atol=1e-12)
    chord = np.linalg.norm(t.samples[:, None] - t.samples[None], axis=-1)
    assert np.all(d >= chord - 1e-12)
    near = np.nonzero((chord < 0.5 * E.log_radius) & (chord > 0))
    np.testing.assert_allclose(d[near], E.dist(t.samples[near[0]], t.samples[near[1]]), rtol=1e-12)
    assert w2(E, t.samples, t.weights, t.samples, t.weights, ground=g) == pytest.approx(0.0, abs=1e-9)
    assert w2_static(E, t.samples[:3], t.samples, t.weights, ground=g) > 0.5


# ------------------------------------------------------------------ prefetch
@pytest.mark.parametrize("kind", ["ellipsoid", "short_sphere"])
@settings(max_examples=12, deadline=None)
@given(seed=seeds, n_ahead=st.integers(0, 60), extra=st.integers(0, 10), batches=st.integers(1, 4))
def test_prefetched_ground_gives_the_same_w2_bit_for_bit(kind, seed, n_ahead, extra, batches):
    """Prefetching any bins (visited ones, unvisited ones, in any batches) changes no figure: the
    rows, the margin and the fallbacks come out as from a fresh ground."""
    from rd2oc_swarm.manifolds import Ellipsoid

    rng = np.random.default_rng(seed)
    make = (lambda: Ellipsoid(3.0, 2.0, 1.0)) if kind == "ellipsoid" else (lambda: ShortLogSphere(2.0, 0.4))
    m = make()
    q = m.random_uniform(40, rng)
    b = random_weights(rng, 40)
    x = m.random_uniform(150, rng)
    starts = m.random_uniform(3, rng)
    fresh = GroundCost(m, q, n_helpers=48, k=12)
    want = w2_pair(m, x, 1.0, starts, q, b, ground=fresh)
    ahead = GroundCost(m, q, n_helpers=48, k=12)
    visited_bins = np.unique(ahead.node_index(x))
    chosen = np.concatenate([rng.permutation(visited_bins)[:n_ahead], rng.integers(0, ahead.nodes.shape[0], extra)])
    for part in np.array_split(chosen, batches):
        ahead.prefetch(part)
    assert w2_pair(m, x, 1.0, starts, q, b, ground=ahead) == want
    assert ahead.n_fallback == fresh.n_fallback and ahead.margin == fresh.margin


def test_prefetch_takes_the_first_exact_distances_off_the_later_rows():
    from rd2oc_swarm.manifolds import Ellipsoid

    m = Ellipsoid(3.0, 2.0, 1.0)
    rng = np.random.default_rng(8)
    q = m.random_uniform(40, rng)
    nodes = np.arange(20)
    counted = []

    def count(g):
        exact = g.exact_pairs

        def counting(x, y):
            counted.append(len(x))
            return exact(x, y)

        g.exact_pairs = counting
        return g

    fresh = count(GroundCost(m, q, n_helpers=48, k=12))
    want = fresh.node_distances(nodes)
    fresh_pairs = sum(counted[1:])  # after the graph's edges
    counted.clear()
    ahead = count(GroundCost(m, q, n_helpers=48, k=12))
    assert ahead.prefetch(nodes) == 20 and ahead.prefetch(nodes) == 0  # each node once
    counted.clear()
    np.testing.assert_array_equal(ahead.node_distances(nodes), want)
    assert sum(counted) < fresh_pairs / 2, (sum(counted), fresh_pairs)
    assert GroundCost(Euclidean(2), np.zeros((3, 2))).prefetch([0, 1]) == 0  # no graph where every pair is exact
