"""Wire messages (schema 3): exact round trips, and every decoder refusing bad input with ProtocolError, only it.

Every decoder gets an entry in :data:`KINDS`: a valid payload with every
optional field set, a canonical re-encoding of what it decodes to, and a
check of the documented invariants of a decoded message. The fuzz tests hold
any accepted payload to that check, so a decoder cannot accept wrong input
silently: it either raises :class:`ProtocolError` or returns a message that
is valid and re-encodes to itself.
"""

from __future__ import annotations

import math
import re
import struct
import sys
from collections.abc import Callable
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from rd2oc_swarm.coverage import delta as L
from rd2oc_swarm.coverage.delta import AGENT, MAX_VERSION, SINCE, Delta, Versions, check_delta
from rd2oc_swarm.coverage.ledger import Ledger
from rd2oc_swarm.errors import ProtocolError
from rd2oc_swarm.wire import deltas as D
from rd2oc_swarm.wire import messages as M
from rd2oc_swarm.wire.keys import MAX_AGENT_ID

SWARM = "demo"
ME = 2  # the agent the base messages are for (state, setup) or from (control)
N = 3  # ambient dimension of the base messages
N_SAMPLES = 12
PROPS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FUZZ = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
F8, I8 = np.dtype("<f8"), np.dtype("<i8")


# ------------------------------------------------------------------ helpers
def f8(*values: float) -> bytes:
    return np.array(values, dtype=F8).tobytes()


def i8(*values: int) -> bytes:
    return np.array(values, dtype=I8).tobytes()


def bits(x: float) -> bytes:
    return struct.pack("<d", x)


def unpack(payload: bytes) -> object:
    return msgpack.unpackb(payload, raw=False, strict_map_key=False)


def pack(obj: object) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def paths(obj: object, prefix: tuple = ()) -> list[tuple]:
    """Every key path into a decoded msgpack object (map keys and list positions)."""
    if isinstance(obj, dict):
        items = list(obj.items())
    elif isinstance(obj, list):
        items = list(enumerate(obj))
    else:
        return []
    out = []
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
    """``obj`` without the map key at the end of ``path``."""
    head, rest = path[0], path[1:]
    if not rest:
        return {k: v for k, v in obj.items() if k != head}
    if isinstance(obj, list):
        return [removed(v, rest) if i == head else v for i, v in enumerate(obj)]
    return {k: (removed(v, rest) if k == head else v) for k, v in obj.items()}


def get(obj: object, path: tuple) -> object:
    for k in path:
        obj = obj[k]
    return obj


def with_(payload: bytes, path: tuple, value: object) -> bytes:
    return pack(replaced(unpack(payload), path, value))


def label(path: tuple) -> str:
    """``("agents", 0, "x")`` as ``agents[0].x``, how the decoders name a field."""
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else str(k))
    return out


def names(message: str, path: tuple) -> bool:
    """Whether an error message names the field at ``path`` (``$.agents[0].x``, ``state.x``, ``field `x```)."""
    text = re.escape(label(path))
    return re.search(rf"[.$]{text}(?![\w\[])|`{text}`", message) is not None


def refusal(decode: Callable[[bytes], object], payload: object) -> ProtocolError | None:
    """The ProtocolError a decoder refuses ``payload`` with, or None if it accepts it (any other exception fails)."""
    try:
        decode(payload)  # type: ignore[arg-type]
    except ProtocolError as exc:
        return exc
    return None


def depth(obj: object) -> int:
    if isinstance(obj, dict):
        return 1 + max(map(depth, obj.values()), default=0)
    if isinstance(obj, list):
        return 1 + max(map(depth, obj), default=0)
    return 0


# ----------------------------------------------------------------- invariant checks
def assert_int(v: object, lo: int, hi: int) -> None:
    assert type(v) is int and lo <= v <= hi, v


def assert_amount(v: object) -> None:
    assert type(v) is float and math.isfinite(v) and v >= 0.0, v


def assert_vector(a: np.ndarray, n: int) -> None:
    assert a.dtype == F8 and a.shape == (n,) and np.isfinite(a).all(), a
    assert not a.flags.writeable


def assert_ids(a: np.ndarray) -> None:
    assert a.dtype == I8 and a.ndim == 1, a
    if a.shape[0]:
        assert a[0] >= 0 and a[-1] <= MAX_AGENT_ID and (np.diff(a) > 0).all(), a


def assert_versions(v: Versions) -> None:
    assert_ids(v.ids)
    assert v.versions.dtype == I8 and v.versions.shape == v.ids.shape
    assert ((v.versions >= 0) & (v.versions <= MAX_VERSION)).all(), v


def assert_plain(obj: object, level: int = 0) -> None:
    """The scenario rule: plain types, string keys, finite floats, nested at most MAX_SCENARIO_DEPTH levels."""
    assert level <= M.MAX_SCENARIO_DEPTH
    if isinstance(obj, dict):
        for k, v in obj.items():
            assert type(k) is str
            assert_plain(v, level + 1)
    elif isinstance(obj, list):
        for v in obj:
            assert_plain(v, level + 1)
    else:
        assert obj is None or type(obj) in (bool, int, float, str), obj
        assert type(obj) is not float or math.isfinite(obj)


def assert_point(at: list | None) -> None:
    if at is not None:
        assert 1 <= len(at) <= M.MAX_DIM and all(type(c) is float and math.isfinite(c) for c in at), at


def same_delta(a: Delta, b: Delta) -> bool:
    return (a.parts.dtype == I8 and a.indices.dtype == I8 and a.values.dtype == F8 and a.stamps.dtype == I8
            and a.parts.reshape(-1, 5).tolist() == b.parts.reshape(-1, 5).tolist()
            and a.indices.tolist() == b.indices.tolist() and a.values.tobytes() == b.values.astype(F8).tobytes()
            and a.stamps.tolist() == b.stamps.tolist())  # fmt: skip


