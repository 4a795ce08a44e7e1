"""The world process's message handling, without a network: validation, counting, presence, admin."""

from __future__ import annotations

import subprocess
import sys

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import world.world as world_module
from rd2oc_swarm.coverage.ledger import LedgerDelta
from rd2oc_swarm.wire import keys, protocol
from world.world import World

from .helpers import small

SW = "w"


class _Query:
    def __init__(self, payload: bytes) -> None:
        self.payload = _Bytes(payload)
        self.replies: list[bytes] = []
        self.errors: list[bytes] = []

    def reply(self, key, payload):
        self.replies.append(payload)

    def reply_err(self, payload):
        self.errors.append(payload)

    def drop(self):
        pass


class _Bytes:
    def __init__(self, b: bytes) -> None:
        self.b = b

    def to_bytes(self) -> bytes:
        return self.b


class _Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload):
        self.sent.append(payload)


@pytest.fixture
def world(tmp_path):
    w = World(small("sphere", agents=2, samples=40, steps=5), SW, tmp_path, conf=None, spawn_agents=False)
    w.publishers = {i: _Pub() for i in range(10)}
    return w


def _setup(world, i):
    q = _Query(protocol.encode_setup_request(SW, i))
    world._handle_query("setup", q)
    return q


def _control(world, i, tick, u=None):
    u = np.zeros(3) if u is None else u
    msg = protocol.ControlMsg(swarm=SW, id=i, tick=tick, u=u, delta=LedgerDelta(40, {}), pid=77)
    world._handle(("control", keys.control_key(SW, i), protocol.encode_control(msg)))


def test_setup_then_token_makes_an_agent_active(world):
    q = _setup(world, 0)
    setup = protocol.decode_setup(q.replies[0], SW, 0)
    np.testing.assert_array_equal(setup.samples, world.core.samples)
    assert setup.alpha == world.core.bodies[0].alpha and setup.tick == 0
    assert world.core.active_ids() == []
    world._handle(("alive", keys.alive_key(SW, 0), True))
    assert world.core.active_ids() == [0]
    world._handle(("alive", keys.alive_key(SW, 0), False))
    assert world.core.active_ids() == []


@settings(max_examples=100, deadline=None)
@given(payload=st.binary(max_size=200))
def test_garbage_controls_and_queries_are_counted(tmp_path_factory, payload):
    w = World(small("sphere", agents=2, samples=40, steps=5), SW, tmp_path_factory.mktemp("w"), conf=None)
    _setup(w, 0)
    w.awaiting = {0}
    before = w.rejected
    w._handle(("control", keys.control_key(SW, 0), payload))
    for verb in ("setup", "add", "kill", "stop"):
        q = _Query(payload)
        w._handle_query(verb, q)
        assert q.errors and not q.replies
    assert w.rejected == before + 5
    assert w.controls == {} and w.awaiting == {0} and w.stop_requested is None


def test_events_beyond_the_queue_bound_are_dropped_and_counted(world, monkeypatch):
    monkeypatch.setattr(world_module, "EVENT_QUEUE", 3)
    for i in range(5):
        world._put(("alive", keys.alive_key(SW, i), True))
    assert world.events.qsize() == 3 and world.rejected_messages == 2
    world.drain()
    world._put(("alive", keys.alive_key(SW, 0), False))  # room again
    assert world.events.qsize() == 1 and world.rejected_messages == 2


def test_controls_are_checked_against_what_the_world_knows(world):
    _setup(world, 0)
    world._handle(("alive", keys.alive_key(SW, 0), True))
    world.awaiting = {0}
    _control(world, 1, 0)  # never asked for its setup
    _control(world, 0, 3)  # ahead of the world's tick
    _control(world, 0, 0, u=np.array([0.0, 0.0, 5.0]))  # not tangent at x_0 (the start is near the pole)
    world._handle(("control", "rd2oc/w/agent/x/control", b""))
    world._handle(("alive", "rd2oc/w/alive/nope", True))
    world._handle(("control", keys.control_key("other", 0), b""))
    assert world.rejected == 6 and world.controls == {}
    _control(world, 0, 0)
    assert list(world.controls) == [0] and world.awaiting == set() and world.core.bodies[0].pid == 77


