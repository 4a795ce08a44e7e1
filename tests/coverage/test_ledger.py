"""Stage C ledger: convergence under any delivery order, deltas, wire validation.

The reference is a central record: every agent's consumption kept in one
place, with the owner's own arithmetic (``new = old + amount``; an entry grows
iff ``new > old``; a version per consuming step).
"""

import copy
import itertools

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rd2oc_swarm.coverage import Ledger, LedgerDelta
from rd2oc_swarm.errors import NonFiniteError, ProtocolError, ShapeError

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------ central record
class Central:
    """Every agent's consumption in one place, with its full version history."""

    def __init__(self, n_agents: int, n: int):
        self.n = n
        self.values = {q: np.zeros(n) for q in range(n_agents)}
        self.stamps = {q: np.zeros(n, dtype=np.int64) for q in range(n_agents)}
        self.history = {q: [np.zeros(n)] for q in range(n_agents)}  # values after each version
        self.touched = {q: [set()] for q in range(n_agents)}  # samples that grew at each version

    def record(self, q: int, idx: np.ndarray, amt: np.ndarray) -> None:
        old = self.values[q][idx]
        new = old + amt
        grew = new > old
        if not grew.any():
            return
        version = len(self.history[q])
        self.values[q][idx[grew]] = new[grew]
        self.stamps[q][idx[grew]] = version
        self.history[q].append(self.values[q].copy())
        self.touched[q].append(set(idx[grew].tolist()))

    def version(self, q: int) -> int:
        return len(self.history[q]) - 1

    def changed_after(self, q: int, v: int) -> set:
        return set().union(*self.touched[q][v + 1 :])


def naive_belief(ledger: Ledger) -> np.ndarray:
    total = sum((ledger.consumed(q) for q in ledger.known_agents), np.zeros(ledger.n_samples))
    return np.maximum(ledger.beta0 - total, 0.0)


def state(ledger: Ledger):
    """Everything observable about a ledger, comparable with ==."""
    full = ledger.delta(None)
    return (
        ledger.known_agents,
        ledger.versions(),
        sorted((q, a.version, a.complete) for q, a in full.agents.items()),
        {q: (ledger.consumed(q).tobytes(), ledger.stamps(q).tobytes()) for q in ledger.known_agents},
        ledger.belief().tobytes(),
    )


def check_never_over_reports(ledger: Ledger, central: Central) -> None:
    """The version held of q is a true claim: everything q did up to it is held, nothing more than q did."""
    for q, v in ledger.versions().items():
        if q not in central.values:
            continue
        assert v <= central.version(q)
        held = ledger.consumed(q)
        assert np.all(held >= central.history[q][v])
        assert np.all(held <= central.values[q])


def wire_round_trip(delta: LedgerDelta) -> LedgerDelta:
    return LedgerDelta.from_wire(msgpack.unpackb(msgpack.packb(delta.to_wire()), raw=False), delta.n_samples)


def draw_consumption(data, n: int):
    k = data.draw(st.integers(1, n), label="k")
    idx = np.array(sorted(data.draw(st.sets(st.integers(0, n - 1), min_size=k, max_size=k), label="idx")), dtype=np.int64)
    amt = np.array(data.draw(st.lists(st.floats(0.0, 0.3, allow_subnormal=False), min_size=k, max_size=k), label="amt"))
    return idx, amt


def setup(data, max_agents=5, max_n=12):
    n_agents = data.draw(st.integers(2, max_agents), label="n_agents")
    n = data.draw(st.integers(1, max_n), label="n")
    beta0 = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n), label="beta0"))
    ledgers = [Ledger(q, beta0) for q in range(n_agents)]
    return ledgers, Central(n_agents, n), beta0


def random_history(data, ledgers, central, steps=(0, 25)):
    """Random consumption and exchanges, delivered at once."""
    n = central.n
    for _ in range(data.draw(st.integers(*steps), label="steps")):
        i = data.draw(st.integers(0, len(ledgers) - 1))
        if data.draw(st.booleans()):
            idx, amt = draw_consumption(data, n)
            ledgers[i].record(idx, amt)
            central.record(i, idx, amt)
        else:
            j = data.draw(st.integers(0, len(ledgers) - 1))
            ledgers[j].merge(ledgers[i].delta(ledgers[j].versions() if data.draw(st.booleans()) else None))


def gossip_line(ledgers):
    """Exchange only between neighbours on a line, enough rounds to cross it."""
    for _ in range(len(ledgers)):
        for i in range(len(ledgers) - 1):
            a, b = ledgers[i], ledgers[i + 1]
            b.merge(a.delta(b.versions()))
            a.merge(b.delta(a.versions()))


