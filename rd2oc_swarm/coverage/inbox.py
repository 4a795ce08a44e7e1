"""Many ledger deltas as one flat wire object: what one agent hears in one tick.

A state message relays the deltas of every agent in range. Sent one map per
delta (:meth:`LedgerDelta.to_wire`), a receiver in a crowd of ``n`` decodes
and validates ``n`` small maps every tick, and the Python work per map, not
the bytes, bounds the swarm. Here the deltas of one inbox travel as six
arrays instead, validated in one call whatever their number::

    {"n": n_samples,
     "senders": <i8, shape [3, m]>,   # rows: sender id, held pairs, agent entries
     "held":    <i4 or i8, shape [2, H]>,   # rows: agent id, version (each sender's held, in turn)
     "parts":   <i8, shape [5, P]>,   # rows: agent id, version, since, complete, entries
     "idx":     <i4 or i8, shape [E]>,
     "val":     <f8, shape [E]>,
     "stamp":   <i8, shape [E]>}

Each array is ``{"dtype", "shape", "data"}`` (raw little-endian bytes).
An empty inbox (``m = 0``) may give any ``n``. Sender ``k`` owns the next ``senders[1, k]`` columns of ``held`` and the next
``senders[2, k]`` columns of ``parts``; part ``p`` owns the next
``parts[4, p]`` entries of ``idx``, ``val`` and ``stamp``. Every part means
what :class:`~rd2oc_swarm.coverage.ledger.AgentDelta` means, and each
sender's slice is exactly the :class:`LedgerDelta` it sent (its ``origin`` is
the sender). Senders are strictly increasing, and so are the agent ids of a
sender's held pairs and parts, and the sample indices of a part.

:func:`inbox_from_wire` treats its input as untrusted and raises
:class:`~rd2oc_swarm.errors.ProtocolError`, and nothing else, for anything
that does not validate (the same rules as :meth:`LedgerDelta.from_wire`).
After the structure (keys, dtypes, shapes, lengths) the value rules run in
one pass of C (``_inbox_check.c``, :func:`_check_fast`); the numpy rules of
:func:`_check_values` are their reference: they name the first value that
fails when the C pass says no, and do the whole check on big-endian hosts.
"""

from __future__ import annotations

import ctypes
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .._clib import load
from ..errors import ProtocolError
from .ledger import (
    MAX_ID,
    MAX_SAMPLES,
    MAX_VERSION,
    MAX_WIRE_AGENTS,
    AgentDelta,
    LedgerDelta,
)
from .ledger import wire_array as _wire_array


def _load_check() -> ctypes._CFuncPtr:
    """The C function ``rd2oc_inbox_check`` of the extension module ``_inbox_check`` (see ``_inbox_check.c``)."""
    fn = load("rd2oc_swarm.coverage._inbox_check", "the compiled inbox check").rd2oc_inbox_check
    # the arrays that are views of the message's bytes go as those bytes (c_char_p), the others as int64 pointers
    i64, raw, mine = ctypes.c_int64, ctypes.c_char_p, ctypes.POINTER(ctypes.c_int64)
    fn.argtypes = [i64, i64, i64, i64, raw, i64, mine, i64, raw, i64, mine, raw, raw, mine]
    fn.restype = i64
    return fn


_c_check = _load_check()
#: Check with the C function: it reads the message's little-endian bytes as they are, so only on such hosts.
FAST_CHECK = sys.byteorder == "little"
_int64_at = ctypes.c_int64.from_buffer
_KEYS = frozenset({"n", "senders", "held", "parts", "idx", "val", "stamp"})
_I8 = ("<i8",)
#: ``held`` travels as int32 when every id and version fits (they are small in practice: half the bytes).
_I4_MAX = 2**31 - 1


# ------------------------------------------------------------------ encoding
def flat_parts(delta: LedgerDelta) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One delta's share of an inbox: ``held`` (2, h), ``parts`` (5, p), ``idx``, ``val``, ``stamp``.

    int64, int64, int32, float64 and int64, little-endian.
    """
    held = delta.held
    held_arr = np.array([sorted(held), [held[q] for q in sorted(held)]], dtype="<i8").reshape(2, -1)
    order = sorted(delta.agents)
    parts = [delta.agents[q] for q in order]
    table = np.array([[q, a.version, a.since, a.complete, a.n_entries] for q, a in zip(order, parts)],
                     dtype="<i8").reshape(-1, 5).T
    if parts:
        idx = np.concatenate([a.indices for a in parts]).astype("<i4")
        val = np.concatenate([a.values for a in parts]).astype("<f8")
        stamp = np.concatenate([a.stamps for a in parts]).astype("<i8")
    else:
        idx, val, stamp = np.zeros(0, "<i4"), np.zeros(0, "<f8"), np.zeros(0, "<i8")
    return held_arr, table, idx, val, stamp


class _DeltaBytes(NamedTuple):
    """One delta's share of an inbox as bytes, row by row (see :func:`flat_parts`)."""

    n_held: int
    n_parts: int
    held_i4: tuple[bytes, bytes] | None  # None: an id or version does not fit int32
    held_i8: tuple[bytes, bytes]
    parts: tuple[bytes, ...]
    idx: bytes
    val: bytes
    stamp: bytes


