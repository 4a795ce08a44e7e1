"""Stage C ledger: convergence under any delivery order, deltas and inboxes, the relay rule, validation.

The reference is a central record: every agent's consumption kept in one
place, with the owner's own arithmetic (``new = old + amount``; an entry grows
iff ``new > old``; a version per consuming step).
"""

import copy
import itertools
import re
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rd2oc_swarm.coverage.delta import (
    MAX_ID,
    MAX_VERSION,
    Delta,
    ReportTable,
    Versions,
    check_delta,
    join,
    least_versions,
)
from rd2oc_swarm.coverage.ledger import MAX_RANGES, Ledger
from rd2oc_swarm.errors import LedgerError, NonFiniteError, ShapeError

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------ central record
class Central:
    """Every agent's consumption in one place, with its full version history."""

    def __init__(self, n_agents: int, n: int):
        self.n = n
        self.values = {q: np.zeros(n) for q in range(n_agents)}
        self.stamps = {q: np.zeros(n, dtype=np.int64) for q in range(n_agents)}
        self.history = {q: [np.zeros(n)] for q in range(n_agents)}  # values after each version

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

    def version(self, q: int) -> int:
        return len(self.history[q]) - 1


class Swarm:
    """A few agents' ledgers, the central record of what they did, and what each ``delta_for`` call remembered."""

    def __init__(self, n_agents: int, beta0: np.ndarray):
        self.beta0 = beta0
        self.n = beta0.shape[0]
        self.ledgers = [Ledger(q, beta0) for q in range(n_agents)]
        self.central = Central(n_agents, self.n)
        self.last_for: list[dict[int, int]] = [{} for _ in range(n_agents)]  # versions() at the previous delta_for

    def consume(self, i: int, idx: np.ndarray, amt: np.ndarray) -> None:
        self.ledgers[i].record(idx, amt)
        self.central.record(i, idx, amt)

    def delta_for(self, i: int, since: Versions | None) -> Delta:
        d = self.ledgers[i].delta_for(since)
        self.last_for[i] = self.ledgers[i].versions()
        return d

    def some_delta(self, data, i: int) -> Delta:
        """A delta of ledger ``i``, made in one of the ways the swarm makes them."""
        ledger = self.ledgers[i]
        mode = data.draw(st.sampled_from(["all", "versions", "since", "for", "for_none"]), label="mode")
        if mode == "all":
            return ledger.delta()
        if mode == "versions":
            return ledger.delta(self.ledgers[data.draw(st.integers(0, len(self.ledgers) - 1))].versions())
        if mode == "since":
            picked = [q for q in ledger.known_agents if data.draw(st.booleans())]
            return ledger.delta({q: data.draw(st.integers(0, 6)) for q in picked})
        if mode == "for":
            agents = st.integers(0, len(self.ledgers) - 1)
            receivers = data.draw(st.lists(agents, min_size=1, max_size=3), label="receivers")
            return self.delta_for(i, least_versions([self.ledgers[k].held() for k in receivers]))
        return self.delta_for(i, None)


def make_delta(parts, indices, values, stamps) -> Delta:
    """A delta by hand, with the dtypes a decoder gives."""
    table = np.array(parts, dtype=np.int64)
    arrays = (
        table.reshape(-1, 5) if table.size == 0 else table,
        np.array(indices, dtype=np.int64),
        np.array(values, dtype=np.float64),
        np.array(stamps, dtype=np.int64),
    )
    for a in arrays:
        a.flags.writeable = False
    return Delta(*arrays)


def naive_belief(ledger: Ledger) -> np.ndarray:
    total = sum((ledger.consumed(q) for q in ledger.known_agents), np.zeros(ledger.n_samples))
    return np.maximum(ledger.beta0 - total, 0.0)


def state(ledger: Ledger):
    """Everything a ledger holds, comparable with == (the version ranges beyond the prefix read from its internals)."""
    full = ledger.delta(None)
    return (
        ledger.known_agents,
        ledger.versions(),
        {q: list(r) for q, r in sorted(ledger._gaps.items())},
        full.parts.tobytes(),
        full.indices.tobytes(),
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


def assert_delta_is(d: Delta, ledger: Ledger, sinces: dict[int, int]) -> None:
    """``d`` has a part for exactly the agents of ``sinces`` that have an entry newer than their since
    (in increasing id), each holding exactly those entries, with the ledger's version and stamps."""
    want = [q for q in sorted(sinces) if (ledger.stamps(q) > sinces[q]).any()]
    assert d.parts[:, 0].tolist() == want
    lo = 0
    for p, q in enumerate(want):
        stamps = ledger.stamps(q)
        cols = np.flatnonzero(stamps > sinces[q])
        assert d.parts[p].tolist() == [q, int(stamps.max()), sinces[q], ledger.versions()[q], cols.shape[0]]
        hi = lo + cols.shape[0]
        np.testing.assert_array_equal(d.indices[lo:hi], cols)
        np.testing.assert_array_equal(d.values[lo:hi], ledger.consumed(q)[cols])
        np.testing.assert_array_equal(d.stamps[lo:hi], stamps[cols])
        lo = hi
    assert d.n_entries == lo


def draw_consumption(data, n: int):
    k = data.draw(st.integers(1, n), label="k")
    idx = np.array(
        sorted(data.draw(st.sets(st.integers(0, n - 1), min_size=k, max_size=k), label="idx")), dtype=np.int64
    )
    amt = np.array(data.draw(st.lists(st.floats(0.0, 0.3, allow_subnormal=False), min_size=k, max_size=k), label="amt"))
    return idx, amt


def setup(data, max_agents=5, max_n=12) -> Swarm:
    n_agents = data.draw(st.integers(2, max_agents), label="n_agents")
    n = data.draw(st.integers(1, max_n), label="n")
    beta0 = np.array(data.draw(st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n), label="beta0"))
    return Swarm(n_agents, beta0)


def random_history(data, swarm: Swarm, steps=(0, 25)) -> None:
    """Random consumption and exchanges (single deltas and inboxes), delivered at once."""
    ledgers = swarm.ledgers
    for _ in range(data.draw(st.integers(*steps), label="steps")):
        i = data.draw(st.integers(0, len(ledgers) - 1))
        action = data.draw(st.sampled_from(["consume", "delta", "inbox"]))
        if action == "consume":
            swarm.consume(i, *draw_consumption(data, swarm.n))
        elif action == "delta":
            ledgers[i].merge(swarm.some_delta(data, data.draw(st.integers(0, len(ledgers) - 1))))
        else:
            senders = data.draw(st.lists(st.integers(0, len(ledgers) - 1), max_size=3))
            ledgers[i].merge(join([swarm.some_delta(data, j) for j in senders]))


def gossip_line(ledgers) -> None:
    """Exchange only between neighbours on a line, enough rounds to cross it."""
    for _ in range(len(ledgers)):
        for i in range(len(ledgers) - 1):
            a, b = ledgers[i], ledgers[i + 1]
            b.merge(a.delta(b.versions()))
            a.merge(b.delta(a.versions()))


