"""The world with keys, without a network: it signs what it sends and counts what does not verify."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from rd2oc_swarm.coverage.delta import Delta, Versions
from rd2oc_swarm.errors import ProtocolError
from rd2oc_swarm.runtime.admin import query_status
from rd2oc_swarm.wire import auth, keys, messages
from world import children as children_module
from world.world import World

from .helpers import small
from .test_world import _Pub, _Query, _Session

SW = "w"
MASTER = bytes(range(100, 132))
RING = auth.Keyring(MASTER, SW)


@pytest.fixture
def world(tmp_path):
    w = World(
        small("sphere", agents=2, samples=40, steps=5),
        SW,
        tmp_path,
        conf=None,
        spawn_agents=False,
        keyring=auth.Keyring(MASTER, SW),
    )
    w.publishers = {i: _Pub() for i in range(10)}
    return w


def _setup_request(i, signer=None, key_of=None):
    signer = i if signer is None else signer
    body = messages.encode(messages.SetupRequest(swarm=SW, id=i))
    return messages.encode_signed(body, "setup-request", SW, signer, RING.agent(signer if key_of is None else key_of))


def _query(world, verb, payload):
    q = _Query(payload)
    world._handle_query(verb, q)
    return q


def _control_payload(i, tick=0, rejected=0):
    return messages.encode_control(
        SW, i, tick, np.zeros(3), Delta.empty(), Versions.of({}), done=False, pid=77, rejected=rejected
    )


def _error(payload):
    return messages.decode(payload, messages.ErrorReply, SW, "error").error


def _join(world, i):
    q = _query(world, "setup", _setup_request(i))
    assert q.replies, q.errors
    world._handle(("alive", keys.alive_key(SW, i), True))
    return q


def test_a_signed_setup_query_gets_a_setup_signed_with_the_agents_key(world):
    q = _join(world, 1)
    signer, body = messages.decode_signed(q.replies[0], "setup", SW, lambda i: auth.agent_key(MASTER, SW, 1), 1)
    assert signer == 1 and messages.decode_setup(body, SW, 1).id == 1
    with pytest.raises(ProtocolError):  # the reply is an envelope: no setup without opening it
        messages.decode_setup(q.replies[0], SW, 1)
    assert world.rejected == 0 and world.core.active_ids() == [1]


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (messages.encode(messages.SetupRequest(swarm=SW, id=0)), "missing required field `body`"),  # unsigned
        (_setup_request(0, key_of=1), "MAC does not verify with agent 0's key"),
        (_setup_request(0, signer=1), "for agent 0, signed for agent 1"),
    ],
)
def test_unsigned_or_forged_setup_queries_are_refused_and_counted(world, payload, match):
    q = _query(world, "setup", payload)
    assert q.errors and not q.replies
    assert match in _error(q.errors[-1])
    assert world.rejected == 1 and not any(b.set_up for b in world.core.bodies.values())


def test_only_controls_signed_with_the_senders_key_count(world):
    _join(world, 0)
    world.awaiting = {0}
    key = keys.control_key(SW, 0)
    forged = [
        _control_payload(0),  # unsigned
        messages.encode_signed(_control_payload(0), "control", SW, 0, RING.agent(1)),  # agent 1's key
        messages.encode_signed(_control_payload(1), "control", SW, 1, RING.agent(1)),  # agent 1's own, on 0's key
        messages.encode_signed(_control_payload(0), "state", SW, 0, RING.agent(0)),  # a MAC for another kind
        messages.encode_signed(_control_payload(0), "control", "other", 0, auth.agent_key(MASTER, "other", 0)),
    ]
    for payload in forged:
        world._handle(("control", key, payload))
    assert world.rejected == len(forged) and world.controls == {} and world.awaiting == {0}
    world._handle(
        ("control", key, messages.encode_signed(_control_payload(0, rejected=3), "control", SW, 0, RING.agent(0)))
    )
    assert list(world.controls) == [0] and world.rejected == len(forged)
    status = query_status(_Session(world), SW)  # status replies are not signed: anyone may read them
    assert status["signed"] is True and status["rejected_messages"] == len(forged)
    assert status["agents"][0]["rejected"] == 3


def test_states_go_out_signed_with_the_key_of_the_agent_they_are_for(world):
    _join(world, 0)
    _join(world, 1)
    world._begin_tick(final=False)
    for i in (0, 1):
        (payload,) = world.publishers[i].sent
        _, body = messages.decode_signed(payload, "state", SW, lambda _, i=i: auth.agent_key(MASTER, SW, i), i)
        state = messages.decode_state(body, SW, i, 3, world.n_samples)
        assert state.tick == 0 and not state.final
        np.testing.assert_array_equal(state.x, world.core.bodies[i].x)
        with pytest.raises(ProtocolError, match="MAC does not verify"):
            messages.decode_signed(payload, "state", SW, lambda _, i=i: auth.agent_key(MASTER, SW, 1 - i), i)
        with pytest.raises(ProtocolError, match="missing required field `tick`"):
            messages.decode_state(payload, SW, i, 3, world.n_samples)  # an envelope, not a state


def test_spawned_agents_get_their_own_key_file_which_goes_at_the_end(world, monkeypatch):
    started = []

    class _Proc:
        pid = 4321
        returncode = 0

        def poll(self):
            return 0

    monkeypatch.setattr(children_module, "spawn", lambda cmd, log: started.append(cmd) or _Proc())
    world.core.place(5)
    world._spawn_agent(5)
    cmd = started[0]
    path = cmd[cmd.index("--key-file") + 1]
    assert auth.read_agent_key(path, SW, 5) == auth.agent_key(MASTER, SW, 5)
    world._end_children()
    assert not (world.run_dir / "keys").exists()


def test_a_keyring_of_another_swarm_is_refused(tmp_path):
    with pytest.raises(ValueError, match="keyring: made for swarm 'other'"):
        World(
            small("sphere", agents=2, samples=40, steps=5),
            SW,
            tmp_path,
            conf=None,
            keyring=auth.Keyring(MASTER, "other"),
        )


@pytest.mark.parametrize(
    ("text", "mode", "match"),
    [
        (None, 0o600, "no such file"),
        (auth.format_agent_key(bytes(32), SW, 0), 0o600, "not a master key"),
        (auth.format_master(MASTER), 0o644, "permissions 0644 let others read or write it"),
    ],
)
def test_the_world_refuses_a_bad_master_key_file_with_exit_2(tmp_path, text, mode, match):
    path = tmp_path / "m.key"
    if text is not None:
        path.write_text(text)
        path.chmod(mode)
    r = subprocess.run(
        [sys.executable, "-m", "world", "--swarm", SW, "--out", str(tmp_path / "run"), "--key-file", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert f"rd2oc-world: error: key file {path}" in r.stderr and match in r.stderr
