"""Stage C: the consumption ledger one agent keeps, and the deltas it shares.

Agent ``i`` keeps, for every agent ``q`` it knows of, ``L[q][j]``: the
cumulative mass of sample ``j`` that ``q`` has consumed. Only ``q`` writes
``L[q]`` and the entries only grow, so "newer wins" is an element-wise max and
merging is commutative, associative and idempotent (a grow-only counter per
agent and sample). The belief of agent ``i`` is
``beta^i = max(beta0 - sum_q L[q], 0)``.

Versions and stamps
-------------------
Agent ``q`` counts its own versions: each :meth:`Ledger.record` call that
consumes something bumps it by one, and the entries it changed carry that
version as their *stamp*. A delta for ``q`` holds every entry whose stamp is
newer than some ``since``.

Deltas can arrive out of order, or be built against a version the receiver
does not have (the world relays a broadcast delta to whoever is in range, so
an agent may hear a delta that was built for other neighbours). A ledger
therefore keeps, for each ``q``, the *set* of ``q``'s versions it knows
completely (a short list of integer ranges), not just the highest stamp. Its
version of ``q`` (:meth:`Ledger.versions`) is the end of the range that starts
at version 1: the ledger holds everything ``q`` did up to that version. A
delta that skips versions is still merged at once (beliefs use it), but the
version advances only when the gap is filled, so neighbours that build deltas
from the reported versions resend what is missing. Without gaps the version
equals the highest stamp held. The whole state -- (value, stamp) per entry,
merged by lexicographic max, and the range sets, merged by union -- is a join
semilattice, so any delivery order, duplicates and relays give the same state.

An agent that restarts under the same id learns its own past entries from its
neighbours like any other's, and continues its stamps above the highest one it
has seen.

Exchanging, and what it costs
-----------------------------
An agent builds its delta with :meth:`Ledger.delta_for_heard` from the deltas
it heard last (their :attr:`LedgerDelta.held`: what each sender held; other
agents' rows only where a neighbour still lacked what this ledger held one
exchange earlier, the relay rule of :meth:`Ledger.delta_for`), and
merges what it hears with :meth:`Ledger.merge_many`: the same ledger as
merging the deltas one by one in that order, with the agent entries that
cannot carry news (an agent's version already held, or neither entries nor
versions) skipped from a table of every delta's entries at once, and the
entries of the rest applied in one pass over a concatenated index space
(numpy, or plain Python for a few). Skipping an agent entry whose version is
held is exact because a held version is a true claim (see above).

Wire format
-----------
:meth:`LedgerDelta.to_wire` gives a dict of msgpack-able types::

    {"n": n_samples,
     "origin": sender id or None,
     "held": {"id": <i8 array, "version": <i8 array},   # the sender's versions
     "agents": [{"id": q, "version": v, "since": s, "complete": c,
                 "idx":   {"dtype": "<i4", "shape": [k], "data": bytes},
                 "val":   {"dtype": "<f8", "shape": [k], "data": bytes},
                 "stamp": {"dtype": "<i8", "shape": [k], "data": bytes}},
                ...]}

Arrays travel as raw little-endian bytes (20 bytes per entry), never as
lists. :meth:`LedgerDelta.from_wire` treats its input as untrusted and raises
:class:`~rd2oc_swarm.errors.ProtocolError`, and nothing else, for anything
that does not validate.
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType

import numpy as np

from .._arrays import as_float_array
from ..errors import ProtocolError, ShapeError

#: Largest agent id and version accepted (both fit int64 with room to spare).
MAX_ID = 2**32 - 1
MAX_VERSION = 2**53
#: Most agents one delta may describe.
MAX_WIRE_AGENTS = 65_536
#: Most disjoint version ranges kept per agent; beyond it the newest ranges are
#: forgotten (safe: the ledger under-reports and the entries are resent).
MAX_RANGES = 64
#: Largest number of samples a ledger accepts (indices travel as int32).
MAX_SAMPLES = 2**31 - 1
#: A merge of at most this many entries runs in Python, not numpy (cheaper for few).
SMALL_MERGE = 128
#: A received agent entry of at most this many entries is validated in Python, not numpy.
SMALL_CHECK = 64

_WIRE_DTYPES = {
    "idx": ("<i4", "<i8"),
    "val": ("<f8",),
    "stamp": ("<i4", "<i8"),
}
_TOP_KEYS = frozenset({"n", "origin", "held", "agents"})
_AGENT_KEYS = frozenset({"id", "version", "since", "complete", "idx", "val", "stamp"})
_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})
#: Estimated msgpack overhead of one agent's header and of the envelope, bytes
#: (an upper bound for ids and versions below 2**32).
_AGENT_OVERHEAD = 160
_ENVELOPE_OVERHEAD = 104


# ------------------------------------------------------------------- deltas
@dataclass(frozen=True)
class AgentDelta:
    """The entries of one agent ``q``'s ledger row carried by a delta.

    Attributes
    ----------
    version : int
        Highest stamp the sender holds for ``q`` (every stamp is <= it).
    since : int
        The delta holds every entry of the sender's row whose stamp is > since.
    complete : int
        The sender holds everything ``q`` did up to this version; so a
        receiver that merges this delta knows versions ``(since, complete]``.
    indices : ndarray of int64, shape=[k]
        Sample indices, strictly increasing.
    values : ndarray of float64, shape=[k]
        ``L[q][indices]``: cumulative consumed mass, finite and >= 0.
    stamps : ndarray of int64, shape=[k]
        Version of ``q`` at which each entry last grew.
    """

    version: int
    since: int
    complete: int
    indices: np.ndarray
    values: np.ndarray
    stamps: np.ndarray

    @property
    def n_entries(self) -> int:
        """Number of entries ``k``."""
        return int(self.indices.shape[0])

    @classmethod
    def _make(cls, version: int, since: int, complete: int, indices: np.ndarray, values: np.ndarray,
              stamps: np.ndarray) -> AgentDelta:
        """The same as the constructor, for the ledger's hot path (no per-field frozen setattr)."""
        obj = object.__new__(cls)
        obj.__dict__.update(version=version, since=since, complete=complete, indices=indices, values=values,
                            stamps=stamps)
        return obj


