"""One agent's method state (AgentController): every step the exact selection whatever its caches
reuse, braking when done, and Stage C -- the deltas it sends against what its neighbours report,
and what it merges."""

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.control import bounds
from rd2oc_swarm.control.controller import AgentController
from rd2oc_swarm.control.rd2oc import stage_b, update
from rd2oc_swarm.control.selection import select_local_mass
from rd2oc_swarm.coverage.delta import AGENT, COMPLETE, COUNT, SINCE, VERSION, Delta, Versions, join, least_versions
from rd2oc_swarm.errors import ConfigError, LedgerError, LogUnavailableError, PointNotOnManifoldError
from rd2oc_swarm.manifolds import Ellipsoid, Sphere
from rd2oc_swarm.sim import Radio
from rd2oc_swarm.wire import messages

from .helpers import MANIFOLDS, assert_same_selection, make_target, reference_selection


# ------------------------------------------------------------ exact steps
@pytest.mark.parametrize("name", ["sphere", "ellipsoid"])
@pytest.mark.parametrize("cache_size", [None, 8], ids=["cache", "tiny_cache"])
def test_controller_steps_equal_brute_force_along_a_trajectory(name, cache_size, monkeypatch):
    """The controller's cached bounds change the cost only: every step is the exact selection."""
    if cache_size is not None:
        monkeypatch.setattr(bounds._DistanceCache, "CAPACITY", cache_size)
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
    fill = [
        m.exp(x1, r * m.to_tangent(x1, d) / np.linalg.norm(m.to_tangent(x1, d)))
        for r, d in ((2.06, [1.0, 0.1, 0.0]), (2.07, [1.0, -0.1, 0.0]), (2.08, [1.0, 0.0, 0.2]))
    ]
    target = SimpleNamespace(samples=np.stack([q, p, *fill]), weights=np.array([0.35, 0.35, 0.1, 0.1, 0.1]))
    ctl = AgentController(0, m, target, 0.3, 0.1, 5, 1.0, 5)
    ctl.plan(x0, np.zeros(3))
    want = reference_selection(m, x1, target.samples, target.weights, 0.3, False)
    np.testing.assert_array_equal(want[0], [0])
    ctl.consume(x1)
    np.testing.assert_allclose(ctl.belief, [0.05, 0.35, 0.1, 0.1, 0.1], atol=1e-15)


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
        saved = bounds._DistanceCache.HARD, bounds._DistanceCache.CALM
        bounds._DistanceCache.HARD, bounds._DistanceCache.CALM = 2, 2
        try:
            _walk(walk)
        finally:
            bounds._DistanceCache.HARD, bounds._DistanceCache.CALM = saved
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
            ctl.incoming(other.outgoing(ctl.held()))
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
    monkeypatch.setattr(bounds._DistanceCache, "CALM", 4)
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
    for _ in range(2 * bounds._DistanceCache.CALM):
        easy.consume(x)
        easy.plan(x, np.zeros(3))
    assert not easy._cache.tracking and easy._cache.m == 0


# ------------------------------------------------------------------ Stage C
def _exchange(radio, ctls, heard):
    """One exchange through ``radio`` (a :class:`rd2oc_swarm.sim.Radio`); ``heard[i]``: who is in range of ``i``.

    Returns the deltas sent and the inbox each gets."""
    in_range = np.zeros((len(ctls), len(ctls)), dtype=bool)
    for i, js in enumerate(heard):
        in_range[i, js] = True
    out = radio.exchange(ctls, in_range)
    return out, radio.inboxes


def _rows(delta):
    return delta.parts[:, AGENT].tolist()


def test_a_neighbour_back_in_range_gets_what_it_missed():
    m = Sphere(1.0)
    rng = np.random.default_rng(7)
    target = make_target(m, 100, rng)
    a, b = (AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(2))
    x = target.samples[0]
    for _ in range(2):  # a consumes and broadcasts; nobody hears it
        a.plan(x, np.zeros(3))
        a.consume(x)
        a.outgoing(None)
    # b comes in range for one exchange: it has reported nothing, so a sends everything it did, from version 0
    out, inboxes = _exchange(Radio(2), [a, b], [[1], [0]])
    assert _rows(out[0]) == [0] and out[0].parts[0, SINCE] == 0
    b.incoming(inboxes[1])
    np.testing.assert_array_equal(b.belief, a.belief)
    assert b.belief.sum() < 1.0 - 0.09
    assert b.ledger.versions() == {0: 2, 1: 0}