def _wire_bytes(delta: LedgerDelta) -> _DeltaBytes:
    """:func:`flat_parts` as bytes, made once per delta and kept on it (a delta relayed to many
    receivers is encoded once)."""
    cached = delta.__dict__.get("_wire_bytes")
    if cached is not None:
        return cached
    held, parts, idx, val, stamp = flat_parts(delta)
    fits = held.size == 0 or int(held.max()) <= _I4_MAX
    cached = _DeltaBytes(held.shape[1], parts.shape[1],
                         tuple(row.astype("<i4").tobytes() for row in held) if fits else None,
                         tuple(row.tobytes() for row in held), tuple(row.tobytes() for row in parts),
                         idx.tobytes(), val.tobytes(), stamp.tobytes())  # fmt: skip
    object.__setattr__(delta, "_wire_bytes", cached)  # frozen dataclass: a cache, not state
    return cached


def _joined(dtype: str, rows: int, length: int, pieces: list) -> dict:
    """A wire array of shape [rows, length] from each piece's row bytes (rows 0: shape [length], one bytes per piece)."""
    if rows == 0:
        return {"dtype": dtype, "shape": [length], "data": b"".join(pieces)}
    return {"dtype": dtype, "shape": [rows, length], "data": b"".join([p[r] for r in range(rows) for p in pieces])}


def inbox_to_wire(senders: Sequence[int], deltas: Sequence[LedgerDelta], n_samples: int) -> dict:
    """The deltas of one inbox as one flat map of msgpack-able types (see the module docstring).

    Each delta is turned into bytes once (kept on it: a delta relayed to
    many receivers is encoded once), and each inbox is those bytes joined.

    Parameters
    ----------
    senders : Sequence[int]
        Sender ids, strictly increasing.
    deltas : Sequence[LedgerDelta]
        The delta each sent, for ``n_samples`` samples.
    n_samples : int
    """
    if len(senders) != len(deltas):
        raise ValueError(f"senders and deltas: {len(senders)} senders but {len(deltas)} deltas")
    pieces = [_wire_bytes(d) for d in deltas]
    m = len(pieces)
    table = np.array([list(senders), [p.n_held for p in pieces], [p.n_parts for p in pieces]], dtype="<i8").reshape(3, m)
    n_held, n_parts = int(table[1].sum()), int(table[2].sum())
    n_entries = sum(len(p.val) for p in pieces) // 8
    small = all(p.held_i4 is not None for p in pieces)
    return {
        "n": int(n_samples),
        "senders": {"dtype": "<i8", "shape": [3, m], "data": table.tobytes()},
        "held": _joined("<i4", 2, n_held, [p.held_i4 for p in pieces]) if small
        else _joined("<i8", 2, n_held, [p.held_i8 for p in pieces]),
        "parts": _joined("<i8", 5, n_parts, [p.parts for p in pieces]),
        "idx": _joined("<i4", 0, n_entries, [p.idx for p in pieces]),
        "val": _joined("<f8", 0, n_entries, [p.val for p in pieces]),
        "stamp": _joined("<i8", 0, n_entries, [p.stamp for p in pieces]),
    }


# ------------------------------------------------------------------ decoding
def _first(bad: np.ndarray) -> int:
    return int(np.flatnonzero(bad)[0])


def _segments(counts: np.ndarray, total: int, name: str, where: str) -> np.ndarray:
    """Start offsets of consecutive segments of ``counts`` (>= 0, summing to ``total``), shape [len + 1]."""
    if (counts < 0).any():
        raise ProtocolError(f"{where}: {name}[{_first(counts < 0)}] is negative")
    if (counts > total).any():  # (also keeps the sum below from wrapping around)
        raise ProtocolError(f"{where}: {name}[{_first(counts > total)}] is more than the {total} there are")
    ptr = np.zeros(counts.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=ptr[1:])
    if ptr[-1] != total:
        raise ProtocolError(f"{where}: {name} add up to {int(ptr[-1])}, but there are {total}")
    return ptr


