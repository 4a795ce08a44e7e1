"""The world's tick arithmetic: it must be the simulator's, and handle faults as documented."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm import sim
from rd2oc_swarm.control.rd2oc import update
from rd2oc_swarm.coverage.delta import AGENT, Delta, Versions, join, least_versions, needed_parts, only_parts
from rd2oc_swarm.coverage.ledger import Ledger
from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.scenario import parse_scenario
from rd2oc_swarm.wire import deltas, messages
from world.core import Body, Control, WorldCore, mirror_own_row

from .helpers import SWARM, drive, small, state_payload


def _same_delta(got: Delta, want: Delta) -> None:
    for f in ("parts", "indices", "values", "stamps"):
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f), err_msg=f)


@pytest.mark.parametrize("name", ["sphere", "flat", "paper"])
def test_core_with_agent_cores_reproduces_simulate_bit_for_bit(name, monkeypatch):
    """Lockstep, every agent answering: the world relays each delta to the agents in range with the least
    of their reports, so positions, controls, coverage and every agent's ledger are sim.run's exactly."""
    sc = small(name, agents=4, samples=100, steps=30, seed=1)
    made = []
    real = sim.make_controllers
    monkeypatch.setattr(sim, "make_controllers", lambda *a: made.append(real(*a)) or made[-1])
    ref = sim.run(sc)
    (ctls,) = made
    relayed = []
    core, results, agents = drive(
        sc, seen=lambda k, inboxes, _: relayed.append(sum(len(b.heard) for b in inboxes.values()))
    )
    assert ref.positions.shape[0] == sc.steps + 1  # nobody was done early: every tick compared
    np.testing.assert_array_equal(np.stack([r.x for r in results]), ref.positions)
    np.testing.assert_array_equal(np.stack([r.v for r in results]), ref.velocities)
    np.testing.assert_array_equal(np.stack([r.u for r in results[:-1]]), ref.controls)
    np.testing.assert_array_equal([r.coverage for r in results], ref.coverage)
    np.testing.assert_array_equal(core.team_belief, ref.final_weights)
    np.testing.assert_array_equal([r.delta_entries for r in results[:-1]], ref.delta_entries)
    assert all(not r.missed for r in results)
    assert sum(relayed) > 0  # the agents did hear each other: the relay was exercised
    for i, a in agents.items():
        # the world's mirror holds each agent's own row exactly ...
        np.testing.assert_array_equal(core.bodies[i].consumed, a.controller.ledger.consumed(i))
        # ... and each agent's ledger is its simulated twin's: the same entries heard, the same versions
        np.testing.assert_array_equal(a.controller.belief, ctls[i].belief)
        assert a.controller.ledger.versions() == ctls[i].ledger.versions()
        assert a.controller.steps == ctls[i].steps
    assert any(len(a.controller.ledger.known_agents) > 1 for a in agents.values())


def test_each_inbox_is_the_senders_deltas_joined_with_the_least_report_of_those_in_range_now():
    raw = small("paper", agents=5, samples=80, steps=8, seed=4).source
    raw["comm"] = {"range": 0.3}  # some pairs in range, some not
    sc = parse_scenario(raw)
    ticks = []
    core, results, _ = drive(sc, seen=lambda k, inboxes, controls: ticks.append((inboxes, controls)))
    checked = alone = trimmed = 0
    for k in range(1, len(ticks)):
        inboxes, _ = ticks[k]
        _, sent = ticks[k - 1]
        before = {tuple(p) for p in results[k - 1].heard.tolist()}
        r = results[k]  # its pairs in range are not listed on the final tick: from its positions
        in_range = sim.neighbours(core.manifold, r.x, sc.comm_range)
        now = {(r.ids[a], r.ids[b]) for a, b in zip(*np.nonzero(np.triu(in_range, k=1)))}
        for i, inbox in inboxes.items():
            expect = sorted(j for j in sent if j != i and (min(i, j), max(i, j)) in before)
            assert inbox.heard == expect
            assert inbox.kept == sent[i].held.as_dict()[i]  # the mirror holds all it sent
            listeners = sorted(j for j in inboxes if j != i and (min(i, j), max(i, j)) in now)
            if listeners:
                least = least_versions([sent[j].held for j in listeners])
                assert inbox.since.as_dict() == least.as_dict()
            else:
                assert inbox.since is None
                alone += 1
            if not expect:
                assert inbox.delta == deltas.EMPTY_DELTA
                continue
            checked += 1
            # the senders' deltas joined in sender order, less the parts the receiver's report shows it needs not
            joined = join([sent[j].delta for j in expect])
            keep = needed_parts(joined.parts, sent[i].held)
            trimmed += int((~keep).sum())
            if keep.all():
                for f in ("parts", "idx", "val", "stamp"):  # then the bytes as they arrived
                    assert getattr(inbox.delta, f) == b"".join(getattr(sent[j].wire, f) for j in expect)
            st = messages.decode_state(state_payload(core, i, inbox), SWARM, i, core.n, core.samples.shape[0])
            _same_delta(st.inbox, only_parts(joined, keep))
            assert same_since(st.since, inbox.since) and st.heard.tolist() == expect and st.kept == inbox.kept
    assert checked > 0 and alone > 0 and trimmed > 0


def same_since(a, b):
    return a is b is None or (a is not None and b is not None and a.as_dict() == b.as_dict())


def test_a_missing_control_is_zero_acceleration_a_miss_and_nothing_relayed():
    sc = small("sphere", agents=3, steps=6)
    ticks = []
    core, results, _ = drive(
        sc, answer=lambda k, i: not (k == 3 and i == 1), seen=lambda k, inboxes, controls: ticks.append(inboxes)
    )
    r3 = results[3]
    assert r3.missed == [1]
    assert core.bodies[1].misses == 1
    a = r3.ids.index(1)
    np.testing.assert_array_equal(r3.u[a], np.zeros(3))
    x, v = update(core.manifold, r3.x[a], r3.v[a], np.zeros(3), sc.dt)
    np.testing.assert_allclose(results[4].x[results[4].ids.index(1)], x, atol=1e-12)
    np.testing.assert_allclose(results[4].v[results[4].ids.index(1)], v, atol=1e-12)
    assert any(1 in inbox.heard for inbox in ticks[3].values())  # heard before ...
    assert all(1 not in inbox.heard for inbox in ticks[4].values())  # ... but no delta of tick 3 to relay


def _controls(core, ids, held=None):
    """Empty deltas (relayed as they are) and, per agent, the report ``held(i)``."""
    held = held or (lambda i: Versions.of({}))
    return {i: Control(np.zeros(core.n), Delta.empty(), deltas.EMPTY_DELTA, held(i)) for i in ids}


def test_an_agent_that_left_is_neither_moved_nor_routed():
    core = WorldCore(small("flat", agents=3, steps=5))
    for b in core.bodies.values():
        b.set_up = b.alive = True
        b.v = np.array([1.0, 0.0])
    ids = core.active_ids()
    before = core.bodies[2].x.copy()
    r = core.step(ids, _controls(core, [0, 1]), left={2})
    assert r.left == [2] and r.missed == []
    np.testing.assert_array_equal(core.bodies[2].x, before)
    assert core.bodies[0].x[0] > r.x[0][0]  # the others coast on
    assert core.bodies[0].inbox.heard == [1] and core.bodies[1].inbox.heard == [0]  # close together, they hear
    assert 2 not in core.bodies[0].inbox.heard + core.bodies[1].inbox.heard
    assert core.bodies[2].inbox.heard == []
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
    first = core.open_tick(ids)
    assert all(first[i].since is None or len(first[i].since) == 0 for i in ids)  # nobody has reported yet
    reports = {i: Versions.of({j: int(rng.integers(0, 4)) for j in range(6)}) for i in ids}
    r = core.step(ids, _controls(core, ids, reports.__getitem__))
    inboxes = core.open_tick(ids)
    for i in ids:
        inbox = inboxes[i]
        expect = [j for j in ids if j != i and float(core.manifold.dist(r.x[i], r.x[j])) <= comm_range]
        assert inbox.heard == expect  # increasing
        x = core.bodies[i].x  # the ranges now: who will hear i's next delta
        listeners = [j for j in ids if j != i and float(core.manifold.dist(x, core.bodies[j].x)) <= comm_range]
        if listeners:
            assert inbox.since.as_dict() == least_versions([reports[j] for j in listeners]).as_dict()
        else:
            assert inbox.since is None
        assert core.bodies[i].inbox.heard == []  # taken: emptied
    pairs = {tuple(p) for p in r.heard.tolist()}
    assert pairs == {(i, j) for i in ids for j in ids if i < j and j in inboxes[i].heard}


def test_a_control_not_to_relay_feeds_the_mirror_only():
    """Realtime's late control: its delta goes into the world's mirror, not to the neighbours."""
    core = WorldCore(small("flat", agents=2, samples=20, steps=5))
    for b in core.bodies.values():
        b.set_up = b.alive = True
    led = Ledger(0, core.beta0)
    led.record(np.array([3, 5]), np.array([0.01, 0.02]))
    d = led.delta_for(None)
    late = Control(np.zeros(core.n), d, deltas.wire_delta(d), led.held(), relay=False)
    r = core.step([0, 1], {0: late, **_controls(core, [1])})
    np.testing.assert_array_equal(core.bodies[0].consumed, led.consumed(0))
    assert r.coverage > 0
    assert core.bodies[1].inbox.heard == [] and core.bodies[0].inbox.heard == [1]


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


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_the_mirror_of_an_own_row_is_the_agents_row_whatever_order_the_deltas_arrive_in(data):
    """Body.consumed ends as the agent's own row, as a Ledger merging the same deltas would,
    with the deltas in any order (late ones) and some relayed rows of others mixed in."""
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
        assert deltas[-1].parts[:, AGENT].tolist() == [0, 1]
    order = data.draw(st.permutations(range(len(deltas))), label="order")
    body = Body(0, np.zeros(3), np.zeros(3), 0.1, 5, np.zeros(n), np.zeros(n, dtype=np.int64))
    reference = Ledger(7, beta0)
    for k in order:
        mirror_own_row(body, deltas[k])
        reference.merge(deltas[k])
    np.testing.assert_array_equal(body.consumed, me.consumed(0))
    np.testing.assert_array_equal(body.consumed, reference.consumed(0))
    np.testing.assert_array_equal(body.stamps, me.stamps(0))
    # kept never skips a version; what the agent sends from kept on fills it
    version = me.versions()[0]
    assert body.kept <= version
    if order == sorted(order):
        assert body.kept == version
    mirror_own_row(body, me.delta({0: body.kept, 1: 10**6}))
    assert body.kept == version


def test_a_report_older_than_the_previous_tick_does_not_lower_since():
    """An agent that missed the previous tick reported less than it holds now: since leaves it out, or every
    delta around it would resend what the others hold already (and a slow swarm would slow down further)."""
    raw = small("paper", agents=5, samples=80, steps=12, seed=4).source
    sc = parse_scenario(raw)
    late = {(k, 2) for k in range(4, 9)} | {(k, 4) for k in (6, 7)}
    ticks = []
    drive(
        sc, answer=lambda k, i: (k, i) not in late, seen=lambda k, inboxes, controls: ticks.append((inboxes, controls))
    )
    latest: dict[int, tuple[int, Versions]] = {}  # agent -> (tick, report) that reached the world
    checked_stale = 0
    for k, (inboxes, controls) in enumerate(ticks):
        for i, inbox in inboxes.items():
            fresh = [j for j in inboxes if j != i and (j not in latest or latest[j][0] >= k - 1)]
            stale = [j for j in inboxes if j != i and j in latest and latest[j][0] < k - 1]
            checked_stale += bool(stale)
            if inbox.since is not None and fresh:  # everyone is in range of everyone in this scenario
                expect = least_versions([latest[j][1] for j in fresh if j in latest] or [Versions.of({})])
                if all(j in latest for j in fresh):
                    assert inbox.since.as_dict() == expect.as_dict(), (k, i)
        for j, c in controls.items():
            latest[j] = (k, c.held)
    assert checked_stale > 0
