"""The agent's method side (AgentCore) and its import budget."""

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

from agent.agent import AgentCore, AgentProcess
from rd2oc_swarm.coverage.delta import AGENT, COMPLETE, SINCE, Versions
from rd2oc_swarm.coverage.ledger import Ledger
from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.wire import deltas, messages
from world.core import Inbox, WorldCore

from ..world.helpers import SWARM, decode_reply, setup_for, small, state_payload


@pytest.fixture(scope="module")
def world():
    return WorldCore(small("sphere", agents=2, samples=60, steps=10))


def _agent(world, i=0):
    return AgentCore(SWARM, i, setup_for(world, i), pid=4242)


def _untouched(agent, world):
    np.testing.assert_array_equal(agent.controller.belief, world.beta0)
    assert agent.controller.steps == 0 and agent.last_tick == -1


def _at(world, tick, i=0):
    """A copy of ``world`` at ``tick`` (agent ``i`` placed)."""
    w = WorldCore(world.scenario)
    w.place(i)
    w.tick = tick
    return w


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(max_size=300))
def test_random_bytes_are_dropped_and_counted(world, payload):
    agent = _agent(world)
    assert agent.handle(payload) == (None, False)
    assert agent.rejected == 1 and agent.last_error
    _untouched(agent, world)


def _f8(values):
    return np.asarray(values, dtype="<f8").tobytes()


def _state(world):
    """A valid state for agent 0 at the north pole, as a plain map to break."""
    obj = msgpack.unpackb(state_payload(world, 0), raw=False)
    obj["x"], obj["v"] = _f8([0.0, 0.0, 1.0]), _f8([0.1, 0.0, 0.0])
    return obj


def _other_ledger(world):
    led = Ledger(1, world.beta0)
    led.record(np.array([4, 9]), np.array([0.01, 0.01]))
    return led


@pytest.mark.parametrize(
    "mutate",
    [
        lambda o: o.update(swarm="other"),
        lambda o: o.update(schema=messages.SCHEMA_VERSION + 1),
        lambda o: o.update(schema=2, x=[0.0, 0.0, 1.0], v=[0.1, 0.0, 0.0], inbox={}),  # schema 2's state
        lambda o: o.update(id=1),
        lambda o: o.update(x=_f8([float("nan"), 0.0, 1.0])),
        lambda o: o.update(x=_f8([0.0, 0.0, 2.0])),  # off the sphere
        lambda o: o.update(x=_f8([0.0, 1.0])),  # n = 2
        lambda o: o.update(x=o["x"][:-1]),  # not whole float64
        lambda o: o.update(x=[0.0, 0.0, 1.0]),  # a list, not bytes
        lambda o: o.update(v=_f8([0.0, 0.0, 1.0])),  # normal, not tangent, at the pole
        lambda o: o.update(x=_f8([1e308, 1e308, 1e308])),
        lambda o: o.update(tick=-1),
        lambda o: o.update(tick=2**63),
        lambda o: o.update(t=float("inf")),
        lambda o: o.update(inbox={**o["inbox"], "parts": "nope"}),
        lambda o: o.update(inbox=[{"from": 1, "delta": {"n": 5, "agents": []}}]),  # schema 1's inbox
        lambda o: o.update(
            inbox={"parts": np.array([1, 1, 0, 1, 1], "<i8").tobytes(), "idx": b"", "val": b"", "stamp": b""}
        ),  # a part of one entry, and none
        lambda o: o.update(
            inbox={
                "parts": np.array([1, 1, 0, 1, 1], "<i8").tobytes(),
                "idx": np.array([60], "<i8").tobytes(),
                "val": _f8([0.1]),
                "stamp": np.array([1], "<i8").tobytes(),
            }
        ),  # sample 60 of 60
        lambda o: o.update(heard=np.array([3, 1], "<i8").tobytes()),  # not increasing
        lambda o: o.update(
            heard=np.array([1], "<i8").tobytes(), since={"ids": np.array([1], "<i8").tobytes(), "versions": b""}
        ),
        lambda o: o.pop("x"),
    ],
)
def test_invalid_states_are_dropped_and_counted(world, mutate):
    obj = _state(world)
    assert _agent(world).handle(msgpack.packb(obj, use_bin_type=True))[0] is not None  # the unbroken one is fine
    mutate(obj)
    agent = _agent(world)
    assert agent.handle(msgpack.packb(obj, use_bin_type=True)) == (None, False)
    assert agent.rejected == 1
    _untouched(agent, world)


