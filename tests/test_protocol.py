"""Wire messages: exact round trips, and every decoder raising ProtocolError (only) on bad input."""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rd2oc_swarm.wire import protocol as P
from rd2oc_swarm.coverage.ledger import Ledger, LedgerDelta
from rd2oc_swarm.errors import ProtocolError

SWARM = "demo"
N_SAMPLES = 40
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

swarms = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
ids = st.integers(0, 2**31 - 1)
ticks = st.integers(0, P.MAX_TICK)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
nonneg = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False, width=64)
dims = st.integers(1, 4)


def vectors(n: int) -> st.SearchStrategy[np.ndarray]:
    return st.lists(finite, min_size=n, max_size=n).map(lambda v: np.array(v, dtype=np.float64))


@st.composite
def deltas(draw: st.DrawFn, n_samples: int = N_SAMPLES) -> LedgerDelta:
    """A real delta: a few agents' ledgers record consumption and merge into one."""
    owners = draw(st.lists(st.integers(0, 50), min_size=1, max_size=3, unique=True))
    ledger = Ledger(owners[0], np.full(n_samples, 1.0 / n_samples))
    for q in owners:
        other = Ledger(q, np.full(n_samples, 1.0 / n_samples))
        for _ in range(draw(st.integers(0, 3))):
            idx = draw(st.lists(st.integers(0, n_samples - 1), min_size=1, max_size=5, unique=True))
            amounts = draw(st.lists(st.floats(1e-9, 1e-2), min_size=len(idx), max_size=len(idx)))
            other.record(np.array(idx), np.array(amounts))
        ledger.merge(other.delta())
    return ledger.delta()


def sent_by(sender: int, delta: LedgerDelta) -> LedgerDelta:
    """``delta`` as agent ``sender`` sent it (an inbox entry's delta has its sender as origin)."""
    return LedgerDelta(delta.n_samples, delta.agents, sender, delta.held)


@st.composite
def states(draw: st.DrawFn) -> P.StateMsg:
    n = draw(dims)
    senders = draw(st.lists(ids, max_size=4, unique=True))
    return P.StateMsg(
        swarm=draw(swarms),
        id=draw(ids),
        tick=draw(ticks),
        t=draw(nonneg),
        x=draw(vectors(n)),
        v=draw(vectors(n)),
        inbox=[(s, sent_by(s, draw(deltas()))) for s in senders],
        final=draw(st.booleans()),
    )


@st.composite
def controls(draw: st.DrawFn) -> P.ControlMsg:
    sender = draw(ids)
    return P.ControlMsg(
        swarm=draw(swarms),
        id=sender,
        tick=draw(ticks),
        u=draw(vectors(draw(dims))),
        delta=sent_by(sender, draw(deltas())),
        known=draw(st.none() | nonneg),
        done=draw(st.booleans()),
        pid=draw(st.integers(0, P.MAX_PID)),
    )


plain = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | finite | st.text(max_size=10),
    lambda kids: st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=5), kids, max_size=3),
    max_leaves=10,
)


@st.composite
def setups(draw: st.DrawFn) -> P.SetupMsg:
    n, m = draw(dims), draw(st.integers(0, 6))
    return P.SetupMsg(
        swarm=draw(swarms),
        id=draw(ids),
        scenario=draw(st.dictionaries(st.text(max_size=8), plain, max_size=4)),
        samples=np.array(draw(st.lists(vectors(n), min_size=m, max_size=m))).reshape(m, n),
        beta0=np.array(draw(st.lists(nonneg, min_size=m, max_size=m))),
        alpha=draw(nonneg),
        capacity=draw(st.integers(0, 10**6)),
        tick=draw(ticks),
    )


@st.composite
def statuses(draw: st.DrawFn) -> P.StatusReply:
    agents = [
        P.AgentStatus(i, draw(st.integers(0, P.MAX_PID)), draw(st.booleans()), draw(st.integers(0, 10**9)),
                      draw(st.none() | vectors(3)))
        for i in draw(st.lists(ids, max_size=4, unique=True))
    ]  # fmt: skip
    return P.StatusReply(
        swarm=draw(swarms),
        tick=draw(ticks),
        mode=draw(st.sampled_from(P.MODES)),
        agents=agents,
        rejected_messages=draw(st.integers(0, P.MAX_COUNT)),
        misses=draw(st.integers(0, P.MAX_COUNT)),
        steps=draw(st.none() | ticks),
        run_dir=draw(st.none() | st.text(max_size=30)),
        world_pid=draw(st.integers(0, P.MAX_PID)),
    )


