"""Signed envelopes: a good MAC opens, and every forgery, misaddressed or malformed envelope is refused (ProtocolError)."""

from __future__ import annotations

import itertools

import pytest
from hypothesis import given
from hypothesis import strategies as st

from rd2oc_swarm.errors import ProtocolError
from rd2oc_swarm.wire import auth
from rd2oc_swarm.wire import messages as M
from rd2oc_swarm.wire.keys import MAX_AGENT_ID

from .test_messages import (
    CONTROL,
    FUZZ,
    KINDS,
    ME,
    PROPS,
    SETUP,
    STATE,
    SWARM,
    get,
    like,
    pack,
    paths,
    refusal,
    replaced,
    unpack,
    wild,
)

MASTER = bytes(range(1, 33))
RING = auth.Keyring(MASTER, SWARM)
#: A body of each kind, and the entry of test_messages that decodes it.
BODIES = {"state": (STATE, "state"), "control": (CONTROL, "control"), "setup": (SETUP, "setup"),
          "setup-request": (M.encode(M.SetupRequest(swarm=SWARM, id=ME)), "setup_request")}  # fmt: skip


def sign(body: bytes = CONTROL, kind: str = "control", signer: int = ME, key: bytes | None = None) -> bytes:
    return M.encode_signed(body, kind, SWARM, signer, RING.agent(signer) if key is None else key)


def open_(payload: bytes, kind: str = "control", agent_id: int | None = ME) -> tuple[int, bytes]:
    return M.decode_signed(payload, kind, SWARM, RING.agent, agent_id)


GOOD = sign()


@PROPS
@given(st.sampled_from(auth.KINDS), st.integers(0, MAX_AGENT_ID), st.binary(max_size=300))
def test_a_good_mac_opens_to_its_signer_and_body(kind: str, signer: int, body: bytes) -> None:
    payload = sign(body, kind, signer)
    assert M.decode_signed(payload, kind, SWARM, RING.agent, signer) == (signer, body)
    assert M.decode_signed(payload, kind, SWARM, RING.agent) == (
        signer,
        body,
    )  # the world: the key by the envelope's id
    env = unpack(payload)
    assert env == {"schema": M.SCHEMA_VERSION, "swarm": SWARM, "id": signer, "body": body,
                   "mac": auth.mac(auth.agent_key(MASTER, SWARM, signer), kind, body)}  # fmt: skip


@pytest.mark.parametrize("kind", sorted(BODIES))
def test_each_signed_message_opens_to_a_body_its_decoder_reads(kind: str) -> None:
    body, name = BODIES[kind]
    signer, got = open_(sign(body, kind), kind)
    assert (signer, got) == (ME, body)
    entry = KINDS[name]
    assert entry.canon(entry.decode(got)) == entry.canon(entry.decode(body))


