"""Every message of the distributed swarm: one typed form each, decoded and validated in compiled code.

Every message is a msgpack map with string keys holding ``"schema"``
(:data:`SCHEMA_VERSION`) and ``"swarm"``; docs/protocol.md documents each
field (type, unit, frame). The forms are :mod:`msgspec` structs: decoding
checks types, ranges and required keys in C, and the few rules a type cannot
state (array lengths, finite values, the ledger's rules) follow in numpy.
Every decoder raises :class:`~rd2oc_swarm.errors.ProtocolError`, and only it,
for any bad payload, so a receiver can drop and count with one ``except``.
An unknown extra key is ignored (a newer sender may add optional fields); a
change of an existing field's meaning or type bumps :data:`SCHEMA_VERSION`.

Arrays travel as raw little-endian bytes: float64 for positions, vectors,
samples, weights and ledger values; int64 for ids, versions, indices and the
delta's part table. A ledger delta's and a report's wire forms, and their
checks, are in :mod:`rd2oc_swarm.wire.deltas`.

Signed messages
---------------
In the secure profile a state, control, setup query or setup reply travels
inside a :class:`Signed` envelope: ``body`` the message's own payload,
``mac`` its HMAC-SHA256 with agent ``id``'s key (:mod:`rd2oc_swarm.wire.auth`).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

import msgspec
import numpy as np
from msgspec import Meta, Struct

from ..coverage.delta import AGENT, MAX_VERSION, SINCE, Delta, Versions
from ..errors import ProtocolError
from . import auth
from .deltas import (
    _F8,
    _I8,
    EMPTY_DELTA,
    MAX_AGENTS,
    WireDelta,
    WireVersions,
    _floats,
    _ints,
    delta_from_wire,
    versions_from_wire,
    wire_delta,
    wire_versions,
)
from .keys import MAX_AGENT_ID

#: Version of the message schema this module reads and writes.
SCHEMA_VERSION = 4
#: Largest payload a decoder accepts, bytes.
MAX_PAYLOAD = 64 * 2**20
#: Largest ambient dimension ``n`` of a position or vector.
MAX_DIM = 64
#: Most target samples ``N`` a setup message may carry.
MAX_SAMPLES = 1_000_000
#: Most agents one add request may ask for.
MAX_ADD = 1024
#: Largest tick accepted (about 350 years at 100 Hz).
MAX_TICK = 2**40
#: Largest counter (misses, rejected messages) and pid accepted.
MAX_COUNT = 2**63 - 1
MAX_PID = 2**31 - 1
#: Longest string field (a run folder, an error message), characters.
MAX_STR = 4096
#: Deepest nesting of the raw scenario map in a setup message.
MAX_SCENARIO_DEPTH = 16
#: Run modes of the world.
MODES = ("lockstep", "realtime")
#: Phases of a run, in order.
PHASES = ("waiting", "running", "finishing", "finished")

Swarm = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
AgentId = Annotated[int, Meta(ge=0, le=MAX_AGENT_ID)]
Tick = Annotated[int, Meta(ge=0, le=MAX_TICK)]
Version = Annotated[int, Meta(ge=0, le=MAX_VERSION)]
RunId = Annotated[str, Meta(pattern=r"^[0-9a-f]{0,32}$")]
Count = Annotated[int, Meta(ge=0, le=MAX_COUNT)]
Pid = Annotated[int, Meta(ge=0, le=MAX_PID)]
Amount = Annotated[float, Meta(ge=0.0, le=sys.float_info.max)]  # finite: NaN and inf fail
Text = Annotated[str, Meta(max_length=MAX_STR)]
Ids = Annotated[list[AgentId], Meta(max_length=MAX_AGENTS)]
Point = Annotated[list[float], Meta(min_length=1, max_length=MAX_DIM)]

T = TypeVar("T")


class _Message(Struct, kw_only=True, frozen=True):
    schema: int = SCHEMA_VERSION
    swarm: Swarm


class _Header(Struct):
    """What every message must carry (read first, so that neither key can be left out)."""

    schema: int
    swarm: str


# ------------------------------------------------------------------ the tick
class StateMsg(_Message, kw_only=True, frozen=True):
    """World -> agent ``id``, once per tick, on ``rd2oc/<swarm>/agent/<id>/state``.

    ``x``, ``v``: the agent's position and velocity at ``t`` (float64, ``n``
    each; ambient coordinates, length unit and length unit / s). ``heard``:
    the senders (int64, increasing) whose deltas of the previous tick
    ``inbox`` joins; ``since``: the least versions reported by the agents in
    range now, which will hear this tick's delta (absent: none in range);
    ``kept``: the version of the agent's own ledger row the world holds.
    ``final``: the last state of the run (or of this agent: killed).
    """

    id: AgentId
    tick: Tick
    t: Amount
    x: bytes
    v: bytes
    final: bool = False
    heard: bytes = b""
    since: WireVersions | None = None
    kept: Version = 0
    inbox: WireDelta = EMPTY_DELTA


class ControlMsg(_Message, kw_only=True, frozen=True):
    """Agent ``id`` -> world, once per tick, on ``rd2oc/<swarm>/agent/<id>/control``.

    ``u``: the covariant acceleration ``u_k`` (float64, ``n``; tangent at
    ``x_k``, length unit / s^2, applied over ``[t_k, t_k + dt]``). ``delta``:
    the agent's outgoing ledger delta; ``held``: what its ledger holds
    (its report). ``known``: the mass it believes the team consumed.
    """

    id: AgentId
    tick: Tick
    u: bytes
    done: bool = False
    pid: Pid = 0
    rejected: Count = 0
    known: Amount | None = None
    held: WireVersions = WireVersions()
    delta: WireDelta = EMPTY_DELTA


@dataclass(frozen=True, slots=True)
class State:
    """A decoded :class:`StateMsg` (arrays read-only)."""

    id: int
    tick: int
    t: float
    x: np.ndarray
    v: np.ndarray
    final: bool
    heard: np.ndarray
    since: Versions | None
    kept: int
    inbox: Delta


@dataclass(frozen=True, slots=True)
class Control:
    """A decoded :class:`ControlMsg` (arrays read-only); ``wire`` is its delta as received, for relaying."""

    id: int
    tick: int
    u: np.ndarray
    done: bool
    pid: int
    rejected: int
    known: float | None
    held: Versions
    delta: Delta
    wire: WireDelta


_ENCODER = msgspec.msgpack.Encoder()
_HEADER = msgspec.msgpack.Decoder(_Header)
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {}


def _decode(payload: bytes, cls: type[T], what: str, swarm: str) -> T:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"{what}: expected bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"{what}: {len(payload)} bytes, more than {MAX_PAYLOAD}")
    dec = _DECODERS.get(cls)
    if dec is None:
        dec = _DECODERS[cls] = msgspec.msgpack.Decoder(cls)
    try:
        head = _HEADER.decode(payload)
        if head.schema != SCHEMA_VERSION:
            raise ProtocolError(f"{what}.schema: expected {SCHEMA_VERSION}, got {head.schema}")
        if head.swarm != swarm:
            raise ProtocolError(f"{what}.swarm: expected {swarm!r}, got {head.swarm!r:.80}")
        return dec.decode(payload)
    except msgspec.ValidationError as exc:
        raise ProtocolError(f"{what}: {exc}{_envelope_hint(payload, cls)}") from None
    except msgspec.DecodeError as exc:
        raise ProtocolError(f"{what}: not a msgpack map ({exc})") from None
    except RecursionError:
        raise ProtocolError(f"{what}: nested too deeply") from None


class _Keys(Struct):
    body: Any = None
    mac: Any = None


def _envelope_hint(payload: bytes, cls: type) -> str:
    """Why a message failed, when the reason is that it is, or is not, signed (the failure path only)."""
    try:
        keys = msgspec.msgpack.decode(payload, type=_Keys)
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
        return ""
    if cls is Signed and keys.body is None and keys.mac is None:
        return " (an unsigned message: this receiver accepts signed messages only)"
    if cls is not Signed and keys.body is not None and keys.mac is not None:
        return " (a signed message, but this receiver has no key)"
    return ""


def encode(msg: Struct) -> bytes:
    """The msgpack payload of any message of this module."""
    return _ENCODER.encode(msg)


def _expect_id(what: str, got: int, want: int | None) -> None:
    if want is not None and got != want:
        raise ProtocolError(f"{what}.id: expected agent {want}, got {got}")


def encode_state(
    swarm: str,
    agent_id: int,
    tick: int,
    t: float,
    x: np.ndarray,
    v: np.ndarray,
    final: bool,
    heard: Sequence[int],
    since: Versions | None,
    inbox: WireDelta,
    kept: int = 0,
) -> bytes:
    """A state's payload from the world's own fields (valid by construction: not checked)."""
    return _ENCODER.encode(StateMsg(
        swarm=swarm, id=agent_id, tick=tick, t=t, x=x.astype(_F8, copy=False).tobytes(),
        v=v.astype(_F8, copy=False).tobytes(), final=final, heard=np.asarray(heard, dtype=_I8).tobytes(),
        since=None if since is None else wire_versions(since), kept=kept, inbox=inbox,
    ))  # fmt: skip


def decode_state(payload: bytes, swarm: str, agent_id: int | None, n: int, n_samples: int) -> State:
    """Decode and validate a state for agent ``agent_id`` (None: any) of dimension ``n`` and ``n_samples`` samples.

    Raises
    ------
    ProtocolError
    """
    msg = _decode(payload, StateMsg, "state", swarm)
    _expect_id("state", msg.id, agent_id)
    heard = _ints(msg.heard, "state.heard")
    if heard.shape[0] and (heard[0] < 0 or heard[-1] > MAX_AGENT_ID or not (heard[1:] > heard[:-1]).all()):
        raise ProtocolError(f"state.heard: expected strictly increasing agent ids in [0, {MAX_AGENT_ID}]")
    since = None if msg.since is None else versions_from_wire(msg.since, "state.since")
    return State(
        id=msg.id, tick=msg.tick, t=msg.t, x=_floats(msg.x, "state.x", n), v=_floats(msg.v, "state.v", n),
        final=msg.final, heard=heard, since=since, kept=msg.kept,
        inbox=delta_from_wire(msg.inbox, n_samples, one_sender=False, name="state.inbox"),
    )  # fmt: skip


def encode_control(
    swarm: str,
    agent_id: int,
    tick: int,
    u: np.ndarray,
    delta: Delta,
    held: Versions,
    done: bool,
    pid: int,
    rejected: int = 0,
    known: float | None = None,
) -> bytes:
    """A control's payload from an agent's own fields (valid by construction: not checked)."""
    return _ENCODER.encode(ControlMsg(
        swarm=swarm, id=agent_id, tick=tick, u=u.astype(_F8, copy=False).tobytes(), done=done, pid=pid,
        rejected=rejected, known=known, held=wire_versions(held), delta=wire_delta(delta),
    ))  # fmt: skip


def decode_control(payload: bytes, swarm: str, agent_id: int | None, n: int, n_samples: int) -> Control:
    """Decode and validate a control from agent ``agent_id`` (the id in its key; None: any).

    Its delta holds one part per agent, strictly increasing.

    Raises
    ------
    ProtocolError
    """
    msg = _decode(payload, ControlMsg, "control", swarm)
    _expect_id("control", msg.id, agent_id)
    return Control(
        id=msg.id, tick=msg.tick, u=_floats(msg.u, "control.u", n), done=msg.done, pid=msg.pid,
        rejected=msg.rejected, known=msg.known, held=versions_from_wire(msg.held, "control.held"),
        delta=delta_from_wire(msg.delta, n_samples, one_sender=True, name="control.delta"), wire=msg.delta,
    )  # fmt: skip


# ------------------------------------------------------------------ joining
class SetupRequest(_Message, kw_only=True, frozen=True):
    """Agent ``id`` -> world, a query on ``rd2oc/<swarm>/world/setup``.

    ``run``: the run the agent took part in (the ``run`` of its first setup
    reply), asking again after the world's token came back; empty for a new
    process.
    """

    id: AgentId
    run: RunId = ""


class SetupMsg(_Message, kw_only=True, frozen=True):
    """The world's reply to agent ``id``'s setup query.

    ``scenario``: the raw scenario map (plain types, finite floats; rebuild
    it with :func:`~rd2oc_swarm.scenario.parse_scenario`); ``samples``:
    float64, ``N x n`` row-major (ambient points, length unit); ``beta0``:
    float64, ``N`` initial weights; ``alpha``: mass per step; ``capacity``:
    consumption steps; ``tick``: the tick the agent joins at; ``row``: the
    agent's own ledger row as the world holds it (a delta of one part for
    ``id`` from version 0, or empty), which an agent started again under its
    id begins from; ``run``: the run's id (32 hex digits), the same for a
    world resumed from the run's journal.
    """

    id: AgentId
    scenario: dict[str, Any]
    n: Annotated[int, Meta(ge=1, le=MAX_DIM)]
    samples: bytes
    beta0: bytes
    alpha: Amount
    capacity: Annotated[int, Meta(ge=0, le=MAX_TICK)]
    tick: Tick = 0
    row: WireDelta = EMPTY_DELTA
    run: RunId = ""

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """``(samples, beta0)``: shape=[N, n] and [N], validated.

        Raises
        ------
        ProtocolError
        """
        flat = _floats(self.samples, "setup.samples")
        if flat.shape[0] % self.n:
            raise ProtocolError(f"setup.samples: {flat.shape[0]} float64, not a multiple of n = {self.n}")
        samples = flat.reshape(-1, self.n)
        if samples.shape[0] > MAX_SAMPLES:
            raise ProtocolError(f"setup.samples: {samples.shape[0]} samples, at most {MAX_SAMPLES}")
        beta0 = _floats(self.beta0, "setup.beta0", samples.shape[0])
        if (beta0 < 0).any():
            raise ProtocolError(f"setup.beta0: expected weights >= 0, got {float(beta0.min())!r}")
        return samples, beta0

    def own_row(self, n_samples: int) -> Delta:
        """:attr:`row` as a delta, validated: at most one part, for agent :attr:`id`, from version 0.

        Raises
        ------
        ProtocolError
        """
        row = delta_from_wire(self.row, n_samples, one_sender=True, name="setup.row")
        if row.n_parts > 1:
            raise ProtocolError(f"setup.row: expected at most one part, got {row.n_parts}")
        if row.n_parts and (int(row.parts[0, AGENT]) != self.id or int(row.parts[0, SINCE]) != 0):
            raise ProtocolError(
                f"setup.row.parts[0]: expected agent {self.id} from version 0, got agent {int(row.parts[0, AGENT])} "
                f"from version {int(row.parts[0, SINCE])}"
            )
        return row


def setup_message(
    swarm: str,
    agent_id: int,
    scenario: Mapping[str, Any],
    samples: np.ndarray,
    beta0: np.ndarray,
    alpha: float,
    capacity: int,
    tick: int,
    row: Delta | None = None,
    run: str = "",
) -> SetupMsg:
    """The world's setup reply for ``agent_id`` (``row``: its own ledger row as the world holds it)."""
    return SetupMsg(swarm=swarm, id=agent_id, scenario=dict(scenario), n=int(samples.shape[1]),
                    samples=np.ascontiguousarray(samples, dtype=_F8).tobytes(),
                    beta0=np.ascontiguousarray(beta0, dtype=_F8).tobytes(), alpha=alpha, capacity=capacity,
                    tick=tick, row=EMPTY_DELTA if row is None else wire_delta(row), run=run)  # fmt: skip


