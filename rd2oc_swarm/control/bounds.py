"""What one agent knows of its distances to the samples: chord lower bounds, exact results, a cache.

The pieces :mod:`rd2oc_swarm.control.selection` searches with (its module
docstring says how they are used): the chord bound of every sample at once,
the exact distances and Logs found at one base point, the listing of
candidates in key order, and what an agent carries from one base point to
the next.
"""

from __future__ import annotations

import math

import numpy as np

from ..manifolds.base import Manifold

#: Relative slack of the chord lower bound on the squared distance.
LB_RTOL = 1e-6
#: Absolute slack, times ``|q|^2 + |x|^2``, for the rounding of ``|q|^2 - 2 q.x + |x|^2``.
CHORD_ATOL = 1e-14
#: The cached bound ``dist >= lbd`` is used only where ``dist <= ubd < (1 - SURE_RTOL) log_radius``.
SURE_RTOL = 1e-6

_EMPTY_I = np.zeros(0, dtype=np.int64)
_EMPTY_I.flags.writeable = False


# ============================================================== exact batches
def _far_tangent(manifold: Manifold, x: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The far fallback: ``|q - x| P_x(q - x) / |P_x(q - x)|`` (0 where ``q - x`` is normal), shape (k, n)."""
    chord_vec = q - x
    w = manifold.to_tangent(x, chord_vec, check=False)
    nw = np.linalg.norm(w, axis=-1)
    chord = np.linalg.norm(chord_vec, axis=-1)
    good = nw > 1e-12 * chord
    scale = np.where(good, chord / np.where(good, nw, 1.0), 0.0)
    return w * scale[:, None]


_LB_X = -2.0 * (1.0 - LB_RTOL)
_LB_XX = 1.0 - LB_RTOL - CHORD_ATOL


class _ChordBounds:
    """The chord lower bound ``lb(x, q) = |q - x|^2 (1 - LB_RTOL) - CHORD_ATOL (|q|^2 + |x|^2)``.

    Below the squared chord even with the rounding of ``|q|^2 - 2 q.x +
    |x|^2``, which it computes as one product of ``[q, |q|^2 (1 - LB_RTOL -
    CHORD_ATOL), 1]`` per sample (precomputed) with a vector made from ``x``.
    """

    def __init__(self, samples: np.ndarray) -> None:
        n = samples.shape[1]
        rows = np.empty((samples.shape[0], n + 2))
        rows[:, :n] = samples
        rows[:, n] = np.einsum("ij,ij->i", samples, samples) * _LB_XX
        rows[:, n + 1] = 1.0
        self.rows = rows  # shape (N, n + 2)
        self.cols = np.ascontiguousarray(rows.T)  # shape (n + 2, N)

    @staticmethod
    def _vector(x: np.ndarray) -> np.ndarray:
        xl = x.tolist()
        xa = [_LB_X * t for t in xl]
        xa.append(1.0)
        xa.append(sum([t * t for t in xl]) * _LB_XX)
        return np.array(xa)

    def all(self, x: np.ndarray) -> np.ndarray:
        """``lb(x, q_j)`` for every sample, shape (N,)."""
        return self._vector(x) @ self.cols

    def some(self, x: np.ndarray, idx: list[int] | np.ndarray) -> np.ndarray:
        """``lb(x, q_j)`` for the samples ``idx``, shape (k,)."""
        return self.rows[idx] @ self._vector(x)


#: Exact results at one base point, per sample: a tuple ``(d2, far, etas, row)``: ``d2`` the
#: squared distance (the far rule's squared chord where ``far``), ``etas[row]`` the Log (``etas``
#: the whole batch's Logs, shape (k, n), NaN rows where far). Tuples: many are made per step.
_Exact = tuple
_D2, _FAR, _ETAS, _ROW = 0, 1, 2, 3


class _Rows:
    """Copies of one base point ``x`` stacked as rows, shape (k, n): the base of a batch of Logs.

    The rows live in ``buffer`` (reused from one base point to the next) and
    are filled on demand.
    """

    __slots__ = ("x", "_buf", "_filled")

    def __init__(self, x: np.ndarray, buffer: np.ndarray | None = None) -> None:
        self.x = x
        self._buf = np.empty((8, x.shape[0])) if buffer is None else buffer
        self._filled = 0

    @property
    def buffer(self) -> np.ndarray:
        return self._buf

    def get(self, k: int) -> np.ndarray:
        """``k`` rows of ``x`` (C-contiguous, shape (k, n)), without broadcasting."""
        if k > self._filled:
            if k > self._buf.shape[0]:
                self._buf = np.empty((max(k, 2 * self._buf.shape[0]), self.x.shape[0]))
                self._filled = 0
            self._buf[self._filled : k] = self.x
            self._filled = k
        return self._buf[:k]


class _Listing:
    """Candidates listed by a Stage B search, in increasing ``lb``, at base point ``x``.

    Every candidate (weight > 0) not in ``idx`` has ``dist(x, q)^2 >= rest``
    (``rest = inf`` and ``full`` when all are listed); if ``chord``, even
    ``|q - x|^2 >= rest`` (no carried bound raised the ``lb``), which
    :meth:`rest_at` needs.
    """

    __slots__ = ("x", "idx", "lbs", "rest", "full", "chord", "_at", "_rest_at")

    def __init__(self, x: np.ndarray, idx: list[int], lbs: list[float], rest: float, full: bool, chord: bool) -> None:
        self.x = x
        self.idx = idx
        self.lbs = lbs
        self.rest = rest
        self.full = full
        self.chord = chord
        self._at: list[float] | None = None
        self._rest_at = 0.0

    def rest_at(self, x: np.ndarray) -> float:
        """A ``rest`` valid at ``x``: ``|q - x| >= |q - self.x| - |x - self.x|`` (0 when that says nothing)."""
        if self.full:
            return math.inf
        if not self.chord:
            return 0.0
        xl = x.tolist()
        if self._at != xl:
            move = math.sqrt(sum([(a - b) * (a - b) for a, b in zip(xl, self.x.tolist())]))
            r = math.sqrt(max(self.rest, 0.0)) * (1.0 - 1e-12) - move * (1.0 + 1e-12)
            self._at, self._rest_at = xl, r * r * (1.0 - LB_RTOL) if r > 0.0 else 0.0
        return self._rest_at


class _DistanceCache:
    """What one agent learnt of its distances, kept between calls (:mod:`rd2oc_swarm.control.selection` says how).

    At the anchor (the base point of the last call): ``here``, the exact
    results found there by sample index; ``lb``, the lower-bound array (made
    on first use); ``listing``, Stage B's candidates there. All serve every
    later call at the same point; ``previous`` (the listing at the previous
    anchor) serves Stage B at the next one.

    The bound entries (at most ``CAPACITY``, kept only while ``tracking``)
    hold, for samples whose distance was found at an earlier anchor, ``lbd <=
    dist(anchor, q) <= ubd``, carried from anchor to anchor by the triangle
    inequality; only entries that can raise a bound are kept (``lbd > 0``
    and ``ubd`` surely inside the Log radius).
    """

    CAPACITY = 1024
    #: A call that needs more exact distances than this turns the bound entries on ...
    HARD = 16
    #: ... and this many calls in a row that need no more turn them off again.
    CALM = 64

    def __init__(self, n_samples: int, beta_cap: float) -> None:
        cap = self.CAPACITY
        self.tracking = False
        self._calm = 0
        self.anchor: np.ndarray | None = None
        self._anchor_key: list[float] | None = None
        self.lb: np.ndarray | None = None
        self.here: dict[int, _Exact] = {}
        self.rows: _Rows | None = None
        self.listing: _Listing | None = None
        self.previous: _Listing | None = None
        #: An upper bound of every weight, ever (weights only decrease).
        self.beta_cap = beta_cap
        self.slot_of = np.full(n_samples, -1, dtype=np.int64)
        self.m = 0
        self.idx = np.zeros(cap, dtype=np.int64)
        self.lbd = np.zeros(cap)
        self.ubd = np.zeros(cap)

    def move(self, manifold: Manifold, x: np.ndarray) -> None:
        """Make ``x`` the anchor (nothing to do if it is)."""
        key = x.tolist()
        if key == self._anchor_key:
            return
        if self.tracking and self.anchor is not None:
            sure = float(manifold.log_radius) * (1.0 - SURE_RTOL)
            self._store_here(sure)
            if self.m:
                self._carry(manifold, x, sure)
        self.anchor = x.copy()
        self._anchor_key = key
        self.here = {}
        self.rows = _Rows(self.anchor, None if self.rows is None else self.rows.buffer)
        if self.listing is not None:
            self.previous = self.listing
        self.listing = None
        self.lb = None

    def full_lb(self, bounds: _ChordBounds) -> np.ndarray:
        """``lb`` at the anchor for every sample: the chord bound raised by the bound entries."""
        if self.lb is None:
            assert self.anchor is not None  # move() set it
            lb = bounds.all(self.anchor)
            m = self.m
            if m:
                i = self.idx[:m]
                b = self.lbd[:m]
                lb[i] = np.maximum(lb[i], b * b * (1.0 - LB_RTOL))
            self.lb = lb
        return self.lb

    def note(self, n_exact: int) -> None:
        """Count a call's exact distances: the bound entries are kept only while the search is hard."""
        if n_exact > self.HARD:
            self.tracking = True
            self._calm = 0
        elif self.tracking:
            self._calm += 1
            if self._calm > self.CALM:
                self.tracking = False
                self._keep(_EMPTY_I)

    def _store_here(self, sure: float) -> None:
        """Turn the exact distances found at the anchor into bound entries."""
        near = [(j, e[_D2]) for j, e in self.here.items() if not e[_FAR]]
        if not near:
            return
        idx = np.array([j for j, _ in near], dtype=np.int64)
        d = np.sqrt(np.array([d2 for _, d2 in near]))
        lbd = d * (1.0 - LB_RTOL)
        ubd = d * (1.0 + LB_RTOL)
        good = (lbd > 0.0) & (ubd < sure)
        if not good.all():
            idx, lbd, ubd = idx[good], lbd[good], ubd[good]
        slots = self.slot_of[idx]
        new = slots < 0
        k = int(np.count_nonzero(new))
        if k > self.CAPACITY - self.m:
            self._keep(_EMPTY_I)
            if idx.shape[0] > self.CAPACITY:
                idx, lbd, ubd = idx[: self.CAPACITY], lbd[: self.CAPACITY], ubd[: self.CAPACITY]
            slots = np.full(idx.shape[0], -1, dtype=np.int64)
            new = np.ones(idx.shape[0], dtype=bool)
            k = idx.shape[0]
        if k:
            m = self.m
            slots[new] = np.arange(m, m + k)
            self.idx[m : m + k] = idx[new]
            self.slot_of[idx[new]] = slots[new]
            self.m = m + k
        self.lbd[slots] = lbd
        self.ubd[slots] = ubd

    def _carry(self, manifold: Manifold, x: np.ndarray, sure: float) -> None:
        """Move the bound entries from the anchor to ``x`` (one Log), dropping those that became useless."""
        step = manifold.log(self.anchor, x, check=False, strict=False)
        dist = math.sqrt(float(step @ step))
        if not dist == dist:  # no Log from the old anchor: the bounds cannot be carried
            self._keep(_EMPTY_I)
            return
        delta = dist * (1.0 + LB_RTOL) + CHORD_ATOL
        m = self.m
        lbd, ubd = self.lbd[:m], self.ubd[:m]
        lbd -= delta
        ubd += delta
        keep = (lbd > 0.0) & (ubd < sure)
        if not keep.all():
            self._keep(np.flatnonzero(keep))

    def _keep(self, keep: np.ndarray) -> None:
        """Keep only the bound entries ``keep`` (positions, increasing)."""
        self.slot_of[self.idx[: self.m]] = -1
        k = keep.shape[0]
        for arr in (self.idx, self.lbd, self.ubd):
            arr[:k] = arr[keep]
        self.slot_of[self.idx[:k]] = np.arange(k)
        self.m = k
