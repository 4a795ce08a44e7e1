"""The world's tick arithmetic: it must be the simulator's, and handle faults as documented."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.control.rd2oc import update
from rd2oc_swarm.coverage.ledger import LedgerDelta
from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.scenario import parse_scenario
from rd2oc_swarm.sim import run
from world.core import Control, WorldCore

from .helpers import drive, small


@pytest.mark.parametrize("name", ["sphere", "flat", "paper"])
def test_core_with_agent_cores_reproduces_simulate(name):
    sc = small(name, agents=4, samples=100, steps=30, seed=1)
    ref = run(sc)
    core, results, agents = drive(sc)
    positions = np.stack([r.x for r in results])
    velocities = np.stack([r.v for r in results])
    controls = np.stack([r.u for r in results[:-1]])
    np.testing.assert_allclose(positions, ref.positions, rtol=0, atol=1e-9)
    np.testing.assert_allclose(velocities, ref.velocities, rtol=0, atol=1e-9)
    np.testing.assert_allclose(controls, ref.controls, rtol=0, atol=1e-9)
    np.testing.assert_allclose([r.coverage for r in results], ref.coverage, rtol=0, atol=1e-12)
    np.testing.assert_allclose(core.team_belief, ref.final_weights, rtol=0, atol=1e-12)
    assert all(not r.missed for r in results)
    for i, a in agents.items():  # the world's mirror holds each agent's own row exactly
        np.testing.assert_array_equal(core.bodies[i].consumed, a.controller.ledger.consumed(i))


def test_a_missing_control_is_zero_acceleration_and_a_miss():
    sc = small("sphere", agents=3, steps=6)
    core, results, _ = drive(sc, answer=lambda k, i: not (k == 3 and i == 1))
    r3 = results[3]
    assert r3.missed == [1]
    assert core.bodies[1].misses == 1
    a = r3.ids.index(1)
    np.testing.assert_array_equal(r3.u[a], np.zeros(3))
    x, v = update(core.manifold, r3.x[a], r3.v[a], np.zeros(3), sc.dt)
    np.testing.assert_allclose(results[4].x[results[4].ids.index(1)], x, atol=1e-12)
    np.testing.assert_allclose(results[4].v[results[4].ids.index(1)], v, atol=1e-12)


def _empty_controls(core, ids):
    return {i: Control(np.zeros(core.n), LedgerDelta(core.samples.shape[0], {})) for i in ids}


def test_an_agent_that_left_is_neither_moved_nor_routed():
    core = WorldCore(small("flat", agents=3, steps=5))
    for b in core.bodies.values():
        b.set_up = b.alive = True
        b.v = np.array([1.0, 0.0])
    ids = core.active_ids()
    before = core.bodies[2].x.copy()
    r = core.step(ids, {}, _empty_controls(core, [0, 1]), left={2})
    assert r.left == [2] and r.missed == []
    np.testing.assert_array_equal(core.bodies[2].x, before)
    assert core.bodies[0].x[0] > r.x[0][0]  # the others coast on
    assert all(s != 2 for i in (0, 1) for s, _ in core.bodies[i].inbox)
    assert 2 not in r.heard


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**16), comm_range=st.floats(0.05, 2.5))
def test_deltas_reach_exactly_the_agents_within_range(seed, comm_range):
    raw = small("sphere", agents=6, samples=50, steps=5, seed=seed).source
    raw["comm"] = {"range": comm_range}
    core = WorldCore(parse_scenario(raw))
    rng = np.random.default_rng(seed)
    for b in core.bodies.values():
        b.set_up = b.alive = True
        b.x = core.manifold.project(rng.standard_normal(3))
    ids = core.active_ids()
    r = core.step(ids, {}, _empty_controls(core, ids))
    for i in ids:
        heard = {s for s, _ in core.bodies[i].inbox}
        expect = {j for j in ids if j != i and float(core.manifold.dist(r.x[i], r.x[j])) <= comm_range}
        assert heard == expect
        assert [s for s, _ in core.bodies[i].inbox] == sorted(heard)
    pairs = {tuple(p) for p in r.heard.tolist()}
    assert pairs == {(i, j) for i in ids for j in ids if i < j and j in {s for s, _ in core.bodies[i].inbox}}


def test_late_agents_start_on_the_manifold_deterministically():
    sc = small("paper", agents=3)
    a, b = WorldCore(sc), WorldCore(sc)
    pa, pb = a.place(7), b.place(7)
    np.testing.assert_array_equal(pa.x, pb.x)
    assert bool(a.manifold.contains(pa.x))
    np.testing.assert_array_equal(pa.v, np.zeros(3))
    assert a.place(7) is pa
    assert a.next_free_id() == 8
    at = a.place(8, at=np.array([10.0, 0.0, 0.0]))
    assert bool(a.manifold.contains(at.x))
    np.testing.assert_allclose(at.x, [3.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("convention", ["agent", "team"])
def test_late_agents_alpha_follows_the_convention(convention):
    raw = small("sphere", agents=3).source
    raw["agents"]["alpha_convention"] = convention
    raw["agents"]["capacities"] = [100, 200, 300]
    raw["agents"].pop("capacity", None)
    core = WorldCore(parse_scenario(raw))
    alpha, cap = core.late_alpha()
    assert cap == 300
    assert alpha == pytest.approx(1 / 300 if convention == "agent" else 1 / 600)


def test_place_refuses_a_point_of_the_wrong_dimension():
    core = WorldCore(small("sphere", agents=2))
    with pytest.raises(ConfigError, match="at: expected 3 finite coordinates"):
        core.place(5, at=np.array([1.0, 0.0]))


@pytest.mark.parametrize("name", ["sphere", "paper"])
def test_a_relayed_delta_flattened_once_encodes_as_a_fresh_one(name):
    """The world relays one delta to many receivers; the arrays kept on it after the first encoding
    give the bytes a fresh copy of the delta gives."""
    from rd2oc_swarm.wire import protocol
    from rd2oc_swarm.wire.protocol import InboxEntry

    sc = small(name, agents=5, samples=60, steps=6, seed=3)
    core, _, agents = drive(sc)
    deltas = {j: a.controller.ledger.delta() for j, a in agents.items()}
    assert all(d.n_entries for d in deltas.values())

    def encoded(i, b, entries, final):
        return protocol.encode_state(protocol.StateMsg(swarm="unit", id=i, tick=7, t=0.7, x=b.x, v=b.v,
                                                       inbox=tuple(entries), final=final))

    for i, b in core.bodies.items():
        inbox = [InboxEntry(j, d) for j, d in sorted(deltas.items()) if j != i]
        for final in (False, True):
            for entries in (inbox, inbox[:1], []):
                fresh = [InboxEntry(e.sender, LedgerDelta(e.delta.n_samples, e.delta.agents, e.delta.origin,
                                                          e.delta.held)) for e in entries]
                assert encoded(i, b, entries, final) == encoded(i, b, fresh, final)
                assert encoded(i, b, entries, final) == encoded(i, b, fresh, final)  # from the cache


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_the_mirror_of_an_own_row_is_the_agents_row_whatever_order_the_deltas_arrive_in(data):
    """Body.consumed ends as the agent's own row, as a Ledger merging the same deltas would,
    with the deltas in any order (late ones) and some relayed rows of others mixed in."""
    from rd2oc_swarm.coverage.ledger import Ledger
    from world.core import Body, mirror_own_row

    n = 12
    beta0 = np.full(n, 1.0)
    me, other = Ledger(0, beta0), Ledger(1, beta0)
    deltas = []
    for _ in range(data.draw(st.integers(1, 8), label="steps")):
        before = me.versions()
        for led in (me, other):
            idx = sorted(data.draw(st.sets(st.integers(0, n - 1), min_size=1, max_size=4)))
            led.record(np.array(idx), np.full(len(idx), 0.01))
        me.merge(other.delta(), check=False)  # the agent hears its neighbour: its deltas relay that row too
        deltas.append(me.delta(before))  # what changed in this step, both rows
        assert set(deltas[-1].agents) == {0, 1}
    order = data.draw(st.permutations(range(len(deltas))), label="order")
    body = Body(0, np.zeros(3), np.zeros(3), 0.1, 5, np.zeros(n))
    reference = Ledger(7, beta0)
    for k in order:
        mirror_own_row(body, deltas[k])
        reference.merge(deltas[k])
    np.testing.assert_array_equal(body.consumed, me.consumed(0))
    np.testing.assert_array_equal(body.consumed, reference.consumed(0))