def _plain(value: object, name: str, depth: int = 0) -> None:
    """Only plain types, finite floats, bounded depth (a scenario map from elsewhere)."""
    if depth > MAX_SCENARIO_DEPTH:
        raise ProtocolError(f"{name}: nested deeper than {MAX_SCENARIO_DEPTH} levels")
    if isinstance(value, float) and not math.isfinite(value):
        raise ProtocolError(f"{name}: expected a finite number, got {value!r}")
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ProtocolError(f"{name}: expected string keys, got {k!r:.40}")
            _plain(v, f"{name}.{k}", depth + 1)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _plain(v, f"{name}[{i}]", depth + 1)
    elif value is not None and not isinstance(value, (bool, int, float, str)):
        raise ProtocolError(f"{name}: expected plain data, got {type(value).__name__}")


def decode_setup(payload: bytes, swarm: str, agent_id: int | None) -> SetupMsg:
    """Decode and validate a setup reply (its arrays: :meth:`SetupMsg.arrays`).

    Raises
    ------
    ProtocolError
    """
    msg = _decode(payload, SetupMsg, "setup", swarm)
    _expect_id("setup", msg.id, agent_id)
    _plain(msg.scenario, "setup.scenario")
    msg.own_row(msg.arrays()[1].shape[0])
    return msg