@dataclass(frozen=True)
class LedgerDelta:
    """Ledger entries one agent shares: per agent ``q``, an :class:`AgentDelta`.

    Attributes
    ----------
    n_samples : int
        Number of target samples ``N`` of the ledgers it comes from and goes to.
    agents : Mapping[int, AgentDelta]
        Read-only mapping from agent id to that agent's entries.
    origin : int or None
        Id of the agent whose ledger built it.
    held : Mapping[int, int]
        The sender's :meth:`Ledger.versions` when it built the delta: what a
        receiver passes back to :meth:`Ledger.delta_for` so that its next
        delta carries only what the sender lacks.
    """

    n_samples: int
    agents: Mapping[int, AgentDelta]
    origin: int | None = None
    held: Mapping[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.agents, MappingProxyType):
            object.__setattr__(self, "agents", MappingProxyType(dict(self.agents)))
        if not isinstance(self.held, MappingProxyType):
            object.__setattr__(self, "held", MappingProxyType(dict(self.held)))

    @cached_property
    def n_entries(self) -> int:
        """Total number of entries over all agents."""
        return sum(a.n_entries for a in self.agents.values())

    @property
    def sender_versions(self) -> Mapping[int, int]:
        """What the sender surely holds: :attr:`held`; for a delta without ``held`` (built by
        hand), the ``complete`` of its agent entries."""
        return self.held if self.held else MappingProxyType({q: a.complete for q, a in self.agents.items()})

    @cached_property
    def _table(self) -> tuple[np.ndarray, list[tuple[int, AgentDelta]]]:
        """The agent entries as a table, shape (5, k) of int64 (id, version, since, complete, entries), and as pairs."""
        parts = list(self.agents.items())
        table = np.array([(q, a.version, a.since, a.complete, a.indices.shape[0]) for q, a in parts], dtype=np.int64)
        return np.ascontiguousarray(table.reshape(-1, 5).T), parts

    @cached_property
    def _sender(self) -> tuple[np.ndarray, np.ndarray]:
        """:attr:`sender_versions` as arrays of ids and versions (int64)."""
        held = self.sender_versions
        ids = np.fromiter(held.keys(), dtype=np.int64, count=len(held))
        versions = np.fromiter(held.values(), dtype=np.int64, count=len(held))
        return ids, versions

    @property
    def nbytes(self) -> int:
        """Estimated size of the msgpack-encoded :meth:`to_wire`, in bytes.

        20 bytes per entry, 16 per ``held`` version, plus a fixed overhead per
        agent; an upper bound for ids and versions below ``2**32``.
        """
        entries = sum(_AGENT_OVERHEAD + 20 * a.n_entries for a in self.agents.values())
        return _ENVELOPE_OVERHEAD + 16 * len(self.held) + entries

    def to_wire(self) -> dict:
        """The delta as plain msgpack-able types (see the module docstring)."""
        agents = []
        for q in sorted(self.agents):
            a = self.agents[q]
            agents.append(
                {
                    "id": int(q),
                    "version": int(a.version),
                    "since": int(a.since),
                    "complete": int(a.complete),
                    "idx": _array_to_wire(a.indices, "<i4"),
                    "val": _array_to_wire(a.values, "<f8"),
                    "stamp": _array_to_wire(a.stamps, "<i8"),
                }
            )
        held_ids = np.array(sorted(self.held), dtype=np.int64)
        held_versions = np.array([self.held[q] for q in sorted(self.held)], dtype=np.int64)
        return {
            "n": int(self.n_samples),
            "origin": None if self.origin is None else int(self.origin),
            "held": {"id": _array_to_wire(held_ids, "<i8"), "version": _array_to_wire(held_versions, "<i8")},
            "agents": agents,
        }

    @classmethod
    def from_wire(cls, obj: object, n_samples: int) -> LedgerDelta:
        """Decode and validate an untrusted :meth:`to_wire` object.

        Parameters
        ----------
        obj : object
            What msgpack decoded (``raw=False``).
        n_samples : int
            The receiver's number of samples; the message must match it.

        Raises
        ------
        ProtocolError
            For anything that does not validate: types, keys, dtypes outside
            the whitelist, inconsistent shapes, indices out of range or not
            strictly increasing, values not finite or negative, stamps not in
            ``(since, version]``, ``complete > version``, duplicate agents,
            too many agents.
        """
        try:
            return cls._from_wire(obj, n_samples)
        except ProtocolError:
            raise
        except Exception as exc:  # noqa: BLE001 -- untrusted input: one error type out
            raise ProtocolError(f"ledger delta: malformed message ({type(exc).__name__}: {exc})") from None

    @classmethod
    def _from_wire(cls, obj: object, n_samples: int) -> LedgerDelta:
        if not isinstance(obj, dict):
            raise ProtocolError(f"ledger delta: expected a map, got {type(obj).__name__}")
        if set(obj) != _TOP_KEYS:
            raise ProtocolError(f"ledger delta: expected keys {sorted(_TOP_KEYS)}, got {sorted(map(repr, obj))}")
        n = _wire_int(obj["n"], "n", 0, MAX_SAMPLES)
        if n != n_samples:
            raise ProtocolError(f"ledger delta: n: message is for {n} samples, this ledger has {n_samples}")
        origin = None if obj["origin"] is None else _wire_int(obj["origin"], "ledger delta: origin", 0, MAX_ID)
        held_in = obj["held"]
        if not isinstance(held_in, dict) or set(held_in) != {"id", "version"}:
            raise ProtocolError("ledger delta: held: expected a map with keys ['id', 'version']")
        held_ids = _array_from_wire(held_in["id"], "ledger delta: held.id", ("<i8",), MAX_WIRE_AGENTS)
        held_versions = _array_from_wire(held_in["version"], "ledger delta: held.version", ("<i8",), MAX_WIRE_AGENTS)
        if held_ids.shape != held_versions.shape:
            raise ProtocolError(f"ledger delta: held: {held_ids.shape[0]} ids but {held_versions.shape[0]} versions")
        ids_list, versions_list = held_ids.tolist(), held_versions.tolist()
        increasing = all(a < b for a, b in zip(ids_list, ids_list[1:]))
        if not increasing or (ids_list and not (0 <= ids_list[0] and ids_list[-1] <= MAX_ID)):
            raise ProtocolError(f"ledger delta: held.id: expected strictly increasing agent ids in [0, {MAX_ID}]")
        if not all(0 <= v <= MAX_VERSION for v in versions_list):
            raise ProtocolError(f"ledger delta: held.version: expected versions in [0, {MAX_VERSION}]")
        held = dict(zip(ids_list, versions_list))
        agents_in = obj["agents"]
        if not isinstance(agents_in, (list, tuple)):
            raise ProtocolError(f"ledger delta: agents: expected a list, got {type(agents_in).__name__}")
        if len(agents_in) > MAX_WIRE_AGENTS:
            raise ProtocolError(f"ledger delta: agents: {len(agents_in)} agents, at most {MAX_WIRE_AGENTS} accepted")
        agents: dict[int, AgentDelta] = {}
        for pos, item in enumerate(agents_in):
            where = f"ledger delta: agents[{pos}]"
            if not isinstance(item, dict):
                raise ProtocolError(f"{where}: expected a map, got {type(item).__name__}")
            if set(item) != _AGENT_KEYS:
                raise ProtocolError(f"{where}: expected keys {sorted(_AGENT_KEYS)}, got {sorted(map(repr, item))}")
            q = _wire_int(item["id"], f"{where}.id", 0, MAX_ID)
            if q in agents:
                raise ProtocolError(f"{where}.id: agent {q} appears twice")
            version = _wire_int(item["version"], f"{where}.version", 0, MAX_VERSION)
            since = _wire_int(item["since"], f"{where}.since", 0, MAX_VERSION)
            complete = _wire_int(item["complete"], f"{where}.complete", 0, MAX_VERSION)
            idx = _array_from_wire(item["idx"], f"{where}.idx", _WIRE_DTYPES["idx"], n)
            val = _array_from_wire(item["val"], f"{where}.val", _WIRE_DTYPES["val"], n)
            st = _array_from_wire(item["stamp"], f"{where}.stamp", _WIRE_DTYPES["stamp"], n)
            a = AgentDelta._make(
                version,
                since,
                complete,
                _frozen(idx.astype(np.int64)),
                _frozen(val.astype(np.float64)),
                _frozen(st.astype(np.int64)),
            )
            if complete > version:
                raise ProtocolError(f"{where}.complete: {complete} exceeds version {version}")
            _check_entries(a, n, where)  # ids, versions and array types are checked above
            agents[q] = a
        return cls(n, agents, origin, held)


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.flags.writeable = False
    return arr


