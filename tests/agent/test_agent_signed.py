"""The agent with its key: it accepts only states signed with it, counts the rest, and signs its controls."""

from __future__ import annotations

import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest

from agent.agent import AgentCore, AgentProcess
from rd2oc_swarm.errors import ProtocolError
from rd2oc_swarm.wire import auth, messages
from world.core import WorldCore

from ..world.helpers import SWARM, decode_reply, setup_for, small, state_payload

MASTER = bytes(range(7, 39))
RING = auth.Keyring(MASTER, SWARM)


@pytest.fixture(scope="module")
def world():
    return WorldCore(small("sphere", agents=2, samples=60, steps=10))


def _agent(world, i=0):
    return AgentCore(SWARM, i, setup_for(world, i), pid=4242, key=RING.agent(i))


def _signed(payload, agent_id, key):
    return messages.encode_signed(payload, "state", SWARM, agent_id, key)


def _at(world, tick):
    w = WorldCore(world.scenario)
    w.place(0)
    w.tick = tick
    return w


def test_forged_states_are_counted_and_move_nothing_then_a_signed_one_is_answered(world):
    agent = _agent(world)
    plain = state_payload(world, 0)
    forged = [
        plain,  # unsigned
        _signed(plain, 0, RING.agent(1)),  # another agent's key
        _signed(plain, 0, auth.agent_key(bytes(32), SWARM, 0)),  # another master's
        messages.encode_signed(plain, "control", SWARM, 0, RING.agent(0)),  # a MAC for another kind
    ]
    for payload in forged:
        assert agent.handle(payload) == (None, False)
    assert agent.rejected == len(forged) and agent.controller.steps == 0 and agent.last_tick == -1
    assert "MAC does not verify" in agent.last_error
    control, final = agent.handle(_signed(plain, 0, RING.agent(0)))
    assert control is not None and not final
    with pytest.raises(ProtocolError):  # signed: not a plain control
        decode_reply(world, 0, control)
    signer, body = messages.decode_signed(control, "control", SWARM, RING.agent, 0)
    c = decode_reply(world, 0, body)
    assert signer == 0 and c.tick == 0 and c.rejected == len(forged) and c.pid == 4242
    with pytest.raises(ProtocolError, match="MAC does not verify"):
        messages.decode_signed(control, "control", SWARM, lambda i: RING.agent(1), 0)  # not with agent 1's key


def test_a_forged_state_among_good_ones_is_dropped_alone(world):
    agent = _agent(world)
    good0 = _signed(state_payload(_at(world, 0), 0), 0, RING.agent(0))
    forged1 = _signed(state_payload(_at(world, 1), 0), 0, RING.agent(1))
    good1 = _signed(state_payload(_at(world, 1), 0), 0, RING.agent(0))
    answers = [agent.handle(p)[0] for p in (good0, forged1, good1)]
    assert answers[1] is None and agent.rejected == 1 and agent.stale == 0
    ticks = [
        decode_reply(world, 0, messages.decode_signed(a, "control", SWARM, RING.agent, 0)[1]).tick
        for a in (answers[0], answers[2])
    ]
    assert ticks == [0, 1] and agent.controller.steps == 2  # the forged state took nothing of tick 1


def test_an_agent_without_key_refuses_signed_states(world):
    agent = AgentCore(SWARM, 0, setup_for(world, 0), pid=1)
    assert agent.handle(_signed(state_payload(world, 0), 0, RING.agent(0))) == (None, False)
    assert agent.rejected == 1 and "missing required field `tick`" in agent.last_error  # an envelope, not a state
    np.testing.assert_array_equal(agent.controller.belief, world.beta0)
    assert agent.controller.steps == 0 and agent.last_tick == -1


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (None, "no such file"),
        (f"rd2oc-agent-key {SWARM} 1 {'ab' * 32}\n", "holds agent 1's key"),
        ("rd2oc-master-key 1234\n", "4 hex digits, expected 64"),
    ],
)
def test_bad_key_files_stop_the_agent_with_exit_2(tmp_path, text, match):
    path = tmp_path / "a.key"
    if text is not None:
        auth.write_key_file(path, text)
    r = subprocess.run(
        [sys.executable, "-m", "agent", "--swarm", SWARM, "--id", "0", "--key-file", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert f"rd2oc-agent: error: key file {path}" in r.stderr and match in r.stderr


def _reply(payload: bytes) -> SimpleNamespace:
    return SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload)), err=None)


class _Session:
    """Answers every setup query with the given payloads, in order."""

    def __init__(self, *payloads: bytes) -> None:
        self.payloads = payloads
        self.requests: list[bytes] = []

    def get(self, key, payload, timeout):
        self.requests.append(payload)
        return [_reply(p) for p in self.payloads]


def test_the_agent_signs_its_setup_query_and_takes_only_a_setup_signed_with_its_key(world):
    setup = messages.encode(setup_for(world, 0))
    genuine = messages.encode_signed(setup, "setup", SWARM, 0, RING.agent(0))
    forged = messages.encode_signed(setup, "setup", SWARM, 0, RING.agent(1))
    proc = AgentProcess(SWARM, 0, conf=None, setup_timeout=1.0, world_timeout=1.0, key=RING.agent(0))
    session = _Session(setup, forged, genuine)
    got = proc.query_setup(session, time.monotonic() + 5.0)
    assert got is not None and got.id == 0
    signer, body = messages.decode_signed(session.requests[0], "setup-request", SWARM, RING.agent)
    assert signer == 0 and messages.decode_setup_request(body, SWARM).id == 0
    assert proc.query_setup(_Session(setup, forged), time.monotonic() + 0.3) is None  # never a forged one
