"""Stage C's messages, as the method sees them: versions, the least of several reports, and flat deltas.

A :class:`Delta` is one flat batch: a table of *parts* (one row per agent
``q``: id, version, since, complete, number of entries) and the entries of
every part, one after the other. The delta one agent sends has one part per
agent in strictly increasing id; an inbox -- the deltas of several senders
joined with :func:`join` -- is a delta too, and
:meth:`~rd2oc_swarm.coverage.ledger.Ledger.merge` takes either.
:func:`check_delta` holds a delta from elsewhere to these rules.

A :class:`Versions` is what a ledger holds of each agent (its report), or
what several receivers all hold (:func:`least_versions`, and
:class:`ReportTable` for a radio that builds one per receiver every tick).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import LedgerError

#: Largest agent id and version accepted (both fit int64 with room to spare).
MAX_ID = 2**32 - 1
MAX_VERSION = 2**53
#: Columns of :attr:`Delta.parts`.
AGENT, VERSION, SINCE, COMPLETE, COUNT = range(5)

#: Above every stamp.
NO_ENTRIES = np.iinfo(np.int64).max
_EMPTY_I = np.zeros(0, dtype=np.int64)


def frozen(arr: np.ndarray) -> np.ndarray:
    """``arr`` made read-only (and returned)."""
    arr.flags.writeable = False
    return arr


# ------------------------------------------------------------------ versions
@dataclass(frozen=True)
class Versions:
    """Per agent, a version: what a ledger holds of each (:meth:`Ledger.held`), or what receivers hold.

    Attributes
    ----------
    ids : ndarray of int64, shape=[h]
        Agent ids, strictly increasing.
    versions : ndarray of int64, shape=[h]
        The version of each; an agent not listed counts as version 0.
    """

    ids: np.ndarray
    versions: np.ndarray

    @staticmethod
    def of(mapping: Mapping[int, int]) -> Versions:
        """From ``{agent: version}``."""
        ids = np.array(sorted(mapping), dtype=np.int64)
        return Versions(frozen(ids), frozen(np.array([mapping[q] for q in ids.tolist()], dtype=np.int64)))

    def as_dict(self) -> dict[int, int]:
        return dict(zip(self.ids.tolist(), self.versions.tolist()))

    def __len__(self) -> int:
        return int(self.ids.shape[0])


def least_versions(reports: Sequence[Versions]) -> Versions:
    """What every one of several ledgers holds: per agent, the least version over ``reports``.

    An agent missing from one report (version 0 there) is left out, and so
    is one whose least version is 0.

    Parameters
    ----------
    reports : Sequence[Versions]
        At least one.
    """
    if len(reports) == 1:
        r = reports[0]
        keep = r.versions > 0
        return r if keep.all() else Versions(frozen(r.ids[keep]), frozen(r.versions[keep]))
    ids = np.concatenate([r.ids for r in reports])
    versions = np.concatenate([r.versions for r in reports])
    uniq, inverse, counts = np.unique(ids, return_inverse=True, return_counts=True)
    low = np.full(uniq.shape[0], NO_ENTRIES, dtype=np.int64)
    np.minimum.at(low, inverse, versions)
    keep = (counts == len(reports)) & (low > 0)
    return Versions(frozen(uniq[keep]), frozen(low[keep]))


_NO_VERSIONS = Versions(frozen(_EMPTY_I.copy()), frozen(_EMPTY_I.copy()))


class ReportTable:
    """The latest :class:`Versions` each of many agents reported, kept dense for :meth:`least`.

    The same results as :func:`least_versions` of the named reports, for a
    radio (the world, the simulator) that builds one digest per receiver
    every tick.
    """

    def __init__(self) -> None:
        self._cols = _EMPTY_I  # agent ids of the columns, increasing
        self._rows: dict[int, int] = {}
        self._table = np.zeros((0, 0), dtype=np.int64)
        self._free: list[int] = []  # rows of dropped reports, for reuse
        self._when: dict[int, int] = {}  # agent -> the tick of its report

    def set(self, agent: int, held: Versions, tick: int = 0) -> None:
        """Agent ``agent``'s report (made at ``tick``), replacing its previous one."""
        self._when[agent] = tick
        at = np.searchsorted(self._cols, held.ids)
        known = at < self._cols.shape[0]
        known[known] = self._cols[at[known]] == held.ids[known]
        if not known.all():
            new = held.ids[~known]
            cols = np.union1d(self._cols, new)
            table = np.zeros((self._table.shape[0], cols.shape[0]), dtype=np.int64)
            table[:, np.searchsorted(cols, self._cols)] = self._table
            self._cols, self._table = cols, table
            at = np.searchsorted(cols, held.ids)
        row = self._rows.get(agent)
        if row is None and self._free:
            row = self._rows[agent] = self._free.pop()
        if row is None:
            row = self._rows[agent] = self._table.shape[0]
            self._table = np.vstack([self._table, np.zeros((1, self._cols.shape[0]), dtype=np.int64)])
        self._table[row] = 0
        self._table[row, at] = held.versions

    def get(self, agent: int) -> Versions | None:
        """``agent``'s latest report (None: it has none)."""
        row = self._rows.get(agent)
        if row is None:
            return None
        keep = np.flatnonzero(self._table[row] > 0)
        return Versions(frozen(self._cols[keep]), frozen(self._table[row, keep]))

    def stale(self, agent: int, tick: int) -> bool:
        """``agent`` has a report, made before ``tick``."""
        when = self._when.get(agent)
        return when is not None and when < tick

    def drop(self, agent: int) -> None:
        """Forget ``agent``'s report: until it reports again it holds nothing."""
        self._when.pop(agent, None)
        row = self._rows.pop(agent, None)
        if row is not None:
            self._table[row] = 0
            self._free.append(row)

    def least(self, agents: Sequence[int]) -> Versions:
        """:func:`least_versions` of the reports of ``agents`` (at least one).

        An agent that has not reported holds nothing: the result is then empty.
        """
        if any(a not in self._rows for a in agents):
            return _NO_VERSIONS
        rows = [self._rows[a] for a in agents]
        low = self._table[rows[0]] if len(rows) == 1 else self._table[rows].min(axis=0)
        keep = np.flatnonzero(low > 0)
        return Versions(frozen(self._cols[keep]), frozen(low[keep]))