# ------------------------------------------------------------- convergence
@SETTINGS
@given(data=st.data())
def test_any_delivery_order_converges_to_the_central_record(data):
    ledgers, central, beta0 = setup(data)
    n = central.n
    in_flight: list[tuple[int, LedgerDelta]] = []
    for _ in range(data.draw(st.integers(0, 40), label="steps")):
        action = data.draw(st.sampled_from(["consume", "send", "deliver", "drop"]))
        i = data.draw(st.integers(0, len(ledgers) - 1))
        if action == "consume":
            idx, amt = draw_consumption(data, n)
            ledgers[i].record(idx, amt)
            central.record(i, idx, amt)
        elif action == "send":
            j = data.draw(st.integers(0, len(ledgers) - 1))
            mode = data.draw(st.sampled_from(["versions", "all", "for_nb", "for_empty"]))
            if mode == "versions":
                d = ledgers[i].delta(ledgers[j].versions())
            elif mode == "all":
                d = ledgers[i].delta(None)
            elif mode == "for_nb":
                nbs = data.draw(st.lists(st.integers(0, len(ledgers) - 1), min_size=1, max_size=3))
                d = ledgers[i].delta_for([ledgers[k].versions() for k in nbs])
            else:
                d = ledgers[i].delta_for([])
            if data.draw(st.booleans()):
                d = wire_round_trip(d)
            in_flight.append((j, d))
        elif action == "deliver" and in_flight:
            k = data.draw(st.integers(0, len(in_flight) - 1))
            j, d = in_flight[k] if data.draw(st.booleans()) else in_flight.pop(k)  # keep = duplicate later
            ledgers[j].merge(d)
            check_never_over_reports(ledgers[j], central)
        elif action == "drop" and in_flight:
            in_flight.pop(data.draw(st.integers(0, len(in_flight) - 1)))
    order = data.draw(st.permutations(range(len(in_flight))), label="final order")
    for k in order:
        j, d = in_flight[k]
        ledgers[j].merge(d)
        check_never_over_reports(ledgers[j], central)
    gossip_line(ledgers)

    for ledger in ledgers:
        held = ledger.versions()
        assert {q: held.get(q, 0) for q in range(len(ledgers))} == {q: central.version(q) for q in range(len(ledgers))}
        for q in range(len(ledgers)):
            np.testing.assert_array_equal(ledger.consumed(q), central.values[q])
            np.testing.assert_array_equal(ledger.stamps(q), central.stamps[q])
        np.testing.assert_allclose(ledger.belief(), np.maximum(beta0 - sum(central.values.values()), 0), rtol=0, atol=1e-12)
    # Converged ledgers agree bit for bit, whatever path the entries took.
    beliefs = {ledger.belief().tobytes() for ledger in ledgers}
    assert len(beliefs) == 1


@SETTINGS
@given(data=st.data())
def test_world_relay_with_stale_versions_changing_range_and_loss_converges(data):
    """The world's way: each agent builds delta_for from the versions held by
    the deltas it heard last tick; the world delivers it to whoever is in
    range now, dropping some; at the end everyone is in range, nothing lost."""
    ledgers, central, beta0 = setup(data, max_agents=5, max_n=8)
    n_agents, n = len(ledgers), central.n
    heard: list[list] = [[] for _ in ledgers]
    pairs = [(i, j) for i in range(n_agents) for j in range(n_agents) if i != j]
    ticks = data.draw(st.integers(1, 12), label="ticks")
    for tick in range(ticks + n_agents + 1):
        final = tick >= ticks  # full range, no loss
        for i in range(n_agents):
            if not final and data.draw(st.booleans()):
                idx, amt = draw_consumption(data, n)
                ledgers[i].record(idx, amt)
                central.record(i, idx, amt)
        links = set(pairs) if final else set(data.draw(st.lists(st.sampled_from(pairs), max_size=len(pairs)), label="links"))
        lost = set() if final else set(data.draw(st.lists(st.sampled_from(pairs), max_size=3), label="lost"))
        outgoing = [ledgers[i].delta_for([d.held for d in heard[i]]) for i in range(n_agents)]
        heard = [[] for _ in ledgers]
        for i, j in sorted(links - lost):
            d = wire_round_trip(outgoing[i]) if data.draw(st.booleans()) else outgoing[i]
            ledgers[j].merge(d)
            heard[j].append(d)
        for ledger in ledgers:
            check_never_over_reports(ledger, central)
    for ledger in ledgers:
        for q in range(n_agents):
            np.testing.assert_array_equal(ledger.consumed(q), central.values[q])
            assert ledger.versions().get(q, 0) == central.version(q)
    assert len({ledger.belief().tobytes() for ledger in ledgers}) == 1


def test_equal_values_tie_break_on_the_newer_stamp_in_either_order():
    from rd2oc_swarm.coverage import AgentDelta

    def one(stamp):
        return LedgerDelta(2, {5: AgentDelta(stamp, 0, 0, np.array([1]), np.array([0.5]), np.array([stamp]))})

    x, y = Ledger(0, np.ones(2)), Ledger(0, np.ones(2))
    x.merge(one(2)), x.merge(one(3))
    y.merge(one(3)), y.merge(one(2))
    assert state(x) == state(y)
    assert x.stamps(5)[1] == 3


