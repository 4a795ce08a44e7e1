"""Wire messages of the distributed swarm: msgpack maps, validated both ways.

Every message is a msgpack map with string keys, holding ``"schema"``
(:data:`SCHEMA_VERSION`) and ``"swarm"`` (the swarm name). docs/protocol.md
documents every field (type, shape, unit, frame); this module is the one
implementation of it.

Arrays travel as ``{"dtype": "<f8", "shape": [...], "data": bytes}``:
little-endian raw bytes in C order, so float64 values round-trip bit-exactly.
Decoders also accept a (nested) list of numbers in place of a float array,
for clients that cannot build the binary form; encoders always write the
binary form. Only the dtypes in :data:`DTYPES` exist on the wire, and each
field accepts only its own (every float field: ``"<f8"``).

Validation
----------
Constructing a message (:class:`StateMsg`, :class:`ControlMsg`, ...)
validates it: types, shapes, finite values, ranges; arrays are copied into
read-only float64 arrays. A decoder takes the raw payload bytes (from zenoh:
``sample.payload.to_bytes()``), unpacks them with size limits, checks what
the receiver knows (schema version, swarm name, agent id, dimension, tick),
and builds the message. Every decoder raises
:class:`~rd2oc_swarm.errors.ProtocolError` and only it on any bad input, so a
receiver can drop and count with one ``except ProtocolError``.

Signed messages
---------------
In the secure profile a state, control, setup query or setup reply travels
inside a signed envelope (:func:`encode_signed`, :func:`decode_signed`):
``{"schema", "swarm", "id", "body", "mac"}``, ``body`` being the message's
own payload and ``mac`` its HMAC-SHA256 with agent ``id``'s key
(:mod:`rd2oc_swarm.wire.auth`). A receiver with a key opens the envelope, then
decodes ``body`` as usual; a receiver without one refuses envelopes.

Key policy: a missing key is an error; an unknown extra key is ignored (so a
newer sender can add optional fields without breaking older receivers). A
change that alters the meaning or type of an existing field bumps
:data:`SCHEMA_VERSION`; a receiver rejects any other version.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import msgpack
import numpy as np

from ..coverage.inbox import Inbox, decode_inbox, inbox_to_wire
from ..coverage.ledger import LedgerDelta
from ..errors import ProtocolError
from . import auth
from .keys import MAX_AGENT_ID, validate_agent_id, validate_swarm

#: Version of the message schema this module reads and writes.
SCHEMA_VERSION = 2
#: Array dtypes that exist on the wire (little-endian float64 and int64).
DTYPES = ("<f8", "<i8")

#: Largest payload a decoder accepts, bytes.
MAX_PAYLOAD = 64 * 2**20
#: Largest ambient dimension ``n`` of a position or vector.
MAX_DIM = 64
#: Most target samples ``N`` a setup message may carry.
MAX_SAMPLES = 1_000_000
#: Most ledger deltas one state message's inbox may hold.
MAX_INBOX = 1024
#: Most agents a status reply may list, or an add or kill request name.
MAX_AGENTS = 65_536
#: Most agents one add request may ask for.
MAX_ADD = 1024
#: Largest tick accepted (about 350 years at 100 Hz).
MAX_TICK = 2**40
#: Largest counter (misses, rejected messages) and pid accepted.
MAX_COUNT = 2**63 - 1
MAX_PID = 2**31 - 1
#: Longest string field (a run directory, an error message), characters.
MAX_STR = 4096
#: Deepest nesting of the raw scenario map in a setup message.
MAX_SCENARIO_DEPTH = 16
#: Run modes of the world.
MODES = ("lockstep", "realtime")

# msgpack's own limits: a hostile payload cannot make the unpacker allocate
# more than a bounded multiple of its own size.
_UNPACK_LIMITS = dict(
    max_bin_len=MAX_PAYLOAD,
    max_str_len=2**20,
    max_array_len=2**20,
    max_map_len=2**16,
    max_ext_len=0,
)
_ARRAY_KEYS = ("dtype", "shape", "data")

T = TypeVar("T")


# --------------------------------------------------------------- scalars
def _int(value: object, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ProtocolError(f"{name}: expected an integer, got {type(value).__name__}")
    value = int(value)
    if not lo <= value <= hi:
        raise ProtocolError(f"{name}: expected an integer in [{lo}, {hi}], got {value}")
    return value


def _float(value: object, name: str, lo: float = -math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ProtocolError(f"{name}: expected a number, got {type(value).__name__}")
    try:
        out = float(value)
    except OverflowError:
        raise ProtocolError(f"{name}: {value} does not fit a float64") from None
    if not math.isfinite(out):
        raise ProtocolError(f"{name}: expected a finite number, got {out!r}")
    if out < lo:
        raise ProtocolError(f"{name}: expected a number >= {lo}, got {out!r}")
    return out


def _bool(value: object, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ProtocolError(f"{name}: expected a boolean, got {type(value).__name__}")
    return bool(value)


def _str(value: object, name: str, choices: Sequence[str] | None = None) -> str:
    if not isinstance(value, str):
        raise ProtocolError(f"{name}: expected a string, got {type(value).__name__}")
    if len(value) > MAX_STR:
        raise ProtocolError(f"{name}: {len(value)} characters, at most {MAX_STR} accepted")
    if choices is not None and value not in choices:
        raise ProtocolError(f"{name}: expected one of {list(choices)}, got {value!r:.80}")
    return value


def _opt(value: object, check: Callable[[object], T]) -> T | None:
    return None if value is None else check(value)


def _swarm(value: object, name: str = "swarm") -> str:
    try:
        return validate_swarm(value, name)
    except ValueError as exc:
        raise ProtocolError(str(exc)) from None


def _agent_id(value: object, name: str) -> int:
    return _int(value, name, 0, MAX_AGENT_ID)


def _ids(value: object, name: str, limit: int = MAX_AGENTS) -> tuple[int, ...]:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ProtocolError(f"{name}: expected a list of agent ids, got {type(value).__name__}")
    if len(value) > limit:
        raise ProtocolError(f"{name}: {len(value)} ids, at most {limit} accepted")
    return tuple(_agent_id(v, f"{name}[{i}]") for i, v in enumerate(value))


# ---------------------------------------------------------------- arrays
def trusted(cls: type[T], **fields: Any) -> T:
    """An instance of a frozen message class from fields known to be valid, without checking them.

    For a decoder that has just validated the fields, and for a sender
    building a message from its own values (an agent's control): the
    class's ``__post_init__`` would validate (and copy) them again. What
    arrives from the network is never built this way.
    """
    obj = object.__new__(cls)
    obj.__dict__.update(fields)
    return obj


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.flags.writeable = False
    return arr


def _float_array(value: object, name: str, shape: tuple[int | None, ...], bounds: tuple[int, ...]) -> np.ndarray:
    """A read-only float64 copy of ``value`` with ``shape`` (None = any length up to its bound), finite."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise ProtocolError(f"{name}: expected real numbers, got dtype {value.dtype}")
        arr = np.array(value, dtype=np.float64, order="C", copy=True)
    elif isinstance(value, (list, tuple)):
        arr = _list_array(value, name, len(shape))
    else:
        raise ProtocolError(f"{name}: expected an array, got {type(value).__name__}")
    _check_shape(arr.shape, name, shape, bounds)
    if not np.isfinite(arr).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ProtocolError(f"{name}: holds NaN or infinity (first at index {bad})")
    return _frozen(arr)


def _list_array(value: Sequence, name: str, ndim: int) -> np.ndarray:
    """A float64 array from nested lists of ints and floats (never bools or objects)."""
    if ndim == 1:
        rows = [value]
    elif ndim == 2:
        rows = value
        for i, row in enumerate(rows):
            if not isinstance(row, (list, tuple)):
                raise ProtocolError(f"{name}[{i}]: expected a list of numbers, got {type(row).__name__}")
        if len({len(r) for r in rows}) > 1:
            raise ProtocolError(f"{name}: rows of different lengths")
    else:  # pragma: no cover -- no field has more than two axes
        raise ProtocolError(f"{name}: lists are accepted for 1-D and 2-D arrays only")
    for row in rows:
        for v in row:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ProtocolError(f"{name}: expected numbers, found {type(v).__name__}")
    try:
        arr = np.array(value, dtype=np.float64)
    except OverflowError:
        raise ProtocolError(f"{name}: a number does not fit a float64") from None
    if ndim == 2 and arr.ndim == 1 and arr.shape[0] == 0:
        arr = arr.reshape(0, 0)
    return arr


def _check_shape(found: tuple[int, ...], name: str, shape: tuple[int | None, ...], bounds: tuple[int, ...]) -> None:
    ok = len(found) == len(shape) and all(
        (want is None and 0 <= got <= bound) or want == got for got, want, bound in zip(found, shape, bounds)
    )
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ProtocolError(f"{name}: expected shape {want} (lengths at most {list(bounds)}), got {tuple(found)}")


def _wire_float_array(obj: object, name: str, shape: tuple[int | None, ...], bounds: tuple[int, ...]) -> np.ndarray:
    """Decode a wire array (binary map or nested list) of float64."""
    if isinstance(obj, (list, tuple)):
        return _float_array(obj, name, shape, bounds)
    if not isinstance(obj, dict):
        raise ProtocolError(f"{name}: expected an array map {{dtype, shape, data}} or a list, got {type(obj).__name__}")
    for key in _ARRAY_KEYS:
        if key not in obj:
            raise ProtocolError(f"{name}: missing key {key!r}")
    dtype, dims, data = obj["dtype"], obj["shape"], obj["data"]
    if dtype != "<f8":
        raise ProtocolError(f"{name}.dtype: expected '<f8', got {dtype!r:.40}")
    if not isinstance(dims, (list, tuple)) or len(dims) != len(shape):
        raise ProtocolError(f"{name}.shape: expected a list of {len(shape)} lengths, got {dims!r:.60}")
    found = tuple(_int(d, f"{name}.shape[{i}]", 0, MAX_PAYLOAD) for i, d in enumerate(dims))
    _check_shape(found, name, shape, bounds)
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError(f"{name}.data: expected bytes, got {type(data).__name__}")
    size = math.prod(found)
    if len(data) != 8 * size:
        raise ProtocolError(f"{name}.data: {len(data)} bytes for shape {list(found)} of <f8 (expected {8 * size})")
    arr = np.frombuffer(data, dtype="<f8").astype(np.float64).reshape(found)
    if not np.isfinite(arr).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise ProtocolError(f"{name}: holds NaN or infinity (first at index {bad})")
    return _frozen(arr)


def _array_to_wire(arr: np.ndarray) -> dict:
    return {"dtype": "<f8", "shape": list(arr.shape), "data": np.ascontiguousarray(arr, dtype="<f8").tobytes()}


# ------------------------------------------------------------- envelopes
def _pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _envelope(swarm: str, body: dict) -> bytes:
    return _pack({"schema": SCHEMA_VERSION, "swarm": swarm, **body})


def _unpack(payload: object, what: str, swarm: str, allow_empty: bool = False, signed: bool = False) -> dict:
    """Unpack a payload into a map, checking size, schema version and swarm (``signed``: a signed envelope)."""
    if isinstance(payload, (bytearray, memoryview)):
        payload = bytes(payload)
    if not isinstance(payload, bytes):
        raise ProtocolError(f"{what}: expected the payload as bytes, got {type(payload).__name__}")
    if allow_empty and len(payload) == 0:
        return {}
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"{what}: payload of {len(payload)} bytes, at most {MAX_PAYLOAD} accepted")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True, **_UNPACK_LIMITS)
    except Exception as exc:  # noqa: BLE001 -- untrusted input: one error type out
        raise ProtocolError(f"{what}: not a msgpack message ({type(exc).__name__}: {exc})") from None
    if not isinstance(obj, dict):
        raise ProtocolError(f"{what}: expected a map, got {type(obj).__name__}")
    schema = _get(obj, "schema", what)
    if isinstance(schema, bool) or not isinstance(schema, int) or schema != SCHEMA_VERSION:
        raise ProtocolError(f"{what}.schema: expected schema version {SCHEMA_VERSION}, got {schema!r:.40}")
    got = _get(obj, "swarm", what)
    if got != swarm:
        raise ProtocolError(f"{what}.swarm: expected swarm {swarm!r}, got {got!r:.80}")
    if not signed and "mac" in obj and "body" in obj:
        raise ProtocolError(f"{what}: a signed message, but this receiver has no key (start it with --key-file)")
    return obj


