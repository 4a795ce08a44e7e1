"""Stage C's guarantees (docs/sharing.md) over random time-varying contact graphs, at the ledger level.

A small model of the swarm's exchange: each agent's :class:`Ledger`, the
world's mirrors (:class:`world.core.Body`, :func:`world.core.mirror_own_row`)
and its table of reports, with the relay rule of ``world.core`` and
``rd2oc_swarm.sim.Radio``: each exchange an agent merges what it was sent,
may consume, and sends one delta against the least report of the agents in
range now (leaving out a report older than the previous exchange) and its
mirror's ``kept``. On top: lost controls (neither the
world nor a neighbour gets them), lost, late and duplicated deliveries, and
agents started again from their mirrored row.
"""

from __future__ import annotations

import itertools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.coverage.delta import Delta, ReportTable, join
from rd2oc_swarm.coverage.ledger import Ledger
from world.core import Body, mirror_own_row, mirrored_row

N_SAMPLES = 6
BETA0 = np.full(N_SAMPLES, 1.0)


class Swarm:
    """Ledgers, mirrors and reports of ``n`` agents (see the module docstring)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.ledgers = [Ledger(i, BETA0) for i in range(n)]
        self.bodies = [Body(i, np.zeros(1), np.zeros(1), 0.1, 1, np.zeros(N_SAMPLES), np.zeros(N_SAMPLES, np.int64))
                       for i in range(n)]  # fmt: skip
        self.reports = ReportTable()
        self.mail: list[tuple[int, int, Delta]] = []  # (exchange due, receiver, delta)
        self.truth = np.zeros((n, N_SAMPLES))  # what each agent consumed, over every incarnation
        self.t = 0

    def restart(self, i: int) -> None:
        """A new process for agent ``i``: a fresh ledger from its mirrored row; its old report dropped."""
        self.ledgers[i] = Ledger(i, BETA0)
        self.ledgers[i].merge(mirrored_row(self.bodies[i]))
        self.reports.drop(i)

    def exchange(
        self,
        edges: set[tuple[int, int]],
        consume: dict[int, tuple[list[int], list[float]]],
        lost_controls: set[int] = frozenset(),
        lost: set[tuple[int, int]] = frozenset(),
        late: set[tuple[int, int]] = frozenset(),
        twice: set[tuple[int, int]] = frozenset(),
    ) -> tuple[list[Delta], list[dict[int, int]]]:
        """One exchange; the deltas sent and each agent's versions when it sent (after merging and consuming)."""
        for j in range(self.n):
            inbox = [d for t, r, d in self.mail if t <= self.t and r == j]
            if inbox:
                self.ledgers[j].merge(join(inbox))
        self.mail = [m for m in self.mail if m[0] > self.t]
        for i, (idx, amt) in consume.items():
            self.ledgers[i].record(np.array(idx), np.array(amt))
            self.truth[i, idx] += amt
        near = [sorted({b for a, b in edges if a == i} | {a for a, b in edges if b == i}) for i in range(self.n)]
        out, held = [], []
        for i in range(self.n):
            hear = [j for j in near[i] if not self.reports.stale(j, self.t - 1)]  # as world.core.open_tick
            since = self.reports.least(hear) if hear else None
            out.append(self.ledgers[i].delta_for(since, self.bodies[i].kept))
            held.append(self.ledgers[i].versions())
        for i in range(self.n):
            if i in lost_controls:
                continue  # the world never got it
            mirror_own_row(self.bodies[i], out[i])
            self.reports.set(i, self.ledgers[i].held(), self.t)
            for j in near[i]:
                if (i, j) in lost:
                    continue
                when = self.t + (3 if (i, j) in late else 1)
                self.mail.append((when, j, out[i]))
                if (i, j) in twice:
                    self.mail.append((self.t + 2, j, out[i]))
        self.t += 1
        return out, held


PAIRS = {n: list(itertools.combinations(range(n), 2)) for n in range(2, 6)}