def test_multi_hop_relay_reaches_an_agent_that_never_met_the_consumer():
    beta0 = np.full(6, 1 / 6)
    a, b, c = Ledger(0, beta0), Ledger(1, beta0), Ledger(2, beta0)
    a.record(np.array([1, 4]), np.array([0.1, 0.05]))
    b.merge(a.delta_for([b.versions()]))
    # b learnt a's entries after its previous call: it waits one call before relaying them
    first = b.delta_for([c.versions()])
    assert 0 not in first.agents
    c.merge(first)
    c.merge(b.delta_for([c.versions()]))
    np.testing.assert_array_equal(c.consumed(0), a.consumed(0))
    assert c.versions()[0] == 1
    np.testing.assert_array_equal(c.belief(), a.belief())


def test_a_crowd_that_hears_everyone_relays_nothing_of_third_parties():
    """All in range of all, every tick: each delta after the first carries only its sender's row."""
    beta0 = np.full(12, 1 / 12)
    ledgers = [Ledger(i, beta0) for i in range(4)]
    heard: list[list[LedgerDelta]] = [[] for _ in ledgers]
    for tick in range(6):
        for i, ledger in enumerate(ledgers):
            ledger.merge_many(heard[i])
            ledger.record(np.array([(tick + 3 * i) % 12]), np.array([1e-3]))
        outgoing = [ledger.delta_for([d.held for d in heard[i]]) for i, ledger in enumerate(ledgers)]
        if tick > 0:
            assert [sorted(d.agents) for d in outgoing] == [[i] for i in range(len(ledgers))]
        heard = [[d for j, d in enumerate(outgoing) if j != i] for i in range(len(ledgers))]
    for ledger in ledgers:
        ledger.merge_many(heard[ledger.owner])
    assert len({ledger.belief().tobytes() for ledger in ledgers}) == 1


def test_agent_restarting_under_its_id_learns_its_past_and_stamps_above_it():
    beta0 = np.full(4, 0.25)
    old, other = Ledger(3, beta0), Ledger(0, beta0)
    old.record(np.array([0]), np.array([0.1]))
    old.record(np.array([1]), np.array([0.2]))
    other.merge(old.delta())
    new = Ledger(3, beta0)
    new.merge(other.delta(new.versions()))
    np.testing.assert_array_equal(new.consumed(3), old.consumed(3))
    new.record(np.array([2]), np.array([0.05]))
    assert new.versions()[3] == 3
    other.merge(new.delta(other.versions()))
    np.testing.assert_allclose(other.consumed(3), [0.1, 0.2, 0.05, 0.0])


def test_delta_that_skips_versions_is_used_but_the_version_waits_for_the_gap():
    beta0 = np.full(3, 1.0)
    a, b, c = Ledger(0, beta0), Ledger(1, beta0), Ledger(2, beta0)
    a.record(np.array([0]), np.array([0.5]))
    b.merge(a.delta())  # b holds version 1, c does not
    a.record(np.array([1]), np.array([0.25]))
    skipping = a.delta_for([b.versions()])  # built for b: only version 2
    c.merge(skipping)
    np.testing.assert_allclose(c.belief(), [1.0, 0.75, 1.0])
    assert c.versions()[0] == 0  # does not claim version 1, which it lacks
    c.merge(a.delta(c.versions()))
    assert c.versions()[0] == 2
    np.testing.assert_allclose(c.belief(), [0.5, 0.75, 1.0])


# --------------------------------------------------------- merge algebra
@SETTINGS
@given(data=st.data())
def test_merge_is_commutative_associative_and_idempotent(data):
    ledgers, central, _ = setup(data, max_agents=3, max_n=8)
    random_history(data, ledgers, central)
    sinces = [data.draw(st.sampled_from([None, ledgers[k].versions(), {}])) for k in range(len(ledgers))]
    deltas = [ledger.delta(s) for ledger, s in zip(ledgers, sinces)]
    deltas.append(ledgers[0].delta_for([]))
    base = Ledger(len(ledgers), ledgers[0].beta0)
    results = set()
    for perm in itertools.permutations(range(len(deltas))):
        target = copy.deepcopy(base)
        for k in perm:
            target.merge(deltas[k])
        once = state(target)
        for k in perm:  # every delta again: idempotent
            assert target.merge(deltas[k]) == 0
        assert state(target) == once
        results.add(repr(once))
    assert len(results) == 1