def _get(obj: dict, key: str, what: str) -> Any:
    try:
        return obj[key]
    except KeyError:
        raise ProtocolError(f"{what}: missing key {key!r}") from None


def _guard(what: str, decode: Callable[[], T]) -> T:
    """Run ``decode``; turn any non-ProtocolError exception into a ProtocolError."""
    try:
        return decode()
    except ProtocolError:
        raise
    except Exception as exc:  # noqa: BLE001 -- untrusted input: one error type out
        raise ProtocolError(f"{what}: malformed message ({type(exc).__name__}: {exc})") from None


def _check_args(swarm: str, agent_id: int | None = None, n: int | None = None, n_samples: int | None = None) -> None:
    """Validate a decoder's own arguments (the receiver's knowledge; bad ones are caller bugs)."""
    validate_swarm(swarm)
    if agent_id is not None:
        validate_agent_id(agent_id)
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_DIM):
        raise ValueError(f"n: expected an ambient dimension in [1, {MAX_DIM}], got {n!r}")
    if n_samples is not None and (isinstance(n_samples, bool) or not isinstance(n_samples, int) or not 0 <= n_samples <= MAX_SAMPLES):
        raise ValueError(f"n_samples: expected an integer in [0, {MAX_SAMPLES}], got {n_samples!r}")


