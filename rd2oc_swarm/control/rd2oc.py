"""R-D²OC per agent: Stage A (local target, LQR command), the update, Stage B (consume).

One tick of the method, the same in every mode (in-process simulator and
distributed agents), is::

    1. every agent i:  res_i = controller_i.plan(x_i, v_i)        # Stage A -> u_i
    2. the world:      x, v = update(manifold, x, v, u, dt)       # all agents at once
    3. every agent i:  controller_i.consume(x_i)                  # Stage B at x_{k+1}
    4. every agent i:  d_i = controller_i.outgoing()              # collect all first,
       then each agent j: controller_j.incoming([d_i for i in range of j])   # Stage C

This is the authors' MATLAB order (A -> move -> B), followed by sharing. The
simulator and the world decide who is in range of whom; collecting every
``outgoing()`` before any ``incoming()`` keeps one hop per tick.

Stage A (paper Sec. II-IV, ``shared/notes/d2oc-stages.md``)
-----------------------------------------------------------
Candidates are the samples with ``beta_j > 0``. Each is scored
``dist_g(x, q_j)^2 / beta_j^2`` (exactly: no ``1e-12`` is added to the
denominator as the Euclidean code does; candidates have ``beta_j > 0``, so
there is nothing to guard, and the ``1e-12`` would reorder partially consumed
samples, whose ``beta_j^2`` is of that size). They are taken in increasing
``(score, index)`` order until the running total reaches ``alpha``; the last
one contributes the remainder, and all the remaining mass is taken when it is
below ``alpha``. A remainder below ``MASS_RTOL * alpha`` counts as spent, so
that rounding (``10 x 1/3000`` against ``1/300``) never takes a speck from one
more sample. Then ``eta_j = Log_x(q_j)``, ``eta_lin = sum_j pi_j eta_j /
sum_j pi_j`` and ``u = k_p eta_lin - k_v v`` with ``K_0 = [k_p I, k_v I]``.
With no mass left at all the agent brakes: ``u = -k_v v``, target its own
position (``eta_lin = 0``). The LQR gains are those of the nominal ``alpha``
also when less mass is left (only the last step of a target sees that), so
the gains are solved once per agent.

Stage B consumes ``alpha`` at ``x_{k+1}`` from the samples with
``beta_j > 0`` nearest in geodesic distance (no weight term), spilling into
the next nearest: ``take = min(beta_j, r)``.

Exact selection without every distance
--------------------------------------
Both stages need the ranking's first few samples, not all ``N`` geodesic
distances. The chord ``|q - x|`` is a lower bound of the geodesic distance
on every manifold here, so ``lb_j = chord_j^2 / beta_j^2`` (Stage B:
``chord_j^2``) bounds each score from below. It is computed for all samples
at once as ``|q|^2 - 2 q.x + |x|^2`` (one matrix-vector product, ``|q|^2``
precomputed) and lowered by ``LB_RTOL`` (relative) and ``CHORD_ATOL (|q|^2 +
|x|^2)`` (the rounding of that formula), so that it stays below the score
computed from the manifold for any manifold whose distance is accurate to
better than ``LB_RTOL / 2``. Candidates are *listed* in increasing key (a
lower bound of their score: the ``FIRST_BLOCK`` smallest by
``np.argpartition``, ``EXPAND_FACTOR`` times more, or all, each time the
list runs out), with a bound ``rest`` on the score of every candidate not
listed. They are visited in list order; each batch costs one
``manifold.log(..., strict=False)`` call (``dist = |Log|``, and Stage A needs
the Logs anyway); a visited candidate is final once its score is below the
key of every unvisited listed one and below ``rest``. Once the budget is
covered, the candidates whose key is still below the cut are visited
``CUT_BLOCK`` at first and twice as many each batch after, not all at once: a
far one scores its key, which lowers the cut to it (late in a mission, near
samples with long geodesics behind a ring of far ones made single Stage B
calls of over a hundred failing Logs). The result is the exact ranking's
selection, ties broken by sample index. Weights only decrease, which the
reuse below relies on.

What :class:`AgentController` reuses (the cost changes, never the selection):

- At one base point: the lower bounds, and the exact distances and Logs
  found there (Stage B at ``x_{k+1}`` and the next Stage A, both at
  ``x_{k+1}``, share them). Stage B's first Log call also takes the
  candidates Stage A will most likely need there (by ``lb / beta^2``), so
  that Stage A usually needs no Log call of its own.
- Stage B's list at a point: Stage A at the same point keys the same
  candidates by ``lb / beta^2`` with the weights it sees; every other score
  is at least ``rest / beta_cap^2`` (``beta_cap`` the largest initial
  weight). Stage B at the next point lists them again (their ``lb`` there),
  with ``rest`` carried by the triangle inequality: ``|q - x'| >= |q - x| -
  |x' - x|``. So most steps compute ``lb`` for a few candidates, not all
  ``N``.
- Only while the searches are hard (a call needs more than
  :attr:`_DistanceCache.HARD` exact distances, until
  :attr:`_DistanceCache.CALM` calls in a row did not): for the samples
  visited recently, bounds ``lbd <= dist(anchor, q) <= ubd`` carried from
  one base point to the next by the triangle inequality (one extra Log, of
  the agent's own step, per move). They raise ``lb`` where the Log surely
  exists (``ubd < log_radius``: the manifold contract's promise), which
  keeps the number of exact distances small when many samples sit at
  almost the same distance (a ring of remaining mass around a consumed
  disc).

Samples beyond the exact Log (the ellipsoid)
--------------------------------------------
Where ``Log_x(q)`` is unavailable (the manifold raises
:class:`~rd2oc_swarm.errors.LogUnavailableError`: on the ellipsoid beyond
``log_radius``, where Newton shooting fails, or where the chord alone is at
least ``log_radius``; on the sphere at the antipode) the sample is *far* and
its distance is taken to be its chord ``|q - x|``: the best lower bound of the
distance known without the Log, deterministic, and the same quantity the
search already orders by. Far samples are ranked with the others by the same
scores (``|q - x|^2 / beta^2``, Stage B ``|q - x|``); so the rule is exact
wherever the Log exists and never raises. (Ranking far samples only after
every near one, the alternative, forces a Log attempt for every sample
within a chord of ``log_radius`` as soon as the near mass runs out, and a
failing Log is the kernel's most expensive case: single Stage B calls of
10-70 ms were measured that way, late in a :func:`bench_step` run on
``Ellipsoid(3, 2, 1)`` with 3000 samples.)

A far sample taken in Stage A gets the tangent vector
``|q - x| * P_x(q - x) / |P_x(q - x)|`` (``P_x`` the projection onto the tangent
plane): the direction in which the chord leaves the tangent plane, with its
distance (the chord) as length; ``0`` where ``q - x`` is normal to the
surface. Its flag in :attr:`StageAResult.far` is set.

A batch's Logs come from one ``manifold.log(x, q, check=False,
strict=False)`` call, whose NaN rows are the pairs without a Log (the
manifold contract), so one far sample does not fail the batch.

Mass per step: the ``alpha`` conventions
----------------------------------------
:func:`alpha_for` gives ``alpha_i``: ``"agent"`` is the paper's
``alpha_i = 1/M_i`` (eq. ``mass``), ``"team"`` is the authors' MATLAB
``alpha = 1/sum_i M_i``. :data:`DEFAULT_ALPHA_CONVENTION` is ``"agent"``: it
is the paper's definition, the one its LQR weights and analysis use, and it
is local: an agent needs only its own capacity, while ``"team"`` needs the
capacity of the whole team, which no agent of a decentralised swarm knows and
which changes when agents join or die at run time. With ``n`` equal agents
``"agent"`` empties the target in ``M/n`` steps, ``"team"`` in ``M`` steps; a
run records the convention it used.
"""