@SETTINGS
@given(data=st.data())
def test_merging_whole_ledgers_is_a_join(data):
    """merge(A, B) then C equals merge(A, C) then B, and merging into a copy of itself changes nothing."""
    ledgers, central, _ = setup(data, max_agents=4, max_n=8)
    random_history(data, ledgers, central)
    a, b, c = (copy.deepcopy(ledgers[k % len(ledgers)]) for k in range(3))
    ab_c = copy.deepcopy(a)
    ab_c.merge(b.delta())
    ab_c.merge(c.delta())
    ac_b = copy.deepcopy(a)
    ac_b.merge(c.delta())
    ac_b.merge(b.delta())
    bc = copy.deepcopy(b)
    bc.merge(c.delta())
    a_bc = copy.deepcopy(a)
    a_bc.merge(bc.delta())
    assert state(ab_c) == state(ac_b) == state(a_bc)
    before = state(a)
    assert a.merge(a.delta()) == 0
    assert state(a) == before


# ------------------------------------------------------------- delta_for
@SETTINGS
@given(data=st.data())
def test_delta_for_makes_every_neighbour_complete_and_carries_only_what_changed(data):
    """Merging it makes every listed neighbour hold the sender's own row and every other row the
    sender held newer at its previous call (the relay rule); a second call with the same reports
    completes the rest. Every row it carries holds exactly the entries newer than the least
    reported version."""
    ledgers, central, _ = setup(data)
    random_history(data, ledgers, central, steps=(1, 30))
    sender = data.draw(st.integers(0, len(ledgers) - 1))
    nbs = data.draw(st.lists(st.integers(0, len(ledgers) - 1).filter(lambda k: k != sender), min_size=1, max_size=4, unique=True))
    reported = [ledgers[k].versions() for k in nbs]
    if data.draw(st.booleans(), label="a previous call"):
        ledgers[sender].delta_for([ledgers[k].versions() for k in data.draw(st.lists(st.sampled_from(nbs)), label="then")])
    before = ledgers[sender]._last_delta_for
    least = {q: min(r.get(q, 0) for r in reported) for q in ledgers[sender].known_agents}
    first = ledgers[sender].delta_for(reported)
    second = ledgers[sender].delta_for(reported)
    want_versions = ledgers[sender].versions()
    for d in (first, second):
        bound = 0
        for q in ledgers[sender].known_agents:
            bound += len(central.changed_after(q, least[q]))
            if q in d.agents:
                assert np.all(d.agents[q].stamps > least[q])
                assert d.agents[q].indices.tolist() == np.flatnonzero(ledgers[sender].stamps(q) > least[q]).tolist()
        assert d.n_entries <= bound
    relayed = {q for q in ledgers[sender].known_agents if q == sender or before.get(q, 0) > least[q]}
    for k in nbs:
        for step, d in enumerate((first, second)):
            ledgers[k].merge(wire_round_trip(d))
            for q in ledgers[sender].known_agents if step else relayed:
                assert np.all(ledgers[k].consumed(q) >= ledgers[sender].consumed(q))
                assert ledgers[k].versions().get(q, 0) >= want_versions[q]
            check_never_over_reports(ledgers[k], central)


def test_delta_for_without_neighbours_advertises_what_changed_since_the_last_call():
    beta0 = np.full(5, 0.2)
    a = Ledger(7, beta0)
    assert a.delta_for([]).n_entries == 0
    a.record(np.array([0, 2]), np.array([0.1, 0.1]))
    first = a.delta_for([])
    assert set(first.agents[7].indices.tolist()) == {0, 2}
    assert a.delta_for([]).n_entries == 0
    a.record(np.array([3]), np.array([0.05]))
    assert a.delta_for([]).agents[7].indices.tolist() == [3]
    other = Ledger(2, beta0)
    other.record(np.array([1]), np.array([0.1]))
    a.merge(other.delta())
    a.record(np.array([4]), np.array([0.01]))
    alone = a.delta_for([])
    assert sorted(alone.agents) == [7]  # what it heard from others waits for a neighbour's report
    assert alone.agents[7].indices.tolist() == [4]


# ------------------------------------------------------------- belief cost path
@SETTINGS
@given(data=st.data())
def test_incremental_belief_equals_the_naive_sum(data):
    ledgers, central, _ = setup(data, max_agents=5, max_n=30)
    random_history(data, ledgers, central, steps=(0, 40))
    for ledger in ledgers:
        np.testing.assert_allclose(ledger.belief(), naive_belief(ledger), rtol=0, atol=1e-12)


def test_belief_is_a_copy_and_beta0_is_read_only():
    a = Ledger(0, np.array([0.5, 0.5]))
    b = a.belief()
    b[:] = 0
    np.testing.assert_array_equal(a.belief(), [0.5, 0.5])
    with pytest.raises(ValueError):
        a.beta0[0] = 1.0


def test_record_adds_up_repeated_indices_and_clips_belief_at_zero():
    a = Ledger(0, np.array([0.3, 0.3]))
    a.record(np.array([1, 0, 1]), np.array([0.1, 0.5, 0.1]))
    np.testing.assert_allclose(a.consumed(0), [0.5, 0.2])
    np.testing.assert_allclose(a.belief(), [0.0, 0.1])
    assert a.versions() == {0: 1}