def _decode_delta(obj: object, name: str, n_samples: int | None) -> LedgerDelta:
    """A ledger delta, validated against ``n_samples`` (or, if None, the delta's own ``n``)."""
    if n_samples is None:
        own = obj.get("n") if isinstance(obj, dict) else None
        n_samples = own if isinstance(own, int) and not isinstance(own, bool) and 0 <= own <= MAX_SAMPLES else -1
    try:
        return LedgerDelta.from_wire(obj, n_samples)
    except ProtocolError as exc:
        raise ProtocolError(f"{name}: {exc}") from None


def _origin(delta: LedgerDelta, sender: int, name: str) -> None:
    """A delta travels as its sender's: its origin must be the sender (or unknown, None)."""
    if delta.origin is not None and delta.origin != sender:
        raise ProtocolError(f"{name}: a delta made by agent {delta.origin}, sent as agent {sender}'s")


def _delta(value: object, name: str) -> LedgerDelta:
    if not isinstance(value, LedgerDelta):
        raise ProtocolError(f"{name}: expected a LedgerDelta, got {type(value).__name__}")
    return value


# ------------------------------------------------------------ state
@dataclass(frozen=True)
class InboxEntry:
    """One ledger delta relayed by the world: sent by ``sender`` at the previous tick.

    Attributes
    ----------
    sender : int
        Id of the agent that emitted the delta.
    delta : LedgerDelta
    """

    sender: int
    delta: LedgerDelta

    def __post_init__(self) -> None:
        object.__setattr__(self, "sender", _agent_id(self.sender, "inbox.from"))
        _delta(self.delta, "inbox.delta")
        _origin(self.delta, self.sender, "inbox.delta.origin")


def _inbox(value: object) -> tuple[InboxEntry, ...]:
    if not isinstance(value, (list, tuple)):
        raise ProtocolError(f"inbox: expected a list, got {type(value).__name__}")
    if len(value) > MAX_INBOX:
        raise ProtocolError(f"inbox: {len(value)} entries, at most {MAX_INBOX} accepted")
    entries = [e if isinstance(e, InboxEntry) else InboxEntry(*e) for e in value]
    entries.sort(key=lambda e: e.sender)
    for a, b in zip(entries, entries[1:]):
        if a.sender == b.sender:
            raise ProtocolError(f"inbox: two deltas from agent {a.sender}")
    return tuple(entries)


@dataclass(frozen=True)
class StateMsg:
    """World to agent ``id``, once per tick, on ``rd2oc/<swarm>/agent/<id>/state``.

    Attributes
    ----------
    swarm : str
    id : int
        The agent this state is for.
    tick : int
        Tick ``k >= 0``.
    t : float
        Simulated time ``k * dt``, s.
    x : ndarray, shape=[n]
        Position ``x_k``: ambient coordinates, manifold length unit.
    v : ndarray, shape=[n]
        Velocity ``v_k``: ambient tangent vector at ``x``, length unit / s.
    inbox : tuple of InboxEntry
        Deltas heard from agents within range at tick ``k - 1``, in
        increasing sender id (constructing sorts them; duplicates are an
        error). Pairs ``(sender, delta)`` are accepted.
    final : bool
        The last tick: the agent consumes at ``x`` and exits after replying.
    """

    swarm: str
    id: int
    tick: int
    t: float
    x: np.ndarray
    v: np.ndarray
    inbox: tuple[InboxEntry, ...] = ()
    final: bool = False

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "swarm", _swarm(self.swarm))
        s(self, "id", _agent_id(self.id, "id"))
        s(self, "tick", _int(self.tick, "tick", 0, MAX_TICK))
        s(self, "t", _float(self.t, "t", 0.0))
        s(self, "x", _float_array(self.x, "x", (None,), (MAX_DIM,)))
        s(self, "v", _float_array(self.v, "v", (self.x.shape[0],), (MAX_DIM,)))
        if self.x.shape[0] == 0:
            raise ProtocolError("x: expected at least one coordinate, got shape (0,)")
        s(self, "inbox", _inbox(self.inbox))
        s(self, "final", _bool(self.final, "final"))

    @property
    def agent_id(self) -> int:
        """Alias of :attr:`id`."""
        return self.id

    @property
    def deltas(self) -> list[LedgerDelta]:
        """The inbox's deltas in increasing sender id (what ``AgentController.incoming`` takes)."""
        return [e.delta for e in self.inbox]


def encode_inbox(inbox: Sequence[InboxEntry]) -> dict:
    """The wire form of a state's inbox: one flat map (:mod:`rd2oc_swarm.coverage.inbox`)."""
    n_samples = inbox[0].delta.n_samples if inbox else 0
    return inbox_to_wire([e.sender for e in inbox], [e.delta for e in inbox], n_samples)


def encode_state(msg: StateMsg) -> bytes:
    """The msgpack payload of a :class:`StateMsg`."""
    return encode_state_fields(msg.swarm, msg.id, msg.tick, msg.t, msg.x, msg.v,
                               [e.sender for e in msg.inbox], [e.delta for e in msg.inbox], msg.final)