def same_versions(a: Versions | None, b: Versions | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a.ids.tolist() == b.ids.tolist() and a.versions.tolist() == b.versions.tolist()


def canon_state(s: M.State) -> bytes:
    return M.encode_state(SWARM, s.id, s.tick, s.t, s.x, s.v, s.final, s.heard, s.since, D.wire_delta(s.inbox), s.kept)


def check_state(s: M.State) -> None:
    assert s.id == ME
    assert_int(s.tick, 0, M.MAX_TICK)
    assert_amount(s.t)
    assert_vector(s.x, N)
    assert_vector(s.v, N)
    assert type(s.final) is bool
    assert_ids(s.heard)
    if s.since is not None:
        assert_versions(s.since)
    assert_int(s.kept, 0, MAX_VERSION)
    check_delta(s.inbox, N_SAMPLES, one_sender=False, where="inbox")
    assert canon_state(decode_state(canon_state(s))) == canon_state(s)


def canon_control(c: M.Control) -> bytes:
    return M.encode_control(SWARM, c.id, c.tick, c.u, c.delta, c.held, c.done, c.pid, c.rejected, c.known)


def check_control(c: M.Control) -> None:
    assert c.id == ME
    assert_int(c.tick, 0, M.MAX_TICK)
    assert_vector(c.u, N)
    assert type(c.done) is bool
    assert_int(c.pid, 0, M.MAX_PID)
    assert_int(c.rejected, 0, M.MAX_COUNT)
    if c.known is not None:
        assert_amount(c.known)
    assert_versions(c.held)
    check_delta(c.delta, N_SAMPLES, one_sender=True, where="delta")
    assert same_delta(D.delta_from_wire(c.wire, N_SAMPLES, True, "wire"), c.delta)
    assert canon_control(decode_control(canon_control(c))) == canon_control(c)


def check_setup(m: M.SetupMsg) -> None:
    assert type(m) is M.SetupMsg and (m.schema, m.swarm, m.id) == (M.SCHEMA_VERSION, SWARM, ME)
    assert_int(m.n, 1, M.MAX_DIM)
    assert_amount(m.alpha)
    assert_int(m.capacity, 0, M.MAX_TICK)
    assert_int(m.tick, 0, M.MAX_TICK)
    assert_plain(m.scenario)
    samples, beta0 = m.arrays()
    k = samples.shape[0]
    assert k <= M.MAX_SAMPLES and samples.shape == (k, m.n) and samples.dtype == F8 and np.isfinite(samples).all()
    assert beta0.shape == (k,) and beta0.dtype == F8 and np.isfinite(beta0).all() and (beta0 >= 0).all()
    row = m.own_row(k)
    check_delta(row, k, one_sender=True, where="row")
    assert row.n_parts <= 1 and (not row.n_parts or (row.parts[0, AGENT], row.parts[0, SINCE]) == (ME, 0))
    assert M.decode_setup(M.encode(m), SWARM, ME) == m


def check_admin(msg: object) -> None:
    """The invariants of an admin message (and a setup request), and its exact round trip."""
    assert (msg.schema, msg.swarm) == (M.SCHEMA_VERSION, SWARM)
    if isinstance(msg, M.StatusReply):
        assert_int(msg.tick, 0, M.MAX_TICK)
        assert msg.mode in M.MODES and msg.phase in M.PHASES
        for c in (msg.rejected_messages, msg.misses, msg.late_controls, msg.overruns):
            assert_int(c, 0, M.MAX_COUNT)
        assert msg.steps is None or type(msg.steps) is int and 0 <= msg.steps <= M.MAX_TICK
        assert_amount(msg.dt)
        assert type(msg.coverage) is float and 0.0 <= msg.coverage <= 1.0
        assert msg.run_dir is None or type(msg.run_dir) is str and len(msg.run_dir) <= M.MAX_STR
        assert_int(msg.world_pid, 0, M.MAX_PID)
        assert type(msg.signed) is bool
        assert len(msg.agents) <= M.MAX_AGENTS and len(msg.ledgers) <= M.MAX_AGENTS
        for a in msg.agents:
            assert_int(a.id, 0, MAX_AGENT_ID)
            assert_int(a.pid, 0, M.MAX_PID)
            assert type(a.alive) is bool
            assert_int(a.misses, 0, M.MAX_COUNT)
            assert_int(a.rejected, 0, M.MAX_COUNT)
            assert_point(a.x)
        for g in msg.ledgers:
            assert_int(g.id, 0, MAX_AGENT_ID)
            assert_amount(g.own)
            assert g.known is None or math.isfinite(g.known) and g.known >= 0
    elif isinstance(msg, M.AddRequest):
        assert_int(msg.count, 1, M.MAX_ADD)
        assert_point(msg.at)
    elif isinstance(msg, (M.AddReply, M.KillRequest, M.KillReply)):
        lists = [msg.killed, msg.unknown] if isinstance(msg, M.KillReply) else [msg.ids]
        for ids in lists:
            assert len(ids) <= M.MAX_AGENTS
            for i in ids:
                assert_int(i, 0, MAX_AGENT_ID)
        assert not isinstance(msg, M.KillRequest) or len(msg.ids) >= 1
    elif isinstance(msg, M.StopReply):
        assert type(msg.stopping) is bool
    elif isinstance(msg, M.ErrorReply):
        assert type(msg.error) is str and len(msg.error) <= M.MAX_STR
    elif isinstance(msg, M.SetupRequest):
        assert_int(msg.id, 0, MAX_AGENT_ID)
    else:
        assert type(msg) in (M.StatusRequest, M.StopRequest), msg
    assert M.decode(M.encode(msg), type(msg), SWARM, "again") == msg


# ------------------------------------------------------------------ base messages
def _ledger(owner: int, steps: list[tuple[list[int], list[float]]]) -> Ledger:
    led = Ledger(owner, np.full(N_SAMPLES, 1.0))
    for idx, amt in steps:
        led.record(np.array(idx), np.array(amt))
    return led


LED3 = _ledger(3, [([1, 4], [0.01, 0.02]), ([4, 7], [0.01, 0.03])])
LED5 = _ledger(5, [([0, 11], [0.5, 0.25])])
LED_ME = _ledger(ME, [([0, 9], [0.001, 0.002])])
LED_ME.merge(LED3.delta())
BASE_INBOX = [LED3.delta(), LED5.delta()]
BASE_SINCE = Versions.of({ME: 1, 3: 1})
BASE_X, BASE_V, BASE_U = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.1, 0.0]), np.array([0.0, 0.0, 0.3])
BASE_SAMPLES = np.linspace(-1.0, 1.0, N_SAMPLES * N).reshape(N_SAMPLES, N)
BASE_BETA0 = np.full(N_SAMPLES, 1.0 / N_SAMPLES)
BASE_SCENARIO = {"name": "demo", "agents": 3, "dt": 0.1, "nested": {"a": [1, 2.5, None, True]}}

STATE = M.encode_state(
    SWARM,
    ME,
    5,
    0.5,
    BASE_X,
    BASE_V,
    True,
    [3, 5],
    BASE_SINCE,
    D.join_wire([D.wire_delta(d) for d in BASE_INBOX]),
    kept=1,
)
CONTROL = M.encode_control(SWARM, ME, 5, BASE_U, LED_ME.delta(), LED_ME.held(), True, 4242, rejected=7, known=0.25)
BASE_ROW = _ledger(ME, [([0, 9], [0.001, 0.002]), ([9], [0.001])]).delta()
SETUP = M.encode(M.setup_message(SWARM, ME, BASE_SCENARIO, BASE_SAMPLES, BASE_BETA0, 0.05, 20, 4, BASE_ROW))
STATUS = M.StatusReply(
    swarm=SWARM, tick=3, mode="lockstep", phase="finishing",
    agents=[M.AgentStatus(id=0, pid=10, alive=True, misses=1, x=[1.0, 0.0, 0.0], rejected=2),
            M.AgentStatus(id=4, pid=11, alive=False, misses=0, x=[0.0, 1.0, 0.0], rejected=0)],
    rejected_messages=2, misses=1, late_controls=3, overruns=4, steps=100, dt=0.1, run_dir="/tmp/run", world_pid=99,
    signed=True, coverage=0.25, ledgers=[M.LedgerStatus(id=0, own=0.1, known=0.2), M.LedgerStatus(id=4, own=0.0, known=0.1)],
)  # fmt: skip


def decode_state(b: bytes) -> M.State:
    return M.decode_state(b, SWARM, ME, N, N_SAMPLES)


def decode_control(b: bytes) -> M.Control:
    return M.decode_control(b, SWARM, ME, N, N_SAMPLES)


@dataclass(frozen=True)
class Kind:
    decode: Callable[[bytes], object]
    payload: bytes
    canon: Callable[[object], bytes]
    check: Callable[[object], None]
    #: Fields that must be present (a list's elements: ``agents.id``); the others are optional.
    required: frozenset[str]
    #: Fields that may be nil.
    nullable: frozenset[str] = frozenset()


def _admin_kind(name: str, msg: object, *required: str, nullable: tuple[str, ...] = ()) -> Kind:
    """An admin message's entry: decoded by :func:`messages.decode`, its errors named ``name``."""
    return Kind(
        lambda b: M.decode(b, type(msg), SWARM, name),
        M.encode(msg),
        M.encode,
        check_admin,
        frozenset({"schema", "swarm", *required}),
        frozenset(nullable),
    )


KINDS: dict[str, Kind] = {
    "state": Kind(decode_state, STATE, canon_state, check_state,
                  frozenset({"schema", "swarm", "id", "tick", "t", "x", "v"}), frozenset({"since"})),
    "control": Kind(decode_control, CONTROL, canon_control, check_control,
                    frozenset({"schema", "swarm", "id", "tick", "u"}), frozenset({"known"})),
    "setup": Kind(lambda b: M.decode_setup(b, SWARM, ME), SETUP, M.encode, check_setup,
                  frozenset({"schema", "swarm", "id", "scenario", "n", "samples", "beta0", "alpha", "capacity"})),
    "setup_request": Kind(lambda b: M.decode_setup_request(b, SWARM),
                          M.encode(M.SetupRequest(swarm=SWARM, id=ME, run="0123456789abcdef0123456789abcdef")),
                          M.encode, check_admin, frozenset({"schema", "swarm", "id"})),
    "status_request": _admin_kind("status_request", M.StatusRequest(swarm=SWARM)),
    "status_reply": _admin_kind("status_reply", STATUS, "tick", "mode", "agents.id", "ledgers.id", "ledgers.own",
                                nullable=("steps", "run_dir", "agents.x", "ledgers.known")),
    "add_request": _admin_kind("add_request", M.AddRequest(swarm=SWARM, count=2, at=[0.0, 0.0, 1.0]), nullable=("at",)),
    "add_reply": _admin_kind("add_reply", M.AddReply(swarm=SWARM, ids=[4, 5]), "ids"),
    "kill_request": _admin_kind("kill_request", M.KillRequest(swarm=SWARM, ids=[1, 2]), "ids"),
    "kill_reply": _admin_kind("kill_reply", M.KillReply(swarm=SWARM, killed=[1], unknown=[2])),
    "stop_request": _admin_kind("stop_request", M.StopRequest(swarm=SWARM)),
    "stop_reply": _admin_kind("stop_reply", M.StopReply(swarm=SWARM, stopping=False)),
    "error": _admin_kind("error", M.ErrorReply(swarm=SWARM, error="no such agent"), "error"),
}  # fmt: skip
NAMES = sorted(KINDS)
WITH_ID = ("state", "control", "setup")  # decoders told which agent the message must be for or from


