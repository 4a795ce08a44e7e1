"""Exact selection of Stage A's local measure and Stage B's nearest mass, without every distance.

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
far one scores its key, which lowers the cut to it, so a ring of far
candidates costs a few Log calls, not one for each. The result is the exact ranking's
selection, ties broken by sample index. Weights only decrease, which the
reuse below relies on.

What :class:`~rd2oc_swarm.control.controller.AgentController` reuses (the cost changes, never the selection):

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
  :attr:`.bounds._DistanceCache.HARD` exact distances, until
  :attr:`.bounds._DistanceCache.CALM` calls in a row did not): for the samples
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
failing Log is the kernel's most expensive case.)

A far sample taken in Stage A gets the tangent vector
``|q - x| * P_x(q - x) / |P_x(q - x)|`` (``P_x`` the projection onto the tangent
plane): the direction in which the chord leaves the tangent plane, with its
distance (the chord) as length; ``0`` where ``q - x`` is normal to the
surface. Its flag in :attr:`StageAResult.far` is set.

A batch's Logs come from one ``manifold.log(x, q, check=False,
strict=False)`` call, whose NaN rows are the pairs without a Log (the
manifold contract), so one far sample does not fail the batch.
"""

from __future__ import annotations

import bisect
import itertools
import math

import numpy as np

from .._arrays import as_float_array, check_positive_real, check_shape
from ..manifolds.base import Manifold
from .bounds import (
    _D2,
    _ETAS,
    _FAR,
    _ROW,
    _ChordBounds,
    _DistanceCache,
    _Exact,
    _far_tangent,
    _Listing,
    _Rows,
)

#: A budget remainder below ``MASS_RTOL * alpha`` counts as spent.
MASS_RTOL = 1e-12
#: Candidates listed first (by ``np.argpartition`` of all ``N``), in increasing key.
FIRST_BLOCK = 16
#: Each time the listed candidates run out, this many times more are listed (or all of them).
EXPAND_FACTOR = 8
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

_EMPTY_F = np.zeros(0)
_EMPTY_B = np.zeros(0, dtype=bool)
_FALSE_1 = np.zeros(1, dtype=bool)
for _a in (_EMPTY_F, _EMPTY_B, _FALSE_1):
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
        assert cache.rows is not None  # move() made them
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
            ks, js, weights, lbs_sorted = zip(*items)
            k_l.extend(ks)
            o_l.extend(js)
            b_l.extend(weights)
            lb_l.extend(lbs_sorted)

    listing = None if cache is None else cache.listing
    previous = None if cache is None or cache.tracking else cache.previous
    if weighted and cache is not None and listing is not None and cache.beta_cap > 0.0:
        # Stage A where Stage B listed candidates by lb: the same ones keyed by lb / beta^2. Weights
        # only decrease, so beta_cap bounds each of them, and rest / beta_cap^2 the other scores.
        list_these(listing.idx, listing.lbs, beta[listing.idx].tolist())
        full = listing.full
        rest = math.inf if full else max(listing.rest, 0.0) / (cache.beta_cap * cache.beta_cap)
    elif not weighted and previous is not None and len(previous.idx) <= REUSE_MAX and previous.rest_at(x) > 0.0:
        # Stage B one move after the last: the candidates listed there, whose bound carries over.
        rest, full = previous.rest_at(x), previous.full
        at = np.array(previous.idx)
        list_these(previous.idx, bounds.some(x, at).tolist(), beta[at].tolist())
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
            assert cache.anchor is not None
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
    for n, pos in enumerate(order, 1):  # noqa: B007 -- n is read after the loop
        mass += b_l[pos]
        if mass >= budget:
            break
    return order[: n + PREDICT_MARGIN]


def _exact(
    manifold: Manifold,
    x: np.ndarray,
    samples: np.ndarray,
    idx: list[int],
    tryable: list[bool],
    here: dict[int, _Exact],
    rows: _Rows,
) -> None:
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


def _selection(
    manifold: Manifold, x: np.ndarray, samples: np.ndarray, taken: list[tuple], pi: list[float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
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


# ============================================================== Stage A's measure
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
    xa, qa, ba, a = _inputs(manifold, x, samples, beta, alpha, check)
    taken, pi = _select(manifold, xa, qa, _ChordBounds(qa), ba, a, True)
    return np.array([item[1] for item in taken], dtype=np.int64), np.array(pi)


def _inputs(
    manifold: Manifold, x: object, samples: object, beta: object, alpha: object, check: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    if check:
        alpha = check_positive_real(alpha, "alpha")
        x = _check_one_point(manifold, x, "x")
        samples, beta = _check_samples(manifold, samples, beta)
    f64 = np.float64
    return (np.asarray(x, dtype=f64), np.asarray(samples, dtype=f64), np.asarray(beta, dtype=f64), float(alpha))  # type: ignore[arg-type]  # a positive real once checked