def _array_to_wire(arr: np.ndarray, dtype: str) -> dict:
    return {"dtype": dtype, "shape": [int(arr.shape[0])], "data": np.ascontiguousarray(arr, dtype=dtype).tobytes()}


def _wire_int(value: object, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(f"{name}: expected an integer, got {type(value).__name__}")
    if not lo <= value <= hi:
        raise ProtocolError(f"{name}: expected an integer in [{lo}, {hi}], got {value}")
    return value


def wire_array(obj: object, name: str, dtypes: tuple[str, ...], rows: int | None, max_len: int) -> np.ndarray:
    """An untrusted ``{"dtype", "shape", "data"}`` map as an array of shape [rows, k] (or [k] when
    ``rows`` is None), read-only; ProtocolError naming ``name`` for anything else."""
    if not isinstance(obj, dict) or set(obj) != _ARRAY_KEYS:
        got = sorted(map(repr, obj)) if isinstance(obj, dict) else type(obj).__name__
        raise ProtocolError(f"{name}: expected a map with keys {sorted(_ARRAY_KEYS)}, got {got}")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype, str) or dtype not in dtypes:
        raise ProtocolError(f"{name}.dtype: expected one of {list(dtypes)}, got {dtype!r:.40}")
    want = 1 if rows is None else 2
    if (not isinstance(shape, list) or len(shape) != want
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in shape)):
        raise ProtocolError(f"{name}.shape: expected a list of {want} integers, got {shape!r:.60}")
    if rows is not None and shape[0] != rows:
        raise ProtocolError(f"{name}.shape: expected {rows} rows, got {shape[0]}")
    k = shape[-1]
    if not 0 <= k <= max_len:
        raise ProtocolError(f"{name}.shape: expected a length in [0, {max_len}], got {k}")
    if not isinstance(data, bytes):
        raise ProtocolError(f"{name}.data: expected bytes, got {type(data).__name__}")
    itemsize = 8 if dtype[-1] == "8" else 4
    if len(data) != (rows or 1) * k * itemsize:
        raise ProtocolError(f"{name}.data: {len(data)} bytes for shape {shape} of {dtype}")
    arr = np.frombuffer(data, dtype=dtype)
    return arr if rows is None else arr.reshape(rows, k)


def _array_from_wire(obj: object, name: str, dtypes: tuple[str, ...], max_len: int) -> np.ndarray:
    return wire_array(obj, name, dtypes, None, max_len)


def _validate_agent_delta(q: int, a: AgentDelta, n_samples: int, where: str) -> None:
    """Check one agent's entries; raise ProtocolError naming ``where``."""
    for name in ("version", "since", "complete"):
        value = getattr(a, name)
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value <= MAX_VERSION:
            raise ProtocolError(f"{where}.{name}: expected an integer in [0, {MAX_VERSION}], got {value!r}")
    if not isinstance(q, (int, np.integer)) or not 0 <= q <= MAX_ID:
        raise ProtocolError(f"{where}: agent id must be an integer in [0, {MAX_ID}], got {q!r}")
    if a.complete > a.version:
        raise ProtocolError(f"{where}.complete: {a.complete} exceeds version {a.version}")
    for name, arr, kind in (("indices", a.indices, "i"), ("values", a.values, "f"), ("stamps", a.stamps, "i")):
        if not isinstance(arr, np.ndarray) or arr.ndim != 1 or arr.dtype.kind != kind:
            raise ProtocolError(f"{where}.{name}: expected a 1-D array of kind {kind!r}")
    _check_entries(a, n_samples, where)