# ------------------------------------------------------------------ deltas
@dataclass(frozen=True)
class Delta:
    """Ledger entries, as one flat batch (see the module docstring). Every array is read-only.

    Attributes
    ----------
    parts : ndarray of int64, shape=[P, 5]
        One row per part: agent ``q``, ``version`` (the highest stamp the
        sender held for ``q``), ``since`` (the part holds every entry of the
        sender's row with a stamp above it), ``complete`` (the sender held
        everything ``q`` did up to this version, so a receiver learns
        versions ``since+1 .. complete``), and the part's number of entries.
    indices : ndarray of int64, shape=[E]
        Sample indices, strictly increasing within a part.
    values : ndarray of float64, shape=[E]
        ``L[q][indices]``: cumulative consumed mass, finite and >= 0.
    stamps : ndarray of int64, shape=[E]
        Version of ``q`` at which each entry last grew, in ``(since, version]``.
    """

    parts: np.ndarray
    indices: np.ndarray
    values: np.ndarray
    stamps: np.ndarray

    @staticmethod
    def empty() -> Delta:
        return _EMPTY_DELTA

    @property
    def n_parts(self) -> int:
        return int(self.parts.shape[0])

    @property
    def n_entries(self) -> int:
        return int(self.indices.shape[0])

    def part_of(self, agent: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """The first part for ``agent``: its row of :attr:`parts` and its indices, values and stamps (None: none)."""
        at = np.flatnonzero(self.parts[:, AGENT] == agent)
        if not at.shape[0]:
            return None
        p = int(at[0])
        lo = int(self.parts[:p, COUNT].sum())
        hi = lo + int(self.parts[p, COUNT])
        return self.parts[p], self.indices[lo:hi], self.values[lo:hi], self.stamps[lo:hi]

    def entries_of(self, agent: int) -> tuple[np.ndarray, np.ndarray]:
        """``(indices, values)`` of the first part for ``agent`` (empty arrays if it has none)."""
        part = self.part_of(agent)
        return (_EMPTY_I, np.zeros(0)) if part is None else (part[1], part[2])


_EMPTY_DELTA = Delta(
    frozen(np.zeros((0, 5), dtype=np.int64)), frozen(_EMPTY_I.copy()), frozen(np.zeros(0)), frozen(_EMPTY_I.copy())
)


def join(deltas: Sequence[Delta]) -> Delta:
    """The deltas of several senders as one batch (an inbox): parts and entries one after the other."""
    if len(deltas) == 0:
        return _EMPTY_DELTA
    if len(deltas) == 1:
        return deltas[0]
    return Delta(
        *(frozen(np.concatenate([getattr(d, f) for d in deltas])) for f in ("parts", "indices", "values", "stamps"))
    )


def needed_parts(parts: np.ndarray, held: Versions | None) -> np.ndarray:
    """Which parts of an inbox a receiver that holds ``held`` needs, as a mask, shape=[P].

    Merging only those parts gives the same ledger as merging them all (the
    same entries, stamps and versions): a part is left out when everything it
    carries is held already (its version is at most the receiver's) or is
    carried by the part of the same agent with the highest version, ``P``
    (the lowest ``since`` among equals): when ``max(since, held) >= P.since``
    and its version is at most ``P.complete``. An entry of such a part with a
    stamp above what the receiver holds has a stamp above ``P.since``, and
    ``P``'s sender, holding every version up to ``P.complete``, holds it at
    that stamp or a later one, so ``P`` carries it or a newer value.

    Parameters
    ----------
    parts : ndarray of int64, shape=[P, 5]
        :attr:`Delta.parts` of an inbox (an agent may have several parts).
    held : Versions or None
        What the receiver holds (its report; None: nothing). A report that
        understates what it holds keeps more parts, never fewer than needed.
    """
    n = parts.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    q, version, since, complete = parts[:, AGENT], parts[:, VERSION], parts[:, SINCE], parts[:, COMPLETE]
    r = np.zeros(n, dtype=np.int64)
    if held is not None and len(held):
        at = np.searchsorted(held.ids, q)
        found = at < held.ids.shape[0]
        found[found] = held.ids[at[found]] == q[found]
        r[found] = held.versions[at[found]]
    useful = (version > r) & ((parts[:, COUNT] > 0) | (complete > since))
    sorted_q = np.sort(q)
    if not (sorted_q[1:] == sorted_q[:-1]).any():  # one part per agent (no relayed copies): nothing carries another
        return useful
    # by agent; the useful parts first; the highest version; the lowest since: each agent's P comes first
    order = np.lexsort((since, -version, ~useful, q))
    first = np.ones(n, dtype=bool)
    first[1:] = q[order][1:] != q[order][:-1]
    group = np.cumsum(first) - 1
    head = order[first]
    p_since = np.empty(n, dtype=np.int64)
    p_complete = np.empty(n, dtype=np.int64)
    p_since[order] = since[head][group]
    p_complete[order] = complete[head][group]
    is_head = np.zeros(n, dtype=bool)
    is_head[head] = True
    covered = (np.maximum(since, r) >= p_since) & (version <= p_complete)
    return useful & (is_head | ~covered)


def only_parts(delta: Delta, keep: np.ndarray) -> Delta:
    """The parts of ``delta`` that ``keep`` (a mask, shape=[P]) names, with their entries."""
    entries = np.repeat(keep, delta.parts[:, COUNT])
    return Delta(
        frozen(delta.parts[keep]), frozen(delta.indices[entries]), frozen(delta.values[entries]),
        frozen(delta.stamps[entries]),
    )  # fmt: skip


def _fail(where: str, text: str) -> LedgerError:
    return LedgerError(f"{where}{text}")


def check_delta(delta: Delta, n_samples: int, one_sender: bool = True, where: str = "delta") -> None:
    """Hold a delta from elsewhere to the rules of :class:`Delta`.

    Parameters
    ----------
    delta : Delta
        Arrays of the right dtypes and dimensions (a decoder made them).
    n_samples : int
        The receiver's number of samples.
    one_sender : bool
        One agent's delta: its parts' agents strictly increasing (an inbox
        may name an agent in several parts).
    where : str
        Prefix of the error messages.

    Raises
    ------
    LedgerError
        Naming the first part or entry that breaks a rule.
    """
    parts, idx, val, st = delta.parts, delta.indices, delta.values, delta.stamps
    if parts.ndim != 2 or parts.shape[1] != 5:
        raise _fail(where, f".parts: expected shape (P, 5), got {parts.shape}")
    if not idx.shape == val.shape == st.shape:
        raise _fail(where, f": indices, values and stamps differ in length ({idx.shape[0]}, {val.shape[0]}, "
                           f"{st.shape[0]})")  # fmt: skip
    n_parts, total = parts.shape[0], idx.shape[0]
    if n_parts == 0:
        if total:
            raise _fail(where, f": {total} entries but no part")
        return
    # The common case in a few whole-array reductions; the names of what fails come from _explain.
    q, version, since, complete, count = parts.T
    limits = np.array([MAX_ID, MAX_VERSION, MAX_VERSION, MAX_VERSION, n_samples], dtype=np.int64)
    ok = parts.min() >= 0 and bool((parts <= limits).all()) and bool((complete <= version).all())
    if ok and one_sender and n_parts > 1:
        ok = bool((q[1:] > q[:-1]).all())
    if ok:
        ok = int(count.sum()) == total
    if ok and total:
        ok = idx.min() >= 0 and idx.max() < n_samples and val.min() >= 0.0 and val.max() < np.inf
        if ok:
            key = idx + np.repeat(np.arange(n_parts, dtype=np.int64) * n_samples, count)  # rising iff rising in parts
            ok = bool((key[1:] > key[:-1]).all()) if total > 1 else True
        if ok:
            ok = bool((st > np.repeat(since, count)).all()) and bool((st <= np.repeat(version, count)).all())
    if not ok:
        _explain(delta, n_samples, one_sender, where)


def _explain(delta: Delta, n_samples: int, one_sender: bool, where: str) -> None:
    """Raise a :class:`LedgerError` naming the first thing in ``delta`` that breaks a rule."""
    parts, idx, val, st = delta.parts, delta.indices, delta.values, delta.stamps
    q, version, since, complete, count = parts.T
    for name, col, hi in (("agent", q, MAX_ID), ("version", version, MAX_VERSION), ("since", since, MAX_VERSION),
                          ("complete", complete, MAX_VERSION), ("count", count, n_samples)):  # fmt: skip
        bad = (col < 0) | (col > hi)
        if bad.any():
            p = int(np.flatnonzero(bad)[0])
            raise _fail(where, f".parts[{p}].{name}: {int(col[p])} is not in [0, {hi}]")
    if (complete > version).any():
        p = int(np.flatnonzero(complete > version)[0])
        raise _fail(where, f".parts[{p}].complete: {int(complete[p])} exceeds version {int(version[p])}")
    if one_sender and parts.shape[0] > 1 and (np.diff(q) <= 0).any():
        p = int(np.flatnonzero(np.diff(q) <= 0)[0]) + 1
        raise _fail(
            where, f".parts[{p}].agent: agents must be strictly increasing, got {int(q[p - 1])} then {int(q[p])}"
        )
    total = int(count.sum())
    if total != idx.shape[0]:
        raise _fail(where, f": the parts hold {total} entries, the arrays {idx.shape[0]}")
    bad = (idx < 0) | (idx >= n_samples)
    if bad.any():
        e = int(np.flatnonzero(bad)[0])
        raise _fail(where, f".indices[{e}]: {int(idx[e])} is not a sample index in [0, {n_samples})")
    starts = np.cumsum(count) - count
    first = np.zeros(total, dtype=bool)
    first[starts[count > 0]] = True
    bad = np.zeros(total, dtype=bool)
    bad[1:] = idx[1:] <= idx[:-1]
    bad &= ~first
    if bad.any():
        e = int(np.flatnonzero(bad)[0])
        raise _fail(where, f".indices[{e}]: indices must be strictly increasing within a part, got "
                           f"{int(idx[e - 1])} then {int(idx[e])}")  # fmt: skip
    if not np.isfinite(val).all():
        raise _fail(where, f".values[{int(np.flatnonzero(~np.isfinite(val))[0])}]: not finite")
    if (val < 0).any():
        e = int(np.flatnonzero(val < 0)[0])
        raise _fail(where, f".values[{e}]: negative consumed mass {float(val[e])!r}")
    low, high = np.repeat(since, count), np.repeat(version, count)
    bad = (st <= low) | (st > high)
    e = int(np.flatnonzero(bad)[0]) if bad.any() else 0
    raise _fail(where, f".stamps[{e}]: {int(st[e])} is not in (since, version] = ({int(low[e])}, {int(high[e])}]")