def test_record_that_consumes_nothing_keeps_the_version():
    a = Ledger(0, np.ones(3))
    a.record(np.array([0, 1]), np.array([0.0, 0.0]))
    a.record(np.array([], dtype=int), np.array([]))
    assert a.versions() == {0: 0}
    assert a.delta().n_entries == 0 and not a.delta().agents


@pytest.mark.parametrize(
    "beta0, error, match",
    [
        (np.ones((2, 2)), ShapeError, "beta0: expected shape"),
        (np.array([0.5, np.nan]), NonFiniteError, "beta0"),
        (np.array([0.5, -0.1]), ValueError, "beta0: weights must be >= 0"),
    ],
)
def test_bad_beta0(beta0, error, match):
    with pytest.raises(error, match=match):
        Ledger(0, beta0)


@pytest.mark.parametrize("owner", [-1, 1.5, True, 2**40])
def test_bad_owner(owner):
    with pytest.raises(ValueError, match="owner"):
        Ledger(owner, np.ones(2))


@pytest.mark.parametrize(
    "idx, amt, error, match",
    [
        ([0, 5], [0.1, 0.1], ValueError, r"indices: expected sample indices in \[0, 3\)"),
        ([-1], [0.1], ValueError, "indices"),
        ([0], [-0.1], ValueError, "amounts: expected consumed mass >= 0"),
        ([0], [np.inf], NonFiniteError, "amounts"),
        ([0, 1], [0.1], ShapeError, "indices, amounts"),
        ([0.5], [0.1], TypeError, "indices: expected integers"),
    ],
)
def test_bad_record(idx, amt, error, match):
    with pytest.raises(error, match=match):
        Ledger(0, np.ones(3)).record(np.array(idx), np.array(amt))


def test_merge_rejects_delta_for_other_sample_count():
    a, b = Ledger(0, np.ones(3)), Ledger(1, np.ones(4))
    b.record(np.array([0]), np.array([0.5]))
    with pytest.raises(ProtocolError, match="for 4 samples, this ledger has 3"):
        a.merge(b.delta())


# ------------------------------------------------------------------ wire
@SETTINGS
@given(data=st.data())
def test_wire_round_trip(data):
    ledgers, central, _ = setup(data)
    random_history(data, ledgers, central)
    d = ledgers[data.draw(st.integers(0, len(ledgers) - 1))].delta(None)
    packed = msgpack.packb(d.to_wire())
    back = LedgerDelta.from_wire(msgpack.unpackb(packed, raw=False), d.n_samples)
    assert back.n_samples == d.n_samples and set(back.agents) == set(d.agents)
    for q, a in d.agents.items():
        b = back.agents[q]
        assert (a.version, a.since, a.complete) == (b.version, b.since, b.complete)
        for name in ("indices", "values", "stamps"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
    assert back.origin == d.origin and dict(back.held) == dict(d.held)
    assert len(packed) <= d.nbytes <= len(packed) + 64 * len(d.agents) + 32


def valid_wire(k=3, n=10):
    a = Ledger(2, np.ones(n))
    for j in range(k):
        a.record(np.array([2 * j]), np.array([0.1 * (j + 1)]))
    return a.delta().to_wire()


def encode(values, dtype):
    arr = np.asarray(values, dtype=dtype)
    return {"dtype": dtype, "shape": [int(arr.size)], "data": arr.tobytes()}


wire_leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**64), 2**64),
    st.floats(allow_nan=True),
    st.text(max_size=8),
    st.binary(max_size=24),
)
wire_objects = st.recursive(
    wire_leaves,
    lambda children: st.one_of(
        st.lists(children, max_size=4),
        st.dictionaries(st.one_of(st.text(max_size=8), st.sampled_from(["n", "agents", "id", "idx", "val", "stamp", "dtype", "shape", "data"])), children, max_size=5),
    ),
    max_leaves=20,
)


def from_wire_or_protocol_error(obj, n=10):
    try:
        return LedgerDelta.from_wire(obj, n)
    except ProtocolError:
        return None