def decode_setup_request(payload: bytes, swarm: str) -> SetupRequest:
    """A setup query (the agent id it asks for, the run it took part in).

    Raises
    ------
    ProtocolError
    """
    return _decode(payload, SetupRequest, "setup request", swarm)


# ------------------------------------------------------------------ signed envelopes
class Signed(_Message, kw_only=True, frozen=True):
    """A message signed with agent ``id``'s key: ``body`` the payload, ``mac`` its HMAC-SHA256."""

    id: AgentId
    body: bytes
    mac: Annotated[bytes, Meta(min_length=auth.MAC_BYTES, max_length=auth.MAC_BYTES)]


def encode_signed(body: bytes, kind: str, swarm: str, agent_id: int, key: bytes) -> bytes:
    """Wrap a payload in a :class:`Signed` envelope (``kind``: one of :data:`rd2oc_swarm.wire.auth.KINDS`)."""
    return _ENCODER.encode(Signed(swarm=swarm, id=agent_id, body=bytes(body), mac=auth.mac(key, kind, body)))


def decode_signed(
    payload: bytes, kind: str, swarm: str, key_for: Callable[[int], bytes], agent_id: int | None = None
) -> tuple[int, bytes]:
    """Open a signed envelope: ``(agent id, body)`` once its MAC verifies with ``key_for(id)``.

    Raises
    ------
    ProtocolError
        Not an envelope (an unsigned message included), another swarm or
        agent, or a MAC that does not verify.
    """
    if kind not in auth.KINDS:
        raise ValueError(f"kind: expected one of {list(auth.KINDS)}, got {kind!r}")
    what = f"signed {kind}"
    msg = _decode(payload, Signed, what, swarm)
    _expect_id(what, msg.id, agent_id)
    if not auth.verify(key_for(msg.id), kind, msg.body, msg.mac):
        raise ProtocolError(
            f"{what}: the MAC does not verify with agent {msg.id}'s key (forged, or signed with another key)"
        )
    return msg.id, msg.body