def encode_state_fields(swarm: str, agent_id: int, tick: int, t: float, x: np.ndarray, v: np.ndarray,
                        senders: Sequence[int], deltas: Sequence[LedgerDelta], final: bool) -> bytes:
    """:func:`encode_state` of the fields of a :class:`StateMsg`, without building (and so validating) one.

    For a sender whose fields are its own, already valid: the world, once
    per agent and tick. ``senders`` strictly increasing, ``deltas[k]``
    sent by ``senders[k]``; x and v float arrays of shape [n].
    """
    n_samples = deltas[0].n_samples if deltas else 0
    return _envelope(
        swarm,
        {
            "id": int(agent_id),
            "tick": int(tick),
            "t": float(t),
            "x": _array_to_wire(x),
            "v": _array_to_wire(v),
            "inbox": inbox_to_wire(senders, deltas, n_samples),
            "final": bool(final),
        },
    )


def decode_state(
    payload: bytes, swarm: str, agent_id: int | None, n: int | None, n_samples: int | None = None
) -> StateMsg:
    """Decode and validate a state payload.

    Parameters
    ----------
    payload : bytes
        The raw payload (``sample.payload.to_bytes()``).
    swarm : str
        The receiver's swarm; the message must name it.
    agent_id : int or None
        The agent it must be for (None: any, e.g. for a watcher).
    n : int or None
        Ambient dimension of ``x`` and ``v`` (None: any up to :data:`MAX_DIM`).
    n_samples : int or None
        Number of target samples the inbox's deltas must be for (None: the
        inbox's own ``n``).

    Raises
    ------
    ProtocolError
        For any bad payload, and only it.
    """
    msg, inbox = decode_state_flat(payload, swarm, agent_id, n, n_samples)
    return dataclasses.replace(msg, inbox=tuple(InboxEntry(sender, delta) for sender, delta in inbox.deltas()))


def decode_state_flat(
    payload: bytes, swarm: str, agent_id: int | None, n: int | None, n_samples: int | None = None
) -> tuple[StateMsg, Inbox]:
    """:func:`decode_state`, with the inbox kept as one flat :class:`~rd2oc_swarm.coverage.inbox.Inbox`.

    The same validation; the returned message's ``inbox`` is empty and the
    second value holds the deltas, for
    :meth:`~rd2oc_swarm.control.rd2oc.AgentController.incoming_inboxes`
    (an agent's hot path: no delta objects are built).

    Returns
    -------
    StateMsg
        With ``inbox = ()``.
    Inbox
    """
    _check_args(swarm, agent_id, n, n_samples)

    def run() -> tuple[StateMsg, Inbox]:
        what = "state"
        obj = _unpack(payload, what, swarm)
        mid = _agent_id(_get(obj, "id", what), "state.id")
        if agent_id is not None and mid != agent_id:
            raise ProtocolError(f"state.id: expected agent {agent_id}, got {mid}")
        shape = (n,) if n is not None else (None,)
        x = _wire_float_array(_get(obj, "x", what), "state.x", shape, (MAX_DIM,))
        v = _wire_float_array(_get(obj, "v", what), "state.v", shape, (MAX_DIM,))
        raw_inbox = _get(obj, "inbox", what)
        if n_samples is None:  # a watcher: the inbox's own number of samples
            own = raw_inbox.get("n") if isinstance(raw_inbox, dict) else None
            expect = own if isinstance(own, int) and not isinstance(own, bool) else -1
        else:
            expect = n_samples
        try:
            inbox = decode_inbox(raw_inbox, expect, MAX_INBOX)
        except ProtocolError as exc:
            raise ProtocolError(f"state.{exc}") from None
        if len(inbox) and int(inbox.senders[-1]) > MAX_AGENT_ID:
            raise ProtocolError(f"state.inbox: sender {int(inbox.senders[-1])} is not an agent id in [0, {MAX_AGENT_ID}]")
        if x.shape[0] == 0:
            raise ProtocolError("state.x: expected at least one coordinate, got shape (0,)")
        if v.shape != x.shape:
            raise ProtocolError(f"state.v: expected shape {x.shape}, got {v.shape}")
        msg = trusted(
            StateMsg,
            swarm=swarm,
            id=mid,
            tick=_int(_get(obj, "tick", what), "state.tick", 0, MAX_TICK),
            t=_float(_get(obj, "t", what), "state.t", 0.0),
            x=x,
            v=v,
            inbox=(),
            final=_bool(_get(obj, "final", what), "state.final"),
        )
        return msg, inbox

    return _guard("state", run)


# ---------------------------------------------------------- control
@dataclass(frozen=True)
class ControlMsg:
    """Agent ``id`` to the world, once per tick, on ``rd2oc/<swarm>/agent/<id>/control``.

    Attributes
    ----------
    swarm : str
    id : int
    tick : int
        The tick of the state this answers.
    u : ndarray, shape=[n]
        Covariant acceleration ``u_k``: ambient tangent vector at ``x_k``,
        length unit / s^2, applied over ``[t_k, t_k + dt]``.
    delta : LedgerDelta
        The agent's ``outgoing()`` after consuming at this tick.
    done : bool
        The agent has consumed its whole capacity.
    pid : int
        The agent's process id (for status and kill).
    rejected : int
        State messages the agent has rejected so far (failed validation or
        their MAC); optional on the wire (0 when absent).
    known : float or None
        Mass the agent believes the team has consumed, ``sum(beta0 -
        belief)``, in the target's weight unit; optional on the wire (None
        when absent).
    """

    swarm: str
    id: int
    tick: int
    u: np.ndarray
    delta: LedgerDelta
    done: bool = False
    pid: int = 0
    rejected: int = 0
    known: float | None = None

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "swarm", _swarm(self.swarm))
        s(self, "id", _agent_id(self.id, "id"))
        s(self, "tick", _int(self.tick, "tick", 0, MAX_TICK))
        s(self, "u", _float_array(self.u, "u", (None,), (MAX_DIM,)))
        if self.u.shape[0] == 0:
            raise ProtocolError("u: expected at least one coordinate, got shape (0,)")
        _delta(self.delta, "delta")
        _origin(self.delta, self.id, "delta.origin")
        s(self, "done", _bool(self.done, "done"))
        s(self, "pid", _int(self.pid, "pid", 0, MAX_PID))
        s(self, "rejected", _int(self.rejected, "rejected", 0, MAX_COUNT))
        if self.known is not None:
            s(self, "known", _float(self.known, "known", 0.0))

    @property
    def agent_id(self) -> int:
        """Alias of :attr:`id`."""
        return self.id