def field(path: tuple) -> str:
    """``("agents", 0, "x")`` as ``agents.x`` (list positions dropped), the form of :attr:`Kind.required`."""
    return ".".join(k for k in path if isinstance(k, str))


def outcome(name: str, payload: object) -> bool:
    """Decode untrusted input: True if refused with ProtocolError, else the decoded message passes every check."""
    kind = KINDS[name]
    try:
        msg = kind.decode(payload)  # type: ignore[arg-type]
    except ProtocolError:
        return True
    kind.check(msg)
    assert kind.canon(kind.decode(kind.canon(msg))) == kind.canon(msg)
    return False


# ------------------------------------------------------------------ strategies
swarms = st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True)
agent_ids = st.integers(0, MAX_AGENT_ID)
ticks = st.integers(0, M.MAX_TICK)
finite = st.floats(allow_nan=False, allow_infinity=False)
amounts = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
counts = st.integers(0, M.MAX_COUNT)
pids = st.integers(0, M.MAX_PID)


def vectors(n: int) -> st.SearchStrategy[np.ndarray]:
    return st.lists(finite, min_size=n, max_size=n).map(lambda v: np.array(v, dtype=np.float64))


versions = st.dictionaries(agent_ids, st.integers(0, MAX_VERSION), max_size=4).map(Versions.of)


@st.composite
def sent_deltas(draw: st.DrawFn, owner: int | None = None) -> tuple[Delta, Versions]:
    """What one agent sends: the delta of its ledger (which recorded, and merged others' deltas) and its report."""
    me = draw(agent_ids) if owner is None else owner
    led = Ledger(me, np.full(N_SAMPLES, 1.0))
    others = [q for q in draw(st.lists(st.integers(0, 60), max_size=3, unique=True)) if q != me]
    for q in [*others, me]:
        src = led if q == me else Ledger(q, np.full(N_SAMPLES, 1.0))
        for _ in range(draw(st.integers(0, 3))):
            idx = draw(st.lists(st.integers(0, N_SAMPLES - 1), min_size=1, max_size=4, unique=True))
            amt = draw(st.lists(st.floats(1e-6, 0.1), min_size=len(idx), max_size=len(idx)))
            src.record(np.array(idx), np.array(amt))
        if src is not led:
            led.merge(src.delta())
    since = draw(st.none() | st.dictionaries(st.sampled_from([*others, me]), st.integers(0, 3), max_size=3))
    return led.delta(since), led.held()


plain = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | finite | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=5), kids, max_size=3),
    max_leaves=10,
)
points = st.none() | st.lists(finite, min_size=1, max_size=4)

wild = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=40) | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=8))
    | st.sampled_from([math.nan, math.inf, -math.inf, -0.0, -1, 2**63, 2**64 - 1, M.SCHEMA_VERSION, SWARM, "lockstep"]),
    lambda kids: st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4),
    max_leaves=8,
)  # fmt: skip


WORD_VALUES = [f8(v) for v in (math.nan, math.inf, -math.inf, -1.0, -0.0, 0.0, 0.5, 1e308)] + [
    i8(v) for v in (-1, 0, 1, 2, 3, 4, 5, N_SAMPLES - 1, N_SAMPLES, MAX_AGENT_ID + 1, MAX_VERSION + 1, 2**63 - 1)
]


def words(raw: bytes) -> st.SearchStrategy[bytes]:
    """``raw`` (an array) with one 8-byte element replaced by a special float or int, or two elements swapped."""
    n = len(raw) // 8
    if not n:
        return st.just(raw)

    def swap(ij: tuple[int, int]) -> bytes:
        w = [raw[8 * k : 8 * k + 8] for k in range(n)]
        w[ij[0]], w[ij[1]] = w[ij[1]], w[ij[0]]
        return b"".join(w) + raw[8 * n :]

    one = st.tuples(st.integers(0, n - 1), st.sampled_from(WORD_VALUES)).map(
        lambda e: raw[: 8 * e[0]] + e[1] + raw[8 * e[0] + 8 :]
    )
    return one | st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)).map(swap)


def like(value: object) -> st.SearchStrategy:
    """A value of the same msgpack type as ``value``, drawn to reach the decoders' range and array rules."""
    if isinstance(value, bool):
        return st.booleans()
    if isinstance(value, int):
        edges = [
            -1,
            0,
            1,
            2,
            3,
            5,
            M.MAX_TICK,
            M.MAX_TICK + 1,
            M.MAX_PID,
            M.MAX_PID + 1,
            2**63 - 1,
            2**64 - 1,
            -(2**63),
        ]
        return st.sampled_from(edges) | st.integers(-(2**63), 2**64 - 1)
    if isinstance(value, float):
        return st.sampled_from([math.nan, math.inf, -math.inf, -1.0, -0.0, 1.5, 1e308, 5e-324]) | st.floats()
    if isinstance(value, str):
        return st.text(max_size=10) | st.sampled_from([*M.MODES, *M.PHASES, SWARM, "other"])
    if isinstance(value, bytes):
        floats = st.lists(st.floats() | st.sampled_from([0.0, 0.5, 1.0]), max_size=2 * N_SAMPLES)
        ints = st.lists(st.sampled_from([-1, 0, 1, 2, 3, 5, N_SAMPLES, MAX_VERSION + 1]) | st.integers(-(2**63), 2**63 - 1),
                        max_size=12)  # fmt: skip
        edited = st.tuples(st.integers(0, max(len(value) - 1, 0)), st.integers(0, 255), st.sampled_from([0, 1, 7, 8])).map(
            lambda e: (value[: e[0]] + bytes([e[1]]) + value[e[0] + 1 :]) if value and e[2] == 0
            else value[: max(len(value) - e[2], 0)] if e[2] == 1 else value + b"\x00" * e[2])  # fmt: skip
        return (
            st.binary(max_size=64) | floats.map(lambda v: f8(*v)) | ints.map(lambda v: i8(*v)) | edited | words(value)
        )
    if isinstance(value, list):
        return (st.lists(wild, max_size=4) | st.just([]) | st.lists(st.floats(), min_size=1, max_size=4)
                | st.tuples(st.integers(0, max(len(value) - 1, 0)), st.sampled_from([math.nan, math.inf, -1, 2**31])).map(
                    lambda e: [e[1] if i == e[0] else v for i, v in enumerate(value)]))  # fmt: skip
    return wild


# ------------------------------------------------------------------ round trips
@PROPS
@given(swarms, agent_ids, ticks, amounts, st.integers(1, 4), st.booleans(), st.lists(agent_ids, max_size=4, unique=True),
       st.data())  # fmt: skip
def test_state_round_trips_exactly(swarm, agent, tick, t, n, final, heard, data) -> None:
    heard = sorted(heard)
    x, v = data.draw(vectors(n)), data.draw(vectors(n))
    since = data.draw(versions) if heard else None
    deltas = [data.draw(sent_deltas())[0] for _ in range(data.draw(st.integers(0, 3)))]
    payload = M.encode_state(
        swarm, agent, tick, t, x, v, final, heard, since, D.join_wire([D.wire_delta(d) for d in deltas])
    )
    for want in (agent, None):
        s = M.decode_state(payload, swarm, want, n, N_SAMPLES)
        assert (s.id, s.tick, s.final, bits(s.t)) == (agent, tick, final, bits(t))
        assert s.x.dtype == s.v.dtype == F8 and s.x.tobytes() == x.tobytes() and s.v.tobytes() == v.tobytes()
        assert s.heard.tolist() == heard and same_versions(s.since, since)
        assert same_delta(s.inbox, L.join(deltas))
        assert (
            M.encode_state(swarm, s.id, s.tick, s.t, s.x, s.v, s.final, s.heard, s.since, D.wire_delta(s.inbox))
            == payload
        )