def test_time_must_move_forward(world):
    agent = _agent(world)
    first, final = agent.handle(state_payload(world, 0))
    c = decode_reply(world, 0, first)
    assert c.tick == 0 and c.pid == 4242 and not c.done and not final and c.rejected == 0
    again, _ = agent.handle(state_payload(world, 0))  # the same tick again (a resumed world): the same control
    assert again == first and agent.repeated == 1 and agent.stale == 0 and agent.rejected == 0
    later, _ = agent.handle(state_payload(_at(world, 3), 0))  # ticks may be skipped (a missed state)
    assert decode_reply(world, 0, later).tick == 3
    older, _ = agent.handle(state_payload(_at(world, 2), 0))
    assert older is None and agent.stale == 1 and agent.last_tick == 3
    assert agent.handle(state_payload(_at(world, 3), 0))[0] == later and agent.repeated == 2


def test_each_state_is_answered_in_the_simulators_order(world):
    """Tick 0 plans without consuming; every later state consumes at x_k, then plans; one control per state."""
    agent = _agent(world)
    ticks, steps, mass = [], [], []
    for k in range(3):
        control, final = agent.handle(state_payload(_at(world, k), 0))
        c = decode_reply(world, 0, control)
        ticks.append(c.tick)
        steps.append(agent.controller.steps)
        mass.append(float(agent.controller.belief.sum()))
        assert not final
        np.testing.assert_allclose(c.known, world.beta0.sum() - mass[-1], rtol=0, atol=1e-15)
        assert c.held.as_dict() == agent.controller.ledger.versions()
    assert ticks == [0, 1, 2] and steps == [1, 2, 3]
    assert mass[0] == pytest.approx(world.beta0.sum()) and mass[0] > mass[1] > mass[2]  # nothing at tick 0


def test_the_inbox_is_merged_and_the_delta_built_against_the_states_since(world):
    agent = _agent(world)
    agent.handle(state_payload(_at(world, 0), 0))
    control, _ = agent.handle(state_payload(_at(world, 1), 0))  # consumed at x_1: version 1 of its own row
    own = decode_reply(world, 0, control)
    assert own.delta.parts[:, AGENT].tolist() == [0] and own.delta.n_entries > 0
    np.testing.assert_array_equal(own.delta.entries_of(0)[1], agent.controller.ledger.consumed(0)[own.delta.indices])

    other = _other_ledger(world)
    sent = other.delta_for(None)
    since = Versions.of({0: 1, 1: 1})  # what those in range hold: agent 0's version 1 included
    inbox = Inbox([1], deltas.wire_delta(sent), since, kept=1)
    control, _ = agent.handle(state_payload(_at(world, 2), 0, inbox))
    c = decode_reply(world, 0, control)
    np.testing.assert_array_equal(agent.controller.ledger.consumed(1), other.consumed(1))  # merged
    expect = world.beta0 - agent.controller.ledger.consumed(0) - other.consumed(1)
    np.testing.assert_allclose(agent.controller.belief, np.maximum(expect, 0.0), rtol=0, atol=1e-15)
    # its own row from the version the senders hold, so only tick 2's consumption; 1's row not echoed back
    assert c.delta.parts[:, AGENT].tolist() == [0]
    assert c.delta.parts[0, SINCE] == 1 and c.delta.parts[0, COMPLETE] == 2
    assert c.held.as_dict() == {0: 2, 1: 1}
    # the world lost that control (its mirror still holds version 1): the agent sends version 2 again
    lost = Inbox([], deltas.EMPTY_DELTA, Versions.of({0: 2, 1: 1}), kept=1)
    c3 = decode_reply(world, 0, agent.handle(state_payload(_at(world, 3), 0, lost))[0])
    assert c3.delta.parts[:, AGENT].tolist() == [0] and c3.delta.parts[0, SINCE] == 1


