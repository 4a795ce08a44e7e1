"""The world process's message handling, without a network: validation, counting, presence, admin."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import world.world as world_module
from rd2oc_swarm.coverage.delta import Delta, Versions
from rd2oc_swarm.coverage.ledger import Ledger
from rd2oc_swarm.runtime.admin import AdminError, ask, query_status
from rd2oc_swarm.wire import keys, messages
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


class _Session:
    """Queries answered by ``world``'s handlers in process, as a zenoh session's ``get`` would return them."""

    def __init__(self, world) -> None:
        self.world = world

    def get(self, key, payload, timeout):
        verb = key.rsplit("/", 1)[-1]
        sw = self.world.swarm
        if key != (keys.setup_key(sw) if verb == "setup" else keys.admin_key(sw, verb)):
            return []  # a key of another swarm: no queryable of this world matches it
        q = _Query(payload)
        self.world._handle_query(verb, q)
        ok = [SimpleNamespace(ok=SimpleNamespace(payload=_Bytes(p)), err=None) for p in q.replies]
        err = [SimpleNamespace(ok=None, err=SimpleNamespace(payload=_Bytes(p))) for p in q.errors]
        return ok + err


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
    q = _Query(messages.encode(messages.SetupRequest(swarm=SW, id=i)))
    world._handle_query("setup", q)
    return q


def _control_payload(i, tick, u=None, delta=None, held=None, **kw):
    u = np.zeros(3) if u is None else u
    return messages.encode_control(
        SW,
        i,
        tick,
        u,
        Delta.empty() if delta is None else delta,
        Versions.of({}) if held is None else held,
        done=False,
        pid=77,
        **kw,
    )


def _control(world, i, tick, u=None, **kw):
    world._handle(("control", keys.control_key(SW, i), _control_payload(i, tick, u, **kw)))


def _error(payload):
    return messages.decode(payload, messages.ErrorReply, SW, "error").error


def test_setup_then_token_makes_an_agent_active(world):
    q = _setup(world, 0)
    setup = messages.decode_setup(q.replies[0], SW, 0)
    samples, beta0 = setup.arrays()
    np.testing.assert_array_equal(samples, world.core.samples)
    np.testing.assert_array_equal(beta0, world.core.beta0)
    assert setup.scenario == world.scenario.source and setup.capacity == world.core.bodies[0].capacity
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


def _bad_delta(n_samples):
    """A delta of agent 0 whose one entry names a sample beyond the target."""
    return Delta(np.array([[0, 1, 0, 1, 1]]), np.array([n_samples]), np.array([0.01]), np.array([1]))


@pytest.mark.parametrize(
    "payload",
    [
        # the same control in schema 2's form (u a list, a ledger-delta map): an old agent
        lambda: msgpack.packb(
            {
                "schema": 2,
                "swarm": SW,
                "id": 0,
                "tick": 0,
                "u": [0.0, 0.0, 0.0],
                "done": False,
                "pid": 77,
                "delta": {"n": 40, "agents": {}},
            },
            use_bin_type=True,
        ),
        lambda: msgpack.packb({**msgpack.unpackb(_control_payload(0, 0)), "schema": messages.SCHEMA_VERSION - 1}),
        lambda: msgpack.packb({**msgpack.unpackb(_control_payload(0, 0)), "u": [0.0, 0.0, 0.0]}),  # a list, not bytes
        lambda: msgpack.packb({**msgpack.unpackb(_control_payload(0, 0)), "u": np.zeros(2).tobytes()}),  # n = 2
        lambda: msgpack.packb({**msgpack.unpackb(_control_payload(0, 0)), "u": np.full(3, np.nan).tobytes()}),
        lambda: _control_payload(0, 0, delta=_bad_delta(40)),
        lambda: _control_payload(0, 0, held=Versions(np.array([1, 0]), np.array([1, 1]))),  # ids not increasing
        lambda: _control_payload(0, 0, known=float("nan")),
    ],
    ids=["schema-2", "older-schema", "u-list", "u-short", "u-nan", "delta-index", "held-order", "known-nan"],
)
def test_controls_that_do_not_validate_are_counted_and_not_applied(world, payload):
    _setup(world, 0)
    world._handle(("alive", keys.alive_key(SW, 0), True))
    world.awaiting = {0}
    world._handle(("control", keys.control_key(SW, 0), payload()))
    assert world.rejected == 1 and world.controls == {} and world.awaiting == {0}
    assert world.core.bodies[0].pid == 0  # nothing of it was taken


def test_a_control_keeps_its_delta_as_received_for_relaying_and_its_report(world):
    _setup(world, 0)
    world._handle(("alive", keys.alive_key(SW, 0), True))
    world.awaiting = {0}
    led = Ledger(0, world.core.beta0)
    led.record(np.array([2, 7]), np.array([0.01, 0.005]))
    led.record(np.array([7]), np.array([0.001]))
    delta = led.delta_for(None)
    payload = _control_payload(0, 0, delta=delta, held=led.held(), known=0.016)
    world._handle(("control", keys.control_key(SW, 0), payload))
    c = world.controls[0]
    for f in ("parts", "indices", "values", "stamps"):
        np.testing.assert_array_equal(getattr(c.delta, f), getattr(delta, f))
    assert c.wire == msgspec.msgpack.decode(payload, type=messages.ControlMsg).delta  # the bytes, not re-encoded
    assert c.held.as_dict() == {0: 2} and c.relay
    assert world.core.bodies[0].known == 0.016


def test_each_on_time_control_records_its_latency_into_the_journal(world):
    """Latency: from the world's put of an agent's state to its control's arrival (the zenoh
    callback's timestamp); none for an agent whose control missed the tick."""
    from rd2oc_swarm.runs.runlog import assemble, read_journal

    for i in (0, 1):
        _setup(world, i)
        world._handle(("alive", keys.alive_key(SW, i), True))
    world.journal = world_module.JournalWriter(world.run_dir, world_module.header_record(world.core, SW, "lockstep"))
    world.t_start = 0.0
    ids = world._begin_tick(final=False)
    assert ids == [0, 1] and len(world.publishers[0].sent) == 1 and set(world._sent_at) == {0, 1}
    world._handle(("control", keys.control_key(SW, 0), _control_payload(0, 0), world._sent_at[0] + 0.025))
    assert world.latency == {0: pytest.approx(0.025)}
    result = world.core.step(ids, dict(world.controls))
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
    world.awaiting = {0}
    _control(world, 0, 0, known=0.25, rejected=4)
    q = _Query(b"")  # an empty status query is valid
    world._handle_query("status", q)
    reply = messages.decode(q.replies[0], messages.StatusReply, SW, "status reply")
    assert isinstance(reply, messages.StatusReply)
    assert [a.id for a in reply.agents] == [0] and reply.agents[0].alive and reply.agents[0].pid == 77
    assert reply.agents[0].rejected == 4 and reply.agents[0].x == world.core.bodies[0].x.tolist()
    assert reply.rejected_messages == 1 and reply.mode == "lockstep" and reply.steps == 5
    assert reply.phase == "waiting" and reply.tick == 0 and not reply.signed and reply.coverage == 0.0
    assert [(lg.id, lg.own, lg.known) for lg in reply.ledgers] == [(0, 0.0, 0.25)]
    assert reply.run_dir == str(world.run_dir.resolve()) and reply.swarm == SW