@PROPS
@given(swarms, agent_ids, ticks, st.integers(1, 4), st.booleans(), pids, counts, st.none() | amounts, st.data())
def test_control_round_trips_exactly(swarm, agent, tick, n, done, pid, rejected, known, data) -> None:
    u = data.draw(vectors(n))
    delta, held = data.draw(sent_deltas(owner=agent))
    payload = M.encode_control(swarm, agent, tick, u, delta, held, done, pid, rejected, known)
    for want in (agent, None):
        c = M.decode_control(payload, swarm, want, n, N_SAMPLES)
        assert (c.id, c.tick, c.done, c.pid, c.rejected) == (agent, tick, done, pid, rejected)
        assert (c.known is None) == (known is None) and (known is None or bits(c.known) == bits(known))
        assert c.u.tobytes() == u.tobytes() and same_versions(c.held, held) and same_delta(c.delta, delta)
        assert c.wire == D.wire_delta(delta)
        assert (
            M.encode_control(swarm, c.id, c.tick, c.u, c.delta, c.held, c.done, c.pid, c.rejected, c.known) == payload
        )


@PROPS
@given(swarms, agent_ids, st.dictionaries(st.text(max_size=8), plain, max_size=4), st.integers(1, 4), st.integers(0, 6),
       amounts, st.integers(0, M.MAX_TICK), ticks, st.data())  # fmt: skip
def test_setup_round_trips_exactly(swarm, agent, scenario, n, k, alpha, capacity, tick, data) -> None:
    assume(depth(scenario) <= M.MAX_SCENARIO_DEPTH)
    samples = np.array(data.draw(st.lists(vectors(n), min_size=k, max_size=k))).reshape(k, n)
    beta0 = np.array(data.draw(st.lists(amounts, min_size=k, max_size=k)), dtype=np.float64)
    msg = M.setup_message(swarm, agent, scenario, samples, beta0, alpha, capacity, tick)
    payload = M.encode(msg)
    out = M.decode_setup(payload, swarm, agent)
    assert out == msg and M.encode(out) == payload and bits(out.alpha) == bits(alpha)
    assert (out.id, out.n, out.capacity, out.tick) == (agent, n, capacity, tick)
    s, b = out.arrays()
    assert s.shape == (k, n) and s.tobytes() == samples.tobytes() and b.tobytes() == beta0.tobytes()
    assert M.decode_setup(payload, swarm, None) == msg


@st.composite
def status_replies(draw: st.DrawFn) -> M.StatusReply:
    agents = [M.AgentStatus(id=i, pid=draw(pids), alive=draw(st.booleans()), misses=draw(counts), x=draw(points),
                            rejected=draw(counts))
              for i in sorted(draw(st.lists(agent_ids, max_size=4, unique=True)))]  # fmt: skip
    ledgers = [M.LedgerStatus(id=i, own=draw(amounts), known=draw(st.none() | amounts))
               for i in sorted(draw(st.lists(agent_ids, max_size=4, unique=True)))]  # fmt: skip
    return M.StatusReply(
        swarm=draw(swarms), tick=draw(ticks), mode=draw(st.sampled_from(M.MODES)), phase=draw(st.sampled_from(M.PHASES)),
        agents=agents, rejected_messages=draw(counts), misses=draw(counts), late_controls=draw(counts),
        overruns=draw(counts), steps=draw(st.none() | ticks), dt=draw(amounts),
        run_dir=draw(st.none() | st.text(max_size=40)), world_pid=draw(pids), signed=draw(st.booleans()),
        coverage=draw(st.floats(0.0, 1.0)), ledgers=ledgers,
    )  # fmt: skip


@PROPS
@given(status_replies())
def test_status_reply_round_trips_exactly(reply: M.StatusReply) -> None:
    payload = M.encode(reply)
    out = M.decode(payload, M.StatusReply, reply.swarm, "status")
    assert out == reply and M.encode(out) == payload
    assert [bits(c) for a in out.agents for c in a.x or ()] == [bits(c) for a in reply.agents for c in a.x or ()]


id_lists = st.lists(agent_ids, max_size=5)
admin_messages = st.one_of(
    st.builds(M.StatusRequest, swarm=swarms),
    st.builds(M.SetupRequest, swarm=swarms, id=agent_ids, run=st.sampled_from(["", "0" * 32, "deadbeef"])),
    st.builds(M.AddRequest, swarm=swarms, count=st.integers(1, M.MAX_ADD), at=points),
    st.builds(M.AddReply, swarm=swarms, ids=id_lists),
    st.builds(M.KillRequest, swarm=swarms, ids=st.lists(agent_ids, min_size=1, max_size=5)),
    st.builds(M.KillReply, swarm=swarms, killed=id_lists, unknown=id_lists),
    st.builds(M.StopRequest, swarm=swarms),
    st.builds(M.StopReply, swarm=swarms, stopping=st.booleans()),
    st.builds(M.ErrorReply, swarm=swarms, error=st.text(max_size=50)),
)


@settings(max_examples=80, deadline=None)
@given(admin_messages)
def test_setup_request_and_admin_messages_round_trip_exactly(msg) -> None:
    payload = M.encode(msg)
    out = M.decode(payload, type(msg), msg.swarm, "msg")
    assert out == msg and type(out) is type(msg) and M.encode(out) == payload
    if isinstance(msg, M.SetupRequest):
        assert M.decode_setup_request(payload, msg.swarm) == msg