def test_the_final_state_consumes_and_ends(world):
    agent = _agent(world)
    agent.handle(state_payload(world, 0))
    control, final = agent.handle(state_payload(_at(world, 1), 0, final=True))
    c = decode_reply(world, 0, control)
    assert final and c.done and c.tick == 1
    np.testing.assert_array_equal(c.u, 0.0)
    assert agent.controller.belief.sum() < world.beta0.sum()  # it consumed at the final position
    assert c.delta.n_entries > 0  # and tells it


class _Pub:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload):
        self.sent.append(payload)


def _sample(payload: bytes) -> SimpleNamespace:
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload))


def test_the_state_callback_answers_at_once_and_stops_after_the_final_state(world):
    """Each state is handled in the zenoh callback that receives it: its control goes out from there."""
    proc = AgentProcess(SWARM, 0, conf=None, setup_timeout=1.0, world_timeout=1.0)
    proc._on_state(_sample(state_payload(world, 0)))  # before the setup: dropped
    proc._core, proc._pub = _agent(world), _Pub()
    proc._on_state(_sample(state_payload(world, 0)))
    assert [decode_reply(world, 0, p).tick for p in proc._pub.sent] == [0] and not proc.wake.is_set()
    proc._on_state(_sample(b"garbage"))
    assert len(proc._pub.sent) == 1 and proc._core.rejected == 1 and proc._logged_rejects == 1
    proc._on_state(_sample(state_payload(_at(world, 1), 0, final=True)))
    assert decode_reply(world, 0, proc._pub.sent[-1]).done and proc._final_tick == 1 and proc.wake.is_set()
    proc._on_state(_sample(state_payload(_at(world, 2), 0)))  # after the final one: ignored
    assert len(proc._pub.sent) == 2 and proc._core.last_tick == 1


def test_states_handled_while_asking_a_returning_world_do_not_make_it_look_like_another_run(world, capsys):
    """The callback keeps handling states while the main thread asks the world that came back for its setup.

    The world answered at tick 2, then sent the state of tick 3, handled before the answer was read: it is
    still the run the agent left at tick 1.
    """
    import signal

    proc = AgentProcess(SWARM, 0, conf=None, setup_timeout=1.0, world_timeout=5.0)
    proc._core, proc._pub = _agent(world), _Pub()
    for k in (0, 1):
        proc._on_state(_sample(state_payload(_at(world, k), 0)))
    reply = msgspec.structs.replace(setup_for(world, 0), tick=2)

    def query_setup(session, deadline):
        proc._on_state(_sample(state_payload(_at(world, 3), 0)))
        proc.stop_signal = signal.SIGTERM  # end the loop after this decision
        return reply

    proc.query_setup = query_setup
    proc._world = [False, True]  # the world's token went, and came back
    assert proc._loop(session=None, core=proc._core) == 0
    err = capsys.readouterr().err
    assert "the world is back at tick 2: going on" in err and "not this run's" not in err
    assert proc._core.last_tick == 3


def test_an_unusable_setup_is_a_config_error(world):
    setup = setup_for(world, 0)
    bad = msgspec.structs.replace(setup, scenario={"manifold": {"kind": "torus"}})
    with pytest.raises(ConfigError, match="manifold.kind"):
        AgentCore(SWARM, 0, bad)
    with pytest.raises(ConfigError, match="capacity"):
        AgentCore(SWARM, 0, msgspec.structs.replace(setup, capacity=0))
    with pytest.raises(ConfigError, match="samples"):
        AgentCore(SWARM, 0, msgspec.structs.replace(setup, samples=(2 * np.frombuffer(setup.samples)).tobytes()))


def test_the_agent_imports_neither_scipy_nor_matplotlib_nor_pot():
    code = (
        "import sys, agent.agent, agent.__main__; "
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'matplotlib', 'ot'}))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "[]"