def test_each_on_time_control_records_its_latency_into_the_journal(world):
    """Latency: from the world's put of an agent's state to its control's arrival (the zenoh
    callback's timestamp); none for an agent whose control missed the tick."""
    from rd2oc_swarm.runs.runlog import assemble, read_journal

    for i in (0, 1):
        _setup(world, i)
        world._handle(("alive", keys.alive_key(SW, i), True))
    world.journal = world_module.JournalWriter(world.run_dir, world_module.header_record(world.core, SW, "lockstep"))
    world.t_start = 0.0
    ids, inboxes = world._begin_tick(final=False)
    assert ids == [0, 1] and len(world.publishers[0].sent) == 1 and set(world._sent_at) == {0, 1}
    msg = protocol.ControlMsg(swarm=SW, id=0, tick=0, u=np.zeros(3), delta=LedgerDelta(40, {}), pid=77)
    world._handle(("control", keys.control_key(SW, 0), protocol.encode_control(msg), world._sent_at[0] + 0.025))
    assert world.latency == {0: pytest.approx(0.025)}
    result = world.core.step(ids, inboxes, dict(world.controls))
    world._record(result)
    world.journal.close()
    lat = assemble(read_journal(world.run_dir))["control_latency"]
    assert lat.shape == (1, 2) and lat[0, 0] == pytest.approx(0.025) and np.isnan(lat[0, 1])


def test_a_token_gone_mid_tick_leaves_after_a_grace(world):
    for i in (0, 1):
        _setup(world, i)
        world._handle(("alive", keys.alive_key(SW, i), True))
    world.awaiting = {0, 1}
    world._handle(("alive", keys.alive_key(SW, 1), False))
    assert 1 in world.leaving and 1 in world.awaiting
    _control(world, 1, 0)  # its last control, queued behind the deletion
    assert 1 in world.controls and 1 not in world.leaving


def test_status_lists_agents_and_counts(world):
    _setup(world, 0)
    world._handle(("alive", keys.alive_key(SW, 0), True))
    world._handle(("control", "rd2oc/w/agent/x/control", b""))
    q = _Query(b"")
    world._handle_query("status", q)
    reply = protocol.decode_status_reply(q.replies[0], SW)
    assert [a.id for a in reply.agents] == [0] and reply.agents[0].alive
    assert reply.rejected_messages == 1 and reply.mode == "lockstep" and reply.steps == 5
    extra = msgpack.unpackb(q.replies[0], raw=False)
    assert extra["phase"] == "waiting" and extra["ledgers"][0]["id"] == 0


def test_add_kill_stop(world):
    q = _Query(protocol.encode_add_request(SW, 2, [0.0, 1.0, 0.0]))
    world._handle_query("add", q)
    assert protocol.decode_add_reply(q.replies[0], SW) == (2, 3)
    np.testing.assert_allclose(world.core.bodies[3].x, [0.0, 1.0, 0.0])
    _setup(world, 2)
    world._handle(("alive", keys.alive_key(SW, 2), True))
    q = _Query(protocol.encode_kill_request(SW, [2, 9]))
    world._handle_query("kill", q)
    reply = protocol.decode_kill_reply(q.replies[0], SW)
    assert reply.killed == (2,) and reply.unknown == (9,)
    final = protocol.decode_state(world.publishers[2].sent[-1], SW, 2, 3)
    assert final.final
    assert 2 not in world.core.active_ids()
    again = _setup(world, 2)
    assert again.errors and "killed" in protocol.decode_error(again.errors[0], SW)
    q = _Query(protocol.encode_stop_request(SW))
    world._handle_query("stop", q)
    assert protocol.decode_stop_reply(q.replies[0], SW) and world.stop_requested == "stop"


def test_the_world_runs_ticks_without_scipy_matplotlib_or_pot():
    """Those load only in the finalizer (W2, the figure): the world's own start-up stays short."""
    code = (
        "import sys\n"
        "import world.world, world.__main__\n"
        "from world.core import WorldCore\n"
        "from tests.world.helpers import small\n"
        "core = WorldCore(small('paper', agents=3, samples=50, steps=3))\n"
        "ids = [core.place(i).id for i in range(3)]\n"
        "for i in ids: core.bodies[i].set_up = core.bodies[i].alive = True\n"
        "for k in range(3): core.step(core.active_ids(), {i: core.take_inbox(i) for i in core.active_ids()}, {})\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'matplotlib', 'ot'}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"
