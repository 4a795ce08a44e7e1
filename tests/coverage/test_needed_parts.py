"""An inbox less the parts a receiver does not need merges into the same ledger (coverage.delta.needed_parts)."""

from __future__ import annotations

import copy

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.coverage.delta import AGENT, Versions, join, needed_parts, only_parts
from rd2oc_swarm.coverage.ledger import Ledger

N = 6


def _same(a: Ledger, b: Ledger) -> None:
    assert a.known_agents == b.known_agents
    for q in a.known_agents:
        np.testing.assert_array_equal(a.consumed(q), b.consumed(q))
        np.testing.assert_array_equal(a.stamps(q), b.stamps(q))
    assert a.versions() == b.versions()
    np.testing.assert_array_equal(a.belief(), b.belief())


@settings(max_examples=300, deadline=None)
@given(st.data())
def test_merging_the_needed_parts_is_merging_them_all(data):
    """Ledgers that heard each other partly (gaps included: deltas from arbitrary versions), an inbox of
    deltas from arbitrary versions, and a receiver's report that is exact, understated or absent."""
    n = data.draw(st.integers(2, 5), label="agents")
    ledgers = [Ledger(i, np.ones(N)) for i in range(n)]
    for _ in range(data.draw(st.integers(1, 10), label="steps")):
        a = data.draw(st.integers(0, n - 1))
        if data.draw(st.booleans()):
            idx = sorted(data.draw(st.sets(st.integers(0, N - 1), min_size=1, max_size=3)))
            ledgers[a].record(np.array(idx), np.full(len(idx), data.draw(st.sampled_from([0.01, 0.25]))))
        else:
            b = data.draw(st.integers(0, n - 1))
            ledgers[a].merge(ledgers[b].delta({q: data.draw(st.integers(0, 3)) for q in ledgers[b].known_agents}))
    me = data.draw(st.integers(0, n - 1), label="receiver")
    inbox = join(
        [
            ledgers[s].delta({q: data.draw(st.integers(0, 4)) for q in ledgers[s].known_agents})
            for s in range(n)
            if s != me
        ]
    )
    report = data.draw(st.sampled_from(["exact", "understated", "none"]), label="report")
    held = ledgers[me].held()
    if report == "understated":
        held = Versions(held.ids, np.maximum(held.versions - 1, 0))
    keep = needed_parts(inbox.parts, None if report == "none" else held)
    full, trimmed = copy.deepcopy(ledgers[me]), copy.deepcopy(ledgers[me])
    full.merge(inbox)
    trimmed.merge(only_parts(inbox, keep))
    _same(full, trimmed)


def test_a_crowd_relaying_the_same_row_needs_one_part_of_it():
    source = Ledger(0, np.ones(N))
    for k in range(3):
        source.record(np.array([k]), np.array([0.1]))
    relays = [Ledger(i, np.ones(N)) for i in range(1, 6)]
    for r in relays:
        r.merge(source.delta())
    inbox = join([r.delta() for r in relays])  # five copies of agent 0's whole row, and each relay's empty own
    assert inbox.parts[:, AGENT].tolist().count(0) == 5
    keep = needed_parts(inbox.parts, None)
    assert inbox.parts[keep, AGENT].tolist() == [0]  # one copy is enough
    assert not needed_parts(inbox.parts, Versions.of({0: 3})).any()  # it holds them all already
    assert needed_parts(inbox.parts, Versions.of({0: 2})).sum() == 1  # version 3 is news: one copy


def test_a_copy_with_a_gap_does_not_stand_for_a_copy_without_one():
    """Relay A holds agent 0's versions 1-3 and 5 (not 4), relay B holds 1-4: A's part has the highest
    version, but only B's carries version 4, so both are needed."""
    source, a, b = (Ledger(i, np.ones(N)) for i in (0, 1, 2))
    for k in range(5):
        source.record(np.array([k]), np.array([0.1]))  # version k + 1 on sample k
        if k == 2:
            a.merge(source.delta())
        if k == 3:
            b.merge(source.delta())
    a.merge(source.delta({0: 4}))  # version 5 only: a gap at 4
    assert a.versions()[0] == 3 and int(a.stamps(0).max()) == 5 and b.versions()[0] == 4
    inbox = join([a.delta(), b.delta()])
    keep = needed_parts(inbox.parts, None)
    assert keep.tolist() == [True, True]
    full, trimmed = Ledger(9, np.ones(N)), Ledger(9, np.ones(N))
    full.merge(inbox)
    trimmed.merge(only_parts(inbox, keep))
    _same(full, trimmed)
    assert full.versions()[0] == 4  # version 5 came with A, but A claims only 1-3 complete
