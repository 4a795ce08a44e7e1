"""Message keys: derivation against an independent computation, MACs, key files and their errors."""

from __future__ import annotations

import hashlib
import hmac
import os
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.wire import auth
from rd2oc_swarm.wire.auth import KeyFileError

MASTER = bytes(range(32))
swarms = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
ids = st.integers(0, 2**31 - 1)


def _hmac(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()


def test_agent_keys_are_hmac_of_the_label_under_the_master():
    # the label written out by hand, as docs/protocol.md gives it
    assert auth.agent_key(MASTER, "s1", 7) == _hmac(MASTER, b"rd2oc/s1/agent/7")
    assert auth.agent_key(MASTER, "default", 0) == _hmac(MASTER, b"rd2oc/default/agent/0")
    assert auth.agent_key(MASTER, "s1", 7).hex() == _hmac(bytes(range(32)), b"rd2oc/s1/agent/7").hex()


def test_the_vector_printed_in_docs_protocol_md():
    key = _hmac(bytes(range(32)), b"rd2oc/s1/agent/7")
    assert key.hex() == "0e0ef77006e0064e9ceca977a3ba77170639b9e4de6d9c04c86f473cd2f87628"
    tag = _hmac(key, b"rd2oc-mac-v1:control:example body")
    assert tag.hex() == "bd12e0c7426163c31ea4724d6980e8a06ae57f9882b870bee7f35adf4864e849"
    assert auth.mac(auth.agent_key(bytes(range(32)), "s1", 7), "control", b"example body") == tag


@settings(max_examples=50, deadline=None)
@given(swarm=swarms, a=ids, b=ids)
def test_agent_keys_differ_between_agents_and_swarms(swarm, a, b):
    ka, kb = auth.agent_key(MASTER, swarm, a), auth.agent_key(MASTER, swarm, b)
    assert (ka == kb) == (a == b)
    assert auth.agent_key(MASTER, swarm + "x", a) != ka
    assert auth.agent_key(bytes(32), swarm, a) != ka


def test_the_mac_covers_a_label_the_kind_and_the_body():
    key = auth.agent_key(MASTER, "s1", 3)
    body = b"\x85\xa6schema\x01"
    assert auth.mac(key, "control", body) == _hmac(key, b"rd2oc-mac-v1:control:" + body)
    assert auth.mac(key, "state", body) == _hmac(key, b"rd2oc-mac-v1:state:" + body)
    assert auth.mac(key, "control", body) != auth.mac(key, "state", body)


@settings(max_examples=100, deadline=None)
@given(body=st.binary(max_size=300), kind=st.sampled_from(auth.KINDS), data=st.data())
def test_sign_verify_round_trip_and_any_flipped_bit_fails(body, kind, data):
    key = auth.agent_key(MASTER, "s", 1)
    tag = auth.mac(key, kind, body)
    assert len(tag) == auth.MAC_BYTES and auth.verify(key, kind, body, tag)
    bit = data.draw(st.integers(0, 8 * auth.MAC_BYTES - 1))
    bad_tag = bytearray(tag)
    bad_tag[bit // 8] ^= 1 << (bit % 8)
    assert not auth.verify(key, kind, body, bytes(bad_tag))
    if body:
        bit = data.draw(st.integers(0, 8 * len(body) - 1))
        bad_body = bytearray(body)
        bad_body[bit // 8] ^= 1 << (bit % 8)
        assert not auth.verify(key, kind, bytes(bad_body), tag)
    assert not auth.verify(auth.agent_key(MASTER, "s", 2), kind, body, tag)
    other = data.draw(st.sampled_from([k for k in auth.KINDS if k != kind]))
    assert not auth.verify(key, other, body, tag)


def test_bad_keys_and_kinds_are_refused():
    with pytest.raises(ValueError, match="master: expected 32 bytes, got 31"):
        auth.agent_key(bytes(31), "s", 0)
    with pytest.raises(ValueError, match="master: expected 32 bytes, got str"):
        auth.agent_key("0" * 32, "s", 0)
    with pytest.raises(ValueError, match="swarm"):
        auth.agent_key(MASTER, "no spaces", 0)
    with pytest.raises(ValueError, match="agent_id"):
        auth.agent_key(MASTER, "s", -1)
    with pytest.raises(ValueError, match="kind: expected one of"):
        auth.mac(MASTER, "admin", b"")


def test_keyring_derives_each_agents_key_once():
    ring = auth.Keyring(MASTER, "s1")
    assert ring.agent(4) == auth.agent_key(MASTER, "s1", 4)
    assert ring.agent(4) is ring.agent(4)


# ------------------------------------------------------------------ key files
def test_master_and_agent_key_files_round_trip(tmp_path):
    path = auth.write_master(tmp_path / "master.key")
    assert os.stat(path).st_mode & 0o777 == 0o600
    master = auth.read_master(path)
    assert len(master) == 32 and path.read_text() == f"rd2oc-master-key {master.hex()}\n"
    ring = auth.Keyring(master, "s1")
    agent_file = ring.write_agent_file(tmp_path / "keys" / "agent-3.key", 3)
    assert os.stat(agent_file).st_mode & 0o777 == 0o600
    assert os.stat(tmp_path / "keys").st_mode & 0o777 == 0o700
    assert auth.read_agent_key(agent_file, "s1", 3) == auth.agent_key(master, "s1", 3)
    kf = auth.read_key_file(agent_file)
    assert (kf.kind, kf.swarm, kf.agent_id) == ("agent", "s1", 3)


def test_an_agent_given_the_master_derives_its_key_and_is_warned(tmp_path):
    path = auth.write_master(tmp_path / "m.key")
    warnings = []
    key = auth.read_agent_key(path, "s1", 5, warn=warnings.append)
    assert key == auth.agent_key(auth.read_master(path), "s1", 5)
    assert len(warnings) == 1 and "master key" in warnings[0] and "forge" in warnings[0]


def test_a_master_is_never_overwritten(tmp_path):
    path = auth.write_master(tmp_path / "m.key")
    before = path.read_bytes()
    with pytest.raises(KeyFileError, match="already exists; refusing to overwrite"):
        auth.write_master(path)
    assert path.read_bytes() == before


def _key_file(tmp_path, text: str | bytes, mode: int = 0o600):
    path = tmp_path / "k.key"
    (path.write_bytes if isinstance(text, bytes) else path.write_text)(text)
    os.chmod(path, mode)
    return path


HEX = "ab" * 32


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (f"rd2oc-master-key {HEX[:-2]}\n", "62 hex digits, expected 64"),
        (f"rd2oc-master-key {HEX}00\n", "66 hex digits, expected 64"),
        (f"rd2oc-master-key {'zz' * 32}\n", "not hexadecimal"),
        (f"{HEX}\n", "not an rd2oc key file"),
        ("", "not an rd2oc key file"),
        (f"rd2oc-agent-key s1 {HEX}\n", "not an rd2oc key file"),
        (f"rd2oc-agent-key s1 07 {HEX}\n", "not a decimal integer without leading zeros"),
        (f"rd2oc-agent-key s1 -1 {HEX}\n", "not a decimal integer"),
        (f"rd2oc-agent-key s1 9999999999 {HEX}\n", "id: expected an integer in"),
        (f"rd2oc-agent-key bad/name 1 {HEX}\n", "swarm: expected a swarm name"),
        (b"\xff\xfe rd2oc-master-key", "not ASCII text"),
    ],
)
def test_malformed_key_files_are_refused_naming_the_file(tmp_path, text, match):
    path = _key_file(tmp_path, text)
    with pytest.raises(KeyFileError, match=match) as info:
        auth.read_key_file(path)
    assert str(path) in str(info.value)


def test_key_files_others_may_read_are_refused(tmp_path):
    path = _key_file(tmp_path, f"rd2oc-master-key {HEX}\n", 0o640)
    with pytest.raises(KeyFileError, match=r"permissions 0640 let others read or write it; chmod 600"):
        auth.read_master(path)


def test_missing_and_wrong_kind_key_files_are_refused(tmp_path):
    with pytest.raises(KeyFileError, match="no such file"):
        auth.read_master(tmp_path / "nope.key")
    with pytest.raises(KeyFileError, match="not a regular file"):
        auth.read_master(tmp_path)
    agent_file = _key_file(tmp_path, f"rd2oc-agent-key s1 2 {HEX}\n")
    with pytest.raises(KeyFileError, match="holds agent 2's key of swarm 's1', not a master key"):
        auth.read_master(agent_file)
    with pytest.raises(KeyFileError, match="holds agent 2's key of swarm 's1', but this is agent 3 of swarm 's1'"):
        auth.read_agent_key(agent_file, "s1", 3)
    with pytest.raises(KeyFileError, match="but this is agent 2 of swarm 's2'"):
        auth.read_agent_key(agent_file, "s2", 2)


# ------------------------------------------------------------------ the keys command
def _cli(*args: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rd2oc_swarm.cli", "keys", *args], capture_output=True, text=True, cwd=cwd, timeout=60
    )


def test_keys_command_writes_a_master_and_derives_agent_keys(tmp_path):
    r = _cli("new", "m.key", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    master = auth.read_master(tmp_path / "m.key")
    r = _cli("agent", "--master", "m.key", "--swarm", "s1", "--id", "4", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout == auth.format_agent_key(auth.agent_key(master, "s1", 4), "s1", 4)
    r = _cli("agent", "--master", "m.key", "--swarm", "s1", "--id", "4", "--out", "a4.key", cwd=tmp_path)
    assert r.returncode == 0 and r.stdout == ""
    assert auth.read_agent_key(tmp_path / "a4.key", "s1", 4) == auth.agent_key(master, "s1", 4)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("new", "m.key"), "m.key: already exists; refusing to overwrite a key"),
        (("agent", "--master", "missing.key", "--id", "1"), "missing.key: no such file"),
        (("agent", "--master", "m.key", "--swarm", "a b", "--id", "1"), "--swarm: expected a swarm name"),
        (("agent", "--master", "m.key", "--id", "-3"), "--id: expected an integer in"),
        (("agent", "--master", "m.key", "--id", "x"), "expected an agent id"),
        (("agent", "--master", "m.key", "--id", "1", "--out", "m.key"), "refusing to overwrite"),
        (("agent", "--id", "1"), "--master"),
    ],
)
def test_keys_command_bad_input_exits_2_naming_it(tmp_path, args, match):
    auth.write_master(tmp_path / "m.key")
    r = _cli(*args, cwd=tmp_path)
    assert r.returncode == 2
    assert match in r.stderr