def encode_control(msg: ControlMsg) -> bytes:
    """The msgpack payload of a :class:`ControlMsg`."""
    body = {
        "id": msg.id,
        "tick": msg.tick,
        "u": _array_to_wire(msg.u),
        "delta": msg.delta.to_wire(),
        "done": msg.done,
        "pid": msg.pid,
        "rejected": msg.rejected,
    }
    if msg.known is not None:
        body["known"] = msg.known
    return _envelope(msg.swarm, body)


def decode_control(
    payload: bytes,
    swarm: str,
    agent_id: int | None,
    n: int | None,
    expected_tick: int | None = None,
    n_samples: int | None = None,
) -> ControlMsg:
    """Decode and validate a control payload.

    Parameters
    ----------
    payload : bytes
    swarm : str
    agent_id : int or None
        The agent it must come from (the id in the key: see
        :func:`rd2oc_swarm.wire.keys.parse_agent_id`); None: any.
    n : int or None
        Ambient dimension of ``u``.
    expected_tick : int or None
        If given, the tick it must answer.
    n_samples : int or None
        Number of samples the delta must be for (None: its own ``n``).

    Raises
    ------
    ProtocolError
        For any bad payload, and only it.
    """
    _check_args(swarm, agent_id, n, n_samples)

    def run() -> ControlMsg:
        what = "control"
        obj = _unpack(payload, what, swarm)
        mid = _agent_id(_get(obj, "id", what), "control.id")
        if agent_id is not None and mid != agent_id:
            raise ProtocolError(f"control.id: expected agent {agent_id}, got {mid}")
        tick = _int(_get(obj, "tick", what), "control.tick", 0, MAX_TICK)
        if expected_tick is not None and tick != expected_tick:
            raise ProtocolError(f"control.tick: expected tick {expected_tick}, got {tick}")
        shape = (n,) if n is not None else (None,)
        u = _wire_float_array(_get(obj, "u", what), "control.u", shape, (MAX_DIM,))
        if u.shape[0] == 0:
            raise ProtocolError("control.u: expected at least one coordinate, got shape (0,)")
        delta = _decode_delta(_get(obj, "delta", what), "control.delta", n_samples)
        _origin(delta, mid, "control.delta.origin")
        return trusted(
            ControlMsg,
            swarm=swarm,
            id=mid,
            tick=tick,
            u=u,
            delta=delta,
            done=_bool(_get(obj, "done", what), "control.done"),
            pid=_int(_get(obj, "pid", what), "control.pid", 0, MAX_PID),
            rejected=_int(obj.get("rejected", 0), "control.rejected", 0, MAX_COUNT),
            known=None if obj.get("known") is None else _float(obj["known"], "control.known", 0.0),
        )

    return _guard("control", run)


# ------------------------------------------------------------ setup
def _plain(value: object, name: str, depth: int = 0) -> object:
    """Check a raw scenario value holds only msgpack/JSON plain types, finite floats, bounded depth."""
    if depth > MAX_SCENARIO_DEPTH:
        raise ProtocolError(f"{name}: nested deeper than {MAX_SCENARIO_DEPTH} levels")
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ProtocolError(f"{name}: expected a finite number, got {value!r}")
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{name}[{i}]", depth + 1) for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ProtocolError(f"{name}: keys must be strings, got {type(k).__name__}")
            out[k] = _plain(v, f"{name}.{k}", depth + 1)
        return out
    raise ProtocolError(f"{name}: unsupported type {type(value).__name__}")


@dataclass(frozen=True)
class SetupMsg:
    """The world's reply to agent ``id``'s setup query on ``rd2oc/<swarm>/world/setup``.

    Attributes
    ----------
    swarm : str
    id : int
    scenario : dict
        The raw scenario map (``Scenario.source``); rebuild it with
        ``parse_scenario``. Plain types only, finite floats.
    samples : ndarray, shape=[N, n]
        Target samples: ambient points on the manifold, length unit.
    beta0 : ndarray, shape=[N]
        Initial sample weights, finite and >= 0.
    alpha : float
        Mass the agent transports per step, >= 0.
    capacity : int
        Number of consumption steps of the agent, >= 0.
    tick : int
        The tick the agent joins at.
    """

    swarm: str
    id: int
    scenario: dict
    samples: np.ndarray
    beta0: np.ndarray
    alpha: float
    capacity: int
    tick: int = 0

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "swarm", _swarm(self.swarm))
        s(self, "id", _agent_id(self.id, "id"))
        if not isinstance(self.scenario, Mapping):
            raise ProtocolError(f"scenario: expected a map, got {type(self.scenario).__name__}")
        s(self, "scenario", _plain(self.scenario, "scenario"))
        s(self, "samples", _float_array(self.samples, "samples", (None, None), (MAX_SAMPLES, MAX_DIM)))
        if self.samples.shape[1] == 0:
            raise ProtocolError("samples: expected at least one coordinate per sample, got shape (N, 0)")
        s(self, "beta0", _float_array(self.beta0, "beta0", (self.samples.shape[0],), (MAX_SAMPLES,)))
        if np.any(self.beta0 < 0):
            raise ProtocolError(f"beta0: expected weights >= 0, got {float(self.beta0.min())!r}")
        s(self, "alpha", _float(self.alpha, "alpha", 0.0))
        s(self, "capacity", _int(self.capacity, "capacity", 0, MAX_TICK))
        s(self, "tick", _int(self.tick, "tick", 0, MAX_TICK))

    @property
    def agent_id(self) -> int:
        """Alias of :attr:`id`."""
        return self.id

    @property
    def n(self) -> int:
        """Ambient dimension."""
        return int(self.samples.shape[1])

    @property
    def n_samples(self) -> int:
        """Number of target samples ``N``."""
        return int(self.samples.shape[0])