def test_two_controllers_exchanging_deltas_agree():
    m = Sphere(1.0)
    rng = np.random.default_rng(4)
    target = make_target(m, 200, rng)
    ctls = [AgentController(i, m, target, 1.0 / 60, 0.1, 10, 20.0, 60) for i in range(2)]
    x = target.samples[[0, 100]].copy()
    v = np.zeros((2, 3))
    sizes = []
    radio = Radio(2)
    inboxes = radio.inboxes
    for k in range(26):  # the simulator's tick order
        for i, c in enumerate(ctls):
            c.incoming(inboxes[i])
        # each heard everything the other did up to the last tick
        np.testing.assert_array_equal(ctls[0].belief, ctls[1].belief)
        if k == 25:
            break
        for i, c in enumerate(ctls):
            if k > 0:
                c.consume(x[i])
        u = np.stack([c.plan(x[i], v[i]).u for i, c in enumerate(ctls)])
        out, inboxes = _exchange(radio, ctls, [[1], [0]])
        sizes.append([d.n_entries for d in out])
        assert all(_rows(d) in ([i], []) for i, d in enumerate(out))  # its own row only: nothing echoed back
        x, v = update(m, x, v, u, 0.1)
    # Each consumed alpha a step; the common belief lost both agents' consumption.
    own = [c.ledger.consumed(i) for i, c in enumerate(ctls)]
    for row in own:
        np.testing.assert_allclose(row.sum(), 24 / 60, rtol=1e-12)
    np.testing.assert_allclose(ctls[0].belief, np.maximum(target.weights - own[0] - own[1], 0.0), atol=1e-15)
    # Deltas carry the recent steps only (what the other's report lacks), not the whole history.
    assert max(max(s) for s in sizes[5:]) <= 2 * max(max(s) for s in sizes[:3]) + 4
    assert sum(sum(s) for s in sizes) < 0.5 * len(sizes) * sum(float((r > 0).sum()) for r in own)


def test_a_silent_neighbour_is_not_resent_what_it_has():
    m = Sphere(1.0)
    rng = np.random.default_rng(6)
    target = make_target(m, 100, rng)
    a, b = (AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(2))
    x = target.samples[0]
    a.plan(x, np.zeros(3))
    a.consume(x)
    b.incoming(a.outgoing(None))
    d = a.outgoing(least_versions([b.held()]))  # b reports what it holds of a
    assert d.n_entries == 0 and d.n_parts == 0
    np.testing.assert_array_equal(a.belief, b.belief)


def test_outgoing_without_receivers_advertises_only_what_is_new():
    m = Sphere(1.0)
    rng = np.random.default_rng(10)
    target = make_target(m, 80, rng)
    a, b = (AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(2))
    y = target.samples[40]
    b.plan(y, np.zeros(3))
    b.consume(y)
    a.incoming(b.outgoing(None))
    x = target.samples[0]
    a.plan(x, np.zeros(3))
    a.consume(x)
    first = a.outgoing(None)
    assert _rows(first) == [0] and first.parts[0, SINCE] == 0  # its own row only, all of it; b's row is b's news
    np.testing.assert_array_equal(first.entries_of(0)[1], a.ledger.consumed(0)[first.indices])
    assert a.outgoing(None).n_parts == 0  # nothing new since
    a.plan(x, np.zeros(3))
    a.consume(x)
    second = a.outgoing(None)
    assert _rows(second) == [0] and second.parts[0, SINCE] == 1 and second.parts[0, VERSION] == 2
    assert (a.ledger.stamps(0)[second.indices] == 2).all()
    assert set(second.indices.tolist()) == set(np.flatnonzero(a.ledger.stamps(0) == 2).tolist())


def test_news_cross_each_hop_and_stop_once_every_neighbour_reports_them():
    """A line 0 - 1 - 2: what 0 consumed reaches 2 through 1, one exchange later per relaying hop;
    1 stops relaying it once 2 reports it, and nobody sends it back to 0."""
    m = Sphere(1.0)
    rng = np.random.default_rng(11)
    target = make_target(m, 60, rng)
    ctls = [AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(3)]
    heard = [[1], [0, 2], [1]]
    x = target.samples[0]
    ctls[0].plan(x, np.zeros(3))
    ctls[0].consume(x)
    radio = Radio(3)
    inboxes = radio.inboxes
    relayed, knows = [], []
    for _ in range(8):
        for i, c in enumerate(ctls):
            c.incoming(inboxes[i])
        knows.append([c.ledger.versions().get(0, 0) for c in ctls])
        out, inboxes = _exchange(radio, ctls, heard)
        relayed.append([0 in _rows(d) for d in out])
    # the reports are one exchange old: 0 sends it until 1's report shows it (exchanges 0 and 1) ...
    assert [r[0] for r in relayed] == [True, True] + [False] * 6
    assert [k[1] for k in knows].index(1) == 1
    # ... and 1, which held it from exchange 1 on, relays it from the exchange after (2) until 2's report shows it
    assert [r[1] for r in relayed] == [False, False, True, True] + [False] * 4
    assert [k[2] for k in knows].index(1) == 3
    assert not any(r[2] for r in relayed)  # 2's only neighbour holds it: never echoed
    assert len({c.belief.tobytes() for c in ctls}) == 1