def _check_entries(a: AgentDelta, n_samples: int, where: str) -> None:
    """Check the entries of an agent delta whose fields have the right types (1-D arrays, ints)."""
    idx, val, st = a.indices, a.values, a.stamps
    if not idx.shape == val.shape == st.shape:
        raise ProtocolError(f"{where}: indices, values and stamps differ in length ({idx.shape[0]}, {val.shape[0]}, {st.shape[0]})")
    k = idx.shape[0]
    if k > n_samples:
        raise ProtocolError(f"{where}: {k} entries for {n_samples} samples")
    if k == 0:
        return
    if k <= SMALL_CHECK and _entries_ok(idx.tolist(), val.tolist(), st.tolist(), n_samples, a.since, a.version):
        return
    # Many entries, or a bad one: the vectorized checks, which also name the first bad entry.
    if idx[0] < 0 or idx[-1] >= n_samples or np.any(idx < 0) or np.any(idx >= n_samples):
        bad = int(np.flatnonzero((idx < 0) | (idx >= n_samples))[0])
        raise ProtocolError(f"{where}.indices[{bad}]: {int(idx[bad])} is not a sample index in [0, {n_samples})")
    if k > 1 and np.any(np.diff(idx) <= 0):
        bad = int(np.flatnonzero(np.diff(idx) <= 0)[0]) + 1
        raise ProtocolError(f"{where}.indices[{bad}]: indices must be strictly increasing (no duplicates), got {int(idx[bad - 1])} then {int(idx[bad])}")
    finite = np.isfinite(val)
    if not np.all(finite):
        raise ProtocolError(f"{where}.values[{int(np.flatnonzero(~finite)[0])}]: not finite")
    if np.any(val < 0):
        bad = int(np.flatnonzero(val < 0)[0])
        raise ProtocolError(f"{where}.values[{bad}]: negative consumed mass {float(val[bad])!r}")
    bad_st = (st <= a.since) | (st > a.version)
    if np.any(bad_st):
        bad = int(np.flatnonzero(bad_st)[0])
        raise ProtocolError(f"{where}.stamps[{bad}]: {int(st[bad])} is not in (since, version] = ({a.since}, {a.version}]")


def _entries_ok(idx: list, val: list, st: list, n_samples: int, since: int, version: int) -> bool:
    """The checks of :func:`_validate_agent_delta` on a few entries, in Python: True if all pass."""
    prev = -1
    for j in idx:
        if not prev < j < n_samples:
            return False
        prev = j
    for x in val:
        if not 0.0 <= x < _INF:  # also False for NaN
            return False
    return all(since < t <= version for t in st)


_INF = float("inf")


# ----------------------------------------------------------- version ranges
def _add_range(ranges: list[tuple[int, int]], lo: int, hi: int) -> None:
    """Union the closed integer range ``[lo, hi]`` into sorted disjoint ``ranges``, in place."""
    if hi < lo:
        return
    if len(ranges) == 1:  # the usual case: one range from version 1, extended
        a, b = ranges[0]
        if lo <= b + 1 and a <= hi + 1:
            ranges[0] = (min(a, lo), max(b, hi))
            return
    out: list[tuple[int, int]] = []
    placed = False
    for a, b in ranges:
        if b + 1 < lo:
            out.append((a, b))
        elif hi + 1 < a:
            if not placed:
                out.append((lo, hi))
                placed = True
            out.append((a, b))
        else:
            lo, hi = min(lo, a), max(hi, b)
    if not placed:
        out.append((lo, hi))
    del out[MAX_RANGES:]
    ranges[:] = out


def _prefix(ranges: list[tuple[int, int]]) -> int:
    return ranges[0][1] if ranges and ranges[0][0] <= 1 else 0


#: ``since`` given to rows that a delta leaves out (above every stamp).
_NO_ENTRIES = np.iinfo(np.int64).max


def _news(table: np.ndarray, ids_held: np.ndarray, versions_held: np.ndarray) -> list[int]:
    """The agent entries of a batch (``table``: columns id, version, since, complete, entries) that
    may carry news: positions, increasing. An entry of an agent whose version the ledger holds
    (``ids_held``, ``versions_held``: sorted ids, their versions) carries none, nor one that has
    neither entries nor versions."""
    ids, version, since, complete, entries = table
    pos = np.searchsorted(ids_held, ids)
    np.minimum(pos, ids_held.shape[0] - 1, out=pos)
    held = np.where(ids_held[pos] == ids, versions_held[pos], -1)
    return np.flatnonzero((version > held) & ((entries > 0) | (since < complete))).tolist()