def assert_converged(swarm: Swarm) -> None:
    central, n_agents = swarm.central, len(swarm.ledgers)
    for ledger in swarm.ledgers:
        held = ledger.versions()
        assert {q: held.get(q, 0) for q in range(n_agents)} == {q: central.version(q) for q in range(n_agents)}
        for q in range(n_agents):
            np.testing.assert_array_equal(ledger.consumed(q), central.values[q])
            np.testing.assert_array_equal(ledger.stamps(q), central.stamps[q])
        want = np.maximum(swarm.beta0 - sum(central.values.values()), 0)
        np.testing.assert_allclose(ledger.belief(), want, rtol=0, atol=1e-12)
    # Converged ledgers agree bit for bit, whatever path the entries took.
    assert len({ledger.belief().tobytes() for ledger in swarm.ledgers}) == 1


# ------------------------------------------------------------- convergence
@SETTINGS
@given(data=st.data())
def test_any_delivery_order_converges_to_the_central_record(data):
    swarm = setup(data)
    ledgers, central = swarm.ledgers, swarm.central
    in_flight: list[Delta] = []
    for _ in range(data.draw(st.integers(0, 40), label="steps")):
        action = data.draw(st.sampled_from(["consume", "send", "deliver", "inbox", "drop"]))
        i = data.draw(st.integers(0, len(ledgers) - 1))
        if action == "consume":
            swarm.consume(i, *draw_consumption(data, swarm.n))
        elif action == "send":
            in_flight.append(swarm.some_delta(data, i))
        elif action == "deliver" and in_flight:
            k = data.draw(st.integers(0, len(in_flight) - 1))
            d = in_flight[k] if data.draw(st.booleans()) else in_flight.pop(k)  # kept: delivered again later
            ledgers[i].merge(d)
            check_never_over_reports(ledgers[i], central)
        elif action == "inbox" and in_flight:
            picks = data.draw(st.lists(st.integers(0, len(in_flight) - 1), min_size=1, max_size=4), label="inbox")
            ledgers[i].merge(join([in_flight[k] for k in picks]))
            check_never_over_reports(ledgers[i], central)
        elif action == "drop" and in_flight:
            in_flight.pop(data.draw(st.integers(0, len(in_flight) - 1)))
    for k in data.draw(st.permutations(range(len(in_flight))), label="final order"):
        j = data.draw(st.integers(0, len(ledgers) - 1))
        ledgers[j].merge(in_flight[k])
        check_never_over_reports(ledgers[j], central)
    gossip_line(ledgers)
    assert_converged(swarm)


@SETTINGS
@given(data=st.data())
def test_world_relay_with_stale_reports_changing_range_and_loss_converges(data):
    """The radio's way: each agent builds delta_for from the least versions its senders of the
    previous tick reported; the deltas reach whoever is in range now, joined into inboxes, some
    lost; at the end everyone is in range of everyone, nothing lost."""
    swarm = setup(data, max_agents=5, max_n=8)
    ledgers, n_agents = swarm.ledgers, len(swarm.ledgers)
    pairs = [(j, i) for i in range(n_agents) for j in range(n_agents) if i != j]  # (sender, receiver)
    reports = ReportTable()
    inbox = [Delta.empty()] * n_agents
    since: list[Versions | None] = [None] * n_agents
    ticks = data.draw(st.integers(1, 12), label="ticks")
    for tick in range(ticks + n_agents + 1):
        final = tick >= ticks  # full range, no loss
        for i, ledger in enumerate(ledgers):
            ledger.merge(inbox[i])
            check_never_over_reports(ledger, swarm.central)
            if not final and data.draw(st.booleans()):
                swarm.consume(i, *draw_consumption(data, swarm.n))
        out = [swarm.delta_for(i, since[i]) for i in range(n_agents)]
        for i, ledger in enumerate(ledgers):
            reports.set(i, ledger.held())
        some = st.lists(st.sampled_from(pairs), max_size=len(pairs))
        links = set(pairs) if final else set(data.draw(some, label="links"))
        lost = set() if final else set(data.draw(st.lists(st.sampled_from(pairs), max_size=3), label="lost"))
        senders = [[j for j in range(n_agents) if (j, i) in links - lost] for i in range(n_agents)]
        inbox = [join([out[j] for j in s]) for s in senders]
        since = [reports.least(s) if s else None for s in senders]
    for i, ledger in enumerate(ledgers):
        ledger.merge(inbox[i])
    assert_converged(swarm)


def test_multi_hop_relay_reaches_an_agent_that_never_met_the_consumer():
    beta0 = np.full(6, 1 / 6)
    a, b, c = Ledger(0, beta0), Ledger(1, beta0), Ledger(2, beta0)
    a.record(np.array([1, 4]), np.array([0.1, 0.05]))
    b.merge(a.delta_for(least_versions([b.held()])))
    # b learnt a's entries after its previous call: it waits one call before relaying them
    first = b.delta_for(least_versions([c.held()]))
    assert 0 not in first.parts[:, 0].tolist()
    c.merge(first)
    c.merge(b.delta_for(least_versions([c.held()])))
    np.testing.assert_array_equal(c.consumed(0), a.consumed(0))
    assert c.versions()[0] == 1
    np.testing.assert_array_equal(c.belief(), a.belief())


@pytest.mark.parametrize("n_agents", [3, 4, 6])
def test_a_crowd_that_hears_everyone_relays_nothing_of_third_parties(n_agents):
    """All in range of all, every tick: each delta after the first tick carries only its sender's row."""
    beta0 = np.full(12, 1 / 12)
    ledgers = [Ledger(i, beta0) for i in range(n_agents)]
    reports = ReportTable()
    inbox = [Delta.empty()] * n_agents
    since: list[Versions | None] = [None] * n_agents
    for tick in range(6):
        for i, ledger in enumerate(ledgers):
            ledger.merge(inbox[i])
            ledger.record(np.array([(tick + 3 * i) % 12]), np.array([1e-3]))
        out = [ledger.delta_for(since[i]) for i, ledger in enumerate(ledgers)]
        for i, ledger in enumerate(ledgers):
            reports.set(i, ledger.held())
        assert all(d.n_entries > 0 for d in out)
        if tick > 0:
            assert [d.parts[:, 0].tolist() for d in out] == [[i] for i in range(n_agents)]
        others = [[j for j in range(n_agents) if j != i] for i in range(n_agents)]
        inbox = [join([out[j] for j in s]) for s in others]
        since = [reports.least(s) for s in others]
    for i, ledger in enumerate(ledgers):
        ledger.merge(inbox[i])
    assert len({ledger.belief().tobytes() for ledger in ledgers}) == 1
    assert all(ledger.versions() == {q: 6 for q in range(n_agents)} for ledger in ledgers)