@st.composite
def exchanges(draw, n: int, faults: bool):
    edges = set(draw(st.lists(st.sampled_from(PAIRS[n]), max_size=len(PAIRS[n]), unique=True)))
    directed = [(a, b) for a, b in edges] + [(b, a) for a, b in edges]
    consume = {}
    for i in draw(st.sets(st.integers(0, n - 1))):
        idx = sorted(draw(st.sets(st.integers(0, N_SAMPLES - 1), min_size=1, max_size=3)))
        consume[i] = (idx, [draw(st.sampled_from([0.01, 0.02, 0.125])) for _ in idx])
    out = {"edges": edges, "consume": consume}
    if faults and directed:
        out["lost_controls"] = draw(st.sets(st.integers(0, n - 1), max_size=1))
        out["lost"] = draw(st.sets(st.sampled_from(directed), max_size=2))
        out["late"] = draw(st.sets(st.sampled_from(directed), max_size=2))
        out["twice"] = draw(st.sets(st.sampled_from(directed), max_size=2))
    return out


def heal(swarm: Swarm, rounds: list[set[tuple[int, int]]]) -> None:
    """Exchanges without consumption or faults whose contacts, repeated, connect everyone."""
    n = swarm.n
    chain = [{(i, i + 1)} for i in range(n - 1)]  # the union of these alone connects everyone
    for _ in range(2 * n):
        for edges in rounds + chain:
            swarm.exchange(edges, {})
    swarm.exchange(set(), {})  # the last deliveries merged


def assert_everyone_holds_the_truth(swarm: Swarm) -> None:
    belief = np.maximum(BETA0 - swarm.truth.sum(axis=0), 0.0)
    for led in swarm.ledgers:
        for q in range(swarm.n):
            np.testing.assert_allclose(led.consumed(q), swarm.truth[q], rtol=0, atol=1e-12)
        np.testing.assert_allclose(led.belief(), belief, rtol=0, atol=1e-12)
    for body in swarm.bodies:
        np.testing.assert_allclose(body.consumed, swarm.truth[body.id], rtol=0, atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_one_tick_of_contact_passes_what_the_sender_held_at_its_previous_tick(data):
    """Lossless: j, in range of i at exchange t, holds after merging at t + 1 every version of i's own
    row i held at t, and of every other row every version i held at t - 1 (nothing, if i was started
    again at t), whether or not i or j was started again at t."""
    n = data.draw(st.integers(2, 5), label="agents")
    swarm = Swarm(n)
    previous: list[dict[int, int]] = [{} for _ in range(n)]
    for _ in range(data.draw(st.integers(1, 12), label="exchanges")):
        for i in data.draw(st.sets(st.integers(0, n - 1), max_size=2), label="restarts"):
            swarm.restart(i)
            previous[i] = {}
        step = data.draw(exchanges(n, faults=False))
        _, held = swarm.exchange(**step)
        swarm.exchange(set(), {})  # deliver, and nothing more: a contact of one tick
        for a, b in step["edges"]:
            for i, j in ((a, b), (b, a)):
                got = swarm.ledgers[j].versions()
                assert got.get(i, 0) >= held[i][i]
                for q, v in previous[i].items():
                    assert got.get(q, 0) >= v, (i, j, q)
        previous = [led.versions() for led in swarm.ledgers]  # as held at the delivering exchange
    heal(swarm, [])
    assert_everyone_holds_the_truth(swarm)


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_every_belief_is_the_true_consumption_once_contacts_connect_everyone(data):
    """With lost controls, lost, late and duplicated deliveries, and agents started again from their
    mirrored row at random exchanges: once the contacts connect everyone, every ledger, every belief
    and every mirror hold exactly what each agent consumed, summed over its incarnations."""
    n = data.draw(st.integers(2, 5), label="agents")
    swarm = Swarm(n)
    rounds = []
    got_last = set(range(n))  # agents whose latest control reached the world
    for _ in range(data.draw(st.integers(1, 12), label="exchanges")):
        for i in data.draw(st.sets(st.sampled_from(sorted(got_last)), max_size=1), label="restarts"):
            before = swarm.ledgers[i].versions()[i]
            swarm.restart(i)
            assert swarm.ledgers[i].versions()[i] == before  # it goes on from its own past ...
            np.testing.assert_array_equal(swarm.ledgers[i].consumed(i), swarm.truth[i])  # ... which it holds
        step = data.draw(exchanges(n, faults=True))
        rounds.append(step["edges"])
        tops = [int(led.stamps(i).max()) for i, led in enumerate(swarm.ledgers)]
        swarm.exchange(**step)
        for i in range(n):  # a new version is never one an earlier incarnation used
            assert i not in step["consume"] or int(swarm.ledgers[i].stamps(i).max()) == tops[i] + 1
        got_last = set(range(n)) - step.get("lost_controls", set())
    heal(swarm, rounds)
    assert_everyone_holds_the_truth(swarm)