# ------------------------------------------------------------ equality
def same_array(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.dtype == b.dtype == np.float64 and a.shape == b.shape and a.tobytes() == b.tobytes()


def same_state(a: P.StateMsg, b: P.StateMsg) -> bool:
    return (
        (a.swarm, a.id, a.tick, a.final) == (b.swarm, b.id, b.tick, b.final)
        and struct.pack("<d", a.t) == struct.pack("<d", b.t)
        and same_array(a.x, b.x)
        and same_array(a.v, b.v)
        and [(e.sender, e.delta.to_wire()) for e in a.inbox] == [(e.sender, e.delta.to_wire()) for e in b.inbox]
    )


def same_control(a: P.ControlMsg, b: P.ControlMsg) -> bool:
    return (
        (a.swarm, a.id, a.tick, a.done, a.pid, a.rejected, a.known)
        == (b.swarm, b.id, b.tick, b.done, b.pid, b.rejected, b.known)
        and same_array(a.u, b.u)
        and a.delta.to_wire() == b.delta.to_wire()
    )


def same_setup(a: P.SetupMsg, b: P.SetupMsg) -> bool:
    return (
        (a.swarm, a.id, a.capacity, a.tick, a.scenario) == (b.swarm, b.id, b.capacity, b.tick, b.scenario)
        and struct.pack("<d", a.alpha) == struct.pack("<d", b.alpha)
        and same_array(a.samples, b.samples)
        and same_array(a.beta0, b.beta0)
    )


# ---------------------------------------------------------- round trips
@settings(max_examples=60, deadline=None)
@given(states())
def test_state_round_trips_exactly(msg: P.StateMsg) -> None:
    out = P.decode_state(P.encode_state(msg), msg.swarm, msg.id, msg.x.shape[0], N_SAMPLES)
    assert same_state(out, msg)
    assert same_state(P.decode_state(P.encode_state(msg), msg.swarm, None, None), msg)


@settings(max_examples=60, deadline=None)
@given(controls())
def test_control_round_trips_exactly(msg: P.ControlMsg) -> None:
    out = P.decode_control(P.encode_control(msg), msg.swarm, msg.id, msg.u.shape[0], msg.tick, N_SAMPLES)
    assert same_control(out, msg)


@settings(max_examples=60, deadline=None)
@given(setups())
def test_setup_round_trips_exactly(msg: P.SetupMsg) -> None:
    assert same_setup(P.decode_setup(P.encode_setup(msg), msg.swarm, msg.id, msg.n), msg)


@settings(max_examples=60, deadline=None)
@given(statuses())
def test_status_reply_round_trips(reply: P.StatusReply) -> None:
    out = P.decode_status_reply(P.encode_status_reply(reply), reply.swarm)
    assert out.as_dict() == reply.as_dict()


@settings(max_examples=40, deadline=None)
@given(swarms, ids, st.integers(1, P.MAX_ADD), st.none() | vectors(3), st.lists(ids, max_size=5), st.lists(ids, max_size=5))
def test_admin_messages_round_trip(swarm, agent_id, count, at, a, b) -> None:
    assert P.decode_setup_request(P.encode_setup_request(swarm, agent_id), swarm) == agent_id
    assert P.decode_status_request(P.encode_status_request(swarm), swarm) is None
    req = P.decode_add_request(P.encode_add_request(swarm, count, at), swarm, None if at is None else 3)
    assert req.count == count and same_array(req.at, None if at is None else np.asarray(at))
    assert P.decode_add_reply(P.encode_add_reply(swarm, a), swarm) == tuple(a)
    assert P.decode_kill_request(P.encode_kill_request(swarm, a), swarm) == tuple(a)
    assert P.decode_kill_reply(P.encode_kill_reply(swarm, a, b), swarm) == P.KillReply(tuple(a), tuple(b))
    assert P.decode_stop_reply(P.encode_stop_reply(swarm), swarm) is True
    assert P.decode_stop_request(P.encode_stop_request(swarm), swarm) is None
    assert P.decode_error(P.encode_error(swarm, "no such agent"), swarm) == "no such agent"


def test_float_arrays_keep_every_bit() -> None:
    specials = np.array([5e-324, -0.0, 1.0 + 2**-52, np.nextafter(1.0, 0.0), 1.7976931348623157e308, math.pi])
    for x in specials.reshape(-1, 3):
        msg = P.StateMsg(SWARM, 1, 0, 0.0, x, x[::-1])
        out = P.decode_state(P.encode_state(msg), SWARM, 1, 3)
        assert out.x.tobytes() == x.tobytes() and out.v.tobytes() == x[::-1].tobytes()


def test_decoded_arrays_are_read_only() -> None:
    msg = P.StateMsg(SWARM, 1, 0, 0.0, [1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    out = P.decode_state(P.encode_state(msg), SWARM, 1, 3)
    with pytest.raises(ValueError, match="read-only"):
        out.x[0] = 7.0


def test_constructor_copies_its_arrays() -> None:
    x = np.array([1.0, 2.0, 3.0])
    msg = P.StateMsg(SWARM, 1, 0, 0.0, x, x)
    x[0] = 9.0
    assert msg.x[0] == 1.0


def test_inbox_is_sorted_by_sender_and_deltas_follow() -> None:
    d = [LedgerDelta(N_SAMPLES, {}) for _ in range(3)]
    msg = P.StateMsg(SWARM, 0, 1, 0.1, [1.0, 0, 0], [0.0, 0, 0], [(7, d[0]), (2, d[1]), (5, d[2])])
    assert [e.sender for e in msg.inbox] == [2, 5, 7]
    assert msg.deltas == [d[1], d[2], d[0]]


def test_duplicate_sender_is_refused() -> None:
    d = LedgerDelta(N_SAMPLES, {})
    with pytest.raises(ProtocolError, match="two deltas from agent 4"):
        P.StateMsg(SWARM, 0, 1, 0.1, [1.0, 0, 0], [0.0, 0, 0], [(4, d), (4, d)])


# --------------------------------------------------- valid-payload maps
def base_state() -> P.StateMsg:
    ledger = Ledger(3, np.full(N_SAMPLES, 1.0 / N_SAMPLES))
    ledger.record(np.array([1, 4]), np.array([0.001, 0.002]))
    return P.StateMsg(SWARM, 2, 5, 0.5, [1.0, 0.0, 0.0], [0.0, 0.1, 0.0], [(3, ledger.delta())], False)


def base_control() -> P.ControlMsg:
    ledger = Ledger(2, np.full(N_SAMPLES, 1.0 / N_SAMPLES))
    ledger.record(np.array([0, 9]), np.array([0.001, 0.002]))
    return P.ControlMsg(SWARM, 2, 5, [0.0, 0.0, 0.3], ledger.delta(), False, 4242, known=0.003)


def base_setup() -> P.SetupMsg:
    samples = np.eye(3)
    return P.SetupMsg(SWARM, 2, {"name": "demo", "agents": 3, "dt": 0.1}, samples, np.full(3, 1 / 3), 0.05, 20, 0)


# (decoder, a valid payload) for every decoder; each decoder is called with what its receiver knows.
DECODERS: dict[str, tuple[Callable[[bytes], object], bytes]] = {
    "state": (lambda b: P.decode_state(b, SWARM, 2, 3, N_SAMPLES), P.encode_state(base_state())),
    "control": (lambda b: P.decode_control(b, SWARM, 2, 3, 5, N_SAMPLES), P.encode_control(base_control())),
    "setup": (lambda b: P.decode_setup(b, SWARM, 2, 3), P.encode_setup(base_setup())),
    "setup_request": (lambda b: P.decode_setup_request(b, SWARM), P.encode_setup_request(SWARM, 2)),
    "status_request": (lambda b: P.decode_status_request(b, SWARM), P.encode_status_request(SWARM)),
    "status_reply": (
        lambda b: P.decode_status_reply(b, SWARM),
        P.encode_status_reply(P.StatusReply(SWARM, 3, "lockstep", [P.AgentStatus(0, 10, True, 1, [1.0, 0, 0])], 2, 1, 100, "/tmp/r", 99)),
    ),
    "add_request": (lambda b: P.decode_add_request(b, SWARM, 3), P.encode_add_request(SWARM, 2, [0.0, 0.0, 1.0])),
    "add_reply": (lambda b: P.decode_add_reply(b, SWARM), P.encode_add_reply(SWARM, [4, 5])),
    "kill_request": (lambda b: P.decode_kill_request(b, SWARM), P.encode_kill_request(SWARM, [1, 2])),
    "kill_reply": (lambda b: P.decode_kill_reply(b, SWARM), P.encode_kill_reply(SWARM, [1], [2])),
    "stop_request": (lambda b: P.decode_stop_request(b, SWARM), P.encode_stop_request(SWARM)),
    "stop_reply": (lambda b: P.decode_stop_reply(b, SWARM), P.encode_stop_reply(SWARM)),
    "error": (lambda b: P.decode_error(b, SWARM), P.encode_error(SWARM, "bad")),
}
NAMES = sorted(DECODERS)


def only_protocol_error(decode: Callable[[bytes], object], payload: object) -> bool:
    """Run a decoder on untrusted input: True if it refused it with ProtocolError, False if it accepted it.

    Any other exception propagates and fails the test.
    """
    try:
        decode(payload)  # type: ignore[arg-type]
    except ProtocolError:
        return True
    return False


def paths(obj: object, prefix: tuple = ()) -> list[tuple]:
    """Every key path into a decoded message (map keys and list positions)."""
    out = []
    if isinstance(obj, dict):
        items = obj.items()
    elif isinstance(obj, list):
        items = enumerate(obj)
    else:
        return out
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(paths(v, prefix + (k,)))
    return out


def replaced(obj: object, path: tuple, value: object) -> object:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        return {k: (replaced(v, rest, value) if k == head else v) for k, v in obj.items()}
    return [replaced(v, rest, value) if i == head else v for i, v in enumerate(obj)]


def removed(obj: object, path: tuple) -> object:
    head, rest = path[0], path[1:]
    if not rest:
        return {k: v for k, v in obj.items() if k != head} if isinstance(obj, dict) else [v for i, v in enumerate(obj) if i != head]
    if isinstance(obj, dict):
        return {k: (removed(v, rest) if k == head else v) for k, v in obj.items()}
    return [removed(v, rest) if i == head else v for i, v in enumerate(obj)]


wild = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.sampled_from([math.nan, math.inf, -math.inf, 2**63, 2**64 - 1, -(2**63), -1, 0, 1e308, "<f8", "<i8", "<f4", "|O"])
    | st.text(max_size=8)
    | st.binary(max_size=40),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
    max_leaves=8,
)


def test_every_valid_payload_decodes() -> None:
    for name, (decode, payload) in DECODERS.items():
        assert not only_protocol_error(decode, payload), name


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.binary(max_size=200))
def test_random_bytes_raise_only_protocol_error(name: str, data: bytes) -> None:
    decode, _ = DECODERS[name]
    only_protocol_error(decode, data)


@pytest.mark.parametrize("name", NAMES)
def test_every_truncated_payload_is_refused(name: str) -> None:
    decode, payload = DECODERS[name]
    for end in range(1 if name == "status_request" else 0, len(payload)):
        assert only_protocol_error(decode, payload[:end]), f"{name}: prefix of {end} bytes accepted"


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.data())
def test_one_field_replaced_by_anything_raises_only_protocol_error(name: str, data: st.DataObject) -> None:
    decode, payload = DECODERS[name]
    obj = msgpack.unpackb(payload, raw=False)
    path = data.draw(st.sampled_from(paths(obj)))
    value = data.draw(wild)
    try:
        bad = msgpack.packb(replaced(obj, path, value), use_bin_type=True)
    except (OverflowError, ValueError, TypeError):
        return
    only_protocol_error(decode, bad)