# ------------------------------------------------------------------ admin
class AgentStatus(Struct, kw_only=True, frozen=True):
    """One agent in a status reply: ``x`` its latest position, ``rejected`` the states it rejected."""

    id: AgentId
    pid: Pid = 0
    alive: bool = False
    misses: Count = 0
    x: Point | None = None
    rejected: Count = 0


class LedgerStatus(Struct, kw_only=True, frozen=True):
    """Per agent: ``own`` the mass it consumed (the world's mirror), ``known`` what it reported knowing consumed."""

    id: AgentId
    own: Amount
    known: Amount | None = None


class StatusRequest(_Message, kw_only=True, frozen=True):
    """A status query (an empty payload is accepted too)."""


class StatusReply(_Message, kw_only=True, frozen=True):
    """The world's answer on ``rd2oc/<swarm>/admin/status`` (docs/protocol.md lists every field)."""

    tick: Tick
    mode: Literal["lockstep", "realtime"]
    phase: Literal["waiting", "running", "finishing", "finished"] = "running"
    agents: Annotated[list[AgentStatus], Meta(max_length=MAX_AGENTS)] = []
    rejected_messages: Count = 0
    misses: Count = 0
    late_controls: Count = 0
    overruns: Count = 0
    steps: Tick | None = None
    dt: Amount = 0.0
    run_dir: Text | None = None
    world_pid: Pid = 0
    signed: bool = False
    coverage: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.0
    ledgers: Annotated[list[LedgerStatus], Meta(max_length=MAX_AGENTS)] = []