def encode_setup(msg: SetupMsg) -> bytes:
    """The msgpack payload of a :class:`SetupMsg`."""
    return _envelope(
        msg.swarm,
        {
            "id": msg.id,
            "scenario": msg.scenario,
            "samples": _array_to_wire(msg.samples),
            "beta0": _array_to_wire(msg.beta0),
            "alpha": msg.alpha,
            "capacity": msg.capacity,
            "tick": msg.tick,
        },
    )


def decode_setup(payload: bytes, swarm: str, agent_id: int | None, n: int | None = None) -> SetupMsg:
    """Decode and validate a setup reply (for ``agent_id``; ``n``: the dimension if known).

    Raises
    ------
    ProtocolError
        For any bad payload, and only it.
    """
    _check_args(swarm, agent_id, n)

    def run() -> SetupMsg:
        what = "setup"
        obj = _unpack(payload, what, swarm)
        mid = _agent_id(_get(obj, "id", what), "setup.id")
        if agent_id is not None and mid != agent_id:
            raise ProtocolError(f"setup.id: expected agent {agent_id}, got {mid}")
        samples = _wire_float_array(_get(obj, "samples", what), "setup.samples", (None, n), (MAX_SAMPLES, MAX_DIM))
        scenario = _get(obj, "scenario", what)
        if not isinstance(scenario, dict):
            raise ProtocolError(f"setup.scenario: expected a map, got {type(scenario).__name__}")
        return SetupMsg(
            swarm=swarm,
            id=mid,
            scenario=scenario,
            samples=samples,
            beta0=_wire_float_array(_get(obj, "beta0", what), "setup.beta0", (samples.shape[0],), (MAX_SAMPLES,)),
            alpha=_float(_get(obj, "alpha", what), "setup.alpha", 0.0),
            capacity=_int(_get(obj, "capacity", what), "setup.capacity", 0, MAX_TICK),
            tick=_int(_get(obj, "tick", what), "setup.tick", 0, MAX_TICK),
        )

    return _guard("setup", run)


def encode_setup_request(swarm: str, agent_id: int) -> bytes:
    """The payload of an agent's setup query: ``{"schema", "swarm", "id"}``."""
    return _envelope(validate_swarm(swarm), {"id": validate_agent_id(agent_id)})


def decode_setup_request(payload: bytes, swarm: str) -> int:
    """The agent id a setup query asks for.

    Raises
    ------
    ProtocolError
        For any bad payload, and only it.
    """
    _check_args(swarm)
    return _guard("setup request", lambda: _agent_id(_get(_unpack(payload, "setup request", swarm), "id", "setup request"), "setup request.id"))


# ------------------------------------------------------------ signed envelopes
def encode_signed(body: bytes, kind: str, swarm: str, agent_id: int, key: bytes) -> bytes:
    """Wrap a message's payload in a signed envelope: ``{"schema", "swarm", "id", "body", "mac"}``.

    Parameters
    ----------
    body : bytes
        The message's own payload (e.g. :func:`encode_state`'s), carried as is.
    kind : str
        What ``body`` is, one of :data:`rd2oc_swarm.wire.auth.KINDS`; part of the MAC input.
    swarm : str
    agent_id : int
        The agent whose key signs it (for a state: the agent it is for).
    key : bytes
        That agent's key (:func:`rd2oc_swarm.wire.auth.agent_key`).
    """
    return _envelope(validate_swarm(swarm), {"id": validate_agent_id(agent_id), "body": bytes(body),
                                            "mac": auth.mac(key, kind, body)})


def decode_signed(payload: bytes, kind: str, swarm: str, key_for: Callable[[int], bytes],
                  agent_id: int | None = None) -> tuple[int, bytes]:
    """Open a signed envelope: check it, verify its MAC, return ``(agent id, body)``.

    Parameters
    ----------
    payload : bytes
    kind : str
        The kind the receiver expects (:data:`rd2oc_swarm.wire.auth.KINDS`).
    swarm : str
    key_for : callable
        Agent id -> that agent's key (the world: its keyring; an agent: its own key).
    agent_id : int or None
        The agent it must be signed for (the id in the key expression, or
        the receiver's own); None: any (the envelope's ``id`` picks the key).

    Returns
    -------
    agent_id : int
        The envelope's ``id``; the body must then be decoded for this agent.
    body : bytes
        The message's payload, to decode with its own decoder.

    Raises
    ------
    ProtocolError
        Not an envelope (an unsigned message included), another swarm or
        agent, or a MAC that does not verify; and only it.
    """
    _check_args(swarm, agent_id)
    if kind not in auth.KINDS:
        raise ValueError(f"kind: expected one of {list(auth.KINDS)}, got {kind!r}")
    what = f"signed {kind}"

    def run() -> tuple[int, bytes]:
        obj = _unpack(payload, what, swarm, signed=True)
        if "mac" not in obj or "body" not in obj:
            raise ProtocolError(f"{what}: an unsigned message (no 'body' and 'mac'); this receiver accepts signed messages only")
        mid = _agent_id(_get(obj, "id", what), f"{what}.id")
        if agent_id is not None and mid != agent_id:
            raise ProtocolError(f"{what}.id: expected agent {agent_id}, got {mid}")
        body, tag = obj["body"], obj["mac"]
        if not isinstance(body, bytes):
            raise ProtocolError(f"{what}.body: expected bytes, got {type(body).__name__}")
        if not isinstance(tag, bytes) or len(tag) != auth.MAC_BYTES:
            raise ProtocolError(f"{what}.mac: expected {auth.MAC_BYTES} bytes, got "
                                f"{len(tag) if isinstance(tag, bytes) else type(tag).__name__}")
        if not auth.verify(key_for(mid), kind, body, tag):
            raise ProtocolError(f"{what}: the MAC does not verify with agent {mid}'s key (forged, or signed with another key)")
        return mid, body

    return _guard(what, run)