#: Optional fields: a control's and a status agent's count of rejected states (absent: 0), a control's ``known``.
OPTIONAL_KEYS = ("rejected", "known")


@pytest.mark.parametrize("name", NAMES)
def test_every_missing_key_is_refused(name: str) -> None:
    decode, payload = DECODERS[name]
    obj = msgpack.unpackb(payload, raw=False)
    for path in paths(obj):
        if isinstance(path[-1], int) or (path[0] == "scenario" and len(path) > 1):
            continue  # list positions, and the scenario's own keys (opaque to the protocol)
        if path[-1] in OPTIONAL_KEYS:
            continue
        bad = msgpack.packb(removed(obj, path), use_bin_type=True)
        assert only_protocol_error(decode, bad), f"{name}: accepted without {path}"


@pytest.mark.parametrize("name", NAMES)
def test_unknown_extra_keys_are_ignored(name: str) -> None:
    decode, payload = DECODERS[name]
    obj = msgpack.unpackb(payload, raw=False)
    obj["future_field"] = {"anything": [1, 2, 3]}
    assert not only_protocol_error(decode, msgpack.packb(obj, use_bin_type=True))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize(
    ("field", "value", "match"),
    [("schema", P.SCHEMA_VERSION - 1, f"schema version {P.SCHEMA_VERSION}"),
     ("schema", P.SCHEMA_VERSION + 1, f"schema version {P.SCHEMA_VERSION}"),
     ("schema", str(P.SCHEMA_VERSION), f"schema version {P.SCHEMA_VERSION}"),
     ("swarm", "other", "expected swarm 'demo'")],
)
def test_wrong_schema_or_swarm_is_refused(name: str, field: str, value: object, match: str) -> None:
    decode, payload = DECODERS[name]
    obj = msgpack.unpackb(payload, raw=False)
    obj[field] = value
    with pytest.raises(ProtocolError, match=match):
        decode(msgpack.packb(obj, use_bin_type=True))