def _increasing_within(values: np.ndarray, ptr: np.ndarray) -> np.ndarray:
    """Positions ``j`` where ``values[j] <= values[j - 1]`` inside one segment (bool, shape [len])."""
    bad = np.zeros(values.shape[0], dtype=bool)
    if values.shape[0] > 1:
        bad[1:] = values[1:] <= values[:-1]
        bad[ptr[:-1][ptr[:-1] < values.shape[0]]] = False  # a segment's first element has no predecessor
    return bad


@dataclass(frozen=True)
class Inbox:
    """A decoded, validated inbox: every sender's delta as flat arrays (see the module docstring).

    Attributes
    ----------
    n_samples : int
    senders : ndarray of int64, shape=[m]
        Sender ids, strictly increasing.
    held : ndarray of int64, shape=[2, H]
        Every sender's held pairs in turn (agent id, version).
    held_ptr : ndarray of int64, shape=[m + 1]
        Sender ``k``'s held pairs are columns ``held_ptr[k]:held_ptr[k + 1]``.
    parts : ndarray of int64, shape=[5, P]
        Every sender's agent entries in turn (agent, version, since, complete, entries).
    part_ptr : ndarray of int64, shape=[m + 1]
    indices, values, stamps : ndarray, shape=[E]
        The entries, part after part (int64, float64, int64; read-only).
    """

    n_samples: int
    senders: np.ndarray
    held: np.ndarray
    held_ptr: np.ndarray
    parts: np.ndarray
    part_ptr: np.ndarray
    indices: np.ndarray
    values: np.ndarray
    stamps: np.ndarray

    def __len__(self) -> int:
        return int(self.senders.shape[0])

    def reports(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per sender, in order, the versions it held: ``(agent ids, versions)``, int64 arrays."""
        ptr = self.held_ptr.tolist()
        ids, versions = self.held[0], self.held[1]
        out = []
        for k in range(len(self)):
            lo, hi = ptr[k], ptr[k + 1]
            if hi > lo:
                out.append((ids[lo:hi], versions[lo:hi]))
            else:  # a sender without held reports what its parts are complete to, as LedgerDelta does
                p0, p1 = int(self.part_ptr[k]), int(self.part_ptr[k + 1])
                out.append((np.ascontiguousarray(self.parts[0, p0:p1]), np.ascontiguousarray(self.parts[3, p0:p1])))
        return out

    def deltas(self) -> list[tuple[int, LedgerDelta]]:
        """``(sender, delta)`` per sender, each delta exactly the one it sent (its origin the sender)."""
        entry_ptr = np.zeros(self.parts.shape[1] + 1, dtype=np.int64)
        np.cumsum(self.parts[4], out=entry_ptr[1:])
        return _deltas(self.n_samples, self.senders, self.held, self.held_ptr, self.parts, self.part_ptr, entry_ptr,
                       self.indices, self.values, self.stamps)


def inbox_from_wire(obj: object, n_samples: int, max_senders: int) -> list[tuple[int, LedgerDelta]]:
    """Decode and validate an untrusted :func:`inbox_to_wire` map into one delta per sender.

    Parameters
    ----------
    obj : object
        What msgpack decoded.
    n_samples : int
        The receiver's number of samples; the inbox must match it.
    max_senders : int
        Most deltas accepted.

    Returns
    -------
    list of (int, LedgerDelta)
        ``(sender, delta)`` in increasing sender id; each delta's ``origin``
        is its sender.

    Raises
    ------
    ProtocolError
        For anything that does not validate.
    """
    return decode_inbox(obj, n_samples, max_senders).deltas()


def decode_inbox(obj: object, n_samples: int, max_senders: int) -> Inbox:
    """Decode and validate an untrusted :func:`inbox_to_wire` map, keeping it flat.

    Parameters and errors as for :func:`inbox_from_wire`; this is its first
    half, for a receiver that merges the batch as it is
    (:meth:`~rd2oc_swarm.coverage.ledger.Ledger.merge_flat`).

    Returns
    -------
    Inbox
    """
    try:
        return _from_wire(obj, n_samples, max_senders)
    except ProtocolError:
        raise
    except Exception as exc:  # noqa: BLE001 -- untrusted input: one error type out
        raise ProtocolError(f"inbox: malformed ({type(exc).__name__}: {exc})") from None


def _from_wire(obj: object, n_samples: int, max_senders: int) -> Inbox:
    n, senders, held, parts, idx, val, stamp = _structure(obj, n_samples, max_senders)
    assert isinstance(obj, dict)  # _structure checked it (and that each "data" is bytes of the right length)
    if FAST_CHECK:
        ptrs = _check_fast(n, obj["senders"]["data"], held, obj["parts"]["data"], idx, obj["val"]["data"],
                           obj["stamp"]["data"], senders.shape[1], parts.shape[1])
        if ptrs is None:
            _check_values(n, senders, held, parts, idx, val, stamp)  # names what is wrong
            raise ProtocolError("inbox: a value rule fails (the fast check and the reference disagree)")
    else:
        ptrs = _check_values(n, senders, held, parts, idx, val, stamp)
    held_ptr, part_ptr = ptrs
    for arr in (idx, val, stamp):
        arr.flags.writeable = False
    return Inbox(n, senders[0], held, held_ptr, parts, part_ptr, idx, val, stamp)


def _structure(obj: object, n_samples: int, max_senders: int) -> tuple[int, np.ndarray, ...]:
    """The inbox map's seven fields, their keys, dtypes, shapes and lengths checked.

    Returns ``n`` and the arrays ``senders`` (3, m), ``held`` (2, H), ``parts``
    (5, P), ``idx``, ``val``, ``stamp`` (E), C-contiguous int64 (``val``
    float64), their values not yet checked.
    """
    where = "inbox"
    if not isinstance(obj, dict):
        raise ProtocolError(f"{where}: expected a map, got {type(obj).__name__}")
    if set(obj) != _KEYS:
        raise ProtocolError(f"{where}: expected keys {sorted(_KEYS)}, got {sorted(map(repr, obj))}")
    n = obj["n"]
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_SAMPLES:
        raise ProtocolError(f"{where}.n: expected a number of samples in [0, {MAX_SAMPLES}], got {n!r:.40}")
    senders = _wire_array(obj["senders"], f"{where}.senders", _I8, 3, max_senders)
    m = senders.shape[1]
    if n != n_samples and m:  # (an empty inbox is for any number of samples)
        raise ProtocolError(f"{where}.n: the inbox is for {n} samples, this ledger has {n_samples}")
    max_parts = m * MAX_WIRE_AGENTS
    held = _wire_array(obj["held"], f"{where}.held", ("<i4", "<i8"), 2, max_parts).astype(np.int64)
    parts = _wire_array(obj["parts"], f"{where}.parts", _I8, 5, max_parts)
    e_max = max(parts.shape[1], 1) * n
    idx = _wire_array(obj["idx"], f"{where}.idx", ("<i4", "<i8"), None, e_max).astype(np.int64)
    val = _wire_array(obj["val"], f"{where}.val", ("<f8",), None, e_max)
    stamp = _wire_array(obj["stamp"], f"{where}.stamp", _I8, None, e_max)
    if not val.shape[0] == stamp.shape[0] == idx.shape[0]:
        raise ProtocolError(f"{where}: idx, val and stamp differ in length ({idx.shape[0]}, {val.shape[0]}, {stamp.shape[0]})")
    return n, senders, held, parts, idx, val.astype(np.float64, copy=False), stamp


def _at(arr: np.ndarray) -> ctypes.c_int64 | None:
    """A writable int64 array for a ``POINTER(c_int64)`` argument (None for an empty one)."""
    return _int64_at(arr) if arr.size else None


def _check_fast(n: int, senders: bytes, held: np.ndarray, parts: bytes, idx: np.ndarray, val: bytes, stamp: bytes,
                m: int, n_parts: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Every value rule at once, in C (``_inbox_check.c``): ``(held_ptr, part_ptr)``, or None if one fails.

    ``held`` and ``idx`` as :func:`_structure` returns them (writable int64
    copies); ``senders``, ``parts``, ``val`` and ``stamp`` the message's own
    bytes, of lengths :func:`_structure` checked (``m`` senders, ``n_parts`` parts).
    """
    ptrs = np.empty((2, m + 1), dtype=np.int64)
    ok = _c_check(n, MAX_ID, MAX_VERSION, m, senders, held.shape[1], _at(held), n_parts, parts, idx.shape[0], _at(idx),
                  val, stamp, _int64_at(ptrs))
    return (ptrs[0], ptrs[1]) if ok else None


def _check_values(n: int, senders: np.ndarray, held: np.ndarray, parts: np.ndarray, idx: np.ndarray, val: np.ndarray,
                  stamp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every value rule, in numpy, the reference of :func:`_check_fast`: ``(held_ptr, part_ptr)``.

    Raises
    ------
    ProtocolError
        Naming the first rule that fails.
    """
    where = "inbox"
    n_entries = idx.shape[0]
    ids = senders[0]
    if ((ids < 0) | (ids > MAX_ID)).any():
        raise ProtocolError(f"{where}.senders[0, {_first((ids < 0) | (ids > MAX_ID))}]: not an agent id in [0, {MAX_ID}]")
    if ids.shape[0] > 1 and (ids[1:] <= ids[:-1]).any():
        raise ProtocolError(f"{where}.senders[0]: senders must be strictly increasing (one delta each)")
    held_ptr = _segments(senders[1], held.shape[1], "held counts (senders[1])", where)
    part_ptr = _segments(senders[2], parts.shape[1], "entry counts (senders[2])", where)

    h_id, h_version = held
    bad = (h_id < 0) | (h_id > MAX_ID) | _increasing_within(h_id, held_ptr)
    if bad.any():
        raise ProtocolError(f"{where}.held[0, {_first(bad)}]: expected strictly increasing agent ids in [0, {MAX_ID}] per sender")
    bad = (h_version < 0) | (h_version > MAX_VERSION)
    if bad.any():
        raise ProtocolError(f"{where}.held[1, {_first(bad)}]: expected a version in [0, {MAX_VERSION}]")

    q, version, since, complete, counts = parts
    bad = (q < 0) | (q > MAX_ID) | _increasing_within(q, part_ptr)
    if bad.any():
        raise ProtocolError(f"{where}.parts[0, {_first(bad)}]: expected strictly increasing agent ids in [0, {MAX_ID}] per sender")
    for row, name, arr in ((1, "version", version), (2, "since", since), (3, "complete", complete)):
        bad = (arr < 0) | (arr > MAX_VERSION)
        if bad.any():
            raise ProtocolError(f"{where}.parts[{row}, {_first(bad)}]: {name} not in [0, {MAX_VERSION}]")
    if (complete > version).any():
        p = _first(complete > version)
        raise ProtocolError(f"{where}.parts[3, {p}]: complete {int(complete[p])} exceeds version {int(version[p])}")
    if (counts > n).any():
        raise ProtocolError(f"{where}.parts[4, {_first(counts > n)}]: more entries than the {n} samples")
    entry_ptr = _segments(counts, n_entries, "entry counts (parts[4])", where)

    bad = (idx < 0) | (idx >= n) | _increasing_within(idx, entry_ptr)
    if bad.any():
        j = _first(bad)
        raise ProtocolError(f"{where}.idx[{j}]: {int(idx[j])} is not a sample index in [0, {n}) increasing within its part")
    bad = ~np.isfinite(val) | (val < 0)
    if bad.any():
        j = _first(bad)
        raise ProtocolError(f"{where}.val[{j}]: expected finite consumed mass >= 0, got {float(val[j])!r}")
    lo, hi = np.repeat(since, counts), np.repeat(version, counts)
    bad = (stamp <= lo) | (stamp > hi)
    if bad.any():
        j = _first(bad)
        raise ProtocolError(f"{where}.stamp[{j}]: {int(stamp[j])} is not in (since, version] = ({int(lo[j])}, {int(hi[j])}]")
    return held_ptr, part_ptr


def _deltas(n: int, ids: np.ndarray, held: np.ndarray, held_ptr: np.ndarray, parts: np.ndarray, part_ptr: np.ndarray,
            entry_ptr: np.ndarray, idx: np.ndarray, val: np.ndarray, stamp: np.ndarray) -> list[tuple[int, LedgerDelta]]:
    """The validated arrays as one :class:`LedgerDelta` per sender."""
    h_ids, h_versions = held[0].tolist(), held[1].tolist()
    p_rows = parts.T.tolist()
    e_ptr = entry_ptr.tolist()
    out = []
    for sender, h0, h1, p0, p1 in zip(ids.tolist(), held_ptr[:-1].tolist(), held_ptr[1:].tolist(),
                                      part_ptr[:-1].tolist(), part_ptr[1:].tolist()):
        agents = {}
        for p in range(p0, p1):
            agent, version, since, complete, _ = p_rows[p]
            lo, hi = e_ptr[p], e_ptr[p + 1]
            agents[agent] = AgentDelta._make(version, since, complete, idx[lo:hi], val[lo:hi], stamp[lo:hi])
        out.append((sender, LedgerDelta(n, agents, sender, dict(zip(h_ids[h0:h1], h_versions[h0:h1])))))
    return out
