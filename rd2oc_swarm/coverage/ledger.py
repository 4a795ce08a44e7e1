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
version as their *stamp*. A delta's part for ``q`` holds every entry of the
sender's row ``L[q]`` whose stamp is newer than the part's ``since``.

Deltas can arrive out of order, or be built against a version the receiver
does not have (the world relays a broadcast delta to whoever is in range).
A ledger therefore keeps, for each ``q``, the *set* of ``q``'s versions it
holds completely: a prefix ``1..v`` and at most :data:`MAX_RANGES` - 1
further ranges beyond it. Its version of ``q`` (:meth:`Ledger.versions`) is
the prefix ``v``: it holds everything ``q`` did up to version ``v``. A part
that skips versions is still merged at once (beliefs use it), but the
version advances only when the gap is filled, so neighbours that build
deltas from the reported versions resend what is missing. The whole state --
(value, stamp) per entry, merged by lexicographic max, and the version sets,
merged by union -- is a join semilattice, so any delivery order, duplicates
and relays give the same state.

An agent that restarts under the same id merges its own past row (in a
swarm, the world's copy of it, from the setup reply) like any delta, and
continues its stamps above the highest one it holds.

Deltas
------
What a ledger sends and merges is a :class:`~rd2oc_swarm.coverage.delta.Delta`
(:mod:`rd2oc_swarm.coverage.delta`): one agent's, or several joined into an
inbox; :meth:`Ledger.merge` takes either.

Who gets what (the relay rule)
------------------------------
:meth:`Ledger.delta_for` builds the delta to broadcast from the least
versions its receivers -- the agents in range now -- reported
(:func:`~rd2oc_swarm.coverage.delta.least_versions` of their
:meth:`Ledger.held`; a receiver that has not reported holds nothing): for
this ledger's own row everything newer, for another agent's row only if
this ledger already held a newer version at its previous call. The reports
are one exchange old, so an agent that has just heard ``q`` would otherwise
echo ``q``'s news to neighbours that heard it from ``q`` at the same time;
waiting one exchange lets the reports show who really lacks it. So one
exchange in range passes a receiver everything of the sender's own row and
everything of the other rows the sender held at its previous exchange;
docs/sharing.md states the guarantees across hops, losses and restarts.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .._arrays import as_float_array
from ..errors import ShapeError
from .delta import _EMPTY_DELTA, MAX_ID, NO_ENTRIES, Delta, Versions, check_delta, frozen

#: Most disjoint version ranges kept per agent (the prefix included); beyond it the newest
#: ranges are forgotten (safe: the ledger under-reports and the entries are resent).
MAX_RANGES = 64
#: Largest number of samples a ledger accepts.
MAX_SAMPLES = 2**31 - 1

_EMPTY_I = np.zeros(0, dtype=np.int64)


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
        self._beta0 = frozen(b0.copy())
        # Row r holds agent self._ids[r]; rows are kept in agent-id order.
        self._ids = _EMPTY_I
        self._rows: dict[int, int] = {}
        self._values = np.zeros((4, self.n_samples))
        self._stamps = np.zeros((4, self.n_samples), dtype=np.int64)
        self._top = np.zeros(4, dtype=np.int64)  # per row: the highest stamp held
        self._prefix = np.zeros(4, dtype=np.int64)  # per row: the version held (1..v complete)
        self._gaps: dict[int, list[tuple[int, int]]] = {}  # agent -> complete ranges beyond its prefix
        self._belief = self._beta0.copy()
        self._last_ids, self._last_prefix = _EMPTY_I, _EMPTY_I  # held() at the previous delta_for
        self._changes = 0
        self._add_rows(np.array([self.owner], dtype=np.int64))
        self._own = self._rows[self.owner]

    @property
    def beta0(self) -> np.ndarray:
        return self._beta0

    # ---------------------------------------------------------------- rows
    def _add_rows(self, qs: np.ndarray) -> None:
        """Empty rows for the agents ``qs`` (distinct, none with a row yet), all at once; rows stay in id order."""
        old = self._ids
        ids = np.union1d(old, qs)
        capacity = self._values.shape[0]
        while capacity < ids.shape[0]:
            capacity *= 2
        at = np.searchsorted(ids, old)  # the old rows' new places
        n_old = old.shape[0]
        values = np.zeros((capacity, self.n_samples))
        stamps = np.zeros((capacity, self.n_samples), dtype=np.int64)
        top = np.zeros(capacity, dtype=np.int64)
        prefix = np.zeros(capacity, dtype=np.int64)
        values[at] = self._values[:n_old]
        stamps[at] = self._stamps[:n_old]
        top[at] = self._top[:n_old]
        prefix[at] = self._prefix[:n_old]
        self._values, self._stamps, self._top, self._prefix = values, stamps, top, prefix
        self._ids = ids
        self._rows = {q: r for r, q in enumerate(ids.tolist())}
        self._own = self._rows[self.owner]

    def _find(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(rows, found)``: the row of each agent of ``qs`` where it has one (``found``), else any row."""
        n = self._ids.shape[0]
        pos = np.minimum(np.searchsorted(self._ids, qs), n - 1)
        return pos, self._ids[pos] == qs

    def _refresh(self, cols: np.ndarray) -> None:
        """Recompute the belief on columns ``cols``, summing rows in agent-id order.

        Ledgers holding the same entries thus hold bit-identical beliefs,
        whatever order the entries arrived in.
        """
        # add.accumulate: one column at a time, row after row, however many columns (a sum() of a single column
        # groups its rows pairwise instead, and the result would depend on how many columns changed together)
        total = np.add.accumulate(self._values[: self._ids.shape[0], cols], axis=0)[-1]
        self._belief[cols] = np.maximum(self._beta0[cols] - total, 0.0)
        self._changes += 1

    def _learn(self, row: int, lo: int, hi: int) -> None:
        """Union the versions ``lo..hi`` (``lo >= 1``) of row ``row``'s agent into those held."""
        if hi < lo:
            return
        q = int(self._ids[row])
        prefix = int(self._prefix[row])
        gaps = self._gaps.get(q)
        if lo <= prefix + 1:
            prefix = max(prefix, hi)
            while gaps and gaps[0][0] <= prefix + 1:
                prefix = max(prefix, gaps.pop(0)[1])
            self._prefix[row] = prefix
            if gaps is not None:
                del gaps[MAX_RANGES - 1 :]  # a prefix that was empty now counts as one of the ranges
                if not gaps:
                    del self._gaps[q]
            return
        out: list[tuple[int, int]] = []
        placed = False
        for a, b in gaps or ():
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
        del out[MAX_RANGES - (1 if prefix else 0) :]
        if out:
            self._gaps[q] = out

    # ----------------------------------------------------------------- reading
    @property
    def known_agents(self) -> tuple[int, ...]:
        """Ids of every agent this ledger has a row for (the owner included), sorted."""
        return tuple(self._ids.tolist())

    def belief(self) -> np.ndarray:
        """Remaining mass as this agent believes it: ``max(beta0 - sum_q L[q], 0)``, shape=[N] (a copy)."""
        return self._belief.copy()

    @property
    def belief_view(self) -> np.ndarray:
        """:meth:`belief` without the copy: a read-only view of the live array, shape=[N].

        Its values change with every :meth:`record` and :meth:`merge`; for
        callers that read it at once (the controller's hot path).
        """
        view = self._belief.view()
        view.flags.writeable = False
        return view

    @property
    def changes(self) -> int:
        """A counter that grows whenever the belief changes (to cache what depends on it)."""
        return self._changes

    def consumed(self, agent: int) -> np.ndarray:
        """``L[agent]``: cumulative mass per sample that ``agent`` consumed, as known here, shape=[N].

        Zeros for an agent this ledger has never heard of.
        """
        row = self._rows.get(agent)
        return np.zeros(self.n_samples) if row is None else self._values[row].copy()

    def stamps(self, agent: int) -> np.ndarray:
        """Per-sample stamp of ``agent``'s entries (0 where it consumed nothing known), int64, shape=[N]."""
        row = self._rows.get(agent)
        return np.zeros(self.n_samples, dtype=np.int64) if row is None else self._stamps[row].copy()

    def held(self) -> Versions:
        """The version this ledger holds of each known agent (:meth:`versions` as arrays).

        Version ``v`` of ``q`` means: this ledger holds everything ``q``
        consumed up to its ``v``-th recorded step. It is the highest stamp
        held unless a part arrived that skipped versions (see the module
        docstring); it never over-reports.
        """
        n = self._ids.shape[0]
        return Versions(frozen(self._ids.copy()), frozen(self._prefix[:n].copy()))

    def versions(self) -> dict[int, int]:
        """:meth:`held` as ``{agent: version}``, in increasing id."""
        return self.held().as_dict()

    # ----------------------------------------------------------------- recording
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
                raise ShapeError(
                    f"indices, amounts: expected two arrays of shape (k,), got {idx.shape} and {amt.shape}"
                )
            if idx.size and idx.dtype.kind not in "iu":
                raise TypeError(f"indices: expected integers, got dtype {idx.dtype}")
            if idx.size and (idx.min() < 0 or idx.max() >= self.n_samples):
                raise ValueError(f"indices: expected sample indices in [0, {self.n_samples}), got range "
                                 f"[{idx.min()}, {idx.max()}]")  # fmt: skip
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
        row = self._own
        values = self._values[row]
        old = values[idx]
        new = old + amt
        grew = new > old
        if not grew.all():
            if not grew.any():
                return
            idx, new = idx[grew], new[grew]
        version = int(self._top[row]) + 1
        values[idx] = new
        self._stamps[row, idx] = version
        self._top[row] = version
        self._learn(row, version, version)
        self._refresh(idx)

    def record_one(self, index: int, amount: float) -> None:
        """:meth:`record` of one entry, without checks: the same result as ``record([index], [amount])``.

        Parameters
        ----------
        index : int
            Sample index in ``[0, N)``.
        amount : float
            Mass consumed, finite and >= 0.
        """
        row = self._own
        old = float(self._values[row, index])
        new = old + amount
        if not new > old:
            return
        version = int(self._top[row]) + 1
        self._values[row, index] = new
        self._stamps[row, index] = version
        self._top[row] = version
        self._learn(row, version, version)
        self._refresh(np.array([index]))

    # ----------------------------------------------------------------- deltas out
    def _since(self, since: Versions | Mapping[int, int] | None) -> np.ndarray:
        """Per row, the version ``since`` gives its agent (0 where it gives none)."""
        n = self._ids.shape[0]
        out = np.zeros(n, dtype=np.int64)
        if since is None:
            return out
        if not isinstance(since, Versions):
            since = Versions.of(since)
        if (since.versions < 0).any():
            p = int(np.flatnonzero(since.versions < 0)[0])
            raise ValueError(f"since[{int(since.ids[p])}]: expected a version >= 0, got {int(since.versions[p])}")
        pos = np.searchsorted(self._ids, since.ids)
        found = pos < n
        found[found] = self._ids[pos[found]] == since.ids[found]
        out[pos[found]] = since.versions[found]
        return out

    def delta(self, since: Versions | Mapping[int, int] | None = None) -> Delta:
        """Every entry whose stamp is newer than ``since``'s version of its agent (0 where it names none).

        Applying it to a receiver that held ``since`` makes the receiver
        hold everything this ledger holds.
        """
        return self._delta(self._since(since))

    def _delta(self, s: np.ndarray) -> Delta:
        """:meth:`delta` for ``s[r]``, the since of row ``r``."""
        n_rows, n = self._ids.shape[0], self.n_samples
        out = np.flatnonzero(self._top[:n_rows] > s)
        if not out.shape[0]:
            return _EMPTY_DELTA
        if out.shape[0] == 1:  # the usual delta: one row (its own), its part made of Python ints
            r = int(out[0])
            cols = np.flatnonzero(self._stamps[r] > s[r])
            flat = cols + r * n
            prefix = int(self._prefix[r])
            parts = np.array([[int(self._ids[r]), max(int(self._top[r]), prefix), int(s[r]), prefix, cols.shape[0]]],
                             dtype=np.int64)  # fmt: skip
        else:
            k, cols = np.nonzero(self._stamps[out] > s[out][:, None])  # row-major: part by part, indices rising
            flat = cols + out[k] * n
            counts = np.bincount(k, minlength=out.shape[0])
            top = np.maximum(self._top[out], self._prefix[out])  # a part's version bounds what it claims held
            parts = np.stack([self._ids[out], top, s[out], self._prefix[out], counts], axis=1)
        return Delta(
            frozen(parts),
            frozen(cols),
            frozen(self._values.reshape(-1)[flat]),
            frozen(self._stamps.reshape(-1)[flat]),
        )

    def delta_for(self, since: Versions | None, kept: int | None = None) -> Delta:
        """The delta to broadcast to receivers that hold ``since`` (None: there is no receiver).

        With ``since`` (the receivers' :func:`least_versions`; empty for a
        receiver that holds nothing): for this ledger's own row, the entries
        newer than ``since``'s version of it; for another agent's row, the
        same, but only if this ledger already held a newer version of it at
        its previous call (the relay rule of the module docstring). A
        receiver that merges it holds everything this ledger holds of itself,
        and everything it held at its previous call of the other rows.

        With None: the entries of this ledger's own row newer than its own
        version at the previous call (everything on the first call), so that
        a keeper of every agent's own row (a swarm's world) still sees its
        new consumption.

        Parameters
        ----------
        since : Versions or None
        kept : int or None
            The version of this ledger's own row that the keeper of that copy
            holds: the own row's entries newer than it are always included, so
            a delta the keeper lost is sent again (None: it holds everything
            sent before).

        Every call remembers the versions held now, for the next one.
        """
        n_rows = self._ids.shape[0]
        before = (
            self._last_prefix
            if self._last_ids is self._ids
            else self._since(Versions(self._last_ids, self._last_prefix))
        )
        if since is None:
            s = np.full(n_rows, NO_ENTRIES, dtype=np.int64)
            s[self._own] = before[self._own]
        else:
            given = self._since(since)
            s = np.where(before > given, given, NO_ENTRIES)  # the relay rule: another's row only if held newer before
            s[self._own] = given[self._own]
        if kept is not None:
            if kept < 0:
                raise ValueError(f"kept: expected a version >= 0, got {kept}")
            s[self._own] = min(int(s[self._own]), kept)
        out = self._delta(s)
        self._last_ids, self._last_prefix = self._ids, self._prefix[:n_rows].copy()
        return out

    # ----------------------------------------------------------------- deltas in
    def merge(self, delta: Delta, check: bool = True) -> int:
        """Apply a delta or an inbox: per entry the larger ``(value, stamp)``, version sets unioned.

        The same ledger as merging its parts one by one in order. A part
        whose version this ledger holds already (by then) is skipped:
        everything its agent did up to that version is here, so it could
        change nothing; so is one that carries neither entries nor versions.

        Parameters
        ----------
        delta : Delta
        check : bool
            Hold it to :func:`check_delta` first (as an inbox: an agent may
            have several parts); nothing is merged if it fails.

        Returns
        -------
        int
            Number of distinct entries whose value grew.

        Raises
        ------
        LedgerError
            If ``check`` and the delta breaks a rule.
        """
        if check:
            check_delta(delta, self.n_samples, one_sender=False)
        parts = delta.parts
        if not parts.shape[0]:
            return 0
        q, version, since, complete, count = parts.T
        rows, found = self._find(q)
        held = np.where(found, self._prefix[rows], -1)
        news = (version > held) & ((count > 0) | (since < complete))
        if not news.any():
            return 0
        if not found[news].all():  # rows for the agents first heard of here, at once (none for a part carrying nothing)
            self._add_rows(np.unique(q[news & ~found]))
            rows, found = self._find(q)
        # Parts of an agent named once (the usual inbox) cannot interact: their versions are learnt at once. An
        # agent with several parts: in order, as merging them one by one would (an earlier part may make a later
        # one old, and it is then skipped).
        times = np.bincount(rows[news], minlength=self._ids.shape[0])
        take = news.copy()
        several = bool(times.max() > 1)
        if several:
            again = (times[rows] > 1) & news
            take &= ~again
            for p in np.flatnonzero(again).tolist():
                r = int(rows[p])
                if version[p] > self._prefix[r]:
                    take[p] = True
                    self._learn(r, int(since[p]) + 1, int(complete[p]))
            once = news & ~again
        else:
            once = news
        learn = np.flatnonzero(once & (complete > since))
        if learn.shape[0]:
            at = rows[learn]
            simple = since[learn] < self._prefix[at] + 1  # extends the prefix, and no gap beyond it to join
            if self._gaps:
                simple &= ~np.isin(q[learn], np.fromiter(self._gaps, dtype=np.int64, count=len(self._gaps)))
            self._prefix[at[simple]] = np.maximum(self._prefix[at[simple]], complete[learn][simple])
            for p in learn[~simple].tolist():
                self._learn(int(rows[p]), int(since[p]) + 1, int(complete[p]))
        return self._apply(rows, take, count, delta, several)

    def _apply(self, rows: np.ndarray, take: np.ndarray, count: np.ndarray, delta: Delta, several: bool) -> int:
        """Apply the entries of the parts ``take`` (``several``: an agent may have several); the entries that grew."""
        n = self.n_samples
        if not (count[take] > 0).any():
            return 0
        keep = np.repeat(take, count)
        flat = delta.indices[keep] + np.repeat(rows * n, count)[keep]
        vals, sts = delta.values[keep], delta.stamps[keep]
        if several and flat.shape[0] > 1:  # an entry in several parts: keep its largest (value, stamp)
            o = np.lexsort((sts, vals, flat))
            flat, vals, sts = flat[o], vals[o], sts[o]
            last = np.empty(flat.shape[0], dtype=bool)
            last[-1] = True
            np.not_equal(flat[1:], flat[:-1], out=last[:-1])
            if not last.all():
                flat, vals, sts = flat[last], vals[last], sts[last]
        vflat = self._values.reshape(-1)
        sflat = self._stamps.reshape(-1)
        cur = vflat[flat]
        larger = vals > cur
        better = larger | ((vals == cur) & (sts > sflat[flat]))
        if not better.all():
            if not better.any():
                return 0
            flat, vals, sts, larger = flat[better], vals[better], sts[better], larger[better]
        vflat[flat] = vals
        sflat[flat] = sts
        np.maximum.at(self._top, flat // n, sts)
        grown = int(np.count_nonzero(larger))
        if grown:
            self._refresh(np.unique(flat[larger] % n))
        return grown