def test_an_inbox_merges_as_its_deltas_one_by_one():
    m = Sphere(1.0)
    rng = np.random.default_rng(13)
    target = make_target(m, 50, rng)
    senders = [AgentController(i, m, target, 0.04, 0.1, 5, 1.0, 20) for i in (1, 2, 3)]
    for j, c in enumerate(senders):
        for _ in range(j + 1):
            c.plan(target.samples[10 * j], np.zeros(3))
            c.consume(target.samples[10 * j])
    senders[1].incoming(senders[0].outgoing(None))  # 2 knows of 1: its later delta may carry 1's row too
    senders[1].outgoing(None)
    deltas = [c.outgoing(Versions.of({})) for c in senders]
    assert 1 in _rows(deltas[1])  # an agent named in two parts of the inbox
    joined, one_by_one = (AgentController(0, m, target, 0.04, 0.1, 5, 1.0, 20) for _ in range(2))
    assert joined.incoming(join(deltas)) > 0
    for d in deltas:
        one_by_one.incoming(d)
    np.testing.assert_array_equal(joined.belief, one_by_one.belief)
    assert joined.ledger.versions() == one_by_one.ledger.versions() == {0: 0, 1: 1, 2: 2, 3: 3}
    assert joined.incoming(join(deltas)) == 0  # merging again changes nothing


def test_incoming_refuses_a_delta_naming_a_sample_beyond_its_target():
    m = Sphere(1.0)
    rng = np.random.default_rng(1)
    a = AgentController(0, m, make_target(m, 10, rng), 0.1, 0.1, 5, 1.0, 5)
    big = make_target(m, 12, rng)
    b = AgentController(1, m, big, 0.01, 0.1, 5, 1.0, 5)
    b.plan(big.samples[11], np.zeros(3))
    b.consume(big.samples[11])  # its nearest sample: index 11
    d = b.outgoing(None)
    assert d.indices.tolist() == [11]
    before = a.belief
    with pytest.raises(LedgerError, match=r"indices\[0\]: 11 is not a sample index in \[0, 10\)"):
        a.incoming(d)
    np.testing.assert_array_equal(a.belief, before)
    assert a.ledger.known_agents == (0,)


def test_deltas_and_reports_survive_the_wire():
    m = Sphere(1.0)
    rng = np.random.default_rng(12)
    target = make_target(m, 80, rng)
    a, b = (AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(2))

    def wire(c, since):
        payload = messages.encode_control(
            "s", c.agent_id, 0, np.zeros(3), c.outgoing(since), c.held(), done=False, pid=1
        )
        return messages.decode_control(payload, "s", c.agent_id, 3, 80)

    x = target.samples[[0, 40]]
    since = [None, None]
    for _ in range(4):
        for i, c in enumerate((a, b)):
            c.plan(x[i], np.zeros(3))
            c.consume(x[i])
        da, db = wire(a, since[0]), wire(b, since[1])
        a.incoming(db.delta)
        b.incoming(da.delta)
        since = [least_versions([db.held]), least_versions([da.held])]
        np.testing.assert_array_equal(a.belief, b.belief)
    # b's report tells what b holds of a; its delta does not resend a's entries
    d = wire(b, since[1])
    assert 0 not in _rows(d.delta) and d.held.as_dict() == {0: 4, 1: 4}