@settings(max_examples=300, deadline=None)
@given(obj=wire_objects)
def test_from_wire_rejects_random_objects_with_protocol_error_only(obj):
    from_wire_or_protocol_error(obj)


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_from_wire_rejects_random_mutations_with_protocol_error_only(data):
    wire = valid_wire()
    agent = wire["agents"][0]
    where = data.draw(st.sampled_from(["n", "agents", "origin", "held", "id", "version", "since", "complete", "idx", "val", "stamp", "dtype", "shape", "data", "drop_key", "extra_key"]))
    field = data.draw(st.sampled_from(["idx", "val", "stamp"]))
    value = data.draw(wire_objects)
    if where in ("n", "agents", "origin", "held"):
        wire[where] = value
    elif where in ("dtype", "shape", "data"):
        agent[field][where] = data.draw(st.binary(max_size=40)) if where == "data" and data.draw(st.booleans()) else value
    elif where == "drop_key":
        del agent[data.draw(st.sampled_from(sorted(agent)))]
    elif where == "extra_key":
        agent[data.draw(st.text(max_size=5))] = value
    else:
        agent[where] = value
    result = from_wire_or_protocol_error(wire)
    if result is not None:
        assert isinstance(result, LedgerDelta)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda a: a.update(val=encode([0.1, np.nan, 0.3], "<f8")), "not finite"),
        (lambda a: a.update(val=encode([0.1, np.inf, 0.3], "<f8")), "not finite"),
        (lambda a: a.update(val=encode([0.1, -0.2, 0.3], "<f8")), "negative consumed mass"),
        (lambda a: a.update(val=encode([0.1, 0.2, 0.3], "<f4")), "dtype: expected one of"),
        (lambda a: a.update(val=encode([0.1, 0.2, 0.3], ">f8")), "dtype: expected one of"),
        (lambda a: a.update(idx=encode([0, 2, 2], "<i8")), "strictly increasing"),
        (lambda a: a.update(idx=encode([0, 2, 10], "<i4")), "not a sample index"),
        (lambda a: a.update(idx=encode([-1, 2, 4], "<i4")), "not a sample index"),
        (lambda a: a.update(idx=encode([0, 2], "<i4")), "differ in length"),
        (lambda a: a.update(stamp=encode([1, 2, 4], "<i8")), r"not in \(since, version\]"),
        (lambda a: a.update(stamp=encode([0, 2, 3], "<i8")), r"not in \(since, version\]"),
        (lambda a: a.update(complete=4), "exceeds version"),
        (lambda a: a.update(version=-1), "version: expected an integer"),
        (lambda a: a.update(version=2.0), "version: expected an integer"),
        (lambda a: a.update(id=True), "id: expected an integer"),
        (lambda a: a["idx"].update(shape=[2**40]), r"idx.shape: expected a length in \[0, 10\]"),
        (lambda a: a["idx"].update(shape=[3, 1]), "shape: expected a list of 1 integers"),
        (lambda a: a["val"].update(data=b"\x00" * 23), "23 bytes for shape"),
        (lambda a: a["val"].update(data="text"), "data: expected bytes"),
        (lambda a: a.pop("since"), "expected keys"),
    ],
)
def test_from_wire_rejects_each_kind_of_bad_field(mutate, match):
    wire = valid_wire()
    mutate(wire["agents"][0])
    with pytest.raises(ProtocolError, match=match):
        LedgerDelta.from_wire(wire, 10)


def test_from_wire_rejects_bad_held_versions_and_origin():
    wire = valid_wire()
    wire["held"] = {"id": encode([2, 2], "<i8"), "version": encode([1, 1], "<i8")}
    with pytest.raises(ProtocolError, match="held.id: expected strictly increasing"):
        LedgerDelta.from_wire(wire, 10)
    wire["held"] = {"id": encode([2], "<i8"), "version": encode([-1], "<i8")}
    with pytest.raises(ProtocolError, match="held.version"):
        LedgerDelta.from_wire(wire, 10)
    wire["held"] = {"id": encode([2], "<i8"), "version": encode([1, 2], "<i8")}
    with pytest.raises(ProtocolError, match="1 ids but 2 versions"):
        LedgerDelta.from_wire(wire, 10)
    wire = valid_wire()
    wire["origin"] = -3
    with pytest.raises(ProtocolError, match="origin"):
        LedgerDelta.from_wire(wire, 10)


def test_from_wire_rejects_duplicate_agents_wrong_sample_count_and_non_maps():
    wire = valid_wire()
    wire["agents"].append(copy.deepcopy(wire["agents"][0]))
    with pytest.raises(ProtocolError, match="agent 2 appears twice"):
        LedgerDelta.from_wire(wire, 10)
    with pytest.raises(ProtocolError, match="message is for 10 samples, this ledger has 11"):
        LedgerDelta.from_wire(valid_wire(), 11)
    with pytest.raises(ProtocolError, match="expected a map"):
        LedgerDelta.from_wire([1, 2], 10)


def test_the_ledger_imports_neither_scipy_nor_pot():
    """Agents import the coverage package for the ledger; the metrics' heavy imports must stay lazy."""
    import subprocess
    import sys

    code = "import sys, rd2oc_swarm.coverage; print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'ot'}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