from __future__ import annotations

import bisect
import itertools
import math
import numbers
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from types import SimpleNamespace
from typing import Any

import numpy as np

from .._arrays import (
    as_float_array,
    check_positive_int,
    check_positive_real,
    check_shape,
)
from ..coverage.inbox import Inbox
from ..coverage.ledger import Ledger, LedgerDelta
from ..errors import ConfigError, ProtocolError
from ..manifolds.base import Manifold
from .lqr import LQRSolution, cached_solution

__all__ = [
    "ALPHA_CONVENTIONS",
    "DEFAULT_ALPHA_CONVENTION",
    "AgentController",
    "StageAResult",
    "alpha_for",
    "bench_step",
    "select_local_mass",
    "stage_a",
    "stage_b",
    "update",
]

#: The ``alpha`` conventions :func:`alpha_for` knows.
ALPHA_CONVENTIONS = ("agent", "team")
#: ``"agent"`` (the paper's ``1/M_i``); see the module docstring for why.
DEFAULT_ALPHA_CONVENTION = "agent"

#: A budget remainder below ``MASS_RTOL * alpha`` counts as spent.
MASS_RTOL = 1e-12
#: Relative slack of the chord lower bound on the squared distance.
LB_RTOL = 1e-6
#: Absolute slack, times ``|q|^2 + |x|^2``, for the rounding of ``|q|^2 - 2 q.x + |x|^2``.
CHORD_ATOL = 1e-14
#: Candidates listed first (by ``np.argpartition`` of all ``N``), in increasing key.
FIRST_BLOCK = 16
#: Each time the listed candidates run out, this many times more are listed (or all of them).
EXPAND_FACTOR = 8
#: The cached bound ``dist >= lbd`` is used only where ``dist <= ubd < (1 - SURE_RTOL) log_radius``.
SURE_RTOL = 1e-6
#: A batch also takes the candidates whose lb is within ``GAP_FACTOR * K * chord^2`` (relative) of
#: the last one the budget needs (``K`` the manifold's curvature bound): the expected gap.
GAP_FACTOR = 1.0 / 12.0
#: Extra candidates evaluated beyond those the mass budget needs, per batch.
MARGIN = 2
#: Candidates that may still rank before the cut are visited this many at first, twice as many each batch after.
CUT_BLOCK = 4
#: Stage B's first Log call also takes Stage A's likely candidates, and this many more.
PREDICT_MARGIN = 2
#: Stage B lists again the candidates it listed at the previous point if they are at most this many.
REUSE_MAX = 64

#: Smallest weight^2 a score divides by (a weight whose square underflows scores as if infinitely far).
_TINY = 5e-324

_EMPTY_I = np.zeros(0, dtype=np.int64)
_EMPTY_F = np.zeros(0)
_EMPTY_B = np.zeros(0, dtype=bool)
_FALSE_1 = np.zeros(1, dtype=bool)
for _a in (_EMPTY_I, _EMPTY_F, _EMPTY_B, _FALSE_1):
    _a.flags.writeable = False
del _a


# ============================================================== validation
def _check_samples(manifold: Manifold, samples: object, beta: object) -> tuple[np.ndarray, np.ndarray]:
    q = manifold.check_point(samples, "samples")
    check_shape(q, (None, manifold.ambient_dim), "samples")
    b = check_shape(as_float_array(beta, "beta"), (q.shape[0],), "beta")
    if np.any(b < 0):
        bad = int(np.flatnonzero(b < 0)[0])
        raise ValueError(f"beta: weights must be >= 0, got {float(b[bad])!r} at index {bad}")
    return np.ascontiguousarray(q), b