def test_agent_restarting_under_its_id_learns_its_past_and_stamps_above_it():
    beta0 = np.full(4, 0.25)
    old, other = Ledger(3, beta0), Ledger(0, beta0)
    old.record(np.array([0]), np.array([0.1]))
    old.record(np.array([1]), np.array([0.2]))
    other.merge(old.delta())
    new = Ledger(3, beta0)
    new.merge(other.delta(new.versions()))
    np.testing.assert_array_equal(new.consumed(3), old.consumed(3))
    np.testing.assert_array_equal(new.stamps(3), old.stamps(3))
    new.record(np.array([2]), np.array([0.05]))
    assert new.versions()[3] == 3 and new.stamps(3).tolist() == [1, 2, 3, 0]
    other.merge(new.delta(other.versions()))
    np.testing.assert_allclose(other.consumed(3), [0.1, 0.2, 0.05, 0.0])
    assert other.versions()[3] == 3


def test_delta_that_skips_versions_is_used_but_the_version_waits_for_the_gap():
    beta0 = np.full(3, 1.0)
    a, b, c = Ledger(0, beta0), Ledger(1, beta0), Ledger(2, beta0)
    a.record(np.array([0]), np.array([0.5]))
    b.merge(a.delta())  # b holds version 1, c does not
    a.record(np.array([1]), np.array([0.25]))
    skipping = a.delta_for(least_versions([b.held()]))  # built for b: only version 2
    assert skipping.parts.tolist() == [[0, 2, 1, 2, 1]]
    c.merge(skipping)
    np.testing.assert_allclose(c.belief(), [1.0, 0.75, 1.0])
    assert c.versions()[0] == 0  # does not claim version 1, which it lacks
    c.merge(a.delta(c.versions()))
    assert c.versions()[0] == 2
    np.testing.assert_allclose(c.belief(), [0.5, 0.75, 1.0])


# --------------------------------------------------------- merge algebra
@SETTINGS
@given(data=st.data())
def test_merge_is_commutative_and_idempotent(data):
    swarm = setup(data, max_agents=3, max_n=8)
    random_history(data, swarm)
    deltas = [swarm.some_delta(data, k) for k in range(len(swarm.ledgers))]
    deltas.append(swarm.delta_for(0, None))
    base = Ledger(len(swarm.ledgers), swarm.beta0)
    results = []
    for perm in itertools.permutations(range(len(deltas))):
        target = copy.deepcopy(base)
        for k in perm:
            target.merge(deltas[k])
        once = state(target)
        for k in perm:  # every delta again: idempotent
            assert target.merge(deltas[k]) == 0
        assert state(target) == once
        results.append(once)
    assert all(r == results[0] for r in results)


@SETTINGS
@given(data=st.data())
def test_merging_whole_ledgers_is_a_join(data):
    """merge(A, B) then C equals merge(A, C) then B and A merged with (B merged with C); merging into
    a copy of itself changes nothing."""
    swarm = setup(data, max_agents=4, max_n=8)
    random_history(data, swarm)
    a, b, c = (copy.deepcopy(swarm.ledgers[data.draw(st.integers(0, len(swarm.ledgers) - 1))]) for _ in range(3))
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


@SETTINGS
@given(data=st.data())
def test_merging_an_inbox_equals_merging_its_deltas_one_by_one(data):
    """An inbox of deltas in any order, some twice (an agent then in several parts), gives the ledger
    that merging them in turn gives; it counts each entry that grew once."""
    swarm = setup(data, max_agents=4, max_n=10)
    random_history(data, swarm, steps=(0, 30))
    deltas = [
        swarm.some_delta(data, data.draw(st.integers(0, len(swarm.ledgers) - 1)))
        for _ in range(data.draw(st.integers(1, 5), label="n_deltas"))
    ]
    picks = data.draw(st.lists(st.integers(0, len(deltas) - 1), min_size=1, max_size=8), label="picks")
    sent = [deltas[k] for k in picks]
    base = copy.deepcopy(swarm.ledgers[data.draw(st.integers(0, len(swarm.ledgers) - 1))])
    one_by_one = copy.deepcopy(base)
    grown_each = sum(one_by_one.merge(d) for d in sent)
    batch = copy.deepcopy(base)
    grown = batch.merge(join(sent))
    assert state(batch) == state(one_by_one)
    new_cells = sum(int(np.count_nonzero(batch.consumed(q) > base.consumed(q))) for q in batch.known_agents)
    assert grown == new_cells <= grown_each
    check_never_over_reports(batch, swarm.central)


def tie(stamp: int, value: float = 0.5, agent: int = 5) -> Delta:
    """One entry of ``agent`` at sample 1, as a one-part delta that learns no version."""
    return make_delta([[agent, stamp, 0, 0, 1]], [1], [value], [stamp])


def merged(deltas, path: str, held: Delta | None = None) -> Ledger:
    ledger = Ledger(0, np.ones(2))
    if held is not None:
        ledger.merge(held)
    if path == "one by one":
        for d in deltas:
            ledger.merge(d)
    else:
        ledger.merge(join(deltas))
    return ledger


@pytest.mark.parametrize("path", ["one by one", "inbox"])
def test_equal_values_tie_break_on_the_newer_stamp_in_either_order(path):
    ledgers = [
        merged([tie(2), tie(3)], path),
        merged([tie(3), tie(2)], path),
        merged([tie(3), tie(1)], path, held=tie(2)),
        merged([tie(1), tie(3)], path, held=tie(2)),
    ]
    for ledger in ledgers:
        assert ledger.stamps(5)[1] == 3 and ledger.consumed(5)[1] == 0.5
        assert state(ledger) == state(ledgers[0])
    # the same through the other path of merge
    other = merged([tie(3), tie(2)], "inbox" if path == "one by one" else "one by one")
    assert state(other) == state(ledgers[0])


@pytest.mark.parametrize("path", ["one by one", "inbox"])
@pytest.mark.parametrize("order", [0, 1])
def test_a_larger_value_wins_over_a_newer_stamp(path, order):
    deltas = [tie(3, 0.5), tie(2, 0.6)]
    ledger = merged(deltas[::-1] if order else deltas, path)
    assert (ledger.consumed(5)[1], ledger.stamps(5)[1]) == (0.6, 2)
    np.testing.assert_allclose(ledger.belief(), [1.0, 0.4])


def test_an_inbox_skips_a_part_made_old_by_an_earlier_part_of_the_same_agent():
    a, b = Ledger(1, np.ones(3)), Ledger(0, np.ones(3))
    a.record(np.array([0]), np.array([0.5]))
    a.record(np.array([2]), np.array([0.25]))
    full, old = a.delta(), a.delta({1: 1})
    want = copy.deepcopy(b)
    want.merge(full)
    assert b.merge(join([full, old, full])) == 2
    assert state(b) == state(want)
    assert b.merge(join([old, full])) == 0 and state(b) == state(want)
    # a part the earlier one made old is skipped even if it claims more (as merging one by one skips it)
    a_row = a.delta()
    claims_more = make_delta([[1, 2, 0, 2, 1]], [1], [0.75], [2])
    one_by_one, inbox = Ledger(0, np.ones(3)), Ledger(0, np.ones(3))
    one_by_one.merge(a_row)
    assert one_by_one.merge(claims_more) == 0
    inbox.merge(join([a_row, claims_more]))
    assert state(inbox) == state(one_by_one)
    assert inbox.consumed(1).tolist() == [0.5, 0.0, 0.25]


