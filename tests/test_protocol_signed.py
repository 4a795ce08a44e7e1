"""Signed envelopes: round trips, every forgery refused with ProtocolError (only), fuzzed envelopes."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from rd2oc_swarm.wire import protocol as P
from rd2oc_swarm.errors import ProtocolError
from rd2oc_swarm.wire import auth

from .test_protocol import (
    FUZZ,
    SWARM,
    base_control,
    base_state,
    only_protocol_error,
    paths,
    replaced,
    same_control,
    wild,
)

MASTER = bytes(range(1, 33))
RING = auth.Keyring(MASTER, SWARM)


def _signed_control(signer: int = 2, key_of: int | None = None) -> bytes:
    body = P.encode_control(base_control())
    return P.encode_signed(body, "control", SWARM, signer, RING.agent(signer if key_of is None else key_of))


def _open_control(payload: bytes, agent_id: int | None = 2) -> tuple[int, bytes]:
    return P.decode_signed(payload, "control", SWARM, RING.agent, agent_id)


def test_a_signed_control_round_trips_and_its_body_is_the_plain_payload():
    payload = _signed_control()
    signer, body = _open_control(payload)
    assert signer == 2 and body == P.encode_control(base_control())
    assert same_control(P.decode_control(body, SWARM, 2, 3), base_control())
    env = msgpack.unpackb(payload, raw=False)
    assert set(env) == {"schema", "swarm", "id", "body", "mac"}
    assert env["mac"] == auth.mac(auth.agent_key(MASTER, SWARM, 2), "control", body)


def test_a_state_is_signed_with_the_key_of_the_agent_it_is_for():
    body = P.encode_state(base_state())
    payload = P.encode_signed(body, "state", SWARM, 1, RING.agent(1))
    assert P.decode_signed(payload, "state", SWARM, lambda i: RING.agent(1), 1) == (1, body)
    with pytest.raises(ProtocolError, match="MAC does not verify with agent 1's key"):
        P.decode_signed(payload, "state", SWARM, lambda i: RING.agent(0), 1)


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (P.encode_control(base_control()), "an unsigned message"),
        (_signed_control(2, key_of=3), "MAC does not verify with agent 2's key"),
        (_signed_control(3), r"signed control.id: expected agent 2, got 3"),
        (P.encode_signed(b"", "control", SWARM, 2, RING.agent(2)), None),
    ],
)
def test_unsigned_wrongly_signed_or_misaddressed_controls_are_refused(payload, match):
    if match is None:  # a valid envelope around a body that is not a control: the body's decoder refuses it
        _, body = _open_control(payload)
        with pytest.raises(ProtocolError, match="control"):
            P.decode_control(body, SWARM, 2, 3)
        return
    with pytest.raises(ProtocolError, match=match):
        _open_control(payload)


def test_a_mac_made_for_one_kind_does_not_verify_as_another():
    body = P.encode_control(base_control())
    payload = P.encode_signed(body, "state", SWARM, 2, RING.agent(2))
    with pytest.raises(ProtocolError, match="MAC does not verify"):
        _open_control(payload)


def test_a_signed_message_to_a_receiver_without_key_is_refused_clearly():
    with pytest.raises(ProtocolError, match="a signed message, but this receiver has no key"):
        P.decode_control(_signed_control(), SWARM, 2, 3)


@FUZZ
@given(data=st.data())
def test_any_flipped_bit_of_body_or_mac_is_refused(data):
    env = msgpack.unpackb(_signed_control(), raw=False)
    field = data.draw(st.sampled_from(["body", "mac"]))
    raw = bytearray(env[field])
    bit = data.draw(st.integers(0, 8 * len(raw) - 1))
    raw[bit // 8] ^= 1 << (bit % 8)
    env[field] = bytes(raw)
    with pytest.raises(ProtocolError, match="MAC does not verify"):
        _open_control(msgpack.packb(env, use_bin_type=True))


@FUZZ
@given(payload=st.binary(max_size=400))
def test_random_bytes_raise_only_protocol_error(payload):
    assert only_protocol_error(_open_control, payload)


def test_every_truncated_envelope_is_refused():
    payload = _signed_control()
    for end in range(len(payload)):
        assert only_protocol_error(_open_control, payload[:end]), f"prefix of {end} bytes accepted"


@FUZZ
@given(data=st.data())
def test_one_envelope_field_replaced_by_anything_raises_only_protocol_error(data):
    env = msgpack.unpackb(_signed_control(), raw=False)
    path = data.draw(st.sampled_from(paths(env)))
    value = data.draw(wild)
    try:
        bad = msgpack.packb(replaced(env, path, value), use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return
    if bad == _signed_control():
        return
    assert only_protocol_error(_open_control, bad)


@pytest.mark.parametrize("key", ["schema", "swarm", "id", "body", "mac"])
def test_every_missing_envelope_key_is_refused(key):
    env = msgpack.unpackb(_signed_control(), raw=False)
    del env[key]
    assert only_protocol_error(_open_control, msgpack.packb(env, use_bin_type=True))


def test_the_world_picks_the_key_by_the_envelope_id_when_no_id_is_expected():
    body = P.encode_setup_request(SWARM, 9)
    payload = P.encode_signed(body, "setup-request", SWARM, 9, RING.agent(9))
    assert P.decode_signed(payload, "setup-request", SWARM, RING.agent) == (9, body)


def test_the_rejected_count_is_optional_and_travels_in_controls_and_status():
    msg = P.ControlMsg(SWARM, 2, 5, [0.0, 0.0, 0.3], base_control().delta, False, 4242, rejected=7)
    assert P.decode_control(P.encode_control(msg), SWARM, 2, 3).rejected == 7
    obj = msgpack.unpackb(P.encode_control(msg), raw=False)
    del obj["rejected"]
    assert P.decode_control(msgpack.packb(obj, use_bin_type=True), SWARM, 2, 3).rejected == 0
    with pytest.raises(ProtocolError, match="control.rejected"):
        obj["rejected"] = -1
        P.decode_control(msgpack.packb(obj, use_bin_type=True), SWARM, 2, 3)
    reply = P.StatusReply(SWARM, 3, "lockstep", [P.AgentStatus(0, 10, True, 1, np.array([1.0, 0, 0]), rejected=4)])
    assert P.decode_status_reply(P.encode_status_reply(reply), SWARM).agents[0].rejected == 4