def _check_one_point(manifold: Manifold, x: object, name: str) -> np.ndarray:
    arr = manifold.check_point(x, name)
    return check_shape(arr, (manifold.ambient_dim,), name)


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

    def some(self, x: np.ndarray, idx: list[int]) -> np.ndarray:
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
    """What one agent learnt of its distances, kept between calls (see the module docstring).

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


# ============================================================== selection core
def _select(
    manifold: Manifold,
    x: np.ndarray,
    samples: np.ndarray,
    bounds: _ChordBounds,
    beta: np.ndarray,
    budget: float,
    weighted: bool,
    cache: _DistanceCache | None = None,
) -> tuple[list[tuple], list[float]]:
    """Greedy mass selection by score (``d^2 / beta^2`` or ``d^2``): see the module docstring.

    Returns the taken candidates in rank order, as ``(score, index, beta,
    _Exact)`` tuples, and the mass taken from each.
    """
    thr = budget - budget * MASS_RTOL
    radius2 = float(manifold.log_radius) ** 2
    if cache is None:
        here: dict[int, _Exact] = {}
        rows = _Rows(x)
        lb_memo: list[np.ndarray] = []

        def full_lb() -> np.ndarray:
            if not lb_memo:
                lb_memo.append(bounds.all(x))
            return lb_memo[0]
    else:
        cache.move(manifold, x)
        here, rows = cache.here, cache.rows
        chord = cache.m == 0  # no carried bound raises lb here

        def full_lb() -> np.ndarray:
            return cache.full_lb(bounds)
    # The candidates in visiting order (increasing key, a lower bound of the score), as
    # lists: for the few a step visits, Python work beats numpy calls. Every candidate
    # not listed has a score >= rest; full: every candidate is listed.
    o_l: list[int] = []
    k_l: list[float] = []
    b_l: list[float] = []
    lb_l: list[float] = []
    keys: list = []  # [active, key, n_active], made on first use

    def all_keys() -> list:
        if not keys:
            lb = full_lb()
            active = beta > 0.0
            if weighted:
                key = np.full(beta.shape[0], np.inf)
                np.divide(lb, beta * beta, out=key, where=active)
            else:
                key = np.where(active, lb, np.inf)
            keys.extend((active, key, int(np.count_nonzero(active))))
        return keys

    def extend(p: int, block: int) -> tuple[float, bool]:
        """List the ``block`` next candidates after the visited ``o_l[:p]`` (all if fewer); ``(rest, full)``."""
        active, key, n_active = all_keys()
        if n_active - p <= block:
            if p:
                seen = np.zeros(beta.shape[0], dtype=bool)
                seen[o_l[:p]] = True
                more = np.flatnonzero(active & ~seen)
            else:
                more = np.flatnonzero(active)
            rest_key, done = math.inf, True
        else:
            k = key
            if p:
                k = key.copy()
                k[o_l[:p]] = np.inf
            part = np.argpartition(k, block)
            more = part[:block]
            rest_key, done = float(k[part[block]]), False
        km = key[more]
        o = np.argsort(km, kind="stable")
        more = more[o]
        ks = km[o].tolist()
        del o_l[p:], k_l[p:], b_l[p:], lb_l[p:]
        o_l.extend(more.tolist())
        k_l.extend(ks)
        b_l.extend(beta[more].tolist())
        lb_l.extend(full_lb()[more].tolist() if weighted else ks)
        return rest_key, done

    def list_these(idx: list[int], lbs: list[float], bs: list[float]) -> None:
        """List the candidates ``idx`` (with their ``lb`` and weights; weight 0: left out) by key."""
        if weighted:
            items = sorted([(c / (b * b or _TINY), j, b, c) for j, b, c in zip(idx, bs, lbs) if b > 0.0])
        else:
            items = sorted([(c, j, b, c) for j, b, c in zip(idx, bs, lbs) if b > 0.0])
        if items:
            ks, js, bs, cs = zip(*items)
            k_l.extend(ks)
            o_l.extend(js)
            b_l.extend(bs)
            lb_l.extend(cs)

    listing = None if cache is None else cache.listing
    previous = None if cache is None or cache.tracking else cache.previous
    if weighted and listing is not None and cache.beta_cap > 0.0:
        # Stage A where Stage B listed candidates by lb: the same ones keyed by lb / beta^2. Weights
        # only decrease, so beta_cap bounds each of them, and rest / beta_cap^2 the other scores.
        list_these(listing.idx, listing.lbs, beta[listing.idx].tolist())
        full = listing.full
        rest = math.inf if full else max(listing.rest, 0.0) / (cache.beta_cap * cache.beta_cap)
    elif not weighted and previous is not None and len(previous.idx) <= REUSE_MAX and previous.rest_at(x) > 0.0:
        # Stage B one move after the last: the candidates listed there, whose bound carries over.
        rest, full = previous.rest_at(x), previous.full
        idx = np.array(previous.idx)
        list_these(previous.idx, bounds.some(x, idx).tolist(), beta[idx].tolist())
    else:
        rest, full = extend(0, FIRST_BLOCK)
    vis: list[tuple] = []  # visited: (score, index, beta, _Exact)
    cum: list[float] = []
    p = 0  # o_l[:p] are visited
    mass_chunk = 0
    cut_chunk = 0
    count = 0
    n_exact = 0
    while True:
        total = 0.0
        if vis:
            vis.sort()  # by (score, index)
            cum = list(itertools.accumulate([item[2] for item in vis]))
            total = cum[-1]
        n_listed = len(o_l)
        # The smallest key not visited (listed keys may exceed rest where a listing is reused).
        t = min(k_l[p], rest) if p < n_listed else rest
        if total >= thr:
            count = bisect.bisect_left(cum, thr) + 1
            s_star = vis[count - 1][0]
            if s_star < t or t == math.inf:
                break
            # Unvisited candidates with key <= s_star may still rank before the cut: the first
            # CUT_BLOCK of them, twice as many each batch after (a far one scores its key, and
            # lowers s_star to it: one batch of all of them would mostly be wasted Logs).
            if not full and rest <= s_star:
                rest, full = extend(p, EXPAND_FACTOR * max(n_listed, FIRST_BLOCK))
            cut_chunk = 2 * cut_chunk if cut_chunk else CUT_BLOCK
            end = min(max(bisect.bisect_right(k_l, s_star, p), p + 1), p + cut_chunk)
        else:
            if t == math.inf:
                count = len(vis)
                break  # every candidate visited: the mass left is less than the budget
            need = thr - total
            if p == n_listed:
                rest, full = extend(p, EXPAND_FACTOR * max(n_listed, FIRST_BLOCK))
            ahead = list(itertools.accumulate(b_l[p:]))
            if ahead[-1] < need and not full:
                rest, full = extend(p, EXPAND_FACTOR * max(len(o_l), FIRST_BLOCK))
                ahead = list(itertools.accumulate(b_l[p:]))
            n_need = min(bisect.bisect_left(ahead, need) + 1, len(ahead))
            # Also the candidates whose lb is within the expected chord-to-geodesic gap
            # of the last one needed (d^2 ~ chord^2 (1 + K chord^2 / 12)): one batch, not two.
            last = p + n_need - 1
            reach = k_l[last] * (1.0 + GAP_FACTOR * float(manifold.curvature_bound()) * max(lb_l[last], 0.0))
            n_gap = bisect.bisect_right(k_l, reach, p) - p
            mass_chunk = max(min(max(n_gap, n_need + MARGIN), 2 * n_need + 8), 2 * mass_chunk)
            end = min(p + mass_chunk, len(o_l))
            if here:  # what is known already costs nothing: stop the batch at the first unknown one
                first = next((pos for pos in range(p, end) if o_l[pos] not in here), end)
                if first >= p + n_need:
                    end = first
        todo = []
        for pos in range(p, end):
            e = here.get(o_l[pos])
            if e is None:
                todo.append(pos)
            else:
                b = b_l[pos]
                vis.append((e[_D2] / (b * b or _TINY) if weighted else e[_D2], o_l[pos], b, e))
        if todo:
            idx = [o_l[pos] for pos in todo]
            tryable = [lb_l[pos] < radius2 for pos in todo]
            if not weighted and cache is not None and p == 0:
                # Stage A follows at this point: add its likely candidates to this Log call.
                for pos in _likely_for_stage_a(b_l, lb_l, budget):
                    if pos >= end and o_l[pos] not in here:
                        idx.append(o_l[pos])
                        tryable.append(lb_l[pos] < radius2)
            n_exact += len(idx)
            _exact(manifold, x, samples, idx, tryable, here, rows)
            for pos in todo:
                j, b = o_l[pos], b_l[pos]
                e = here[j]
                vis.append((e[_D2] / (b * b or _TINY) if weighted else e[_D2], j, b, e))
        p = end

    if cache is not None:
        cache.note(n_exact)
        if not weighted:
            cache.listing = _Listing(cache.anchor, o_l, lb_l, rest, full, chord)
    if count == 0:
        return [], []
    taken = vis[:count]
    pi = [item[2] for item in taken]
    before = cum[count - 2] if count >= 2 else 0.0
    pi[-1] = min(pi[-1], budget - before)
    return taken, pi


def _likely_for_stage_a(b_l: list[float], lb_l: list[float], budget: float) -> list[int]:
    """Positions of the listed candidates Stage A will likely visit first: by ``lb / beta^2``, the
    mass ``budget`` and ``PREDICT_MARGIN`` more."""
    keys = [c / (b * b or _TINY) for b, c in zip(b_l, lb_l)]
    order = sorted(range(len(b_l)), key=keys.__getitem__)
    mass = 0.0
    n = 0
    for n, pos in enumerate(order, 1):
        mass += b_l[pos]
        if mass >= budget:
            break
    return order[: n + PREDICT_MARGIN]


def _exact(manifold: Manifold, x: np.ndarray, samples: np.ndarray, idx: list[int], tryable: list[bool],
           here: dict[int, _Exact], rows: _Rows) -> None:
    """Exact squared distances of a batch into ``here``: ``|Log|^2`` where the Log exists, else the squared chord.

    One ``manifold.log(..., strict=False)`` call for the candidates that may
    have a Log (``tryable``: ``lb < log_radius^2``); its NaN rows are the
    pairs whose Log is unavailable (far).
    """
    q = samples[idx]
    if all(tryable):
        eta = manifold.log(rows.get(len(idx)), q, check=False, strict=False)
    else:
        eta = np.full(q.shape, np.nan)
        tr = [r for r, t in enumerate(tryable) if t]
        if tr:
            eta[tr] = manifold.log(rows.get(len(tr)), q[tr], check=False, strict=False)
    d2 = np.einsum("ij,ij->i", eta, eta)
    d2_l = d2.tolist()
    far = [d != d for d in d2_l]  # NaN: no Log
    if any(far):
        diff = q[far] - x
        d2[far] = np.einsum("ij,ij->i", diff, diff)
        d2_l = d2.tolist()
    for r, j in enumerate(idx):
        here[j] = (d2_l[r], far[r], eta, r)


def _selection(manifold: Manifold, x: np.ndarray, samples: np.ndarray, taken: list[tuple],
               pi: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(indices, amounts, eta, far)`` of a non-empty selection, in rank order; the far fallback applied."""
    exact = [item[3] for item in taken]
    etas = exact[0][_ETAS]
    if all(e[_ETAS] is etas for e in exact):
        eta = etas[[e[_ROW] for e in exact]]
    else:
        eta = np.array([e[_ETAS][e[_ROW]] for e in exact])
    indices = np.array([item[1] for item in taken], dtype=np.int64)
    far = np.array([e[_FAR] for e in exact], dtype=bool)
    if far.any():
        eta[far] = _far_tangent(manifold, x, samples[indices[far]])
    return indices, np.array(pi), eta, far