def test_outgoing_parts_carry_the_versions_held_and_only_rows_with_entries():
    m = Sphere(1.0)
    rng = np.random.default_rng(14)
    target = make_target(m, 60, rng)
    ctls = [AgentController(i, m, target, 0.02, 0.1, 5, 1.0, 20) for i in range(3)]
    x = target.samples[[0, 20, 40]]
    heard = [[1, 2], [0, 2], [0, 1]]
    radio = Radio(3)
    inboxes = radio.inboxes
    for k in range(5):
        for i, c in enumerate(ctls):
            c.incoming(inboxes[i])
            if k > 0:
                c.consume(x[i])
            c.plan(x[i], np.zeros(3))
        out, inboxes = _exchange(radio, ctls, heard)
        for i, d in enumerate(out):
            held = ctls[i].ledger.versions()
            for q, version, _, complete, count in d.parts.tolist():
                assert version == int(ctls[i].ledger.stamps(q).max()) and complete == held[q] and count > 0
            assert (d.parts[:, COUNT] > 0).all() and (d.parts[:, SINCE] < d.parts[:, COMPLETE]).all()
    for i, c in enumerate(ctls):
        c.incoming(inboxes[i])
    assert len({c.belief.tobytes() for c in ctls}) == 1  # the same entries: bit-identical beliefs


def test_incoming_merges_nothing_when_a_delta_fails_validation():
    m = Sphere(1.0)
    rng = np.random.default_rng(2)
    target = make_target(m, 10, rng)
    a, b = (AgentController(i, m, target, 0.1, 0.1, 5, 1.0, 5) for i in range(2))
    b.plan(target.samples[0], np.zeros(3))
    b.consume(target.samples[0])
    bad = Delta(np.array([[2, 1, 0, 1, 1]]), np.array([3]), np.array([np.nan]), np.array([1]))
    before = a.belief
    with pytest.raises(LedgerError, match="not finite"):
        a.incoming(join([b.outgoing(None), bad]))
    np.testing.assert_array_equal(a.belief, before)
    assert a.ledger.versions() == {0: 0}


def test_a_restarted_agent_learns_its_past_from_a_neighbour_and_stamps_above_it():
    m = Sphere(1.0)
    rng = np.random.default_rng(3)
    target = make_target(m, 40, rng)
    a, b = (AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(2))
    x = target.samples[5]
    for _ in range(2):
        a.plan(x, np.zeros(3))
        a.consume(x)
    b.incoming(a.outgoing(None))
    b.outgoing(least_versions([a.held()]))
    again = AgentController(0, m, target, 0.05, 0.1, 5, 1.0, 20)  # agent 0 restarted: an empty ledger
    d = b.outgoing(least_versions([again.held()]))
    assert _rows(d) == [0]  # b held a's row at its previous send, and 0's report now lacks it
    again.incoming(d)
    np.testing.assert_array_equal(again.ledger.consumed(0), a.ledger.consumed(0))
    assert again.ledger.versions()[0] == 2
    again.plan(x, np.zeros(3))
    again.consume(x)
    assert again.ledger.versions()[0] == 3 and int(again.ledger.stamps(0).max()) == 3


def test_the_radio_delivers_what_the_controllers_send_to_those_in_range():
    m = Sphere(1.0)
    rng = np.random.default_rng(5)
    target = make_target(m, 40, rng)
    ctls = [AgentController(i, m, target, 0.05, 0.1, 5, 1.0, 20) for i in range(3)]
    for i, c in enumerate(ctls):
        c.plan(target.samples[i], np.zeros(3))
        c.consume(target.samples[i])
    radio = Radio(3)
    heard = np.array([[False, True, False], [True, False, True], [False, True, False]])
    out = radio.exchange(ctls, heard)
    assert [_rows(d) for d in out] == [[0], [1], [2]]  # nobody in range has reported: each sends all it did
    assert [_rows(d) for d in radio.inboxes] == [[1], [0, 2], [1]]
    for f in ("parts", "indices", "values", "stamps"):
        np.testing.assert_array_equal(getattr(radio.inboxes[1], f), getattr(join([out[0], out[2]]), f))
    assert [radio.reports.least([j]).as_dict() for j in range(3)] == [{0: 1}, {1: 1}, {2: 1}]
    for i, c in enumerate(ctls):
        c.incoming(radio.inboxes[i])
    # the reports are one exchange old (made before these merges): 1 and 2 send their own rows again; 1 holds
    # 0's row now but did not at its previous exchange, so it relays it one exchange later
    heard[0, 1] = heard[1, 0] = False  # 0 leaves 1's range: it hears nobody, and nobody hears it
    out = radio.exchange(ctls, heard)
    assert [_rows(d) for d in out] == [[], [1], [2]]
    out = radio.exchange(ctls, heard)
    assert [_rows(d) for d in out] == [[], [0], []]  # 0's row, which 2's report lacks; 1 and 2 hold each other's
    assert [_rows(d) for d in radio.inboxes] == [[], [], [0]]