@PROPS
@given(swarms, st.text(max_size=3 * M.MAX_STR // 2))
def test_error_reply_carries_its_message_cut_to_max_str(swarm, text) -> None:
    out = M.decode(M.error_reply(swarm, text), M.ErrorReply, swarm, "error")
    assert out.error == text[: M.MAX_STR] and out.swarm == swarm


SPECIALS = [5e-324, -0.0, 2.2250738585072014e-308, 1.0 + 2**-52, float(np.nextafter(1.0, 0.0)), sys.float_info.max,
            -sys.float_info.max, math.pi, 1e-300, -1 / 3]  # fmt: skip


def test_float64_values_round_trip_bit_exactly() -> None:
    values = np.array(SPECIALS)
    nonneg = np.abs(values)
    n = len(SPECIALS)
    s = M.decode_state(M.encode_state(SWARM, 1, 0, 5e-324, values, values[::-1], False, [], None, D.EMPTY_DELTA),
                       SWARM, 1, n, 0)  # fmt: skip
    assert s.x.tobytes() == values.tobytes() and s.v.tobytes() == values[::-1].tobytes() and bits(s.t) == bits(5e-324)
    c = M.decode_control(M.encode_control(SWARM, 1, 0, values, L.Delta.empty(), Versions.of({}), False, 0, known=-0.0),
                         SWARM, 1, n, 0)  # fmt: skip
    assert c.u.tobytes() == values.tobytes() and bits(c.known) == bits(-0.0)
    msg = M.decode_setup(M.encode(M.setup_message(SWARM, 1, {"v": SPECIALS}, values.reshape(-1, 2), nonneg[: n // 2],
                                                  sys.float_info.max, 1, 0)), SWARM, 1)  # fmt: skip
    samples, beta0 = msg.arrays()
    assert samples.tobytes() == values.tobytes() and beta0.tobytes() == nonneg[: n // 2].tobytes()
    assert [bits(v) for v in msg.scenario["v"]] == [bits(v) for v in SPECIALS]
    assert bits(msg.alpha) == bits(sys.float_info.max)


def test_decoded_arrays_are_read_only() -> None:
    s, c = decode_state(STATE), decode_control(CONTROL)
    for arr in (s.x, s.v, s.heard, s.inbox.parts, s.inbox.values, c.u, c.delta.indices, c.held.ids):
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 7


# ------------------------------------------------------------------ joining deltas
@PROPS
@given(st.lists(sent_deltas(), max_size=4))
def test_join_wire_decodes_to_the_ledger_join_and_merges_the_same(sent) -> None:
    deltas = [d for d, _ in sent]
    joined = D.join_wire([D.wire_delta(d) for d in deltas])
    got = D.delta_from_wire(joined, N_SAMPLES, one_sender=False, name="inbox")
    want = L.join(deltas)
    assert same_delta(got, want) and got.n_parts == sum(d.n_parts for d in deltas)
    one, each = Ledger(10**9, np.full(N_SAMPLES, 1.0)), Ledger(10**9, np.full(N_SAMPLES, 1.0))
    one.merge(got)
    for d in deltas:
        each.merge(d)
    assert one.versions() == each.versions() and one.known_agents == each.known_agents
    for q in one.known_agents:  # the very same entries, bit for bit
        assert one.consumed(q).tobytes() == each.consumed(q).tobytes() and (one.stamps(q) == each.stamps(q)).all()
    assert one.belief().tobytes() == each.belief().tobytes()


def test_one_sender_refuses_a_delta_that_names_an_agent_twice() -> None:
    w = D.wire_delta(LED3.delta())
    twice = D.join_wire([w, w])
    assert D.delta_from_wire(twice, N_SAMPLES, one_sender=False, name="inbox").n_parts == 2
    with pytest.raises(ProtocolError, match=r"^control\.delta\.parts\[1\]\.agent: agents must be strictly increasing"):
        D.delta_from_wire(twice, N_SAMPLES, one_sender=True, name="control.delta")
    down = D.join_wire([D.wire_delta(LED5.delta()), w])  # 5 then 3
    with pytest.raises(ProtocolError, match=r"parts\[1\]\.agent: agents must be strictly increasing, got 5 then 3"):
        D.delta_from_wire(down, N_SAMPLES, one_sender=True, name="d")
    ctl = unpack(CONTROL)
    ctl["delta"] = {"parts": twice.parts, "idx": twice.idx, "val": twice.val, "stamp": twice.stamp}
    with pytest.raises(ProtocolError, match=r"control\.delta\.parts\[1\]\.agent"):
        decode_control(pack(ctl))
    state = unpack(STATE)
    state["inbox"] = ctl["delta"]
    assert decode_state(pack(state)).inbox.parts[:, L.AGENT].tolist() == [3, 3]  # an inbox may name an agent twice


def test_join_wire_of_none_or_one_delta() -> None:
    assert D.join_wire([]) == D.EMPTY_DELTA
    assert D.delta_from_wire(D.join_wire([]), 0, one_sender=True, name="d").n_parts == 0
    w = D.wire_delta(LED3.delta())
    assert D.join_wire([w]) is w


# ------------------------------------------------------------------ every decoder, generically
@pytest.mark.parametrize("name", NAMES)
def test_the_base_payload_decodes_and_satisfies_the_checks(name: str) -> None:
    assert not outcome(name, KINDS[name].payload)
    assert not outcome(name, bytearray(KINDS[name].payload)) and not outcome(name, memoryview(KINDS[name].payload))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("value", [M.SCHEMA_VERSION - 1, M.SCHEMA_VERSION + 1, 0, -1, str(M.SCHEMA_VERSION),
                                   float(M.SCHEMA_VERSION), True, None, b"\x03"])  # fmt: skip
def test_a_wrong_schema_is_refused(name: str, value: object) -> None:
    exc = refusal(KINDS[name].decode, with_(KINDS[name].payload, ("schema",), value))
    assert exc is not None and names(str(exc), ("schema",)), exc


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("key", ["schema", "swarm"])
def test_a_missing_schema_or_swarm_is_refused(name: str, key: str) -> None:
    exc = refusal(KINDS[name].decode, pack(removed(unpack(KINDS[name].payload), (key,))))
    assert exc is not None and f"missing required field `{key}`" in str(exc), exc


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("value", ["other", "demo2", "Demo", "", 5, b"demo", None])
def test_another_swarm_is_refused(name: str, value: object) -> None:
    exc = refusal(KINDS[name].decode, with_(KINDS[name].payload, ("swarm",), value))
    assert exc is not None and names(str(exc), ("swarm",)), exc
    if isinstance(value, str):
        assert f"swarm: expected 'demo', got {value!r}" in str(exc)


@pytest.mark.parametrize("name", WITH_ID)
def test_a_message_for_another_agent_is_refused(name: str) -> None:
    with pytest.raises(ProtocolError, match=rf"^{name}\.id: expected agent {ME}, got {ME + 1}$"):
        KINDS[name].decode(with_(KINDS[name].payload, ("id",), ME + 1))


def _fields(name: str) -> list[tuple]:
    """Every field path of a base payload except inside the scenario (opaque to the protocol)."""
    return [p for p in paths(unpack(KINDS[name].payload)) if not (p[0] == "scenario" and len(p) > 1)]


@pytest.mark.parametrize("name", NAMES)
def test_every_required_field_is_required_and_every_other_optional(name: str) -> None:
    kind = KINDS[name]
    obj = unpack(kind.payload)
    seen = set()
    for path in _fields(name):
        if isinstance(path[-1], int) or path[0] in ("since", "inbox", "held", "delta", "row") and len(path) > 1:
            continue  # list elements; the halves of an array pair, which the value tests cover
        seen.add(field(path))
        exc = refusal(kind.decode, pack(removed(obj, path)))
        if field(path) in kind.required:
            assert exc is not None and f"missing required field `{path[-1]}`" in str(exc), (path, exc)
            if len(path) > 1:
                assert f"`$.{label(path[:-1])}`" in str(exc)
        else:
            assert exc is None, (path, exc)
            kind.check(kind.decode(pack(removed(obj, path))))
    assert kind.required <= seen  # the base payload has every required field


WRONG_TYPES: dict[type, list] = {
    bool: ["no", "yes", "false", 1, 0, 1.0, b"\x01", [], {}, None],
    int: ["1", 1.5, 2.0, True, b"\x01", [1], {}, None],
    float: ["0.5", "nan", True, b"\x00" * 8, [0.5], {}, None],
    bytes: [5, "x" * 8, [0.0], {}, True, 0.5, None],
    str: [5, b"demo", True, 1.5, [], {}, None],
    list: ["x", 5, {}, b"", True, None],
    dict: [[], "x", 5, b"", True, None],
}


@pytest.mark.parametrize("name", NAMES)
def test_a_value_of_the_wrong_type_is_refused_in_every_field(name: str) -> None:
    kind = KINDS[name]
    obj = unpack(kind.payload)
    tried = 0
    for path in _fields(name):
        current = get(obj, path)
        for value in WRONG_TYPES[type(current)]:
            if value is None and field(path) in kind.nullable:
                continue
            exc = refusal(kind.decode, pack(replaced(obj, path, value)))
            assert exc is not None, f"{name}: {label(path)} = {value!r} accepted"
            assert names(str(exc), path), (path, value, str(exc))
            tried += 1
    assert tried >= 5 * len(_fields(name))


@pytest.mark.parametrize("value", ["no", "yes", "", 0, 1, None, [True]])
def test_done_and_final_must_be_booleans(value: object) -> None:
    with pytest.raises(ProtocolError, match=r"Expected `bool`, got `\w+` - at `\$\.done`"):
        decode_control(with_(CONTROL, ("done",), value))
    with pytest.raises(ProtocolError, match=r"Expected `bool`, got `\w+` - at `\$\.final`"):
        decode_state(with_(STATE, ("final",), value))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("value", [[1, 2], 5, "text", None, b"bytes", 1.5, True, msgpack.ExtType(1, b"x")])
def test_a_msgpack_value_that_is_not_a_map_is_refused(name: str, value: object) -> None:
    with pytest.raises(ProtocolError, match=r"Expected `object`, got `\w+`"):
        KINDS[name].decode(pack(value))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("payload", [b"\xc1", b"\x81", b"\x82\xa6schema\x03", b"\xdf\xff\xff\xff\xff", b"\x8f"])
def test_bytes_that_are_not_msgpack_are_refused(name: str, payload: bytes) -> None:
    with pytest.raises(ProtocolError, match=r"not a msgpack map"):
        KINDS[name].decode(payload)


@pytest.mark.parametrize("name", NAMES)
def test_every_truncated_or_extended_payload_is_refused(name: str) -> None:
    kind = KINDS[name]
    for end in range(1 if name == "status_request" else 0, len(kind.payload)):
        assert refusal(kind.decode, kind.payload[:end]) is not None, f"{name}: the first {end} bytes accepted"
    for tail in (b"\x00", b"\xc0", kind.payload):
        assert "trailing characters" in str(refusal(kind.decode, kind.payload + tail))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("payload", [None, "text", 12, [1, 2], {"schema": 3}])
def test_a_payload_that_is_not_bytes_is_refused(name: str, payload: object) -> None:
    with pytest.raises(ProtocolError, match=r"expected bytes, got \w+"):
        KINDS[name].decode(payload)  # type: ignore[arg-type]


BIG = b"\x80" + bytes(M.MAX_PAYLOAD)  # one byte above the limit


@pytest.mark.parametrize("name", NAMES)
def test_a_payload_above_max_payload_is_refused(name: str) -> None:
    with pytest.raises(ProtocolError, match=rf"{M.MAX_PAYLOAD + 1} bytes, more than {M.MAX_PAYLOAD}"):
        KINDS[name].decode(BIG)


@pytest.mark.parametrize("name", NAMES)
def test_deep_nesting_is_refused(name: str) -> None:
    kind = KINDS[name]
    obj = unpack(kind.payload)
    head = pack({k: obj[k] for k in ("schema", "swarm")})
    key = "scenario" if name == "setup" else "future_field"
    for deep in (b"\x91" * 100_000 + b"\xc0", b"\x81\xa1a" * 100_000 + b"\xc0"):
        assert refusal(kind.decode, deep) is not None
        nested = bytes([head[0] + 1]) + head[1:] + pack(key) + deep  # {"schema", "swarm", key: [[[...]]]}
        assert str(refusal(kind.decode, nested)).endswith(": nested too deeply")


@pytest.mark.parametrize("name", NAMES)
def test_unknown_extra_keys_are_ignored(name: str) -> None:
    kind = KINDS[name]
    obj = unpack(kind.payload)
    obj["future_field"] = {"anything": [1, 2.5, None], "deeper": {"x": b"\x00"}}
    assert kind.canon(kind.decode(pack(obj))) == kind.canon(kind.decode(kind.payload))


# ------------------------------------------------------------------ values out of range, bad arrays
def _inbox(**change) -> dict:
    """The base state's inbox (two parts: agent 3 with 3 entries, agent 5 with 2) as arrays, ``change`` applied."""
    w = unpack(STATE)["inbox"]
    arrays = {"parts": np.frombuffer(w["parts"], I8).reshape(-1, 5).copy(), "idx": np.frombuffer(w["idx"], I8).copy(),
              "val": np.frombuffer(w["val"], F8).copy(), "stamp": np.frombuffer(w["stamp"], I8).copy()}  # fmt: skip
    for k, fn in change.items():
        arrays[k] = fn(arrays[k])
    return {k: v.tobytes() for k, v in arrays.items()}


def _set(where, value):
    def fn(a):
        a[where] = value
        return a

    return fn


OUT_OF_RANGE = [
    ("setup_request", ("run",), "Run-1", r"^setup request: Expected `str` matching regex .* - at `\$\.run`$"),
    ("setup_request", ("run",), "a" * 33, r"^setup request: Expected `str` matching regex .* - at `\$\.run`$"),
    ("state", ("kept",), -1, r"^state: Expected `int` >= 0 - at `\$\.kept`$"),
    # state
    ("state", ("tick",), -1, r"^state: Expected `int` >= 0 - at `\$\.tick`$"),
    ("state", ("tick",), M.MAX_TICK + 1, rf"Expected `int` <= {M.MAX_TICK} - at `\$\.tick`"),
    ("state", ("tick",), 2**64 - 1, r"at `\$\.tick`"),
    ("state", ("t",), math.nan, r"at `\$\.t`"),
    ("state", ("t",), math.inf, r"at `\$\.t`"),
    ("state", ("t",), -math.inf, r"at `\$\.t`"),
    ("state", ("t",), -0.5, r"Expected `float` >= 0.0 - at `\$\.t`"),
    ("state", ("id",), -1, r"at `\$\.id`"),
    ("state", ("id",), MAX_AGENT_ID + 1, rf"Expected `int` <= {MAX_AGENT_ID} - at `\$\.id`"),
    ("state", ("x",), b"\x00" * 23, r"^state\.x: 23 bytes, not a whole number of float64$"),
    ("state", ("x",), f8(1.0, 2.0, 3.0, 4.0), r"^state\.x: expected 3 float64, got 4$"),
    ("state", ("x",), f8(1.0, 2.0), r"^state\.x: expected 3 float64, got 2$"),
    ("state", ("x",), b"", r"^state\.x: expected 3 float64, got 0$"),
    ("state", ("x",), f8(1.0, math.nan, 0.0), r"^state\.x\[1\]: not finite$"),
    ("state", ("v",), f8(0.0, 0.0, -math.inf), r"^state\.v\[2\]: not finite$"),
    ("state", ("heard",), i8(5, 3), r"^state\.heard: expected strictly increasing agent ids"),
    ("state", ("heard",), i8(3, 3), r"^state\.heard: expected strictly increasing agent ids"),
    ("state", ("heard",), i8(-1, 3), r"^state\.heard: expected strictly increasing agent ids"),
    ("state", ("heard",), i8(3, MAX_AGENT_ID + 1), r"^state\.heard: expected strictly increasing agent ids"),
    ("state", ("heard",), b"\x03" * 12, r"^state\.heard: 12 bytes, not a whole number of int64$"),
    ("state", ("since", "ids"), i8(3, ME), r"^state\.since\.ids: expected strictly increasing agent ids"),
    ("state", ("since", "ids"), i8(ME, ME), r"^state\.since\.ids: expected strictly increasing agent ids"),
    ("state", ("since", "ids"), i8(-1, ME), r"^state\.since\.ids: expected strictly increasing agent ids"),
    ("state", ("since", "ids"), i8(ME), r"^state\.since: 1 ids but 2 versions$"),
    ("state", ("since", "versions"), i8(1, 1, 1), r"^state\.since: 2 ids but 3 versions$"),
    ("state", ("since", "versions"), i8(1, -1), r"^state\.since\.versions: expected versions in \[0, "),
    ("state", ("since", "versions"), i8(1, MAX_VERSION + 1), r"^state\.since\.versions: expected versions in \[0, "),
    ("state", ("since", "versions"), b"\x00" * 9, r"^state\.since\.versions: 9 bytes"),
    ("state", ("inbox", "parts"), i8(*range(7)), r"^state\.inbox\.parts: 7 int64, not 5 per part$"),
    ("state", ("inbox", "parts"), b"\x00" * 12, r"^state\.inbox\.parts: 12 bytes"),
    ("state", ("inbox", "val"), b"\x00" * 7, r"^state\.inbox\.val: 7 bytes"),
    ("state", ("inbox",), _inbox(val=_set(0, math.nan)), r"^state\.inbox\.values\[0\]: not finite$"),
    ("state", ("inbox",), _inbox(val=_set(4, math.inf)), r"state\.inbox\.values\[4\]: not finite"),
    ("state", ("inbox",), _inbox(val=_set(1, -0.5)), r"^state\.inbox\.values\[1\]: negative consumed mass -0\.5$"),
    ("state", ("inbox",), _inbox(idx=_set(0, N_SAMPLES)), rf"^state\.inbox\.indices\[0\]: {N_SAMPLES} is not a sample"),
    ("state", ("inbox",), _inbox(idx=_set(0, -1)), r"^state\.inbox\.indices\[0\]: -1 is not a sample index"),
    ("state", ("inbox",), _inbox(idx=_set(1, 1)), r"^state\.inbox\.indices\[1\]: indices must be strictly increasing"),
    ("state", ("inbox",), _inbox(stamp=_set(0, 0)), r"^state\.inbox\.stamps\[0\]: 0 is not in \(since, version\]"),
    ("state", ("inbox",), _inbox(stamp=_set(0, 9)), r"^state\.inbox\.stamps\[0\]: 9 is not in \(since, version\]"),
    ("state", ("inbox",), _inbox(parts=_set((0, L.COMPLETE), 9)), r"^state\.inbox\.parts\[0\]\.complete: 9 exceeds"),
    ("state", ("inbox",), _inbox(parts=_set((1, L.AGENT), -1)), r"^state\.inbox\.parts\[1\]\.agent: -1 is not in"),
    (
        "state",
        ("inbox",),
        _inbox(parts=_set((1, L.COUNT), 1)),
        r"^state\.inbox: the parts hold 4 entries, the arrays 5$",
    ),
    (
        "state",
        ("inbox",),
        _inbox(stamp=lambda a: a[:-1]),
        r"^state\.inbox: indices, values and stamps differ in length",
    ),
    ("state", ("inbox",), _inbox(parts=lambda a: a[:0]), r"^state\.inbox: 5 entries but no part$"),
    # control
    ("control", ("tick",), M.MAX_TICK + 1, r"at `\$\.tick`"),
    ("control", ("pid",), M.MAX_PID + 1, rf"Expected `int` <= {M.MAX_PID} - at `\$\.pid`"),
    ("control", ("pid",), -1, r"Expected `int` >= 0 - at `\$\.pid`"),
    ("control", ("rejected",), -1, r"at `\$\.rejected`"),
    ("control", ("rejected",), 2**63, r"at `\$\.rejected`"),
    ("control", ("known",), math.nan, r"at `\$\.known`"),
    ("control", ("known",), math.inf, r"at `\$\.known`"),
    ("control", ("known",), -1.0, r"Expected `float` >= 0.0 - at `\$\.known`"),
    ("control", ("u",), f8(0.0, math.nan, 0.0), r"^control\.u\[1\]: not finite$"),
    ("control", ("u",), f8(0.0, 0.0), r"^control\.u: expected 3 float64, got 2$"),
    ("control", ("u",), b"\x00" * 25, r"^control\.u: 25 bytes"),
    ("control", ("held", "ids"), i8(3, ME), r"^control\.held\.ids: expected strictly increasing agent ids"),
    ("control", ("held", "ids"), i8(ME, 3, 4), r"^control\.held: 3 ids but 2 versions$"),
    ("control", ("held", "ids"), i8(ME, MAX_AGENT_ID + 1), r"^control\.held\.ids: expected strictly increasing"),
    ("control", ("held", "versions"), i8(-1, 1), r"^control\.held\.versions: expected versions in \[0, "),
    ("control", ("delta", "parts"), i8(*range(6)), r"^control\.delta\.parts: 6 int64, not 5 per part$"),
    # setup
    ("setup", ("alpha",), math.nan, r"at `\$\.alpha`"),
    ("setup", ("alpha",), math.inf, r"at `\$\.alpha`"),
    ("setup", ("alpha",), -0.1, r"Expected `float` >= 0.0 - at `\$\.alpha`"),
    ("setup", ("n",), 0, r"Expected `int` >= 1 - at `\$\.n`"),
    ("setup", ("n",), M.MAX_DIM + 1, rf"Expected `int` <= {M.MAX_DIM} - at `\$\.n`"),
    ("setup", ("n",), 5, r"^setup\.samples: 36 float64, not a multiple of n = 5$"),
    ("setup", ("capacity",), -1, r"at `\$\.capacity`"),
    ("setup", ("capacity",), M.MAX_TICK + 1, r"at `\$\.capacity`"),
    ("setup", ("tick",), -1, r"at `\$\.tick`"),
    ("setup", ("id",), MAX_AGENT_ID + 1, r"at `\$\.id`"),
    ("setup", ("samples",), b"\x00" * 20, r"^setup\.samples: 20 bytes, not a whole number of float64$"),
    ("setup", ("samples",), f8(*[0.0] * 4), r"^setup\.samples: 4 float64, not a multiple of n = 3$"),
    ("setup", ("samples",), f8(*[0.0] * 7, math.nan, *[0.0] * 28), r"^setup\.samples\[7\]: not finite$"),
    ("setup", ("samples",), f8(*[0.0] * 33), r"^setup\.beta0: expected 11 float64, got 12$"),
    ("setup", ("beta0",), f8(*[0.1] * 11), r"^setup\.beta0: expected 12 float64, got 11$"),
    ("setup", ("beta0",), f8(*[0.1] * 13), r"^setup\.beta0: expected 12 float64, got 13$"),
    ("setup", ("beta0",), b"\x00" * 95, r"^setup\.beta0: 95 bytes"),
    ("setup", ("beta0",), f8(*[0.1] * 11, math.inf), r"^setup\.beta0\[11\]: not finite$"),
    ("setup", ("beta0",), f8(0.1, -0.25, *[0.1] * 10), r"^setup\.beta0: expected weights >= 0, got -0\.25$"),
    ("setup", ("scenario", "dt"), math.nan, r"^setup\.scenario\.dt: expected a finite number, got nan$"),
    ("setup", ("scenario", "nested", "a", 1), -math.inf, r"^setup\.scenario\.nested\.a\[1\]: expected a finite number"),
    ("setup", ("scenario", "name"), b"demo", r"^setup\.scenario\.name: expected plain data, got bytes$"),
    ("setup", ("scenario", "name"), msgpack.ExtType(3, b"x"), r"^setup\.scenario\.name: expected plain data, got Ext$"),
    ("setup", ("scenario", "nested"), {1: "a"}, r"^setup\.scenario\.nested: expected string keys, got 1$"),
    ("setup", ("scenario",), {1: "a"}, r"Expected `str`, got `int` - at `key` in `\$\.scenario`"),
    # status
    ("status_reply", ("tick",), -1, r"at `\$\.tick`"),
    ("status_reply", ("mode",), "turbo", r"Invalid enum value 'turbo' - at `\$\.mode`"),
    ("status_reply", ("phase",), "paused", r"Invalid enum value 'paused' - at `\$\.phase`"),
    ("status_reply", ("dt",), math.nan, r"at `\$\.dt`"),
    ("status_reply", ("dt",), math.inf, r"at `\$\.dt`"),
    ("status_reply", ("dt",), -0.1, r"at `\$\.dt`"),
    ("status_reply", ("coverage",), 1.5, r"Expected `float` <= 1.0 - at `\$\.coverage`"),
    ("status_reply", ("coverage",), math.nan, r"at `\$\.coverage`"),
    ("status_reply", ("coverage",), -0.1, r"at `\$\.coverage`"),
    ("status_reply", ("misses",), -1, r"at `\$\.misses`"),
    ("status_reply", ("overruns",), 2**64 - 1, r"at `\$\.overruns`"),
    ("status_reply", ("steps",), M.MAX_TICK + 1, r"at `\$\.steps`"),
    ("status_reply", ("world_pid",), M.MAX_PID + 1, r"at `\$\.world_pid`"),
    ("status_reply", ("run_dir",), "x" * (M.MAX_STR + 1), rf"length <= {M.MAX_STR} - at `\$\.run_dir`"),
    ("status_reply", ("agents", 1, "id"), -1, r"at `\$\.agents\[1\]\.id`"),
    ("status_reply", ("agents", 0, "pid"), M.MAX_PID + 1, r"at `\$\.agents\[0\]\.pid`"),
    ("status_reply", ("agents", 0, "misses"), -1, r"at `\$\.agents\[0\]\.misses`"),
    (
        "status_reply",
        ("agents", 0, "x"),
        [1.0, math.nan, 0.0],
        r"^status_reply\.agents\[0\]\.x: expected finite coordinates",
    ),
    ("status_reply", ("agents", 1, "x"), [math.inf], r"^status_reply\.agents\[1\]\.x: expected finite coordinates"),
    ("status_reply", ("agents", 0, "x"), [], r"length >= 1 - at `\$\.agents\[0\]\.x`"),
    ("status_reply", ("agents", 0, "x"), [0.0] * (M.MAX_DIM + 1), rf"length <= {M.MAX_DIM} - at `\$\.agents\[0\]\.x`"),
    ("status_reply", ("ledgers", 0, "own"), math.nan, r"at `\$\.ledgers\[0\]\.own`"),
    ("status_reply", ("ledgers", 1, "own"), -1.0, r"at `\$\.ledgers\[1\]\.own`"),
    ("status_reply", ("ledgers", 0, "known"), math.inf, r"at `\$\.ledgers\[0\]\.known`"),
    ("status_reply", ("agents",), [{"id": 0}] * (M.MAX_AGENTS + 1), rf"length <= {M.MAX_AGENTS} - at `\$\.agents`"),
    # the others
    ("add_request", ("count",), 0, r"Expected `int` >= 1 - at `\$\.count`"),
    ("add_request", ("count",), M.MAX_ADD + 1, rf"Expected `int` <= {M.MAX_ADD} - at `\$\.count`"),
    ("add_request", ("at",), [0.0, math.nan, 1.0], r"^add_request\.at: expected finite coordinates"),
    ("add_request", ("at",), [math.inf, 0.0, 1.0], r"^add_request\.at: expected finite coordinates"),
    ("add_request", ("at",), [-math.inf], r"^add_request\.at: expected finite coordinates"),
    ("add_request", ("at",), [], r"length >= 1 - at `\$\.at`"),
    ("add_request", ("at",), [0.0] * (M.MAX_DIM + 1), rf"length <= {M.MAX_DIM} - at `\$\.at`"),
    ("add_reply", ("ids", 1), MAX_AGENT_ID + 1, r"at `\$\.ids\[1\]`"),
    ("kill_request", ("ids",), [], r"length >= 1 - at `\$\.ids`"),
    ("kill_request", ("ids", 0), -1, r"at `\$\.ids\[0\]`"),
    ("kill_reply", ("unknown", 0), MAX_AGENT_ID + 1, r"at `\$\.unknown\[0\]`"),
    ("error", ("error",), "x" * (M.MAX_STR + 1), rf"Expected `str` of length <= {M.MAX_STR} - at `\$\.error`"),
    ("setup_request", ("id",), -1, r"at `\$\.id`"),
    ("setup_request", ("id",), MAX_AGENT_ID + 1, r"at `\$\.id`"),
]


@pytest.mark.parametrize(("name", "path", "value", "match"), OUT_OF_RANGE, ids=lambda v: str(v)[:40])
def test_a_value_out_of_range_or_a_bad_array_is_refused(name: str, path: tuple, value: object, match: str) -> None:
    decode = KINDS[name].decode
    assert refusal(decode, KINDS[name].payload) is None
    with pytest.raises(ProtocolError, match=match):
        decode(with_(KINDS[name].payload, path, value))


def test_since_is_optional_and_checked_whenever_present() -> None:
    obj = unpack(STATE)
    obj["heard"] = b""
    assert same_versions(decode_state(pack(obj)).since, BASE_SINCE)  # with no sender heard: for those in range now
    obj["since"] = None
    assert decode_state(pack(obj)).since is None  # nobody in range
    del obj["since"]
    assert decode_state(pack(obj)).since is None
    for since, match in [({"ids": i8(3, ME), "versions": i8(1, 1)}, r"^state\.since\.ids: expected strictly increasing"),
                         ({"ids": i8(ME), "versions": b""}, r"^state\.since: 1 ids but 0 versions$"),
                         ({"ids": b"\x00" * 3}, r"^state\.since\.ids: 3 bytes")]:  # fmt: skip
        obj["since"] = since
        with pytest.raises(ProtocolError, match=match):
            decode_state(pack(obj))


def test_a_setup_with_too_many_samples_is_refused() -> None:
    obj = unpack(SETUP)
    obj.update(n=1, samples=bytes(8 * (M.MAX_SAMPLES + 1)), beta0=bytes(8 * (M.MAX_SAMPLES + 1)))
    with pytest.raises(ProtocolError, match=rf"^setup\.samples: {M.MAX_SAMPLES + 1} samples, at most {M.MAX_SAMPLES}$"):
        M.decode_setup(pack(obj), SWARM, ME)
    obj.update(samples=bytes(8 * M.MAX_SAMPLES), beta0=bytes(8 * M.MAX_SAMPLES))
    assert M.decode_setup(pack(obj), SWARM, ME).arrays()[0].shape == (M.MAX_SAMPLES, 1)


def test_a_setup_scenario_nested_too_deep_is_refused() -> None:
    scenario: object = 1
    for _ in range(M.MAX_SCENARIO_DEPTH):
        scenario = {"a": scenario}
    obj = unpack(SETUP)
    obj["scenario"] = scenario
    assert M.decode_setup(pack(obj), SWARM, ME).scenario == scenario  # 16 levels: the limit
    obj["scenario"] = {"a": scenario}
    with pytest.raises(
        ProtocolError, match=rf"^setup\.scenario(\.a){{{M.MAX_SCENARIO_DEPTH + 1}}}: nested deeper than"
    ):
        M.decode_setup(pack(obj), SWARM, ME)
    obj["scenario"] = {"a": [[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]}  # lists count as levels too
    with pytest.raises(ProtocolError, match="nested deeper than"):
        M.decode_setup(pack(obj), SWARM, ME)


def test_setup_arrays_validates_a_message_built_in_memory() -> None:
    good = M.decode_setup(SETUP, SWARM, ME)
    samples, beta0 = good.arrays()
    assert samples.tobytes() == BASE_SAMPLES.tobytes() and beta0.tobytes() == BASE_BETA0.tobytes()
    for change, match in [({"samples": f8(1.0, 2.0)}, r"2 float64, not a multiple of n = 3"),
                          ({"beta0": f8(-1.0, *[0.0] * 11)}, r"expected weights >= 0"),
                          ({"samples": f8(math.inf, *[0.0] * 35)}, r"setup\.samples\[0\]: not finite")]:  # fmt: skip
        bad = M.SetupMsg(**{f: getattr(good, f) for f in good.__struct_fields__} | change)
        with pytest.raises(ProtocolError, match=match):
            bad.arrays()


# ------------------------------------------------------------------ admin specifics
def test_a_status_request_may_be_empty() -> None:
    for empty in (b"", bytearray(), memoryview(b"")):
        assert M.decode(empty, M.StatusRequest, SWARM, "status") == M.StatusRequest(swarm=SWARM)
    with pytest.raises(ProtocolError, match=r"status\.swarm: expected 'demo', got 'other'"):
        M.decode(M.encode(M.StatusRequest(swarm="other")), M.StatusRequest, SWARM, "status")


def test_a_stop_request_must_name_the_swarm() -> None:
    with pytest.raises(ProtocolError, match=r"^stop: not a msgpack map"):
        M.decode(b"", M.StopRequest, SWARM, "stop")
    with pytest.raises(ProtocolError, match=r"^stop: Object missing required field `swarm`$"):
        M.decode(pack({"schema": M.SCHEMA_VERSION}), M.StopRequest, SWARM, "stop")
    with pytest.raises(ProtocolError, match=r"^stop\.swarm: expected 'demo', got 'other'$"):
        M.decode(M.encode(M.StopRequest(swarm="other")), M.StopRequest, SWARM, "stop")
    assert M.decode(M.encode(M.StopRequest(swarm=SWARM)), M.StopRequest, SWARM, "stop") == M.StopRequest(swarm=SWARM)


@pytest.mark.parametrize("at", [[math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf]])
def test_an_add_request_at_a_non_finite_point_is_refused(at: list) -> None:
    with pytest.raises(ProtocolError, match=r"^add\.at: expected finite coordinates"):
        M.decode(M.encode(M.AddRequest(swarm=SWARM, count=1, at=at)), M.AddRequest, SWARM, "add")
    assert M.decode(M.encode(M.AddRequest(swarm=SWARM, count=1)), M.AddRequest, SWARM, "add").at is None


def test_a_kill_request_naming_no_agent_is_refused() -> None:
    with pytest.raises(ProtocolError, match=r"^kill: Expected `array` of length >= 1 - at `\$\.ids`$"):
        M.decode(M.encode(M.KillRequest(swarm=SWARM, ids=[])), M.KillRequest, SWARM, "kill")
    with pytest.raises(ProtocolError, match=r"^kill: Object missing required field `ids`$"):
        M.decode(M.encode(M.StopRequest(swarm=SWARM)), M.KillRequest, SWARM, "kill")


# ------------------------------------------------------------------ fuzz
@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.binary(max_size=300))
def test_random_bytes_are_refused_or_valid(name: str, data: bytes) -> None:
    outcome(name, data)


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.data())
def test_random_msgpack_objects_are_refused_or_valid(name: str, data: st.DataObject) -> None:
    keys = sorted({k for k in unpack(KINDS[name].payload)} | {"junk"})
    shaped = st.dictionaries(st.sampled_from(keys), wild, max_size=len(keys)).map(
        lambda d: {"schema": M.SCHEMA_VERSION, "swarm": SWARM} | d
    )
    outcome(name, pack(data.draw(wild | shaped)))


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.data())
def test_one_field_changed_is_refused_or_valid(name: str, data: st.DataObject) -> None:
    obj = unpack(KINDS[name].payload)
    path = data.draw(st.sampled_from(paths(obj)))
    value = data.draw(like(get(obj, path)) | wild)
    outcome(name, pack(replaced(obj, path, value)))


@pytest.mark.parametrize(
    ("row", "match"),
    [
        (
            lambda: _ledger(ME + 1, [([2], [0.01])]).delta(),
            r"^setup\.row\.parts\[0\]: expected agent 2 from version 0, got agent 3",
        ),
        (lambda: _since_one(), r"^setup\.row\.parts\[0\]: expected agent 2 from version 0, got agent 2 from version 1"),
        (lambda: LED_ME.delta(), r"^setup\.row: expected at most one part, got 2"),
        (lambda: _beyond(), r"^setup\.row\.indices\[0\]: 12 is not a sample index"),
    ],
    ids=["another agent", "not from version 0", "two parts", "index beyond the samples"],
)
def test_a_setup_row_that_is_not_the_agents_own_whole_row_is_refused(row: Callable[[], Delta], match: str) -> None:
    obj = unpack(SETUP)
    w = D.wire_delta(row())
    obj["row"] = {"parts": w.parts, "idx": w.idx, "val": w.val, "stamp": w.stamp}
    with pytest.raises(ProtocolError, match=match):
        M.decode_setup(pack(obj), SWARM, ME)


def _since_one() -> Delta:
    led = _ledger(ME, [([0], [0.01]), ([1], [0.01])])
    return led.delta({ME: 1})


def _beyond() -> Delta:
    i8 = lambda *v: np.array(v, dtype=np.int64)
    return Delta(i8(ME, 1, 0, 1, 1).reshape(1, 5), i8(N_SAMPLES), np.array([0.01]), i8(1))