# ------------------------------------------------------------ admin
@dataclass(frozen=True)
class AgentStatus:
    """One agent in a status reply.

    Attributes
    ----------
    id : int
    pid : int
        Its process id as it reported (0 if not known yet).
    alive : bool
        Its liveliness token exists.
    misses : int
        Ticks it failed to answer in time.
    x : ndarray, shape=[n], or None
        Its latest position (ambient coordinates, length unit).
    rejected : int
        State messages the agent reported it rejected (its latest control's
        ``rejected``; optional on the wire, 0 when absent).
    """

    id: int
    pid: int
    alive: bool
    misses: int = 0
    x: np.ndarray | None = None
    rejected: int = 0

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "id", _agent_id(self.id, "agents.id"))
        s(self, "pid", _int(self.pid, "agents.pid", 0, MAX_PID))
        s(self, "alive", _bool(self.alive, "agents.alive"))
        s(self, "misses", _int(self.misses, "agents.misses", 0, MAX_COUNT))
        s(self, "x", _opt(self.x, lambda x: _float_array(x, "agents.x", (None,), (MAX_DIM,))))
        s(self, "rejected", _int(self.rejected, "agents.rejected", 0, MAX_COUNT))

    def as_dict(self) -> dict:
        """JSON-ready form (``x`` as a list or None)."""
        return {"id": self.id, "pid": self.pid, "alive": self.alive, "misses": self.misses,
                "x": None if self.x is None else self.x.tolist(), "rejected": self.rejected}


@dataclass(frozen=True)
class StatusReply:
    """The world's answer on ``rd2oc/<swarm>/admin/status``.

    Attributes
    ----------
    swarm : str
    tick : int
        The tick in progress.
    mode : str
        ``"lockstep"`` or ``"realtime"``.
    agents : tuple of AgentStatus
        In increasing id (constructing sorts them).
    rejected_messages : int
        Messages dropped because they failed validation.
    misses : int
        Total controls that missed their tick.
    steps : int or None
        Ticks the run lasts (None: until stopped).
    run_dir : str or None
        The run folder the world records into.
    world_pid : int
    """

    swarm: str
    tick: int
    mode: str
    agents: tuple[AgentStatus, ...] = ()
    rejected_messages: int = 0
    misses: int = 0
    steps: int | None = None
    run_dir: str | None = None
    world_pid: int = 0

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "swarm", _swarm(self.swarm))
        s(self, "tick", _int(self.tick, "tick", 0, MAX_TICK))
        s(self, "mode", _str(self.mode, "mode", MODES))
        if not isinstance(self.agents, (list, tuple)) or len(self.agents) > MAX_AGENTS:
            raise ProtocolError(f"agents: expected a list of at most {MAX_AGENTS} agents")
        agents = sorted((a if isinstance(a, AgentStatus) else AgentStatus(**a) for a in self.agents), key=lambda a: a.id)
        if len({a.id for a in agents}) != len(agents):
            raise ProtocolError("agents: an id appears twice")
        s(self, "agents", tuple(agents))
        s(self, "rejected_messages", _int(self.rejected_messages, "rejected_messages", 0, MAX_COUNT))
        s(self, "misses", _int(self.misses, "misses", 0, MAX_COUNT))
        s(self, "steps", _opt(self.steps, lambda v: _int(v, "steps", 0, MAX_TICK)))
        s(self, "run_dir", _opt(self.run_dir, lambda v: _str(v, "run_dir")))
        s(self, "world_pid", _int(self.world_pid, "world_pid", 0, MAX_PID))

    def as_dict(self) -> dict:
        """JSON-ready form: what ``rd2oc-swarm status --json`` prints (plus ``schema``)."""
        return {
            "schema": SCHEMA_VERSION,
            "swarm": self.swarm,
            "tick": self.tick,
            "mode": self.mode,
            "agents": [a.as_dict() for a in self.agents],
            "rejected_messages": self.rejected_messages,
            "misses": self.misses,
            "steps": self.steps,
            "run_dir": self.run_dir,
            "world_pid": self.world_pid,
        }


def encode_status_request(swarm: str) -> bytes:
    """The payload of a status query (an empty payload is accepted too)."""
    return _envelope(validate_swarm(swarm), {})


def decode_status_request(payload: bytes, swarm: str) -> None:
    """Check a status query; an empty payload is valid (any zenoh tool can ask).

    Raises
    ------
    ProtocolError
    """
    _check_args(swarm)
    _guard("status request", lambda: _unpack(payload, "status request", swarm, allow_empty=True))


def encode_status_reply(reply: StatusReply) -> bytes:
    """The msgpack payload of a :class:`StatusReply`."""
    return _pack(reply.as_dict())


def decode_status_reply(payload: bytes, swarm: str) -> StatusReply:
    """Decode and validate a status reply.

    Raises
    ------
    ProtocolError
    """
    _check_args(swarm)

    def run() -> StatusReply:
        what = "status"
        obj = _unpack(payload, what, swarm)
        raw_agents = _get(obj, "agents", what)
        if not isinstance(raw_agents, list) or len(raw_agents) > MAX_AGENTS:
            raise ProtocolError(f"status.agents: expected a list of at most {MAX_AGENTS} agents")
        agents = []
        for i, a in enumerate(raw_agents):
            where = f"status.agents[{i}]"
            if not isinstance(a, dict):
                raise ProtocolError(f"{where}: expected a map, got {type(a).__name__}")
            x = _get(a, "x", where)
            agents.append(
                AgentStatus(
                    id=_get(a, "id", where),
                    pid=_get(a, "pid", where),
                    alive=_get(a, "alive", where),
                    misses=_get(a, "misses", where),
                    x=None if x is None else _wire_float_array(x, f"{where}.x", (None,), (MAX_DIM,)),
                    rejected=a.get("rejected", 0),
                )
            )
        return StatusReply(
            swarm=swarm,
            tick=_get(obj, "tick", what),
            mode=_get(obj, "mode", what),
            agents=tuple(agents),
            rejected_messages=_get(obj, "rejected_messages", what),
            misses=_get(obj, "misses", what),
            steps=_get(obj, "steps", what),
            run_dir=_get(obj, "run_dir", what),
            world_pid=_get(obj, "world_pid", what),
        )

    return _guard("status", run)


@dataclass(frozen=True)
class AddRequest:
    """An add query on ``rd2oc/<swarm>/admin/add``.

    Attributes
    ----------
    count : int
        Agents to add, in ``[1, MAX_ADD]``.
    at : ndarray, shape=[n], or None
        Where to start them (ambient coordinates; the world projects it onto
        the manifold); None: the scenario's initial distribution.
    """

    count: int = 1
    at: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "count", _int(self.count, "count", 1, MAX_ADD))
        object.__setattr__(self, "at", _opt(self.at, lambda a: _float_array(a, "at", (None,), (MAX_DIM,))))