# ------------------------------------------------------------ fast paths
def random_deltas(data, ledgers):
    """Deltas as the swarm makes them: full, since a neighbour's versions, for several
    neighbours, for none, some through the wire, some twice."""
    out = []
    for _ in range(data.draw(st.integers(0, 8), label="n_deltas")):
        i = data.draw(st.integers(0, len(ledgers) - 1))
        mode = data.draw(st.sampled_from(["all", "versions", "for_nb", "for_empty", "again"]))
        if mode == "again" and out:
            out.append(out[data.draw(st.integers(0, len(out) - 1))])
            continue
        if mode == "versions":
            d = ledgers[i].delta(ledgers[data.draw(st.integers(0, len(ledgers) - 1))].versions())
        elif mode == "for_nb":
            nbs = data.draw(st.lists(st.integers(0, len(ledgers) - 1), min_size=1, max_size=3))
            d = ledgers[i].delta_for([ledgers[k].versions() for k in nbs])
        elif mode == "for_empty":
            d = ledgers[i].delta_for([])
        else:
            d = ledgers[i].delta(None)
        out.append(wire_round_trip(d) if data.draw(st.booleans()) else d)
    return out


@SETTINGS
@given(data=st.data(), small=st.sampled_from([0, 10**9]))
def test_merge_many_equals_merging_one_by_one(data, small):
    """Both ways of applying entries (numpy for many, Python for few) and the batch's
    shortcuts give the ledger that merging each delta in turn gives."""
    import rd2oc_swarm.coverage.ledger as ledger_module

    ledgers, central, _ = setup(data, max_agents=4, max_n=10)
    random_history(data, ledgers, central, steps=(0, 30))
    deltas = random_deltas(data, ledgers)
    base = copy.deepcopy(ledgers[data.draw(st.integers(0, len(ledgers) - 1))])
    one_by_one = copy.deepcopy(base)
    grown_each = sum(one_by_one.merge(d) for d in deltas)
    saved = ledger_module.SMALL_MERGE
    ledger_module.SMALL_MERGE = small
    try:
        batch = copy.deepcopy(base)
        grown = batch.merge_many(deltas)
    finally:
        ledger_module.SMALL_MERGE = saved
    assert state(batch) == state(one_by_one)
    assert batch.belief().tobytes() == one_by_one.belief().tobytes()
    assert grown <= grown_each
    # Distinct entries that grew: the consumption that was new to the base ledger.
    new_cells = sum(int(np.count_nonzero(batch.consumed(q) > base.consumed(q))) for q in batch.known_agents)
    assert grown == new_cells


@SETTINGS
@given(data=st.data())
def test_delta_for_heard_equals_delta_for_the_senders_versions(data):
    ledgers, central, _ = setup(data)
    random_history(data, ledgers, central, steps=(0, 30))
    sender = data.draw(st.integers(0, len(ledgers) - 1))
    heard = [ledgers[k].delta_for([]) if data.draw(st.booleans()) else ledgers[k].delta(None)
             for k in data.draw(st.lists(st.integers(0, len(ledgers) - 1), max_size=4), label="heard")]
    a, b = copy.deepcopy(ledgers[sender]), copy.deepcopy(ledgers[sender])
    da = a.delta_for_heard(heard)
    db = b.delta_for([d.sender_versions for d in heard])
    assert da.to_wire() == db.to_wire()
    assert a.delta_for([]).to_wire() == b.delta_for([]).to_wire()  # both remembered the same versions


@SETTINGS
@given(data=st.data())
def test_delta_holds_exactly_the_entries_newer_than_since(data):
    ledgers, central, _ = setup(data)
    random_history(data, ledgers, central, steps=(0, 30))
    ledger = ledgers[data.draw(st.integers(0, len(ledgers) - 1))]
    since = {q: data.draw(st.integers(0, 6)) for q in ledger.known_agents if data.draw(st.booleans())}
    d = ledger.delta(since)
    for q in ledger.known_agents:
        s = since.get(q, 0)
        stamps = ledger.stamps(q)
        want = np.flatnonzero(stamps > s)
        if q not in d.agents:
            assert want.size == 0
            continue
        a = d.agents[q]
        assert (a.since, a.complete) == (s, ledger.versions()[q]) and a.version >= a.complete
        np.testing.assert_array_equal(a.indices, want)
        np.testing.assert_array_equal(a.values, ledger.consumed(q)[want])
        np.testing.assert_array_equal(a.stamps, stamps[want])
        assert not a.indices.flags.writeable and not a.values.flags.writeable
    assert dict(d.held) == ledger.versions() and d.origin == ledger.owner


def test_merge_skips_an_agent_whose_version_is_held_and_entries_that_carry_nothing():
    from rd2oc_swarm.coverage import AgentDelta

    beta0 = np.full(4, 0.25)
    a, b = Ledger(0, beta0), Ledger(1, beta0)
    a.record(np.array([1]), np.array([0.1]))
    b.merge(a.delta())
    before = state(b)
    assert b.merge(a.delta()) == 0 and state(b) == before
    empty = np.zeros(0, dtype=np.int64)
    nothing = LedgerDelta(4, {7: AgentDelta(3, 3, 3, empty, np.zeros(0), empty)})
    assert b.merge(nothing) == 0 and state(b) == before and 7 not in b.known_agents