def test_a_part_that_carries_only_versions_is_learnt():
    """Entries that arrived beyond a gap, then a part that fills the gap's versions without entries."""
    ledger = Ledger(0, np.ones(2))
    ledger.merge(make_delta([[4, 2, 1, 2, 1]], [0], [0.5], [2]))  # version 2 of agent 4 alone
    assert ledger.versions()[4] == 0
    assert ledger.merge(make_delta([[4, 2, 0, 1, 0]], [], [], [])) == 0
    assert ledger.versions()[4] == 2


@pytest.mark.parametrize("rising", [True, False])
def test_adjacent_versions_beyond_a_gap_join_into_one_range(rising):
    """More adjacent versions than MAX_RANGES beyond a gap are one range: none is forgotten."""
    k = MAX_RANGES + 8
    _, central, singles = single_versions(k)
    receiver = Ledger(0, np.ones(k))
    for v in range(3, k + 1) if rising else range(k, 2, -1):
        receiver.merge(singles[v - 1])
        assert ranges_held(receiver, 1) == 1
    receiver.merge(singles[1])
    receiver.merge(singles[0])
    assert receiver.versions()[1] == k
    check_never_over_reports(receiver, central)


# ------------------------------------------------------------- reports
versions_reports = st.dictionaries(st.integers(0, 12), st.integers(0, 5), max_size=8).map(Versions.of)


@settings(max_examples=100, deadline=None)
@given(reports=st.lists(versions_reports, min_size=1, max_size=4))
def test_least_versions_is_the_least_version_of_each_agent_every_report_names(reports):
    dicts = [r.as_dict() for r in reports]
    common = set(dicts[0]).intersection(*dicts[1:])
    want = {q: min(d[q] for d in dicts) for q in sorted(common) if min(d[q] for d in dicts) > 0}
    got = least_versions(reports)
    assert got.as_dict() == want and list(got.as_dict()) == sorted(want)
    assert got.ids.dtype == got.versions.dtype == np.int64


@settings(max_examples=100, deadline=None)
@given(data=st.data())
def test_report_table_least_equals_least_versions_of_the_same_reports(data):
    table = ReportTable()
    latest: dict[int, Versions] = {}
    for _ in range(data.draw(st.integers(1, 12), label="reports")):
        agent = data.draw(st.integers(0, 6), label="agent")
        report = data.draw(versions_reports, label="report")
        table.set(agent, report)  # replaces the agent's previous report
        latest[agent] = report
        senders = data.draw(st.lists(st.sampled_from(sorted(latest)), min_size=1, max_size=5), label="senders")
        got, want = table.least(senders), least_versions([latest[a] for a in senders])
        assert got.ids.tolist() == want.ids.tolist() and got.versions.tolist() == want.versions.tolist()


# ------------------------------------------------------------- delta_for
@SETTINGS
@given(data=st.data())
def test_delta_for_gives_every_receiver_the_rows_the_relay_rule_lets_through(data):
    """The delta for the receivers' least versions carries exactly the own row and the rows held newer
    at the previous call, each with the entries newer than the least version; merging it makes every
    receiver hold what the sender holds of them. A second call with the same reports lets through
    every row the sender holds newer, and leaves every receiver holding every version the sender holds."""
    swarm = setup(data)
    random_history(data, swarm, steps=(1, 30))
    n_agents = len(swarm.ledgers)
    i = data.draw(st.integers(0, n_agents - 1), label="sender")
    sender = swarm.ledgers[i]
    receivers = data.draw(st.lists(st.integers(0, n_agents - 1).filter(lambda k: k != i), min_size=1, max_size=4,
                                   unique=True), label="receivers")  # fmt: skip
    if data.draw(st.booleans(), label="a previous call"):
        then = data.draw(st.lists(st.sampled_from(receivers), min_size=1), label="then")
        swarm.delta_for(i, least_versions([swarm.ledgers[k].held() for k in then]))
    before = swarm.last_for[i]
    reported = least_versions([swarm.ledgers[k].held() for k in receivers])
    least = reported.as_dict()
    held = sender.versions()
    first = swarm.delta_for(i, reported)
    relayed = {q: least.get(q, 0) for q in sender.known_agents if q == i or before.get(q, 0) > least.get(q, 0)}
    assert_delta_is(first, sender, relayed)
    second = swarm.delta_for(i, reported)
    relayed_next = {q: least.get(q, 0) for q in sender.known_agents if q == i or held[q] > least.get(q, 0)}
    assert_delta_is(second, sender, relayed_next)
    for k in receivers:
        receiver = swarm.ledgers[k]
        receiver.merge(first)
        for q in relayed:
            assert np.all(receiver.consumed(q) >= sender.consumed(q))
            assert receiver.versions().get(q, 0) >= held[q]
        check_never_over_reports(receiver, swarm.central)
        receiver.merge(second)
        for q in sender.known_agents:
            assert receiver.versions().get(q, 0) >= held[q]
        for q in relayed_next:
            assert np.all(receiver.consumed(q) >= sender.consumed(q))
        check_never_over_reports(receiver, swarm.central)


@SETTINGS
@given(data=st.data())
def test_delta_for_none_advertises_only_the_own_row_since_the_previous_call(data):
    swarm = setup(data)
    random_history(data, swarm, steps=(0, 30))
    i = data.draw(st.integers(0, len(swarm.ledgers) - 1), label="sender")
    if data.draw(st.booleans(), label="consume first"):
        swarm.consume(i, *draw_consumption(data, swarm.n))
    before = swarm.last_for[i].get(i, 0)
    assert_delta_is(swarm.delta_for(i, None), swarm.ledgers[i], {i: before})
    assert swarm.delta_for(i, None).n_parts == 0  # nothing new since that call


def test_delta_for_none_advertises_what_changed_since_the_last_call():
    beta0 = np.full(5, 0.2)
    a = Ledger(7, beta0)
    assert a.delta_for(None).n_entries == 0
    a.record(np.array([0, 2]), np.array([0.1, 0.1]))
    assert a.delta_for(None).entries_of(7)[0].tolist() == [0, 2]
    assert a.delta_for(None).n_entries == 0
    a.record(np.array([3]), np.array([0.05]))
    assert a.delta_for(None).entries_of(7)[0].tolist() == [3]
    other = Ledger(2, beta0)
    other.record(np.array([1]), np.array([0.1]))
    a.merge(other.delta())
    a.record(np.array([4]), np.array([0.01]))
    alone = a.delta_for(None)
    assert alone.parts[:, 0].tolist() == [7]  # what it heard from others waits for a receiver's report
    assert alone.entries_of(7)[0].tolist() == [4]