@FUZZ
@given(st.sampled_from(["body", "mac"]), st.data())
def test_any_flipped_bit_of_body_or_mac_is_refused(key: str, data: st.DataObject) -> None:
    env = unpack(GOOD)
    raw = bytearray(env[key])
    bit = data.draw(st.integers(0, 8 * len(raw) - 1))
    raw[bit // 8] ^= 1 << (bit % 8)
    env[key] = bytes(raw)
    with pytest.raises(ProtocolError, match=rf"^signed control: the MAC does not verify with agent {ME}'s key"):
        open_(pack(env))


@pytest.mark.parametrize("change", [lambda b: b[:-1], lambda b: b + b"\x00", lambda b: b"", lambda b: b[1:]])
def test_a_body_cut_or_extended_is_refused(change) -> None:
    env = unpack(GOOD)
    env["body"] = change(env["body"])
    with pytest.raises(ProtocolError, match="the MAC does not verify"):
        open_(pack(env))


@pytest.mark.parametrize("key", [
    RING.agent(ME + 1),  # another agent's
    auth.agent_key(MASTER, "other", ME),  # the same agent of another swarm
    auth.agent_key(bytes(32), SWARM, ME),  # another master's
    MASTER,  # the master itself
])  # fmt: skip
def test_a_mac_made_with_the_wrong_key_is_refused(key: bytes) -> None:
    with pytest.raises(ProtocolError, match=rf"^signed control: the MAC does not verify with agent {ME}'s key"):
        open_(sign(key=key))
    assert open_(sign()) == (ME, CONTROL)


@pytest.mark.parametrize(("made", "opened"), [p for p in itertools.product(auth.KINDS, repeat=2) if p[0] != p[1]])
def test_a_mac_made_for_one_kind_does_not_open_as_another(made: str, opened: str) -> None:
    payload = sign(CONTROL, made)
    assert open_(payload, made) == (ME, CONTROL)
    with pytest.raises(ProtocolError, match=rf"^signed {opened}: the MAC does not verify"):
        open_(payload, opened)


def test_another_agents_envelope_is_refused() -> None:
    with pytest.raises(ProtocolError, match=rf"^signed control\.id: expected agent {ME}, got {ME + 1}$"):
        open_(sign(signer=ME + 1))
    assert open_(sign(signer=ME + 1), agent_id=None) == (ME + 1, CONTROL)  # signed by ME + 1 with its own key: fine
    relabelled = pack(replaced(unpack(GOOD), ("id",), ME + 1))  # ME's MAC claimed as ME + 1's
    with pytest.raises(ProtocolError, match=rf"the MAC does not verify with agent {ME + 1}'s key"):
        open_(relabelled, agent_id=None)
    with pytest.raises(ProtocolError, match=rf"signed control\.id: expected agent {ME}, got {ME + 1}"):
        open_(relabelled)


@pytest.mark.parametrize("kind", sorted(BODIES))
def test_an_unsigned_message_is_refused(kind: str) -> None:
    body, _ = BODIES[kind]
    with pytest.raises(
        ProtocolError,
        match=rf"^signed {kind}: Object missing required field `body` "
        r"\(an unsigned message: this receiver accepts signed messages only\)$",
    ):
        open_(body, kind)


@pytest.mark.parametrize("kind", ["state", "control", "setup"])  # an envelope holds every field of a setup request
def test_a_signed_message_given_to_a_receiver_without_a_key_says_so(kind: str) -> None:
    body, _ = BODIES[kind]
    envelope = M.encode_signed(body, kind, SWARM, ME, RING.agent(ME))
    decoders = {
        "state": lambda p: M.decode_state(p, SWARM, ME, 3, 10),
        "control": lambda p: M.decode_control(p, SWARM, ME, 3, 10),
        "setup": lambda p: M.decode_setup(p, SWARM, ME),
        "setup-request": lambda p: M.decode_setup_request(p, SWARM),
    }
    with pytest.raises(ProtocolError, match=r"\(a signed message, but this receiver has no key\)$"):
        decoders[kind](envelope)


@pytest.mark.parametrize("mac", [b"", b"\x00" * 16, b"\x00" * (auth.MAC_BYTES - 1), b"\x00" * (auth.MAC_BYTES + 1),
                                 b"\x00" * 64])  # fmt: skip
def test_a_mac_of_the_wrong_length_is_refused(mac: bytes) -> None:
    bound = ">=" if len(mac) < auth.MAC_BYTES else "<="
    with pytest.raises(ProtocolError, match=rf"Expected `bytes` of length {bound} {auth.MAC_BYTES} - at `\$\.mac`$"):
        open_(pack(replaced(unpack(GOOD), ("mac",), mac)))


@pytest.mark.parametrize(("key", "value"), [
    ("mac", "x" * auth.MAC_BYTES), ("mac", list(range(auth.MAC_BYTES))), ("mac", 5), ("mac", None),
    ("body", "text"), ("body", 5), ("body", [1]), ("body", None),
    ("id", "2"), ("id", -1), ("id", MAX_AGENT_ID + 1), ("id", True), ("id", 2.0),
    ("swarm", "other"), ("swarm", 5), ("schema", M.SCHEMA_VERSION - 1), ("schema", "3"),
])  # fmt: skip
def test_a_malformed_envelope_field_is_refused_naming_it(key: str, value: object) -> None:
    exc = refusal(open_, pack(replaced(unpack(GOOD), (key,), value)))
    assert exc is not None and (f"`$.{key}`" in str(exc) or f"signed control.{key}:" in str(exc)), exc


@pytest.mark.parametrize("key", ["schema", "swarm", "id", "body", "mac"])
def test_every_envelope_field_is_required(key: str) -> None:
    env = {k: v for k, v in unpack(GOOD).items() if k != key}
    with pytest.raises(ProtocolError, match=rf"^signed control: Object missing required field `{key}`$"):
        open_(pack(env))


def test_an_unknown_extra_key_is_ignored_and_an_unknown_kind_is_a_caller_error() -> None:
    env = unpack(GOOD)
    env["future_field"] = [1, 2]
    assert open_(pack(env)) == (ME, CONTROL)
    with pytest.raises(ValueError, match="kind: expected one of"):
        M.decode_signed(GOOD, "admin", SWARM, RING.agent)
    with pytest.raises(ValueError, match="kind: expected one of"):
        M.encode_signed(CONTROL, "admin", SWARM, ME, RING.agent(ME))


def test_every_truncated_or_extended_envelope_is_refused() -> None:
    for end in range(len(GOOD)):
        assert refusal(open_, GOOD[:end]) is not None, f"the first {end} bytes accepted"
    assert "trailing characters" in str(refusal(open_, GOOD + b"\x00"))


@FUZZ
@given(st.binary(max_size=400) | wild.map(pack))
def test_random_bytes_or_msgpack_never_open(payload: bytes) -> None:
    assert refusal(open_, payload) is not None
    assert refusal(lambda b: open_(b, agent_id=None), payload) is not None


@FUZZ
@given(st.data())
def test_one_envelope_field_changed_is_refused_unless_nothing_changed(data: st.DataObject) -> None:
    env = unpack(GOOD)
    path = data.draw(st.sampled_from(paths(env)))
    value = data.draw(like(get(env, path)) | wild)
    bad = pack(replaced(env, path, value))
    for agent_id in (ME, None):
        try:
            got = open_(bad, agent_id=agent_id)
        except ProtocolError:
            continue
        # Only an envelope that still says the same thing opens (e.g. the schema replaced by itself).
        assert got == (ME, CONTROL) and value == env[path[0]], (path, value)