# ============================================================== Stage A
def select_local_mass(
    manifold: Manifold,
    x: object,
    samples: object,
    beta: object,
    alpha: float,
    *,
    check: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Stage A steps 1-3: the local measure ``nu = sum_j pi_j delta_{q_j}``.

    Samples with ``beta_j > 0`` are ranked by ``(dist_g(x, q_j)^2 / beta_j^2,
    j)`` and taken greedily until ``sum pi_j = min(alpha, sum beta)``; the
    last one gives only the remainder. Exact without computing every
    distance, and with the far-sample rule, as the module docstring says.

    Parameters
    ----------
    manifold : Manifold
    x : array_like, shape=[n]
        The agent's position.
    samples : array_like, shape=[N, n]
        Target samples ``q_j`` on the manifold.
    beta : array_like, shape=[N]
        Remaining weights, ``>= 0``.
    alpha : float
        Mass budget, ``> 0``.
    check : bool
        Validate the arguments (False on hot paths with valid input).

    Returns
    -------
    indices : ndarray of int64, shape=[k]
        Taken samples in rank order.
    pi : ndarray, shape=[k]
        Mass taken from each, ``0 < pi_j <= beta_j``.
    """
    x, samples, beta, alpha = _inputs(manifold, x, samples, beta, alpha, check)
    taken, pi = _select(manifold, x, samples, _ChordBounds(samples), beta, alpha, True)
    return np.array([item[1] for item in taken], dtype=np.int64), np.array(pi)


def _inputs(manifold: Manifold, x: object, samples: object, beta: object, alpha: object, check: bool):
    if check:
        alpha = check_positive_real(alpha, "alpha")
        x = _check_one_point(manifold, x, "x")
        samples, beta = _check_samples(manifold, samples, beta)
    f64 = np.float64
    return np.asarray(x, dtype=f64), np.asarray(samples, dtype=f64), np.asarray(beta, dtype=f64), float(alpha)


@dataclass(frozen=True, eq=False)
class StageAResult:
    """What Stage A computed at one agent's position ``x``.

    Attributes
    ----------
    indices : ndarray of int64, shape=[k]
        Samples of the local measure, in rank order.
    pi : ndarray, shape=[k]
        Their masses; ``sum pi = min(alpha, remaining mass)``.
    eta : ndarray, shape=[k, n]
        ``Log_x(q_j)`` (the far fallback where ``far``).
    far : ndarray of bool, shape=[k]
        Samples whose Log was unavailable (see the module docstring).
    eta_lin : ndarray, shape=[n]
        ``sum pi_j eta_j / sum pi_j``; 0 when nothing is left.
    u : ndarray, shape=[n]
        ``k_p eta_lin - k_v v``: the covariant acceleration at ``x``.
    rho_max : float
        ``max_j |eta_j|`` (0 when ``k = 0``).
    x : ndarray, shape=[n]
        The base point.
    """

    indices: np.ndarray
    pi: np.ndarray
    eta: np.ndarray
    far: np.ndarray
    eta_lin: np.ndarray
    u: np.ndarray
    rho_max: float
    x: np.ndarray
    manifold: Manifold = field(repr=False, compare=False)

    @property
    def braking(self) -> bool:
        """True when nothing was selected and ``u = -k_v v``."""
        return self.indices.shape[0] == 0

    @property
    def mass(self) -> float:
        """``sum_j pi_j``."""
        return float(self.pi.sum())

    @cached_property
    def q_tilde(self) -> np.ndarray:
        """``Exp_x(eta_lin)``, the virtual target (eq. ``virtual_target``), shape=[n]; computed on first use."""
        return self.manifold.exp(self.x, self.eta_lin, check=False)


def stage_a(
    manifold: Manifold,
    x: object,
    v: object,
    samples: object,
    beta: object,
    alpha: float,
    lqr: LQRSolution,
    *,
    check: bool = True,
) -> StageAResult:
    """Stage A: local measure, tangent-space target and the LQR command ``u = -K_0 y``.

    Parameters
    ----------
    manifold : Manifold
    x : array_like, shape=[n]
    v : array_like, shape=[n]
        Velocity, tangent at ``x``.
    samples : array_like, shape=[N, n]
    beta : array_like, shape=[N]
    alpha : float
        Mass budget ``> 0``.
    lqr : LQRSolution
        Gains for ``d = manifold.dim``; only ``K_0`` is used.
    check : bool
        Validate the arguments.

    Returns
    -------
    StageAResult
    """
    if check:
        x = _check_one_point(manifold, x, "x")
        v = check_shape(manifold.check_tangent(x, v, "v"), (manifold.ambient_dim,), "v")
        if not isinstance(lqr, LQRSolution):
            raise TypeError(f"lqr: expected an LQRSolution, got {type(lqr).__name__}")
        if lqr.d != manifold.dim:
            raise ConfigError(f"lqr: solved for d = {lqr.d}, the manifold has dimension {manifold.dim}")
    x, samples, beta, alpha = _inputs(manifold, x, samples, beta, alpha, check)
    k_p, k_v = lqr.first_gain_scalars
    return _stage_a(manifold, x, np.asarray(v, dtype=np.float64), samples, _ChordBounds(samples),
                    beta, alpha, k_p, k_v)


def _stage_a(manifold, x, v, samples, bounds, beta, alpha, k_p, k_v, cache=None) -> StageAResult:
    taken, pi = _select(manifold, x, samples, bounds, beta, alpha, True, cache)
    if not taken:
        return _brake(manifold, x, v, k_v)
    if len(taken) == 1 and not taken[0][3][_FAR]:
        # One sample (the usual case): the same arithmetic as below, in Python floats.
        (_, j, _, e), a = taken[0], pi[0]
        el = e[_ETAS][e[_ROW]].tolist()
        eta_lin_l = [(a * t) / a for t in el]
        u = np.array([k_p * t - k_v * w for t, w in zip(eta_lin_l, v.tolist())])
        return StageAResult(np.array([j]), np.array([a]), np.array([el]), _FALSE_1, np.array(eta_lin_l), u,
                            math.sqrt(e[_D2]), x.copy(), manifold)
    indices, amounts, eta, far = _selection(manifold, x, samples, taken, pi)
    eta_lin = amounts @ eta / amounts.sum()
    if any(item[3][_FAR] for item in taken):
        rho = float(np.sqrt(np.max(np.einsum("ij,ij->i", eta, eta))))
    else:  # |eta_j|^2 is the d2 found with it
        rho = math.sqrt(max(item[3][_D2] for item in taken))
    u = np.array([k_p * e - k_v * w for e, w in zip(eta_lin.tolist(), v.tolist())])
    return StageAResult(indices, amounts, eta, far, eta_lin, u, rho, x.copy(), manifold)


def _brake(manifold: Manifold, x: np.ndarray, v: np.ndarray, k_v: float) -> StageAResult:
    n = x.shape[0]
    return StageAResult(_EMPTY_I, _EMPTY_F, np.zeros((0, n)), _EMPTY_B, np.zeros(n), -k_v * v, 0.0, x.copy(), manifold)


# ============================================================== update
def update(
    manifold: Manifold, x: object, v: object, u: object, dt: float, check: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's update (eq. ``position_update``), for any number of agents.

    ``x' = Exp_x(dt v + dt^2/2 u)``, ``v' = P_{x -> x'}(v + dt u)`` along that
    same geodesic, from one :meth:`Manifold.exp_transport` call.

    Parameters
    ----------
    manifold : Manifold
    x : array_like, shape=[..., n]
        Positions.
    v, u : array_like, shape=[..., n]
        Velocities and commands, tangent at ``x``.
    dt : float
        Step, ``> 0``.
    check : bool
        Validate the arguments.

    Returns
    -------
    x_next : ndarray, shape=[..., n]
    v_next : ndarray, shape=[..., n]
    """
    if check:
        dt = check_positive_real(dt, "dt")
        x = manifold.check_point(x, "x")
        v = manifold.check_tangent(x, v, "v")
        u = manifold.check_tangent(x, u, "u")
    v = np.asarray(v, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    h = 0.5 * dt * dt
    if v.ndim == 1 and u.shape == v.shape:  # one agent: the same arithmetic in Python floats
        vl, ul = v.tolist(), u.tolist()
        step = np.array([dt * a + h * b for a, b in zip(vl, ul)])
        vel = np.array([a + dt * b for a, b in zip(vl, ul)])
        return manifold.exp_transport(x, step, vel, check=False)
    return manifold.exp_transport(x, dt * v + h * u, v + dt * u, check=False)


# ============================================================== Stage B
def stage_b(
    manifold: Manifold,
    x_next: object,
    samples: object,
    beta: object,
    alpha: float,
    *,
    check: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Stage B: consume ``alpha`` from the nearest samples with mass left.

    Samples with ``beta_j > 0`` ranked by ``(dist_g(x_next, q_j), j)``;
    ``take = min(beta_j, r)`` until ``r = 0`` or nothing is left. Exact,
    with the far rule (chord order beyond the exact Log), as in Stage A.
    ``beta`` is not changed.

    Parameters
    ----------
    manifold : Manifold
    x_next : array_like, shape=[n]
        Position after the move.
    samples : array_like, shape=[N, n]
    beta : array_like, shape=[N]
    alpha : float
        Mass to consume, ``> 0``.
    check : bool

    Returns
    -------
    indices : ndarray of int64, shape=[k]
        Nearest first.
    taken : ndarray, shape=[k]
        ``0 < taken_j <= beta_j``, summing to ``min(alpha, sum beta)``.
    """
    x, samples, beta, alpha = _inputs(manifold, x_next, samples, beta, alpha, check)
    taken, pi = _select(manifold, x, samples, _ChordBounds(samples), beta, alpha, False)
    return np.array([item[1] for item in taken], dtype=np.int64), np.array(pi)


# ============================================================== alpha
def alpha_for(convention: str, capacities: Sequence[int], i: int) -> float:
    """Mass per step ``alpha_i`` of agent ``i``.

    Parameters
    ----------
    convention : {"agent", "team"}
        ``"agent"``: ``1 / M_i`` (the paper, eq. ``mass``). ``"team"``:
        ``1 / sum_i M_i`` (the authors' MATLAB code).
        :data:`DEFAULT_ALPHA_CONVENTION` is ``"agent"``.
    capacities : Sequence[int]
        ``M_i``, the number of steps each agent can run, each ``>= 1``.
    i : int
        Index of the agent in ``capacities``.

    Returns
    -------
    float

    Raises
    ------
    ConfigError
        Unknown convention, a capacity that is not a positive integer, ``i``
        out of range.
    """
    if convention not in ALPHA_CONVENTIONS:
        raise ConfigError(f"convention: expected one of {list(ALPHA_CONVENTIONS)}, got {convention!r}")
    caps = list(capacities)
    if not caps:
        raise ConfigError("capacities: expected at least one agent's capacity, got none")
    for j, m in enumerate(caps):
        if isinstance(m, bool) or not isinstance(m, numbers.Integral) or m < 1:
            raise ConfigError(f"capacities[{j}]: expected a positive integer number of steps, got {m!r}")
    if isinstance(i, bool) or not isinstance(i, numbers.Integral) or not 0 <= i < len(caps):
        raise ConfigError(f"i: expected an agent index in [0, {len(caps)}), got {i!r}")
    return 1.0 / int(caps[i]) if convention == "agent" else 1.0 / sum(int(m) for m in caps)


# ============================================================== controller
class AgentController:
    """One agent's method state: its ledger, gains, step counter and distance bounds.

    The in-process simulator and the distributed agent process both drive it,
    in the tick order of the module docstring: :meth:`plan` (Stage A at
    ``x_k``), then, after the world's update, :meth:`consume` (Stage B at
    ``x_{k+1}``; once per active plan), then :meth:`outgoing` and
    :meth:`incoming` (Stage C). The agent is :attr:`done` after ``capacity``
    active plans or when its belief holds no mass; from then on :meth:`plan`
    brakes and :meth:`consume` takes nothing.

    Parameters
    ----------
    agent_id : int
        Owner id of the ledger.
    manifold : Manifold
    target : object
        Has ``samples`` (shape=[N, n], on ``manifold``) and ``weights``
        (shape=[N], ``>= 0``), e.g. :class:`rd2oc_swarm.coverage.targets.Target`.
    alpha : float
        Mass per step (see :func:`alpha_for`).
    dt : float
        Step.
    horizon : int
        LQR horizon ``T``.
    w_f : float
        Terminal weight factor.
    capacity : int
        ``M_i``: active steps before the agent is done.
    """

    def __init__(self, agent_id: int, manifold: Manifold, target: Any, alpha: float, dt: float,
                 horizon: int, w_f: float, capacity: int) -> None:
        if not isinstance(manifold, Manifold):
            raise TypeError(f"manifold: expected a Manifold, got {type(manifold).__name__}")
        self.alpha = check_positive_real(alpha, "alpha")
        self.dt = check_positive_real(dt, "dt")
        self.capacity = check_positive_int(capacity, "capacity")
        samples, weights = _check_samples(manifold, getattr(target, "samples", None), getattr(target, "weights", None))
        self.manifold = manifold
        self.agent_id = int(agent_id)
        self._samples = samples
        self._bounds = _ChordBounds(samples)
        self._ledger = Ledger(agent_id, weights)
        self.lqr = cached_solution(self.alpha, self.dt, horizon, w_f, manifold.dim)
        self._k_p, self._k_v = self.lqr.first_gain_scalars
        self._steps = 0
        self._pending = False
        self._mass_at, self._mass = -1, 0.0  # the belief's total mass, at ledger.changes == _mass_at
        self._reports: list[tuple[np.ndarray, np.ndarray]] = []  # what the senders heard last held
        self._cache = _DistanceCache(samples.shape[0], float(weights.max()) if weights.shape[0] else 0.0)

    # -------------------------------------------------------------- state
    @property
    def ledger(self) -> Ledger:
        """The Stage C ledger (owner ``agent_id``)."""
        return self._ledger

    @property
    def belief(self) -> np.ndarray:
        """Remaining mass per sample as this agent believes it, shape=[N] (a copy)."""
        return self._ledger.belief()

    @property
    def steps(self) -> int:
        """Active (non-braking) steps planned so far."""
        return self._steps

    @property
    def done(self) -> bool:
        """``steps >= capacity``, or the belief holds no more than ``MASS_RTOL * alpha``."""
        return self._is_done(self._ledger.belief_view)

    def _is_done(self, belief: np.ndarray) -> bool:
        if self._steps >= self.capacity:
            return True
        changes = self._ledger.changes
        if changes != self._mass_at:
            self._mass_at, self._mass = changes, float(belief.sum())
        return self._mass <= MASS_RTOL * self.alpha

    # -------------------------------------------------------------- method
    def plan(self, x: object, v: object, check: bool = True) -> StageAResult:
        """Stage A at ``(x, v)`` on the current belief; a done agent brakes (``u = -k_v v``).

        Parameters
        ----------
        x, v : array_like, shape=[n]
        check : bool
            Validate ``x`` and ``v``.

        Returns
        -------
        StageAResult
        """
        m = self.manifold
        if check:
            x = _check_one_point(m, x, "x")
            v = check_shape(m.check_tangent(x, v, "v"), (m.ambient_dim,), "v")
        x = np.asarray(x, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        belief = self._ledger.belief_view
        if self._is_done(belief):
            self._pending = False
            return _brake(m, x, v, self._k_v)
        res = _stage_a(m, x, v, self._samples, self._bounds, belief, self.alpha, self._k_p, self._k_v, self._cache)
        self._steps += 1
        self._pending = True
        return res

    def consume(self, x: object, check: bool = True) -> float:
        """Stage B at the new position, once per active :meth:`plan`; records into the ledger.

        Parameters
        ----------
        x : array_like, shape=[n]
            Position after the update.
        check : bool

        Returns
        -------
        float
            Mass taken (0 after a braking plan, or without one).
        """
        if check:
            x = _check_one_point(self.manifold, x, "x")
        if not self._pending:
            return 0.0
        self._pending = False
        taken, pi = _select(self.manifold, np.asarray(x, dtype=np.float64), self._samples, self._bounds,
                            self._ledger.belief_view, self.alpha, False, self._cache)
        if not taken:
            return 0.0
        if len(taken) == 1:
            self._ledger.record_one(taken[0][1], pi[0])
            return pi[0]
        by_index = sorted(zip([item[1] for item in taken], pi))
        self._ledger.record(np.array([j for j, _ in by_index]), np.array([a for _, a in by_index]), check=False)
        return float(np.array(pi).sum())

    # -------------------------------------------------------------- Stage C
    def outgoing(self) -> LedgerDelta:
        """The delta to broadcast: what the neighbours heard last may lack.

        :meth:`Ledger.delta_for` against the versions the senders of the
        last :meth:`incoming` (or :meth:`incoming_inboxes`) held
        (:attr:`LedgerDelta.sender_versions`;
        everything new since the previous call when none). The delta's own
        ``held`` tells its receivers this agent's versions of everyone, so
        that they need not resend what it already holds.
        """
        return self._ledger.delta_for_reports(self._reports)

    def incoming(self, deltas: Sequence[LedgerDelta], check: bool = True) -> int:
        """Merge the neighbours' deltas (as merging them in the given order); remember their versions.

        Each sender's versions are remembered from its last delta in ``deltas``
        (several ticks' inboxes can be merged in one call, oldest first).

        A sender's versions are its delta's :attr:`LedgerDelta.sender_versions`:
        its ``held``, or for a delta without ``held`` (one built by hand) the
        ``complete`` of its agent entries, which the sender holds too.

        Parameters
        ----------
        deltas : Sequence[LedgerDelta]
            What the agents in range sent this tick (possibly none).
        check : bool
            Validate each delta's entries (see :meth:`Ledger.merge_many`);
            nothing is merged if one fails.

        Returns
        -------
        int
            Entries whose value grew.

        Raises
        ------
        ProtocolError
            A delta for another number of samples, or (with ``check``) one
            whose entries do not validate.
        """
        n = self._ledger.n_samples
        for d in deltas:
            if d.n_samples != n:
                raise ProtocolError(f"deltas: a delta for {d.n_samples} samples, this ledger has {n}")
        grown = self._ledger.merge_many(deltas, check=check) if deltas else 0
        newest: dict[int, LedgerDelta] = {}
        unnamed = []
        for d in deltas:
            if d.origin is None:
                unnamed.append(d)
            else:
                newest.pop(d.origin, None)
                newest[d.origin] = d
        self._reports = [d._sender for d in unnamed + list(newest.values())]
        return grown

    def incoming_inboxes(self, inboxes: Sequence[Inbox]) -> int:
        """:meth:`incoming` for decoded inboxes, oldest first, merged as flat batches.

        The same ledger and the same next :meth:`outgoing` as ``incoming``
        of their deltas (``Inbox.deltas``) in order, without building them.

        Parameters
        ----------
        inboxes : Sequence[Inbox]
            From :func:`rd2oc_swarm.coverage.inbox.decode_inbox` (validated),
            for this ledger's number of samples.

        Returns
        -------
        int
            Entries whose value grew, summed over the inboxes.

        Raises
        ------
        ProtocolError
            An inbox for another number of samples.
        """
        n = self._ledger.n_samples
        grown = 0
        newest: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for box in inboxes:
            if len(box) == 0:
                continue
            if box.n_samples != n:
                raise ProtocolError(f"inbox: for {box.n_samples} samples, this ledger has {n}")
            grown += self._ledger.merge_flat(box.parts, box.indices, box.values, box.stamps)
            for sender, report in zip(box.senders.tolist(), box.reports()):
                newest.pop(sender, None)
                newest[sender] = report
        self._reports = list(newest.values())
        return grown


# ============================================================== benchmark
def bench_step(
    manifold: Manifold,
    n_samples: int,
    horizon: int,
    dt: float,
    repeats: int,
    *,
    capacity: int = 300,
    w_f: float = 20.0,
    seed: int = 0,
) -> dict[str, Any]:
    """Median wall time of one agent's whole step: plan + update + consume.

    One agent on a target of ``n_samples`` area-uniform samples (uniform
    weights), ``alpha = 1/capacity``, starting at rest on a sample; a fresh
    controller replaces one that is done. Stage A's Logs, the cached LQR
    gains, the update and Stage B are all inside the timed step; input
    checks are off (the hot path). Prints nothing.

    Returns
    -------
    dict
        ``manifold, n_samples, horizon, dt, repeats, capacity, alpha, w_f``;
        median wall-clock microseconds ``step_us``, ``plan_us``,
        ``update_us``, ``consume_us``; ``p90_step_us``; ``cpu_step_us``, the
        median of the step's thread CPU time (less sensitive to other
        processes on a loaded machine); ``mean_taken`` (samples in the local
        measure per step) and ``far_steps`` (steps that used the far rule).
    """
    n_samples = check_positive_int(n_samples, "n_samples")
    repeats = check_positive_int(repeats, "repeats")
    rng = np.random.default_rng(seed)

    samples = manifold.random_uniform(n_samples, rng)
    target = SimpleNamespace(samples=samples, weights=np.full(n_samples, 1.0 / n_samples))

    alpha = 1.0 / capacity

    def fresh() -> tuple[AgentController, np.ndarray, np.ndarray]:
        ctl = AgentController(0, manifold, target, alpha, dt, horizon, w_f, capacity)
        x0 = target.samples[int(rng.integers(n_samples))].copy()
        return ctl, x0, np.zeros_like(x0)

    ctl, x, v = fresh()
    ctl.plan(x, v, check=False)  # warm the caches
    ctl, x, v = fresh()
    plan_ns, upd_ns, cons_ns, step_ns, cpu_ns, taken = [], [], [], [], [], []
    far_steps = 0
    clock, cpu = time.perf_counter_ns, time.thread_time_ns
    for _ in range(repeats):
        if ctl.done:
            ctl, x, v = fresh()
        c0 = cpu()
        t0 = clock()
        res = ctl.plan(x, v, check=False)
        t1 = clock()
        x, v = update(manifold, x, v, res.u, dt, check=False)
        t2 = clock()
        ctl.consume(x, check=False)
        t3 = clock()
        cpu_ns.append(cpu() - c0)
        plan_ns.append(t1 - t0)
        upd_ns.append(t2 - t1)
        cons_ns.append(t3 - t2)
        step_ns.append(t3 - t0)
        taken.append(res.indices.shape[0])
        far_steps += bool(np.any(res.far))
    med = lambda a: statistics.median(a) / 1e3  # noqa: E731
    return {
        "manifold": repr(manifold),
        "n_samples": n_samples,
        "horizon": horizon,
        "dt": dt,
        "repeats": repeats,
        "capacity": capacity,
        "alpha": alpha,
        "w_f": w_f,
        "step_us": med(step_ns),
        "p90_step_us": float(np.percentile(step_ns, 90)) / 1e3,
        "cpu_step_us": med(cpu_ns),
        "plan_us": med(plan_ns),
        "update_us": med(upd_ns),
        "consume_us": med(cons_ns),
        "mean_taken": float(np.mean(taken)),
        "far_steps": far_steps,
    }