# ------------------------------------------------------------- delta(since)
@SETTINGS
@given(data=st.data())
def test_delta_holds_exactly_the_entries_newer_than_since(data):
    swarm = setup(data)
    random_history(data, swarm, steps=(0, 30))
    ledger = swarm.ledgers[data.draw(st.integers(0, len(swarm.ledgers) - 1))]
    since = {q: data.draw(st.integers(0, 6)) for q in [*ledger.known_agents, 99] if data.draw(st.booleans())}
    d = ledger.delta(since)
    assert_delta_is(d, ledger, {q: since.get(q, 0) for q in ledger.known_agents})
    assert all(not a.flags.writeable for a in (d.parts, d.indices, d.values, d.stamps))
    assert ledger.delta(Versions.of(since)).parts.tolist() == d.parts.tolist()
    for q in ledger.known_agents:
        idx, val = d.entries_of(q)
        np.testing.assert_array_equal(val, ledger.consumed(q)[idx])
    # a receiver that held since holds everything the ledger holds once it merges it
    receiver = copy.deepcopy(swarm.ledgers[data.draw(st.integers(0, len(swarm.ledgers) - 1))])
    receiver.merge(ledger.delta(receiver.versions()))
    for q, v in ledger.versions().items():
        assert receiver.versions().get(q, 0) >= v
        assert np.all(receiver.consumed(q) >= ledger.consumed(q))