class AddRequest(_Message, kw_only=True, frozen=True):
    """Add ``count`` agents, at ``at`` (ambient coordinates, projected) or the scenario's start."""

    count: Annotated[int, Meta(ge=1, le=MAX_ADD)] = 1
    at: Point | None = None


class AddReply(_Message, kw_only=True, frozen=True):
    ids: Ids


class KillRequest(_Message, kw_only=True, frozen=True):
    ids: Annotated[list[AgentId], Meta(min_length=1, max_length=MAX_AGENTS)]


class KillReply(_Message, kw_only=True, frozen=True):
    killed: Ids = []
    unknown: Ids = []


class StopRequest(_Message, kw_only=True, frozen=True):
    """Stop the run (it must name the swarm: a stray empty query cannot stop a run)."""


class StopReply(_Message, kw_only=True, frozen=True):
    stopping: bool = True


class ErrorReply(_Message, kw_only=True, frozen=True):
    """An error reply (``query.reply_err``) to any query."""

    error: Text


def decode(payload: bytes, cls: type[T], swarm: str, what: str) -> T:
    """Decode and validate any admin or setup-request message of type ``cls``.

    A status query may also be an empty payload.

    Raises
    ------
    ProtocolError
    """
    if cls is StatusRequest and isinstance(payload, (bytes, bytearray, memoryview)) and not payload:
        return StatusRequest(swarm=swarm)  # type: ignore[return-value]
    msg = _decode(payload, cls, what, swarm)
    if isinstance(msg, AddRequest) and msg.at is not None and not all(math.isfinite(c) for c in msg.at):
        raise ProtocolError(f"{what}.at: expected finite coordinates, got {msg.at!r:.80}")
    if isinstance(msg, StatusReply):
        for i, a in enumerate(msg.agents):
            if a.x is not None and not all(math.isfinite(c) for c in a.x):
                raise ProtocolError(f"{what}.agents[{i}].x: expected finite coordinates, got {a.x!r:.80}")
    return msg


def error_reply(swarm: str, message: str) -> bytes:
    """The payload of an error reply."""
    return encode(ErrorReply(swarm=swarm, error=str(message)[:MAX_STR]))