def test_non_bytes_payload_is_refused() -> None:
    for name, (decode, _) in DECODERS.items():
        for payload in (None, "text", 12, [1, 2]):
            with pytest.raises(ProtocolError, match="payload as bytes"):
                decode(payload)  # type: ignore[arg-type]


def test_deep_nesting_is_refused() -> None:
    for name, (decode, _) in DECODERS.items():
        assert only_protocol_error(decode, b"\x91" * 100_000 + b"\xc0"), name
        assert only_protocol_error(decode, b"\x81\xa1a" * 100_000 + b"\xc0"), name


def test_deep_scenario_is_refused() -> None:
    scenario: object = 1
    for _ in range(P.MAX_SCENARIO_DEPTH + 2):
        scenario = {"a": scenario}
    obj = msgpack.unpackb(DECODERS["setup"][1], raw=False)
    obj["scenario"] = scenario
    with pytest.raises(ProtocolError, match="nested deeper"):
        DECODERS["setup"][0](msgpack.packb(obj))


# ------------------------------------------------------- targeted checks
def state_obj() -> dict:
    return msgpack.unpackb(DECODERS["state"][1], raw=False)


def decode_state_obj(obj: dict, **kw) -> P.StateMsg:
    args = {"swarm": SWARM, "agent_id": 2, "n": 3, "n_samples": N_SAMPLES} | kw
    return P.decode_state(msgpack.packb(obj, use_bin_type=True), **args)