def test_sender_versions_are_held_or_else_the_complete_of_the_entries():
    from rd2oc_swarm.coverage import AgentDelta

    a = Ledger(2, np.ones(3))
    a.record(np.array([0]), np.array([0.5]))
    d = a.delta()
    assert dict(d.sender_versions) == {2: 1} == dict(d.held)
    bare = LedgerDelta(3, dict(d.agents))  # no held: built by hand
    assert dict(bare.sender_versions) == {2: 1}
    empty = np.zeros(0, dtype=np.int64)
    assert dict(LedgerDelta(3, {5: AgentDelta(4, 4, 2, empty, np.zeros(0), empty)}).sender_versions) == {5: 2}


@SETTINGS
@given(data=st.data())
def test_record_one_equals_record(data):
    n = data.draw(st.integers(1, 8))
    a, b = Ledger(0, np.full(n, 1.0 / n)), Ledger(0, np.full(n, 1.0 / n))
    for _ in range(data.draw(st.integers(1, 10))):
        j = data.draw(st.integers(0, n - 1))
        amount = data.draw(st.floats(0.0, 0.3, allow_subnormal=False))
        a.record(np.array([j]), np.array([amount]))
        b.record_one(j, amount)
        assert state(a) == state(b)


def test_belief_view_is_read_only_and_follows_the_ledger():
    a = Ledger(0, np.array([0.5, 0.5]))
    view = a.belief_view
    with pytest.raises(ValueError):
        view[0] = 0.0
    changes = a.changes
    a.record(np.array([1]), np.array([0.2]))
    assert a.changes > changes
    np.testing.assert_array_equal(view, [0.5, 0.3])
    np.testing.assert_array_equal(copy.deepcopy(a).belief_view, a.belief())


def test_merge_many_validates_every_delta_before_merging_any():
    a, b = Ledger(0, np.ones(3)), Ledger(1, np.ones(3))
    b.record(np.array([0]), np.array([0.5]))
    good = b.delta()
    from rd2oc_swarm.coverage import AgentDelta

    bad = LedgerDelta(3, {1: AgentDelta(1, 0, 1, np.array([0]), np.array([-1.0]), np.array([1]))})
    with pytest.raises(ProtocolError, match="negative consumed mass"):
        a.merge_many([good, bad])
    np.testing.assert_array_equal(a.belief(), np.ones(3))
    with pytest.raises(ProtocolError, match="for 4 samples"):
        a.merge_many([good, LedgerDelta(4, {})])


def _internals(ledger: Ledger):
    """The row layout and indexes behind a ledger (what ``_add_rows`` builds), comparable with ==."""
    n = len(ledger._ids)
    return (
        list(ledger._ids),
        dict(ledger._rows),
        ledger._values[:n].tobytes(),
        ledger._stamps[:n].tobytes(),
        list(ledger._versions.items()),  # in agent-id order
        ledger._ids_arr.tolist(),
        ledger._ver_arr.tolist(),
        dict(ledger._max_stamp),
        {q: list(r) for q, r in ledger._ranges.items()},
    )


@SETTINGS
@given(data=st.data())
def test_rows_for_many_new_agents_at_once_equal_adding_them_one_by_one_in_any_order(data):
    """The first inbox of a run brings every neighbour at once: one copy of the rows, the same ledger."""
    n = data.draw(st.integers(1, 8), label="n")
    beta0 = np.ones(n)
    known = data.draw(st.lists(st.integers(0, 40), min_size=1, max_size=5, unique=True), label="known")
    base = Ledger(known[0], beta0)  # agents with ids spread out, so that new ones fall between them
    for q in known:
        other = base if q == known[0] else Ledger(q, beta0)
        for _ in range(data.draw(st.integers(0, 3))):
            j = data.draw(st.integers(0, n - 1))
            other.record([j], [data.draw(st.floats(0.01, 0.5))])
        if other is not base:
            base.merge(other.delta(None))
    fresh = [q for q in data.draw(st.lists(st.integers(0, 40), unique=True, max_size=12), label="fresh")
             if q not in base.known_agents]
    batch, single = copy.deepcopy(base), copy.deepcopy(base)
    if fresh:
        batch._add_rows(sorted(fresh))
    for q in data.draw(st.permutations(fresh), label="order"):
        single._add_rows([q])
    assert _internals(batch) == _internals(single)
    assert batch.known_agents == tuple(sorted([*base.known_agents, *fresh]))
    for q in base.known_agents:  # what base held, unchanged, under its agent's id
        assert batch.consumed(q).tobytes() == base.consumed(q).tobytes()
        assert batch.stamps(q).tobytes() == base.stamps(q).tobytes()
        assert batch.versions()[q] == base.versions()[q]
    assert all(batch.versions()[q] == 0 and not batch.consumed(q).any() for q in fresh)
    assert batch.belief().tobytes() == base.belief().tobytes()