def encode_add_request(swarm: str, count: int = 1, at: Sequence[float] | np.ndarray | None = None) -> bytes:
    """The payload of an add query: ``{"count", "at"}`` (``at`` a list of floats or null)."""
    req = AddRequest(count, at)
    return _envelope(validate_swarm(swarm), {"count": req.count, "at": None if req.at is None else req.at.tolist()})


def decode_add_request(payload: bytes, swarm: str, n: int | None = None) -> AddRequest:
    """Decode and validate an add query (``n``: the dimension ``at`` must have).

    Raises
    ------
    ProtocolError
    """
    _check_args(swarm, n=n)

    def run() -> AddRequest:
        obj = _unpack(payload, "add", swarm)
        at = _get(obj, "at", "add")
        shape = (n,) if n is not None else (None,)
        return AddRequest(
            _get(obj, "count", "add"), None if at is None else _wire_float_array(at, "add.at", shape, (MAX_DIM,))
        )

    return _guard("add", run)


def encode_add_reply(swarm: str, ids: Iterable[int]) -> bytes:
    """The payload of an add reply: ``{"ids": [...]}``, the new agents' ids."""
    return _envelope(validate_swarm(swarm), {"ids": list(_ids(list(ids), "ids"))})


def decode_add_reply(payload: bytes, swarm: str) -> tuple[int, ...]:
    """The ids of the agents an add query created.

    Raises
    ------
    ProtocolError
    """
    _check_args(swarm)
    return _guard("add reply", lambda: _ids(_get(_unpack(payload, "add reply", swarm), "ids", "add reply"), "add reply.ids"))


def encode_kill_request(swarm: str, ids: Iterable[int]) -> bytes:
    """The payload of a kill query: ``{"ids": [...]}``."""
    return _envelope(validate_swarm(swarm), {"ids": list(_ids(list(ids), "ids"))})


def decode_kill_request(payload: bytes, swarm: str) -> tuple[int, ...]:
    """The ids a kill query names (in the order given).

    Raises
    ------
    ProtocolError
    """
    _check_args(swarm)
    return _guard("kill", lambda: _ids(_get(_unpack(payload, "kill", swarm), "ids", "kill"), "kill.ids"))


@dataclass(frozen=True)
class KillReply:
    """The answer to a kill query: which ids were killed, which were unknown."""

    killed: tuple[int, ...] = ()
    unknown: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "killed", _ids(list(self.killed), "killed"))
        object.__setattr__(self, "unknown", _ids(list(self.unknown), "unknown"))


def encode_kill_reply(swarm: str, killed: Iterable[int], unknown: Iterable[int] = ()) -> bytes:
    """The payload of a kill reply: ``{"killed": [...], "unknown": [...]}``."""
    r = KillReply(tuple(killed), tuple(unknown))
    return _envelope(validate_swarm(swarm), {"killed": list(r.killed), "unknown": list(r.unknown)})


def decode_kill_reply(payload: bytes, swarm: str) -> KillReply:
    """Decode and validate a kill reply.

    Raises
    ------
    ProtocolError
    """
    _check_args(swarm)

    def run() -> KillReply:
        obj = _unpack(payload, "kill reply", swarm)
        return KillReply(
            _ids(_get(obj, "killed", "kill reply"), "kill reply.killed"),
            _ids(_get(obj, "unknown", "kill reply"), "kill reply.unknown"),
        )

    return _guard("kill reply", run)


def encode_stop_request(swarm: str) -> bytes:
    """The payload of a stop query: ``{"schema", "swarm"}`` (an empty payload is refused)."""
    return _envelope(validate_swarm(swarm), {})


def decode_stop_request(payload: bytes, swarm: str) -> None:
    """Check a stop query; it must name the swarm (so a stray empty query cannot stop a run).

    Raises
    ------
    ProtocolError
    """
    _check_args(swarm)
    _guard("stop", lambda: _unpack(payload, "stop", swarm))


def encode_stop_reply(swarm: str) -> bytes:
    """The payload of a stop reply: ``{"stopping": true}``."""
    return _envelope(validate_swarm(swarm), {"stopping": True})


def decode_stop_reply(payload: bytes, swarm: str) -> bool:
    """Whether the world accepted a stop query.

    Raises
    ------
    ProtocolError
    """
    _check_args(swarm)
    return _guard("stop reply", lambda: _bool(_get(_unpack(payload, "stop reply", swarm), "stopping", "stop reply"), "stop reply.stopping"))


def encode_error(swarm: str, message: str) -> bytes:
    """An error reply (``query.reply_err``) to any query: ``{"error": str}``."""
    return _envelope(validate_swarm(swarm), {"error": _str(str(message)[:MAX_STR], "error")})


def decode_error(payload: bytes, swarm: str) -> str:
    """The message of an error reply.

    Raises
    ------
    ProtocolError
    """
    _check_args(swarm)
    return _guard("error", lambda: _str(_get(_unpack(payload, "error", swarm), "error", "error"), "error.error"))


__all__ = [
    "SCHEMA_VERSION", "DTYPES", "MAX_PAYLOAD", "MAX_DIM", "MAX_SAMPLES", "MAX_INBOX", "MAX_AGENTS", "MAX_ADD",
    "MAX_TICK", "MAX_COUNT", "MAX_PID", "MAX_STR", "MAX_SCENARIO_DEPTH", "MODES",
    "InboxEntry", "StateMsg", "ControlMsg", "SetupMsg", "AgentStatus", "StatusReply", "AddRequest", "KillReply",
    "encode_state", "encode_state_fields", "trusted", "decode_state", "decode_state_flat",
    "encode_control", "decode_control", "encode_setup", "decode_setup",
    "encode_setup_request", "decode_setup_request", "encode_status_request", "decode_status_request",
    "encode_status_reply", "decode_status_reply", "encode_add_request", "decode_add_request",
    "encode_add_reply", "decode_add_reply", "encode_kill_request", "decode_kill_request",
    "encode_kill_reply", "decode_kill_reply", "encode_stop_request", "decode_stop_request",
    "encode_stop_reply", "decode_stop_reply", "encode_error", "decode_error", "encode_signed", "decode_signed",
]  # fmt: skip