@pytest.mark.parametrize(
    ("path", "value", "match"),
    [
        (("tick",), -1, r"state.tick: expected an integer in \[0"),
        (("tick",), 2**64 - 1, r"state.tick: expected an integer in \[0"),
        (("tick",), 1.0, "state.tick: expected an integer, got float"),
        (("tick",), True, "state.tick: expected an integer, got bool"),
        (("t",), math.nan, "state.t: expected a finite number"),
        (("t",), math.inf, "state.t: expected a finite number"),
        (("t",), -0.5, "state.t: expected a number >= 0"),
        (("id",), 3, "state.id: expected agent 2, got 3"),
        (("id",), 2**31, r"state.id: expected an integer in \[0, 2147483647\]"),
        (("final",), 1, "state.final: expected a boolean"),
        (("x", "dtype"), "<f4", "state.x.dtype: expected '<f8'"),
        (("x", "dtype"), "|O", "state.x.dtype: expected '<f8'"),
        (("x", "shape"), [4], r"state.x: expected shape \(3,\)"),
        (("x", "shape"), [2**40], r"state.x.shape\[0\]: expected an integer in \[0"),
        (("x", "shape"), [3, 1], "state.x.shape: expected a list of 1 lengths"),
        (("x", "shape"), [-3], r"state.x.shape\[0\]: expected an integer in \[0"),
        (("x", "data"), b"\x00" * 23, "state.x.data: 23 bytes for shape"),
        (("x", "data"), struct.pack("<3d", 1.0, math.nan, 0.0), r"state.x: holds NaN or infinity \(first at index \(1,\)\)"),
        (("v", "data"), struct.pack("<3d", 1.0, 0.0, -math.inf), r"state.v: holds NaN or infinity \(first at index \(2,\)\)"),
        (("x",), [1.0, math.inf, 0.0], "state.x: holds NaN or infinity"),
        (("x",), [1.0, True, 0.0], "state.x: expected numbers, found bool"),
        (("x",), [1.0, 2.0], r"state.x: expected shape \(3,\)"),
        (("x",), "1,2,3", "state.x: expected an array map"),
        (("inbox",), {}, "state.inbox: expected keys"),
        (("inbox",), [], "state.inbox: expected a map"),
        (("inbox", "n"), N_SAMPLES + 1, f"state.inbox.n: the inbox is for {N_SAMPLES + 1} samples, this ledger has {N_SAMPLES}"),
        (("inbox", "senders", "dtype"), "<f8", r"state.inbox.senders.dtype: expected one of \['<i8'\]"),
        (("inbox", "senders", "shape"), [2, 1], "state.inbox.senders.shape: expected 3 rows"),
        (("inbox", "senders", "data"), b"\x00" * 8, "state.inbox.senders.data: 8 bytes"),
        (("inbox", "senders", "data"), struct.pack("<3q", -1, 1, 1), r"state.inbox.senders\[0, 0\]: not an agent id"),
        (("inbox", "senders", "data"), struct.pack("<3q", 1, 2, 1), "state.inbox: held counts"),
        (("inbox", "val", "data"), struct.pack("<2d", 0.001, math.nan), r"state.inbox.val\[1\]: expected finite consumed mass"),
        (("inbox", "val", "data"), struct.pack("<2d", 0.001, -1.0), r"state.inbox.val\[1\]: expected finite consumed mass"),
        (("inbox", "idx", "data"), struct.pack("<2i", 3, 3), r"state.inbox.idx\[1\]: 3 is not a sample index .* increasing"),
        (("inbox", "idx", "data"), struct.pack("<2i", 3, N_SAMPLES), rf"state.inbox.idx\[1\]: {N_SAMPLES} is not a sample index"),
        (("inbox", "stamp", "data"), struct.pack("<2q", 1, 9), r"state.inbox.stamp\[1\]: 9 is not in \(since, version\]"),
        (("inbox", "parts", "data"), struct.pack("<5q", 4, 1, 0, 2, 2), r"state.inbox.parts\[3, 0\]: complete 2 exceeds version 1"),
        (("inbox", "parts", "data"), struct.pack("<5q", 4, 1, 0, 1, 1), "state.inbox: entry counts .parts.4.. add up to 1, but there are 2"),
    ],
)
def test_bad_state_fields_are_refused_with_a_clear_message(path: tuple, value: object, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode_state_obj(replaced(state_obj(), path, value))


def test_state_accepts_lists_for_vectors() -> None:
    obj = replaced(replaced(state_obj(), ("x",), [1, 0.0, 0.0]), ("v",), [0.0, 0.1, 0.0])
    out = decode_state_obj(obj)
    assert out.x.dtype == np.float64 and out.x.tolist() == [1.0, 0.0, 0.0]


def _inbox_array(obj: dict, key: str) -> np.ndarray:
    a = obj["inbox"][key]
    return np.frombuffer(a["data"], dtype=a["dtype"]).reshape(a["shape"]).copy()


def _with_array(obj: dict, key: str, arr: np.ndarray) -> dict:
    return replaced(obj, ("inbox", key), {"dtype": obj["inbox"][key]["dtype"], "shape": list(arr.shape),
                                          "data": arr.astype(obj["inbox"][key]["dtype"]).tobytes()})


def test_state_senders_must_increase_on_the_wire() -> None:
    obj = state_obj()
    senders = _inbox_array(obj, "senders")
    two = np.concatenate([senders, senders], axis=1)
    obj = _with_array(obj, "senders", two)
    for key in ("held", "parts"):
        obj = _with_array(obj, key, np.concatenate([_inbox_array(obj, key)] * 2, axis=1))
    for key in ("idx", "val", "stamp"):
        obj = _with_array(obj, key, np.concatenate([_inbox_array(obj, key)] * 2))
    with pytest.raises(ProtocolError, match="senders must be strictly increasing"):
        decode_state_obj(obj)
    two[0, 1] += 1
    assert len(decode_state_obj(_with_array(obj, "senders", two)).inbox) == 2  # the same delta from two senders is fine


def test_state_inbox_size_is_bounded() -> None:
    obj = state_obj()
    many = np.zeros((3, P.MAX_INBOX + 1), dtype=np.int64)
    many[0] = np.arange(P.MAX_INBOX + 1)
    with pytest.raises(ProtocolError, match=rf"state.inbox.senders.shape: expected a length in \[0, {P.MAX_INBOX}\]"):
        decode_state_obj(_with_array(obj, "senders", many))


def test_a_delta_travels_as_its_senders() -> None:
    d = base_state().inbox[0].delta
    with pytest.raises(ProtocolError, match="inbox.delta.origin: a delta made by agent 3, sent as agent 4's"):
        P.InboxEntry(4, d)
    with pytest.raises(ProtocolError, match="delta.origin: a delta made by agent 3, sent as agent 2's"):
        P.ControlMsg(SWARM, 2, 5, [0.0, 0.0, 0.3], d, False, 4242)
    obj = msgpack.unpackb(P.encode_control(base_control()), raw=False)
    obj["delta"]["origin"] = 7
    with pytest.raises(ProtocolError, match="delta.origin: a delta made by agent 7, sent as agent 2.s"):
        P.decode_control(msgpack.packb(obj, use_bin_type=True), SWARM, 2, 3, n_samples=N_SAMPLES)


def test_an_empty_inbox_is_for_any_number_of_samples() -> None:
    empty = P.encode_state(P.StateMsg(swarm=SWARM, id=2, tick=1, t=0.1, x=np.array([1.0, 0, 0]), v=np.zeros(3)))
    for n_samples in (0, N_SAMPLES, None):
        assert P.decode_state(empty, SWARM, 2, 3, n_samples).inbox == ()


def test_state_without_n_samples_checks_each_delta_against_its_own_n() -> None:
    out = decode_state_obj(state_obj(), n_samples=None, agent_id=None, n=None)
    assert out.inbox[0].delta.n_samples == N_SAMPLES


@pytest.mark.parametrize(("value", "match"), [(-0.5, "control.known: expected a number >= 0"),
                                              (math.nan, "control.known: expected a finite number"),
                                              ("1", "control.known: expected a number, got str")])
def test_control_known_mass_must_be_a_finite_non_negative_number(value, match) -> None:
    obj = msgpack.unpackb(P.encode_control(base_control()), raw=False)
    obj["known"] = value
    with pytest.raises(ProtocolError, match=match):
        P.decode_control(msgpack.packb(obj, use_bin_type=True), SWARM, 2, 3, n_samples=N_SAMPLES)
    obj.pop("known")
    assert P.decode_control(msgpack.packb(obj, use_bin_type=True), SWARM, 2, 3, n_samples=N_SAMPLES).known is None


def test_control_tick_must_match_when_expected() -> None:
    payload = DECODERS["control"][1]
    with pytest.raises(ProtocolError, match="control.tick: expected tick 6, got 5"):
        P.decode_control(payload, SWARM, 2, 3, expected_tick=6)
    assert P.decode_control(payload, SWARM, 2, 3).tick == 5


def test_control_from_another_agent_is_refused() -> None:
    with pytest.raises(ProtocolError, match="control.id: expected agent 1, got 2"):
        P.decode_control(DECODERS["control"][1], SWARM, 1, 3)


def test_setup_huge_declared_shape_is_refused_without_allocating() -> None:
    obj = msgpack.unpackb(DECODERS["setup"][1], raw=False)
    obj["samples"]["shape"] = [2**40, 3]
    with pytest.raises(ProtocolError, match=r"setup.samples.shape\[0\]: expected an integer in \[0"):
        P.decode_setup(msgpack.packb(obj), SWARM, 2)
    obj["samples"]["shape"] = [P.MAX_SAMPLES + 1, 3]
    with pytest.raises(ProtocolError, match="setup.samples: expected shape"):
        P.decode_setup(msgpack.packb(obj), SWARM, 2)
    obj["samples"]["shape"] = [P.MAX_SAMPLES, 3]
    with pytest.raises(ProtocolError, match="bytes for shape"):
        P.decode_setup(msgpack.packb(obj), SWARM, 2)


def test_setup_negative_weight_is_refused() -> None:
    obj = msgpack.unpackb(DECODERS["setup"][1], raw=False)
    obj["beta0"] = [0.5, -0.1, 0.6]
    with pytest.raises(ProtocolError, match="beta0: expected weights >= 0"):
        P.decode_setup(msgpack.packb(obj), SWARM, 2)


def test_setup_scenario_with_nan_is_refused() -> None:
    obj = msgpack.unpackb(DECODERS["setup"][1], raw=False)
    obj["scenario"]["dt"] = math.nan
    with pytest.raises(ProtocolError, match="scenario.dt: expected a finite number"):
        P.decode_setup(msgpack.packb(obj), SWARM, 2)


def test_payload_size_is_bounded() -> None:
    with pytest.raises(ProtocolError, match="at most"):
        P.decode_state(b"\x00" * (P.MAX_PAYLOAD + 1), SWARM, 2, 3)


def test_status_request_may_be_empty_but_stop_may_not() -> None:
    assert P.decode_status_request(b"", SWARM) is None
    with pytest.raises(ProtocolError, match="stop"):
        P.decode_stop_request(b"", SWARM)


def test_add_request_count_is_bounded() -> None:
    obj = msgpack.unpackb(DECODERS["add_request"][1], raw=False)
    for count, match in ((0, r"count: expected an integer in \[1"), (P.MAX_ADD + 1, r"count: expected an integer in \[1")):
        obj["count"] = count
        with pytest.raises(ProtocolError, match=match):
            P.decode_add_request(msgpack.packb(obj), SWARM, 3)


# ------------------------------------------------------- constructors
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"tick": 2**70}, r"tick: expected an integer in \[0"),
        ({"tick": -1}, r"tick: expected an integer in \[0"),
        ({"t": math.inf}, "t: expected a finite number"),
        ({"t": 2**1100}, "t: .* does not fit a float64"),
        ({"id": 2**70}, r"id: expected an integer in \[0, 2147483647\]"),
        ({"swarm": "a/b"}, r"swarm: expected a swarm name matching"),
        ({"swarm": "x" * 65}, r"swarm: expected a swarm name matching"),
        ({"x": [1.0, math.nan, 0.0]}, "x: holds NaN or infinity"),
        ({"x": np.array([[1.0, 0.0, 0.0]])}, "x: expected shape"),
        ({"x": [[1.0, 0.0, 0.0]]}, "x: expected numbers, found list"),
        ({"v": [0.0, 0.0]}, r"v: expected shape \(3,\)"),
        ({"x": [], "v": []}, "x: expected at least one coordinate"),
        ({"x": np.array(["a", "b", "c"])}, "x: expected real numbers"),
        ({"final": "yes"}, "final: expected a boolean"),
        ({"inbox": [(1, {"n": 3})]}, "inbox.delta: expected a LedgerDelta"),
    ],
)
def test_state_constructor_validates(kwargs: dict, match: str) -> None:
    args = {"swarm": SWARM, "id": 0, "tick": 0, "t": 0.0, "x": [1.0, 0.0, 0.0], "v": [0.0, 0.0, 0.0]} | kwargs
    with pytest.raises(ProtocolError, match=match):
        P.StateMsg(**args)


def test_decoder_arguments_are_checked() -> None:
    payload = DECODERS["state"][1]
    with pytest.raises(ValueError, match="swarm: expected a swarm name"):
        P.decode_state(payload, "bad/swarm", 2, 3)
    with pytest.raises(ValueError, match="n: expected an ambient dimension"):
        P.decode_state(payload, SWARM, 2, 0)
    with pytest.raises(ValueError, match="n_samples: expected an integer"):
        P.decode_state(payload, SWARM, 2, 3, -1)