def test_query_status_gives_the_reply_as_plain_data(world):
    _setup(world, 0)
    world._handle(("alive", keys.alive_key(SW, 0), True))
    status = query_status(_Session(world), SW)
    q = _Query(b"")
    world._handle_query("status", q)
    reply = messages.decode(q.replies[0], messages.StatusReply, SW, "status reply")
    assert status == msgspec.to_builtins(reply)
    assert status["agents"][0]["id"] == 0 and status["agents"][0]["alive"] is True
    assert status["ledgers"] == [{"id": 0, "own": 0.0, "known": None}]
    assert status["schema"] == messages.SCHEMA_VERSION and status["phase"] == "waiting"
    with pytest.raises(AdminError, match="no world of swarm 'other'"):
        query_status(_Session(world), "other")  # the world's queryables are under its own swarm's keys


def test_add_kill_stop(world):
    session = _Session(world)
    reply = ask(session, SW, "add", messages.AddRequest(swarm=SW, count=2, at=[0.0, 1.0, 0.0]), messages.AddReply)
    assert reply.ids == [2, 3]
    np.testing.assert_allclose(world.core.bodies[3].x, [0.0, 1.0, 0.0])
    _setup(world, 2)
    world._handle(("alive", keys.alive_key(SW, 2), True))
    reply = ask(session, SW, "kill", messages.KillRequest(swarm=SW, ids=[2, 9]), messages.KillReply)
    assert reply.killed == [2] and reply.unknown == [9]
    final = messages.decode_state(world.publishers[2].sent[-1], SW, 2, 3, world.n_samples)
    assert final.final and final.heard.size == 0 and final.inbox.n_parts == 0
    assert 2 not in world.core.active_ids()
    again = _setup(world, 2)
    assert again.errors and "killed" in _error(again.errors[0])
    with pytest.raises(AdminError, match="at: expected 3 coordinates"):
        ask(session, SW, "add", messages.AddRequest(swarm=SW, at=[0.0, 1.0]), messages.AddReply)
    assert world.stop_requested is None
    reply = ask(session, SW, "stop", messages.StopRequest(swarm=SW), messages.StopReply)
    assert reply.stopping and world.stop_requested == "stop"
    with pytest.raises(AdminError, match="the run is ending; no agent can join"):
        world.phase = "finishing"
        ask(session, SW, "add", messages.AddRequest(swarm=SW), messages.AddReply)


def test_the_world_runs_ticks_without_scipy_matplotlib_or_pot():
    """Those load only when the final files are written (W2, the figure): the ticks never need them."""
    code = (
        "import sys\n"
        "import world.world, world.__main__\n"
        "from world.core import WorldCore\n"
        "from tests.world.helpers import small\n"
        "core = WorldCore(small('paper', agents=3, samples=50, steps=3))\n"
        "ids = [core.place(i).id for i in range(3)]\n"
        "for i in ids: core.bodies[i].set_up = core.bodies[i].alive = True\n"
        "for k in range(3): core.step(core.active_ids(), {})\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'matplotlib', 'ot'}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"