# ------------------------------------------------------------- belief cost path
@SETTINGS
@given(data=st.data())
def test_incremental_belief_equals_the_naive_sum(data):
    swarm = setup(data, max_agents=5, max_n=30)
    random_history(data, swarm, steps=(0, 40))
    for ledger in swarm.ledgers:
        np.testing.assert_allclose(ledger.belief(), naive_belief(ledger), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(ledger.belief_view, ledger.belief())


def test_belief_is_a_copy_and_beta0_is_read_only():
    a = Ledger(0, np.array([0.5, 0.5]))
    b = a.belief()
    b[:] = 0
    np.testing.assert_array_equal(a.belief(), [0.5, 0.5])
    with pytest.raises(ValueError):
        a.beta0[0] = 1.0


def test_belief_view_is_read_only_and_follows_the_ledger():
    a = Ledger(0, np.array([0.5, 0.5]))
    view = a.belief_view
    with pytest.raises(ValueError):
        view[0] = 0.0
    changes = a.changes
    a.record(np.array([1]), np.array([0.2]))
    assert a.changes > changes
    np.testing.assert_array_equal(view, [0.5, 0.3])
    changes = a.changes
    other = Ledger(1, np.array([0.5, 0.5]))
    other.record(np.array([0]), np.array([0.1]))
    a.merge(other.delta())
    assert a.changes > changes
    np.testing.assert_allclose(view, [0.4, 0.3])
    np.testing.assert_array_equal(copy.deepcopy(a).belief_view, a.belief())


def test_record_adds_up_repeated_indices_and_clips_belief_at_zero():
    a = Ledger(0, np.array([0.3, 0.3]))
    a.record(np.array([1, 0, 1]), np.array([0.1, 0.5, 0.1]))
    np.testing.assert_allclose(a.consumed(0), [0.5, 0.2])
    np.testing.assert_allclose(a.belief(), [0.0, 0.1])
    assert a.versions() == {0: 1}


def test_record_that_consumes_nothing_keeps_the_version():
    a = Ledger(0, np.ones(3))
    changes = a.changes
    a.record(np.array([0, 1]), np.array([0.0, 0.0]))
    a.record(np.array([], dtype=int), np.array([]))
    a.record_one(2, 0.0)
    assert a.versions() == {0: 0} and a.changes == changes
    assert a.delta().n_parts == 0 and a.delta_for(None).n_parts == 0


@SETTINGS
@given(data=st.data())
def test_record_one_equals_record(data):
    """record_one against record of the same entry, alone (its shortcut) and next to one that consumes
    nothing (the path for several entries), on a ledger that holds other agents' rows."""
    swarm = setup(data, max_agents=4, max_n=8)
    random_history(data, swarm, steps=(0, 15))
    n = swarm.n
    base = swarm.ledgers[0]
    a, b, c = copy.deepcopy(base), copy.deepcopy(base), copy.deepcopy(base)
    for _ in range(data.draw(st.integers(1, 10))):
        j = data.draw(st.integers(0, n - 1))
        amount = data.draw(st.floats(0.0, 0.3, allow_subnormal=False))
        a.record_one(j, amount)
        b.record(np.array([j]), np.array([amount]))
        c.record(np.array([j, (j + 1) % n]), np.array([amount, 0.0]))
        assert state(a) == state(b) == state(c)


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
            other.record([data.draw(st.integers(0, n - 1))], [data.draw(st.floats(0.01, 0.5))])
        if other is not base:
            base.merge(other.delta({q: data.draw(st.integers(0, 1))}))  # since 1: a gap for some
    fresh = [
        q
        for q in data.draw(st.lists(st.integers(0, 40), unique=True, max_size=12), label="fresh")
        if q not in base.known_agents
    ]
    batch, single = copy.deepcopy(base), copy.deepcopy(base)
    if fresh:
        batch._add_rows(np.array(fresh, dtype=np.int64))
    for q in data.draw(st.permutations(fresh), label="order"):
        single._add_rows(np.array([q], dtype=np.int64))

    def internals(ledger: Ledger):
        k = ledger._ids.shape[0]
        return (
            ledger._ids.tolist(),
            dict(ledger._rows),
            ledger._own,
            ledger._values[:k].tobytes(),
            ledger._stamps[:k].tobytes(),
            ledger._top[:k].tolist(),
            ledger._prefix[:k].tolist(),
            state(ledger),
        )

    assert internals(batch) == internals(single)
    assert batch.known_agents == tuple(sorted([*base.known_agents, *fresh]))
    for q in base.known_agents:  # what base held, unchanged, under its agent's id
        assert batch.consumed(q).tobytes() == base.consumed(q).tobytes()
        assert batch.stamps(q).tobytes() == base.stamps(q).tobytes()
        assert batch.versions()[q] == base.versions()[q]
    assert all(batch.versions()[q] == 0 and not batch.consumed(q).any() for q in fresh)
    assert batch.belief().tobytes() == base.belief().tobytes()
    # the owner's row is still its own
    batch.record([0], [0.25])
    base.record([0], [0.25])
    assert batch.consumed(base.owner).tobytes() == base.consumed(base.owner).tobytes()
    assert batch.belief().tobytes() == base.belief().tobytes()


# ------------------------------------------------------------- version ranges
def single_versions(k: int, owner: int = 1) -> tuple[Ledger, Central, list[Delta]]:
    """An agent that consumes once at each of ``k`` samples; the delta of each version alone."""
    sender, central = Ledger(owner, np.ones(k)), Central(owner + 1, k)
    singles = []
    for v in range(1, k + 1):
        idx, amt = np.array([v - 1]), np.array([0.5])
        sender.record(idx, amt)
        central.record(owner, idx, amt)
        singles.append(sender.delta({owner: v - 1}))
    return sender, central, singles


def ranges_held(ledger: Ledger, q: int) -> int:
    """Disjoint version ranges the ledger keeps of ``q`` (the prefix included when not empty)."""
    return (1 if ledger.versions().get(q, 0) else 0) + len(ledger._gaps.get(q, []))


def test_more_than_max_ranges_gaps_under_report_and_converge_once_filled():
    k = 2 * MAX_RANGES + 4
    sender, central, singles = single_versions(k)
    receiver = Ledger(0, np.ones(k))
    for v in range(2, k + 1, 2):  # every even version: more disjoint ranges than are kept
        receiver.merge(singles[v - 1])
        check_never_over_reports(receiver, central)
        assert ranges_held(receiver, 1) <= MAX_RANGES
    assert receiver.versions()[1] == 0
    for v in range(1, k + 1, 2):  # the gaps filled, oldest first
        receiver.merge(singles[v - 1])
        check_never_over_reports(receiver, central)
        assert ranges_held(receiver, 1) <= MAX_RANGES
    np.testing.assert_array_equal(receiver.consumed(1), sender.consumed(1))  # every entry is used...
    assert 2 * MAX_RANGES - 1 <= receiver.versions()[1] < k  # ...but the newest forgotten ranges are not claimed
    receiver.merge(sender.delta(receiver.versions()))
    assert receiver.versions()[1] == k
    np.testing.assert_array_equal(receiver.stamps(1), sender.stamps(1))


def test_a_prefix_that_appears_below_max_ranges_gaps_counts_as_one_of_the_ranges():
    k = 2 * MAX_RANGES + 2
    sender, central, singles = single_versions(k)
    receiver = Ledger(0, np.ones(k))
    for v in range(3, k + 1, 2):  # MAX_RANGES ranges, none touching version 1 or 2
        receiver.merge(singles[v - 1])
    assert ranges_held(receiver, 1) == MAX_RANGES
    receiver.merge(singles[0])  # version 1: a prefix, still apart from the ranges
    assert receiver.versions()[1] == 1
    assert ranges_held(receiver, 1) <= MAX_RANGES
    check_never_over_reports(receiver, central)
    receiver.merge(sender.delta(receiver.versions()))
    assert receiver.versions()[1] == k


def test_up_to_max_ranges_gaps_are_all_kept():
    k = 2 * MAX_RANGES - 2
    _, central, singles = single_versions(k)
    receiver = Ledger(0, np.ones(k))
    for v in [*range(2, k + 1, 2), *range(1, k + 1, 2)]:
        receiver.merge(singles[v - 1])
        check_never_over_reports(receiver, central)
    assert receiver.versions()[1] == k


@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_versions_in_any_order_beyond_max_ranges_never_over_report_and_converge(data):
    k = data.draw(st.integers(MAX_RANGES, 3 * MAX_RANGES), label="k")
    sender, central, singles = single_versions(k)
    receiver = Ledger(0, np.ones(k))
    order = data.draw(st.permutations(range(k)), label="order")
    sent = order[: data.draw(st.integers(0, k), label="sent")]
    at = 0
    while at < len(sent):
        size = data.draw(st.integers(1, 8), label="inbox")
        receiver.merge(join([singles[v] for v in sent[at : at + size]]))
        at += size
        check_never_over_reports(receiver, central)
        assert ranges_held(receiver, 1) <= MAX_RANGES
    receiver.merge(sender.delta(receiver.versions()))
    assert receiver.versions()[1] == k
    np.testing.assert_array_equal(receiver.consumed(1), sender.consumed(1))
    np.testing.assert_array_equal(receiver.stamps(1), sender.stamps(1))


# ------------------------------------------------------------- check_delta
# A valid two-part delta for 10 samples; its indices restart at the part boundary (4 then 0).
GOOD = dict(parts=[[2, 3, 0, 3, 2], [5, 4, 1, 2, 3]], indices=[1, 4, 0, 6, 9], values=[0.1, 0.2, 0.3, 0.4, 0.5],
            stamps=[1, 3, 2, 4, 3])  # fmt: skip


def good_with(**changes) -> Delta:
    """GOOD with some of its arrays changed: ``name=fn`` gets a writable copy and returns the new array."""
    arrays = {name: np.array(value) for name, value in GOOD.items()}
    for name, fn in changes.items():
        arrays[name] = fn(arrays[name].copy())
    return make_delta(arrays["parts"], arrays["indices"], arrays["values"], arrays["stamps"])


def at(pos, value):
    def fn(arr):
        arr[pos] = value
        return arr

    return fn


def test_a_valid_delta_passes_with_indices_restarting_at_a_part_boundary():
    d = good_with()
    check_delta(d, 10)
    check_delta(d, 10, one_sender=False)
    ledger = Ledger(0, np.ones(10))
    assert ledger.merge(d) == 5
    assert ledger.versions() == {0: 0, 2: 3, 5: 0}  # 5: versions 2..2 only, beyond a gap


BAD_DELTAS = [
    ("parts with 4 columns", dict(parts=lambda p: p[:, :4]), r"\.parts: expected shape \(P, 5\), got \(2, 4\)"),
    ("parts of one dimension", dict(parts=lambda p: p.reshape(-1)), r"\.parts: expected shape \(P, 5\), got \(10,\)"),
    ("values shorter", dict(values=lambda v: v[:4]), r": indices, values and stamps differ in length \(5, 4, 5\)"),
    ("stamps longer", dict(stamps=lambda s: np.append(s, 3)), r": indices, values and stamps differ .* \(5, 5, 6\)"),
    ("entries without a part", dict(parts=lambda p: p[:0]), ": 5 entries but no part"),
    ("agent negative", dict(parts=at((1, 0), -1)), rf"\.parts\[1\]\.agent: -1 is not in \[0, {MAX_ID}\]"),
    ("agent too large", dict(parts=at((1, 0), MAX_ID + 1)), rf"\.parts\[1\]\.agent: {MAX_ID + 1} is not in"),
    ("version negative", dict(parts=at((1, 1), -1)), rf"\.parts\[1\]\.version: -1 is not in \[0, {MAX_VERSION}\]"),
    ("version too large", dict(parts=at((1, 1), MAX_VERSION + 1)), rf"\.parts\[1\]\.version: {MAX_VERSION + 1} is not"),
    ("since negative", dict(parts=at((1, 2), -1)), r"\.parts\[1\]\.since: -1 is not in"),
    ("since too large", dict(parts=at((0, 2), MAX_VERSION + 1)), rf"\.parts\[0\]\.since: {MAX_VERSION + 1} is not"),
    ("complete negative", dict(parts=at((1, 3), -2)), r"\.parts\[1\]\.complete: -2 is not in"),
    ("count negative", dict(parts=at((1, 4), -1)), r"\.parts\[1\]\.count: -1 is not in \[0, 10\]"),
    ("count above the samples", dict(parts=at((1, 4), 11)), r"\.parts\[1\]\.count: 11 is not in \[0, 10\]"),
    ("complete above version", dict(parts=at((1, 3), 5)), r"\.parts\[1\]\.complete: 5 exceeds version 4"),
    ("agents repeated", dict(parts=at((1, 0), 2)), r"\.parts\[1\]\.agent: agents must be strictly .* got 2 then 2"),
    ("agents decreasing", dict(parts=at((1, 0), 1)), r"\.parts\[1\]\.agent: agents must be strictly .* got 2 then 1"),
    ("counts sum short", dict(parts=at((0, 4), 1)), ": the parts hold 4 entries, the arrays 5"),
    ("counts sum long", dict(parts=at((1, 4), 4)), ": the parts hold 6 entries, the arrays 5"),
    ("index negative", dict(indices=at(2, -1)), r"\.indices\[2\]: -1 is not a sample index in \[0, 10\)"),
    ("index at n", dict(indices=at(4, 10)), r"\.indices\[4\]: 10 is not a sample index in \[0, 10\)"),
    ("index repeated in a part", dict(indices=at(4, 6)), r"\.indices\[4\]: .* within a part, got 6 then 6"),
    ("index decreasing in a part", dict(indices=at(1, 0)), r"\.indices\[1\]: .* within a part, got 1 then 0"),
    ("value NaN", dict(values=at(2, np.nan)), r"\.values\[2\]: not finite"),
    ("value inf", dict(values=at(3, np.inf)), r"\.values\[3\]: not finite"),
    ("value -inf", dict(values=at(0, -np.inf)), r"\.values\[0\]: not finite"),
    ("value negative", dict(values=at(3, -0.25)), r"\.values\[3\]: negative consumed mass -0\.25"),
    ("stamp at since", dict(stamps=at(2, 1)), r"\.stamps\[2\]: 1 is not in \(since, version\] = \(1, 4\]"),
    ("stamp above version", dict(stamps=at(1, 4)), r"\.stamps\[1\]: 4 is not in \(since, version\] = \(0, 3\]"),
    ("stamp zero", dict(stamps=at(0, 0)), r"\.stamps\[0\]: 0 is not in \(since, version\] = \(0, 3\]"),
]


@pytest.mark.parametrize("changes, match", [case[1:] for case in BAD_DELTAS], ids=[case[0] for case in BAD_DELTAS])
def test_check_delta_names_what_breaks_each_rule(changes, match):
    d = good_with(**changes)
    with pytest.raises(LedgerError, match="^msg from 7" + match):
        check_delta(d, 10, where="msg from 7")
    if "agents must be" in match:  # an inbox may name an agent in several parts, in any order
        check_delta(d, 10, one_sender=False)
    else:
        with pytest.raises(LedgerError, match="^delta" + match):
            check_delta(d, 10, one_sender=False)


def test_merge_checks_first_and_merges_nothing_if_the_inbox_fails():
    a, b = Ledger(0, np.ones(3)), Ledger(1, np.ones(3))
    b.record(np.array([0]), np.array([0.5]))
    good = b.delta()
    bad = make_delta([[4, 1, 0, 1, 1]], [0], [-1.0], [1])
    before = state(a)
    with pytest.raises(LedgerError, match=r"^delta\.values\[1\]: negative consumed mass"):
        a.merge(join([good, bad]))
    assert state(a) == before
    wider = Ledger(2, np.ones(4))
    wider.record(np.array([3]), np.array([0.5]))
    with pytest.raises(LedgerError, match=r"^delta\.indices\[1\]: 3 is not a sample index in \[0, 3\)"):
        a.merge(join([good, wider.delta()]))
    assert state(a) == before
    assert a.merge(join([good, good])) == 1


RULE_MESSAGE = {
    "shape": r"\.parts: expected shape",
    "length": ": indices, values and stamps differ in length",
    "no part": r": \d+ entries but no part",
    "sum": r": the parts hold \d+ entries",
    "column": r"\.parts\[{0}\]\.{1}: -?\d+ is not in \[0, ",
    "complete": r"\.parts\[{0}\]\.complete: -?\d+ exceeds version",
    "order": r"\.parts\[{0}\]\.agent: agents must be strictly increasing",
    "index": r"\.indices\[{0}\]: -?\d+ is not a sample index",
    "rising": r"\.indices\[{0}\]: indices must be strictly increasing within a part",
    "finite": r"\.values\[{0}\]: not finite",
    "negative": r"\.values\[{0}\]: negative consumed mass",
    "stamp": r"\.stamps\[{0}\]: -?\d+ is not in \(since, version\]",
}


def broken_rules(d: Delta, n: int, one_sender: bool) -> list[str]:
    """The messages (as patterns) that the first broken level of rules may raise, by a plain reading
    of the rules of Delta: one pattern per broken rule, naming its first bad part or entry."""
    parts, idx, val, stamps = d.parts, d.indices.tolist(), d.values.tolist(), d.stamps.tolist()
    if parts.ndim != 2 or parts.shape[1] != 5:
        return [RULE_MESSAGE["shape"]]
    if not len(idx) == len(val) == len(stamps):
        return [RULE_MESSAGE["length"]]
    if parts.shape[0] == 0:
        return [RULE_MESSAGE["no part"]] if idx else []
    rows = parts.tolist()
    found: dict[str, str] = {}

    def note(rule, where, *args):
        found.setdefault(rule, RULE_MESSAGE[where].format(*args))

    for p, (q, version, since, complete, count) in enumerate(rows):
        for name, x, hi in (("agent", q, MAX_ID), ("version", version, MAX_VERSION), ("since", since, MAX_VERSION),
                            ("complete", complete, MAX_VERSION), ("count", count, n)):  # fmt: skip
            if not 0 <= x <= hi:
                note(name, "column", p, name)
        if complete > version:
            note("complete>version", "complete", p)
        if one_sender and p and q <= rows[p - 1][0]:
            note("order", "order", p)
    if found:
        return list(found.values())
    if sum(r[4] for r in rows) != len(idx):
        return [RULE_MESSAGE["sum"]]
    e = 0
    for _, version, since, _, count in rows:
        for k in range(count):
            if not 0 <= idx[e] < n:
                note("index", "index", e)
            if k and idx[e] <= idx[e - 1]:
                note("rising", "rising", e)
            if not np.isfinite(val[e]):
                note("finite", "finite", e)
            elif val[e] < 0:
                note("negative", "negative", e)
            if not since < stamps[e] <= version:
                note("stamp", "stamp", e)
            e += 1
    return list(found.values())


@st.composite
def near_valid_deltas(draw):
    """A valid delta (one sender's, or an inbox's), then up to two small changes that may break a rule."""
    n = draw(st.integers(1, 6))
    one_sender = draw(st.booleans())
    n_parts = draw(st.integers(0, 3))
    if one_sender:
        agents = sorted(draw(st.sets(st.integers(0, 9), min_size=n_parts, max_size=n_parts)))
    else:
        agents = draw(st.lists(st.integers(0, 3), min_size=n_parts, max_size=n_parts))
    parts, idx, val, stamps = [], [], [], []
    for q in agents:
        version = draw(st.integers(0, 5))
        since = draw(st.integers(0, 6))
        complete = draw(st.integers(0, version))
        cols = sorted(draw(st.sets(st.integers(0, n - 1), max_size=n))) if since < version else []
        parts.append([q, version, since, complete, len(cols)])
        idx += cols
        val += [draw(st.floats(0.0, 2.0)) for _ in cols]
        stamps += [draw(st.integers(since + 1, version)) for _ in cols]
    parts = np.array(parts, dtype=np.int64).reshape(-1, 5)
    idx, val, stamps = np.array(idx, dtype=np.int64), np.array(val), np.array(stamps, dtype=np.int64)
    specials = [-1, 0, 1, 2, n, n + 1, 6, MAX_ID, MAX_ID + 1, MAX_VERSION, MAX_VERSION + 1]
    for _ in range(draw(st.integers(0, 2))):
        kind = draw(st.sampled_from(["part", "index", "value", "stamp", "drop one", "drop entry", "swap"]))
        if kind == "part" and parts.shape[0]:
            parts[draw(st.integers(0, parts.shape[0] - 1)), draw(st.integers(0, 4))] = draw(st.sampled_from(specials))
        elif kind == "swap" and parts.shape[0] > 1:
            p = draw(st.integers(0, parts.shape[0] - 2))
            parts[[p, p + 1]] = parts[[p + 1, p]]
        elif min(idx.shape[0], val.shape[0], stamps.shape[0]):
            e = draw(st.integers(0, min(idx.shape[0], val.shape[0], stamps.shape[0]) - 1))
            if kind == "index":
                idx[e] = draw(st.integers(-1, n))
            elif kind == "value":
                val[e] = draw(st.sampled_from([np.nan, np.inf, -np.inf, -0.5, -0.0, 0.0, 1.0]))
            elif kind == "stamp":
                stamps[e] = draw(st.integers(-1, 7))
            elif kind == "drop one":
                which = draw(st.sampled_from(["idx", "val", "stamps"]))
                idx, val, stamps = (
                    np.delete(a, e) if name == which else a
                    for name, a in (("idx", idx), ("val", val), ("stamps", stamps))
                )
            else:
                idx, val, stamps = np.delete(idx, e), np.delete(val, e), np.delete(stamps, e)
    return n, one_sender, make_delta(parts, idx, val, stamps)


@settings(max_examples=400, deadline=None)
@given(case=near_valid_deltas())
def test_check_delta_refuses_exactly_the_deltas_that_break_a_rule_and_names_one(case):
    n, one_sender, d = case
    patterns = broken_rules(d, n, one_sender)
    if not patterns:
        check_delta(d, n, one_sender=one_sender)
        return
    with pytest.raises(LedgerError) as info:
        check_delta(d, n, one_sender=one_sender, where="d")
    message = str(info.value)
    assert any(re.match("d" + p, message) for p in patterns), (message, patterns)


@SETTINGS
@given(data=st.data())
def test_deltas_made_by_ledgers_always_pass_check_delta(data):
    swarm = setup(data)
    random_history(data, swarm, steps=(0, 30))
    deltas = [
        swarm.some_delta(data, data.draw(st.integers(0, len(swarm.ledgers) - 1)))
        for _ in range(data.draw(st.integers(1, 5)))
    ]
    for d in deltas:
        check_delta(d, swarm.n)
    check_delta(join(deltas), swarm.n, one_sender=False)


# ------------------------------------------------------------- bad input
def test_merge_skips_a_part_whose_version_is_held_and_one_that_carries_nothing():
    beta0 = np.full(4, 0.25)
    a, b = Ledger(0, beta0), Ledger(1, beta0)
    a.record(np.array([1]), np.array([0.1]))
    b.merge(a.delta())
    before = state(b)
    assert b.merge(a.delta()) == 0 and state(b) == before
    # version 1 is held: a part with a larger value at that version cannot be newer, and is skipped
    assert b.merge(make_delta([[0, 1, 0, 1, 1]], [2], [0.3], [1])) == 0 and state(b) == before
    nothing = make_delta([[7, 3, 3, 3, 0]], [], [], [])
    assert b.merge(nothing) == 0
    assert b.versions().get(7, 0) == 0 and not b.consumed(7).any()
    assert b.belief().tobytes() == before[-1]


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
    ledger = Ledger(0, np.ones(3))
    with pytest.raises(error, match=match):
        ledger.record(np.array(idx), np.array(amt))
    assert ledger.versions() == {0: 0} and ledger.belief().tolist() == [1.0, 1.0, 1.0]


def test_delta_refuses_a_negative_since():
    ledger = Ledger(3, np.ones(2))
    with pytest.raises(ValueError, match=r"since\[3\]: expected a version >= 0, got -1"):
        ledger.delta({3: -1})
    with pytest.raises(ValueError, match=r"since\[3\]"):
        ledger.delta_for(Versions.of({3: -1}))


def test_the_ledger_imports_neither_scipy_nor_pot():
    """Agents import the coverage package for the ledger; the metrics' heavy imports must stay lazy."""
    code = "import sys, rd2oc_swarm.coverage; print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'ot'}))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_the_belief_is_bit_identical_however_the_same_entries_arrived(seed):
    """A belief sums the rows in id order, one after the other: the same entries give the same bits, whether
    they came in one inbox or one delta at a time, in any order (a column refreshed before some rows existed
    holds zeros where a pairwise sum would group the other rows differently)."""
    rng = np.random.default_rng(seed)
    for _ in range(20):
        n = int(rng.integers(1, 6))
        beta0 = rng.random(n)
        senders = [Ledger(q, beta0) for q in range(int(rng.integers(8, 16)))]  # 8 rows or more
        deltas = []
        for led in senders:
            for _ in range(int(rng.integers(1, 4))):
                m = int(rng.integers(1, n + 1))
                led.record(np.sort(rng.choice(n, m, replace=False)), rng.random(m) * 10.0 ** float(rng.integers(-8, 0)))
                deltas.append(led.delta_for(None))
        at_once, one_by_one = Ledger(99, beta0), Ledger(99, beta0)
        at_once.merge(join(deltas))
        for k in rng.permutation(len(deltas)):
            one_by_one.merge(deltas[k])
        assert at_once.versions() == one_by_one.versions()
        assert at_once.belief().tobytes() == one_by_one.belief().tobytes()