# ------------------------------------------------------------------- ledger
class Ledger:
    """The Stage C ledger of one agent.

    Parameters
    ----------
    owner : int
        Id of the agent that keeps this ledger, in ``[0, 2**32)``.
    beta0 : array_like, shape=[N]
        Initial sample weights, finite and >= 0.

    Attributes
    ----------
    owner : int
    n_samples : int
    beta0 : ndarray, shape=[N]
        Read-only view of the initial weights.
    """

    def __init__(self, owner: int, beta0: object) -> None:
        if isinstance(owner, bool) or not isinstance(owner, (int, np.integer)) or not 0 <= owner <= MAX_ID:
            raise ValueError(f"owner: expected an integer agent id in [0, {MAX_ID}], got {owner!r}")
        b0 = as_float_array(beta0, "beta0")
        if b0.ndim != 1:
            raise ShapeError(f"beta0: expected shape (N,), got {b0.shape}")
        if b0.shape[0] > MAX_SAMPLES:
            raise ShapeError(f"beta0: at most {MAX_SAMPLES} samples, got {b0.shape[0]}")
        if np.any(b0 < 0):
            bad = int(np.flatnonzero(b0 < 0)[0])
            raise ValueError(f"beta0: weights must be >= 0, got {float(b0[bad])!r} at index {bad}")
        self.owner = int(owner)
        self.n_samples = int(b0.shape[0])
        self._beta0 = b0.copy()
        self._beta0.flags.writeable = False
        # Row r holds agent self._ids[r]; rows are kept in agent-id order.
        self._ids: list[int] = []
        self._rows: dict[int, int] = {}
        self._values = np.zeros((4, self.n_samples))
        self._stamps = np.zeros((4, self.n_samples), dtype=np.int64)
        self._max_stamp: dict[int, int] = {}
        self._ranges: dict[int, list[tuple[int, int]]] = {}
        self._versions: dict[int, int] = {}  # _prefix(self._ranges[q]), in agent-id order
        self._ids_arr = np.zeros(0, dtype=np.int64)  # self._ids as an array
        self._ver_arr = np.zeros(0, dtype=np.int64)  # self._versions by row
        self._belief = self._beta0.copy()
        self._last_delta_for: dict[int, int] = {}
        self._changes = 0
        self._add_rows([self.owner])

    @property
    def beta0(self) -> np.ndarray:
        return self._beta0

    # ---------------------------------------------------------------- rows
    def _add_rows(self, qs: Sequence[int]) -> None:
        """Empty rows for the agents ``qs`` (distinct, none with a row yet), all at once; rows stay in agent-id order.

        One copy of the rows and one rebuild of the indexes however many
        agents come (the first inboxes of a run bring every neighbour at
        once), the same ledger as adding them one by one.
        """
        old = self._ids
        ids = sorted([*old, *qs])
        capacity = self._values.shape[0]
        while capacity < len(ids):
            capacity *= 2
        at = np.searchsorted(np.array(ids, dtype=np.int64), np.array(old, dtype=np.int64))  # old rows' new places
        values = np.zeros((capacity, self.n_samples))
        stamps = np.zeros((capacity, self.n_samples), dtype=np.int64)
        values[at] = self._values[: len(old)]
        stamps[at] = self._stamps[: len(old)]
        self._values, self._stamps = values, stamps
        self._ids = ids
        self._rows = {other: r for r, other in enumerate(ids)}
        for q in qs:
            self._max_stamp[q] = 0
            self._ranges[q] = []
            self._versions[q] = 0
        self._versions = {other: self._versions[other] for other in ids}
        self._ids_arr = np.array(ids, dtype=np.int64)
        self._ver_arr = np.array(list(self._versions.values()), dtype=np.int64)

    def _add_versions(self, q: int, lo: int, hi: int) -> None:
        """Union ``[lo, hi]`` into the versions known of ``q`` (a row for ``q`` exists)."""
        ranges = self._ranges[q]
        _add_range(ranges, lo, hi)
        v = _prefix(ranges)
        self._versions[q] = v
        self._ver_arr[self._rows[q]] = v

    def _refresh(self, cols: np.ndarray) -> None:
        """Recompute the belief on columns ``cols``, summing rows in agent-id order.

        Ledgers holding the same entries thus hold bit-identical beliefs,
        whatever order the entries arrived in.
        """
        total = self._values[: len(self._ids), cols].sum(axis=0)
        self._belief[cols] = np.maximum(self._beta0[cols] - total, 0.0)
        self._changes += 1

    # ----------------------------------------------------------------- API
    @property
    def known_agents(self) -> tuple[int, ...]:
        """Ids of every agent this ledger has a row for (the owner included), sorted."""
        return tuple(self._ids)

    def record(self, indices: object, amounts: object, check: bool = True) -> None:
        """Record the owner's own consumption this step.

        Bumps the owner's version by one if any entry grows, and stamps the
        entries that grew with it. Repeated indices add up.

        Parameters
        ----------
        indices : array_like of int, shape=[k]
            Sample indices in ``[0, N)``.
        amounts : array_like of float, shape=[k]
            Mass consumed from each, finite and >= 0.
        check : bool
            Validate the arguments (pass False on hot paths with valid input).
        """
        idx = np.asarray(indices)
        amt = np.asarray(amounts, dtype=np.float64) if not check else as_float_array(amounts, "amounts")
        if check:
            if idx.ndim != 1 or amt.ndim != 1 or idx.shape != amt.shape:
                raise ShapeError(f"indices, amounts: expected two arrays of shape (k,), got {idx.shape} and {amt.shape}")
            if idx.size and idx.dtype.kind not in "iu":
                raise TypeError(f"indices: expected integers, got dtype {idx.dtype}")
            if idx.size and (idx.min() < 0 or idx.max() >= self.n_samples):
                raise ValueError(f"indices: expected sample indices in [0, {self.n_samples}), got range [{idx.min()}, {idx.max()}]")
            if np.any(amt < 0):
                raise ValueError(f"amounts: expected consumed mass >= 0, got {float(amt.min())!r}")
        k = idx.shape[0]
        if k == 0:
            return
        if k == 1:
            self.record_one(int(idx[0]), float(amt[0]))
            return
        if (idx[1:] <= idx[:-1]).any():
            idx, inverse = np.unique(idx, return_inverse=True)
            amt = np.bincount(inverse, weights=amt, minlength=idx.size)
        values = self._values[self._rows[self.owner]]
        old = values[idx]
        new = old + amt
        grew = new > old
        if not grew.all():
            if not grew.any():
                return
            idx, new = idx[grew], new[grew]
        version = self._max_stamp[self.owner] + 1
        values[idx] = new
        self._stamps[self._rows[self.owner], idx] = version
        self._max_stamp[self.owner] = version
        self._add_versions(self.owner, version, version)
        self._refresh(idx)

    def record_one(self, index: int, amount: float) -> None:
        """:meth:`record` of one entry, without checks: for hot paths with a valid index and amount.

        The same result as ``record([index], [amount])``, in Python floats.

        Parameters
        ----------
        index : int
            Sample index in ``[0, N)``.
        amount : float
            Mass consumed, finite and >= 0.
        """
        row = self._rows[self.owner]
        old = float(self._values[row, index])
        new = old + amount
        if not new > old:
            return
        version = self._max_stamp[self.owner] + 1
        self._values[row, index] = new
        self._stamps[row, index] = version
        self._max_stamp[self.owner] = version
        self._add_versions(self.owner, version, version)
        # _refresh of one column, the same arithmetic
        total = self._values[: len(self._ids), [index]].sum(axis=0)
        self._belief[index] = max(float(self._beta0[index]) - float(total[0]), 0.0)
        self._changes += 1

    def belief(self) -> np.ndarray:
        """Remaining mass as this agent believes it: ``max(beta0 - sum_q L[q], 0)``.

        Kept up to date by :meth:`record` and :meth:`merge`; this returns a copy.

        Returns
        -------
        ndarray, shape=[N]
        """
        return self._belief.copy()

    @property
    def changes(self) -> int:
        """A counter that grows whenever the belief changes (to cache what depends on it)."""
        return self._changes

    @property
    def belief_view(self) -> np.ndarray:
        """:meth:`belief` without the copy: a read-only view of the live array, shape=[N].

        Its values change with every :meth:`record` and :meth:`merge`; for
        callers that read it at once (the controller's hot path).
        """
        view = self._belief.view()
        view.flags.writeable = False
        return view

    def consumed(self, agent: int) -> np.ndarray:
        """``L[agent]``: cumulative mass per sample that ``agent`` consumed, as known here.

        Returns
        -------
        ndarray, shape=[N]
            Zeros for an agent this ledger has never heard of.
        """
        row = self._rows.get(agent)
        return np.zeros(self.n_samples) if row is None else self._values[row].copy()

    def stamps(self, agent: int) -> np.ndarray:
        """Per-sample stamp of ``agent``'s entries (0 where it consumed nothing known).

        Returns
        -------
        ndarray of int64, shape=[N]
        """
        row = self._rows.get(agent)
        return np.zeros(self.n_samples, dtype=np.int64) if row is None else self._stamps[row].copy()

    def versions(self) -> dict[int, int]:
        """The version this ledger holds of each known agent, in increasing id.

        Version ``v`` of ``q`` means: this ledger holds everything ``q``
        consumed up to its ``v``-th recorded step. It is the highest stamp
        held unless a delta arrived that skipped versions (see the module
        docstring); it never over-reports.
        """
        return dict(self._versions)

    def delta(self, since: Mapping[int, int] | None = None) -> LedgerDelta:
        """Every entry whose stamp is newer than ``since.get(q, 0)``.

        Parameters
        ----------
        since : Mapping[int, int] or None
            Versions the receiver holds (e.g. its :meth:`versions`); None
            means everything.

        Returns
        -------
        LedgerDelta
            Applying it to a receiver that held ``since`` makes the receiver
            hold everything this ledger holds.
        """
        ids = self._ids
        s = [0] * len(ids) if not since else list(map(since.get, ids, [0] * len(ids)))
        return self._delta(self._check_since(s))

    def _check_since(self, s: list) -> list[int]:
        """``s`` (a version per row) as ints, or ValueError naming the first negative one."""
        s = [int(v) for v in s]
        if s and min(s) < 0:
            r = next(r for r, v in enumerate(s) if v < 0)
            raise ValueError(f"since[{self._ids[r]}]: expected a version >= 0, got {s[r]}")
        return s

    def _delta(self, s: list[int]) -> LedgerDelta:
        """:meth:`delta` for ``s[r]`` = the since of row ``r`` (valid, >= 0)."""
        ids, max_stamp, versions = self._ids, self._max_stamp, self._versions
        out = [r for r, q in enumerate(ids) if max_stamp[q] > s[r]]
        agents: dict[int, AgentDelta] = {}
        if out:
            n, n_rows = self.n_samples, len(ids)
            if len(out) == 1:
                r = out[0]
                cols = np.flatnonzero(self._stamps[r] > s[r])
                flat = cols + r * n
                bounds = [0, cols.shape[0]]
            else:
                # One pass over every row: rows left out get a since above every stamp.
                s_eff = np.full(n_rows, _NO_ENTRIES, dtype=np.int64)
                s_eff[out] = [s[r] for r in out]
                flat = np.flatnonzero(self._stamps[:n_rows] > s_eff[:, None])
                rows, cols = np.divmod(flat, n)
                counts = np.bincount(rows, minlength=n_rows)
                bounds = [0, *np.cumsum(counts[out]).tolist()]
            values = self._values.reshape(-1)[flat]
            stamps = self._stamps.reshape(-1)[flat]
            for arr in (cols, values, stamps):
                arr.flags.writeable = False
            for k, r in enumerate(out):
                q = ids[r]
                lo, hi = bounds[k], bounds[k + 1]
                agents[q] = AgentDelta._make(max_stamp[q], s[r], versions[q], cols[lo:hi], values[lo:hi], stamps[lo:hi])
        return LedgerDelta(self.n_samples, agents, self.owner, versions)

    def delta_for(self, neighbour_versions: Sequence[Mapping[int, int]]) -> LedgerDelta:
        """The delta to broadcast to the agents in range.

        With neighbours: for each agent ``q``, the entries newer than the
        minimum over the neighbours of the version of ``q`` they reported (0
        where one has not heard of ``q``), for this ledger's own row always
        and for another agent's row only if this ledger already held a newer
        version of it at its previous call (the *relay rule*). A listed
        neighbour that merges it holds everything this ledger holds of
        itself and of those rows; the rest follows with the next call.

        The relay rule is what keeps a crowd's deltas small: the neighbours'
        reports are one exchange old, so an agent that has just heard ``q``
        would otherwise echo ``q``'s news to neighbours that heard it from
        ``q`` at the same time, and every delta would carry a row for every
        agent in range (n^2 rows per tick in a crowd of n). Waiting one
        exchange lets the reports show who really lacks it; news still
        crosses every hop, one tick later per relaying hop.
        Its size is at most the number of entries that changed after those
        minimum versions.

        With no neighbours: the entries of this ledger's own row newer than
        its own version at the previous ``delta_for`` call (everything on the
        first call), so an agent that heard no one still advertises its new
        consumption to whoever is in range. Other agents' rows follow the
        relay rule once neighbours report what they hold. Its size is at
        most the number of own entries that changed since that call.

        Every call remembers the versions held now, for the next
        no-neighbour call.

        Parameters
        ----------
        neighbour_versions : Sequence[Mapping[int, int]]
            The :meth:`versions` each neighbour reported, e.g. the
            :attr:`LedgerDelta.held` of the last delta heard from it.

        Returns
        -------
        LedgerDelta
        """
        ids = self._ids
        zeros = [0] * len(ids)
        if len(neighbour_versions) == 0:
            mine = self._last_delta_for.get(self.owner, 0)
            s = [mine if q == self.owner else _NO_ENTRIES for q in ids]
        else:
            columns = [list(map(nv.get, ids, zeros)) for nv in neighbour_versions]
            s = self._relayed(columns[0] if len(columns) == 1 else list(map(min, *columns)))
        out = self._delta(self._check_since(s))
        self._last_delta_for = dict(self._versions)
        return out

    def _relayed(self, s: list[int]) -> list[int]:
        """``s`` (the neighbours' least version, per row) with the rows of other agents left out
        unless this ledger held a newer version at its previous :meth:`delta_for` call (the relay
        rule, see :meth:`delta_for`)."""
        before = self._last_delta_for
        owner = self.owner
        return [v if q == owner or before.get(q, 0) > v else _NO_ENTRIES for q, v in zip(self._ids, s)]

    def delta_for_heard(self, heard: Sequence[LedgerDelta]) -> LedgerDelta:
        """:meth:`delta_for` the senders of ``heard``: ``delta_for([d.sender_versions for d in heard])``.

        The same delta, with the senders' versions read from each delta's
        arrays in a few vectorized steps (a crowd's many neighbours).

        Parameters
        ----------
        heard : Sequence[LedgerDelta]
            The deltas heard from the neighbours (one each).

        Returns
        -------
        LedgerDelta
        """
        return self.delta_for_reports([d._sender for d in heard])

    def delta_for_reports(self, reports: Sequence[tuple[np.ndarray, np.ndarray]]) -> LedgerDelta:
        """:meth:`delta_for` neighbours whose versions are given as arrays.

        Parameters
        ----------
        reports : Sequence[tuple[ndarray, ndarray]]
            Per neighbour, the agent ids it reported (int64, shape=[h]) and
            its version of each (int64, shape=[h]), e.g. a decoded inbox's
            ``held`` per sender.

        Returns
        -------
        LedgerDelta
        """
        if len(reports) == 0:
            return self.delta_for([])
        n_rows = len(self._ids)
        if len(reports) == 1:
            ids, versions = reports[0]
        else:
            ids = np.concatenate([r[0] for r in reports])
            versions = np.concatenate([r[1] for r in reports])
        pos = np.searchsorted(self._ids_arr, ids)
        np.minimum(pos, n_rows - 1, out=pos)
        mine = self._ids_arr[pos] == ids
        pos, versions = pos[mine], versions[mine]
        # since[q]: the least version of q a neighbour holds, 0 where one has not heard of q.
        lowest = np.full(n_rows, _NO_ENTRIES, dtype=np.int64)
        np.minimum.at(lowest, pos, versions)
        heard_by = np.bincount(pos, minlength=n_rows)
        since = np.where(heard_by == len(reports), lowest, 0)
        out = self._delta(self._check_since(self._relayed(since.tolist())))
        self._last_delta_for = dict(self._versions)
        return out

    def merge(self, delta: LedgerDelta, check: bool = True) -> int:
        """Apply a delta: per-entry max (the newer stamp wins ties), version ranges unioned.

        An agent entry whose version this ledger already holds (``version <=
        versions()[q]``) is skipped: everything that agent did up to that
        version is here already, so it could change nothing; so is one that
        carries neither entries nor versions (it makes no row either).

        Parameters
        ----------
        delta : LedgerDelta
        check : bool
            Validate the delta's entries (pass False for deltas from
            :meth:`LedgerDelta.from_wire` or :meth:`delta`).

        Returns
        -------
        int
            Number of entries whose value grew.

        Raises
        ------
        ProtocolError
            If ``check`` and the delta does not validate or is for another
            number of samples.
        """
        return self.merge_many((delta,), check)

    def merge_many(self, deltas: Sequence[LedgerDelta], check: bool = True) -> int:
        """Merge several deltas at once: the same ledger as merging them one by one, in order.

        The entries of all of them are applied in one vectorized pass (per
        entry, the largest ``(value, stamp)`` wins, as any merge order
        gives); the version ranges are unioned in the given order.

        Parameters
        ----------
        deltas : Sequence[LedgerDelta]
        check : bool
            Validate every delta first; nothing is merged if one fails.

        Returns
        -------
        int
            Number of distinct entries whose value grew.

        Raises
        ------
        ProtocolError
            If a delta is for another number of samples, or (with ``check``)
            does not validate.
        """
        n = self.n_samples
        for d in deltas:
            if d.n_samples != n:
                raise ProtocolError(f"delta: for {d.n_samples} samples, this ledger has {n}")
        if check:
            for d in deltas:
                for q, a in d.agents.items():
                    _validate_agent_delta(q, a, n, f"delta.agents[{q}]")
        if not deltas:
            return 0
        # Which agent entries may carry news, from the deltas' tables at once: an agent's
        # version this ledger holds already, or neither entries nor versions, carry none.
        tables = [d._table for d in deltas]
        table = tables[0][0] if len(tables) == 1 else np.concatenate([t[0] for t in tables], axis=1)
        if table.shape[1] == 0:
            return 0
        news = _news(table, self._ids_arr, self._ver_arr)
        if not news:
            return 0
        starts = list(itertools.accumulate([0] + [t[0].shape[1] for t in tables]))

        def part(i: int) -> AgentDelta:
            k = bisect.bisect_right(starts, i) - 1
            return tables[k][1][i - starts[k]][1]

        return self._merge_news(news, table, part)

    def merge_flat(self, table: np.ndarray, indices: np.ndarray, values: np.ndarray, stamps: np.ndarray) -> int:
        """:meth:`merge_many` of deltas given as one flat, validated batch (a decoded inbox).

        Parameters
        ----------
        table : ndarray of int64, shape=[5, P]
            The deltas' agent entries in merge order, one column each: agent
            ``q``, ``version``, ``since``, ``complete``, number of entries.
        indices, values, stamps : ndarray, shape=[E]
            Their entries, column after column (int64, float64, int64).

        Returns
        -------
        int
            Number of distinct entries whose value grew.

        Notes
        -----
        No validation: the batch comes from
        :func:`rd2oc_swarm.coverage.inbox.decode_inbox`. The result is the
        ledger that :meth:`merge_many` of the same deltas gives (a property
        test checks it).
        """
        if table.shape[1] == 0:
            return 0
        news = _news(table, self._ids_arr, self._ver_arr)
        if not news:
            return 0
        rows = table[1:].T.tolist()  # (version, since, complete, entries) per column, as Python ints
        ptr = [0, *itertools.accumulate([r[3] for r in rows])]

        def part(i: int) -> AgentDelta:
            lo, hi = ptr[i], ptr[i + 1]
            version, since, complete, _ = rows[i]
            return AgentDelta._make(version, since, complete, indices[lo:hi], values[lo:hi], stamps[lo:hi])

        return self._merge_news(news, table, part)

    def _merge_news(self, news: list[int], table: np.ndarray, part: Callable[[int], AgentDelta]) -> int:
        """Merge the agent entries ``news`` (columns of ``table``, in order; ``part(i)`` gives column ``i``'s)."""
        # In the given order, as merging one by one would (an earlier entry may make a later one old).
        agents = table[0][news].tolist()
        fresh = {q for q in agents if q not in self._rows}
        if fresh:  # a row for each agent first heard of here, at once (held 0: a part at version 0 carries nothing)
            self._add_rows(sorted(fresh))
        versions, ranges = self._versions, self._ranges
        parts: list[tuple[int, AgentDelta]] = []
        for i, q, version in zip(news, agents, table[1][news].tolist()):
            if version <= versions[q]:
                continue
            a = part(i)
            since, complete = int(a.since), int(a.complete)
            if complete > since:
                r = ranges[q]
                if len(r) == 1 and r[0][0] == 1 and since <= r[0][1]:  # extends the versions held
                    if complete > r[0][1]:
                        r[0] = (1, complete)
                        versions[q] = complete
                        self._ver_arr[self._rows[q]] = complete
                else:
                    self._add_versions(q, since + 1, complete)
            if a.indices.shape[0]:
                parts.append((q, a))
        if not parts:
            return 0
        if sum(a.indices.shape[0] for _, a in parts) <= SMALL_MERGE:
            return self._apply_few(parts)
        return self._apply(parts)

    def _apply(self, parts: list[tuple[int, AgentDelta]]) -> int:
        """Apply the entries of ``parts`` (agent, entries) to the rows; returns the entries that grew."""
        n, rows = self.n_samples, self._rows
        if len(parts) == 1:
            q, a = parts[0]
            flat = a.indices + rows[q] * n
            vals, sts = a.values, a.stamps
            one_agent = True
        else:
            idx = np.concatenate([a.indices for _, a in parts])
            offsets = np.repeat(np.array([rows[q] * n for q, _ in parts], dtype=np.int64),
                                [a.indices.shape[0] for _, a in parts])
            flat = idx + offsets
            vals = np.concatenate([a.values for _, a in parts])
            sts = np.concatenate([a.stamps for _, a in parts])
            qs = {q for q, _ in parts}
            one_agent = len(qs) == 1
            if len(qs) < len(parts):  # an agent in several deltas: keep each entry's largest (value, stamp)
                o = np.lexsort((sts, vals, flat))
                flat, vals, sts = flat[o], vals[o], sts[o]
                last = np.empty(flat.shape[0], dtype=bool)
                last[-1] = True
                np.not_equal(flat[1:], flat[:-1], out=last[:-1])
                flat, vals, sts = flat[last], vals[last], sts[last]
        vflat = self._values.reshape(-1)
        sflat = self._stamps.reshape(-1)
        cur = vflat[flat]
        larger = vals > cur
        take = larger | ((vals == cur) & (sts > sflat[flat]))
        if not take.all():
            if not take.any():
                return 0
            flat, vals, sts, larger = flat[take], vals[take], sts[take], larger[take]
        vflat[flat] = vals
        sflat[flat] = sts
        max_stamp = self._max_stamp
        if one_agent:
            q = parts[0][0]
            max_stamp[q] = max(max_stamp[q], int(sts.max()))
        else:
            top = np.zeros(len(self._ids), dtype=np.int64)
            np.maximum.at(top, flat // n, sts)
            for q, t in zip(self._ids, top.tolist()):
                if t > max_stamp[q]:
                    max_stamp[q] = t
        grown = int(np.count_nonzero(larger))
        if grown:
            cols = flat[larger] % n
            if not one_agent:
                cols = np.unique(cols)
            self._refresh(cols)
        return grown

    def _apply_few(self, parts: list[tuple[int, AgentDelta]]) -> int:
        """:meth:`_apply` for few entries: the same decisions, in Python."""
        n, rows = self.n_samples, self._rows
        flat: list[int] = []
        vals: list[float] = []
        sts: list[int] = []
        agent: list[int] = []
        for q, a in parts:
            off = rows[q] * n
            k = a.indices.shape[0]
            flat.extend([off + j for j in a.indices.tolist()])
            vals.extend(a.values.tolist())
            sts.extend(a.stamps.tolist())
            agent.extend([q] * k)
        if len({q for q, _ in parts}) < len(parts):  # an agent in several deltas: each entry's largest (value, stamp)
            best: dict[int, tuple[float, int, int]] = {}
            for f, v, t, q in zip(flat, vals, sts, agent):
                b = best.get(f)
                if b is None or (v, t) > (b[0], b[1]):
                    best[f] = (v, t, q)
            flat = list(best)
            vals = [b[0] for b in best.values()]
            sts = [b[1] for b in best.values()]
            agent = [b[2] for b in best.values()]
        vflat = self._values.reshape(-1)
        sflat = self._stamps.reshape(-1)
        cur_v = vflat[flat].tolist()
        cur_s = sflat[flat].tolist()
        max_stamp = self._max_stamp
        t_flat: list[int] = []
        t_vals: list[float] = []
        t_sts: list[int] = []
        grew: list[int] = []
        for f, v, t, q, cv, cs in zip(flat, vals, sts, agent, cur_v, cur_s):
            if v > cv:
                grew.append(f % n)
            elif not (v == cv and t > cs):
                continue
            t_flat.append(f)
            t_vals.append(v)
            t_sts.append(t)
            if t > max_stamp[q]:
                max_stamp[q] = t
        if not t_flat:
            return 0
        vflat[t_flat] = t_vals
        sflat[t_flat] = t_sts
        if grew:
            self._refresh(np.array(sorted(set(grew)), dtype=np.int64))
        return len(grew)
