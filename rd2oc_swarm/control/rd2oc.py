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
at once as ``|q|^2 - 2 q.x + |x|^2`` (``|q|^2`` precomputed) and lowered by
``LB_RTOL`` (relative) and ``CHORD_ATOL (|q|^2 + |x|^2)`` (the rounding of that
formula), so that it stays below the score computed from the manifold for
any manifold whose distance is accurate to better than ``LB_RTOL / 2``.
Candidates are visited in increasing ``lb`` (the ``FIRST_BLOCK`` smallest by
``np.argpartition``; a full sort only if those run out); each batch costs one
``manifold.log`` call (``dist = |Log|``, and Stage A needs the Logs anyway); a
visited candidate is final once its score is below the ``lb`` of every
unvisited one. The result is the exact ranking's selection, ties broken by
sample index.

:class:`AgentController` also keeps, for the samples it visited recently,
bounds ``lbd <= dist(anchor, q) <= ubd`` carried from one base point to the
next by the triangle inequality (one extra Log, of the agent's own step,
per move). They raise ``lb`` where the Log surely exists
(``ubd < log_radius``: the manifold contract's promise), which keeps the number of exact distances small when
many samples sit at almost the same distance (a ring of remaining mass
around a consumed disc). Results at the same base point are reused. The
selection is the same with or without these bounds; only its cost changes.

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

On the ellipsoid a batch's Logs come from the compiled kernel in one call
with a status per pair, so one far sample does not fail the batch; on other
manifolds a batch that raises is redone pair by pair.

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

from .._arrays import as_float_array, check_shape
from ..coverage.ledger import AgentDelta, Ledger, LedgerDelta
from ..errors import ConfigError, LogUnavailableError, ProtocolError
from ..manifolds import _kernel
from ..manifolds.base import Manifold
from ..manifolds.ellipsoid import Ellipsoid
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
#: Candidates partitioned out of all ``N`` by ``np.argpartition`` before a full sort is needed.
FIRST_BLOCK = 128
#: The cached bound ``dist >= lbd`` is used only where ``dist <= ubd < (1 - SURE_RTOL) log_radius``.
SURE_RTOL = 1e-6
#: A batch also takes the candidates whose lb is within ``GAP_FACTOR * K * chord^2`` (relative) of
#: the last one the budget needs (``K`` the manifold's curvature bound): the expected gap.
GAP_FACTOR = 1.0 / 12.0
#: Extra candidates evaluated beyond those the mass budget needs, per batch.
MARGIN = 2

_EMPTY_I = np.zeros(0, dtype=np.int64)
_EMPTY_F = np.zeros(0)
_EMPTY_B = np.zeros(0, dtype=bool)
for _a in (_EMPTY_I, _EMPTY_F, _EMPTY_B):
    _a.flags.writeable = False
del _a


# ============================================================== validation
def _positive(value: object, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)) or value <= 0:
        raise ConfigError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


def _positive_int(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ConfigError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


def _check_samples(manifold: Manifold, samples: object, beta: object) -> tuple[np.ndarray, np.ndarray]:
    q = manifold.check_point(samples, "samples")
    check_shape(q, (None, manifold.ambient_dim), "samples")
    b = check_shape(as_float_array(beta, "beta"), (q.shape[0],), "beta")
    if np.any(b < 0):
        bad = int(np.flatnonzero(b < 0)[0])
        raise ValueError(f"beta: weights must be >= 0, got {float(b[bad])!r} at index {bad}")
    return np.ascontiguousarray(q), b


def _sq(samples: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", samples, samples)


def _check_one_point(manifold: Manifold, x: object, name: str) -> np.ndarray:
    arr = manifold.check_point(x, name)
    return check_shape(arr, (manifold.ambient_dim,), name)


# ============================================================== exact batches
def _log_batch(manifold: Manifold, x: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Log_x(q_i)`` for a batch and which of them exist: shapes (k, n), (k,); rows not ok are 0.

    One call for the whole batch: on the ellipsoid through its kernel's
    per-pair status; elsewhere the batch, then pair by pair only if it raised.
    """
    if isinstance(manifold, Ellipsoid):
        xs = np.ascontiguousarray(np.broadcast_to(x, q.shape))
        v, status, bad = _kernel.log(manifold._params, xs, np.ascontiguousarray(q))
        if not bad:
            return v, np.ones(q.shape[0], dtype=bool)
        ok = status == _kernel.LOG_OK
        v[~ok] = 0.0
        return v, ok
    try:
        return manifold.log(x, q, check=False), np.ones(q.shape[0], dtype=bool)
    except LogUnavailableError:
        pass
    eta = np.zeros_like(q)
    ok = np.zeros(q.shape[0], dtype=bool)
    for i in range(q.shape[0]):
        try:
            eta[i] = manifold.log(x, q[i], check=False)
            ok[i] = True
        except LogUnavailableError:
            pass
    return eta, ok


def _far_tangent(manifold: Manifold, x: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The far fallback: ``|q - x| P_x(q - x) / |P_x(q - x)|`` (0 where ``q - x`` is normal), shape (k, n)."""
    chord_vec = q - x
    w = manifold.to_tangent(x, chord_vec, check=False)
    nw = np.linalg.norm(w, axis=-1)
    chord = np.linalg.norm(chord_vec, axis=-1)
    good = nw > 1e-12 * chord
    scale = np.where(good, chord / np.where(good, nw, 1.0), 0.0)
    return w * scale[:, None]


def _lower_bound_base(sq_norms: np.ndarray) -> np.ndarray:
    """``|q|^2 (1 - LB_RTOL - CHORD_ATOL)``: the per-sample part of the chord lower bound, shape (N,)."""
    return sq_norms * (1.0 - LB_RTOL - CHORD_ATOL)


def _chord_lower_bound(samples: np.ndarray, lb_base: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``|q - x|^2 (1 - LB_RTOL) - CHORD_ATOL (|q|^2 + |x|^2)`` for every sample, shape (N,).

    Below the squared chord even with the rounding of ``|q|^2 - 2 q.x + |x|^2``.
    """
    lb = samples @ x
    lb *= -2.0 * (1.0 - LB_RTOL)
    lb += lb_base
    lb += float(x @ x) * (1.0 - LB_RTOL - CHORD_ATOL)
    return lb


class _DistanceCache:
    """What one agent learnt of its distances, kept between calls (see the module docstring).

    Entries are the samples visited recently (at most ``CAPACITY``). At the
    anchor (the base point of the last call) an entry may hold the exact
    squared distance, Log and far flag found there; every entry holds
    ``lbd <= dist(anchor, q) <= ubd``, carried from anchor to anchor by the
    triangle inequality. ``lb`` is the last lower-bound array computed at the
    anchor, reused by the next call at the same point.
    """

    CAPACITY = 1024

    def __init__(self, n_samples: int, n_dim: int) -> None:
        cap = self.CAPACITY
        self.anchor: np.ndarray | None = None
        self.lb: np.ndarray | None = None
        self.slot_of = np.full(n_samples, -1, dtype=np.int64)
        self.m = 0
        self.idx = np.zeros(cap, dtype=np.int64)
        self.lbd = np.zeros(cap)
        self.ubd = np.zeros(cap)
        self.known = np.zeros(cap, dtype=bool)
        self.far = np.zeros(cap, dtype=bool)
        self.d2 = np.zeros(cap)
        self.eta = np.zeros((cap, n_dim))

    def move_to(self, manifold: Manifold, x: np.ndarray) -> bool:
        """Make ``x`` the anchor; True if it already was."""
        if self.anchor is not None and np.array_equal(self.anchor, x):
            return True
        m = self.m
        if m:
            step, ok = _log_batch(manifold, self.anchor, x[None, :])
            if ok[0]:
                delta = float(np.sqrt(step[0] @ step[0])) * (1.0 + LB_RTOL) + CHORD_ATOL
                self.lbd[:m] -= delta
                self.ubd[:m] += delta
                self.known[:m] = False
            else:
                self._keep(_EMPTY_I)
        self.anchor = x.copy()
        self.lb = None
        return False

    def _keep(self, keep: np.ndarray) -> None:
        """Keep only the entries ``keep`` (positions, increasing)."""
        self.slot_of[self.idx[: self.m]] = -1
        k = keep.shape[0]
        for arr in (self.idx, self.lbd, self.ubd, self.known, self.far, self.d2, self.eta):
            arr[:k] = arr[keep]
        self.slot_of[self.idx[:k]] = np.arange(k)
        self.m = k

    def tighten(self, lb: np.ndarray, radius: float) -> None:
        """Raise ``lb`` (squared-distance bounds at the anchor) with the cached distance bounds."""
        m = self.m
        if not m:
            return
        lbd = self.lbd[:m]
        # dist >= lbd bounds the score only where the Log surely exists (else the score is the chord's).
        use = (self.ubd[:m] < radius * (1.0 - SURE_RTOL)) & (lbd > 0.0)
        i = self.idx[:m][use]
        b = lbd[use]
        lb[i] = np.maximum(lb[i], b * b * (1.0 - LB_RTOL))

    def lookup(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(hit, slots)`` for sample indices ``idx``: which have results at the anchor."""
        slots = self.slot_of[idx]
        hit = self.known[slots] & (slots >= 0)
        return hit, slots

    def store(self, idx: np.ndarray, slots: np.ndarray, d2: np.ndarray, far: np.ndarray, eta: np.ndarray) -> None:
        """Record results at the anchor for samples ``idx`` (``slots`` from :meth:`lookup`)."""
        new = slots < 0
        k = int(np.count_nonzero(new))
        if k and self.m + k > self.CAPACITY:
            keep = np.flatnonzero(self.lbd[: self.m] > 0.0)
            self._keep(keep if keep.shape[0] + k <= self.CAPACITY else _EMPTY_I)
            slots = self.slot_of[idx]
            new = slots < 0
            k = int(np.count_nonzero(new))
        if k and k > self.CAPACITY - self.m:  # a batch larger than the cache: keep what had slots
            old = ~new
            idx, slots, d2, far, eta = idx[old], slots[old], d2[old], far[old], eta[old]
        elif k:
            m = self.m
            slots = slots.copy()
            slots[new] = np.arange(m, m + k)
            self.idx[m : m + k] = idx[new]
            self.slot_of[idx[new]] = slots[new]
            self.m = m + k
        self.known[slots] = True
        self.far[slots] = far
        self.d2[slots] = d2
        self.eta[slots] = eta
        d = np.sqrt(d2)
        self.lbd[slots] = d * (1.0 - LB_RTOL)
        self.ubd[slots] = d * (1.0 + LB_RTOL)
        if far.any():
            self.lbd[slots[far]] = 0.0
            self.ubd[slots[far]] = np.inf


# ============================================================== selection core
@dataclass(frozen=True)
class _Selection:
    indices: np.ndarray  # (k,) int64, in rank order
    amounts: np.ndarray  # (k,)
    eta: np.ndarray  # (k, n); the Logs (far fallback where far)
    far: np.ndarray  # (k,) bool


def _cut(cum: np.ndarray, budget: float, tol: float) -> int:
    """How many of the ranked samples the greedy takes: first prefix whose total reaches ``budget - tol``."""
    return min(int(np.searchsorted(cum, budget - tol, side="left")) + 1, cum.shape[0])


def _amounts(beta_sorted: np.ndarray, cum: np.ndarray, count: int, budget: float) -> np.ndarray:
    """The greedy's ``pi``: whole weights, the last one clipped to the remainder."""
    pi = beta_sorted[:count].copy()
    if count:
        before = float(cum[count - 2]) if count >= 2 else 0.0
        pi[count - 1] = min(pi[count - 1], budget - before)
    return pi


def _select(
    manifold: Manifold,
    x: np.ndarray,
    samples: np.ndarray,
    lb_base: np.ndarray,
    beta: np.ndarray,
    budget: float,
    weighted: bool,
    cache: _DistanceCache | None = None,
) -> _Selection:
    """Greedy mass selection by score (``d^2 / beta^2`` or ``d^2``): see the module docstring."""
    tol = budget * MASS_RTOL
    curvature = float(manifold.curvature_bound())
    radius = float(manifold.log_radius)
    radius2 = radius * radius
    if cache is None:
        lb = _chord_lower_bound(samples, lb_base, x)
    else:
        if not cache.move_to(manifold, x) or cache.lb is None:
            cache.lb = _chord_lower_bound(samples, lb_base, x)
        lb = cache.lb
        cache.tighten(lb, radius)
    active = beta > 0.0
    if weighted:
        key = np.full(beta.shape[0], np.inf)
        np.divide(lb, beta * beta, out=key, where=active)
    else:
        key = np.where(active, lb, np.inf)

    n_active = int(np.count_nonzero(active))
    if n_active > FIRST_BLOCK:
        part = np.argpartition(key, FIRST_BLOCK)
        order = np.sort(part[:FIRST_BLOCK])
        rest_lb = float(key[part[FIRST_BLOCK]])
        full = False
    else:
        order = np.flatnonzero(active)
        rest_lb = math.inf
        full = True
    order = order[np.argsort(key[order], kind="stable")]
    okey = key[order]

    vis_i: list[np.ndarray] = []
    vis_s: list[np.ndarray] = []
    vis_far: list[np.ndarray] = []
    vis_eta: list[np.ndarray] = []
    p = 0  # order[:p] are visited
    mass_chunk = 0
    count = 0
    while True:
        total = 0.0
        if vis_i:
            vi = np.concatenate(vis_i) if len(vis_i) > 1 else vis_i[0]
            vs = np.concatenate(vis_s) if len(vis_s) > 1 else vis_s[0]
            o = np.lexsort((vi, vs))
            si, ss = vi[o], vs[o]
            cum = np.cumsum(beta[si])
            total = float(cum[-1])
        if p < order.shape[0]:
            t = float(okey[p])
        else:
            t = math.inf if full else rest_lb
        if total >= budget - tol:
            count = _cut(cum, budget, tol)
            s_star = float(ss[count - 1])
            if s_star < t or math.isinf(t):
                break
            # Unvisited candidates with lb <= s_star may still rank before the cut.
            if not full and (p == order.shape[0] or (okey[-1] <= s_star and rest_lb <= s_star)):
                order, okey, full = _expand(order, p, active, key)
            end = max(p + int(np.searchsorted(okey[p:], s_star, side="right")), p + 1)
        else:
            if math.isinf(t):
                count = si.shape[0] if vis_i else 0
                break  # every candidate visited: the mass left is less than the budget
            need = budget - tol - total
            if p == order.shape[0]:
                order, okey, full = _expand(order, p, active, key)
            ahead = np.cumsum(beta[order[p:]])
            if ahead[-1] < need and not full:
                order, okey, full = _expand(order, p, active, key)
                ahead = np.cumsum(beta[order[p:]])
            n_need = min(int(np.searchsorted(ahead, need, side="left")) + 1, ahead.shape[0])
            # Also the candidates whose lb is within the expected chord-to-geodesic gap
            # of the last one needed (d^2 ~ chord^2 (1 + K chord^2 / 12)): one batch, not two.
            last = order[p + n_need - 1]
            reach = float(okey[p + n_need - 1]) * (1.0 + GAP_FACTOR * curvature * max(float(lb[last]), 0.0))
            n_gap = int(np.searchsorted(okey[p:], reach, side="right"))
            mass_chunk = max(min(max(n_gap, n_need + MARGIN), 2 * n_need + 8), 2 * mass_chunk)
            end = min(p + mass_chunk, order.shape[0])
        idx = order[p:end]
        d2, far, eta = _exact(manifold, x, samples, idx, lb[idx] < radius2, cache)
        vis_i.append(idx)
        vis_s.append(d2 / (beta[idx] * beta[idx]) if weighted else d2)
        vis_far.append(far)
        vis_eta.append(eta)
        p = end

    if count == 0:
        return _Selection(_EMPTY_I, _EMPTY_F, np.zeros((0, x.shape[0])), _EMPTY_B)
    taken = si[:count]
    pi = _amounts(beta[taken], cum, count, budget)
    sel = o[:count]
    far = (np.concatenate(vis_far) if len(vis_far) > 1 else vis_far[0])[sel]
    eta = (np.concatenate(vis_eta) if len(vis_eta) > 1 else vis_eta[0])[sel]
    if far.any():
        eta[far] = _far_tangent(manifold, x, samples[taken[far]])
    return _Selection(taken.astype(np.int64, copy=False), pi, eta, far)


def _expand(order: np.ndarray, p: int, active: np.ndarray, key: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Order every unvisited candidate (the head ran out): visited ``order[:p]`` then the rest by key."""
    seen = np.zeros(active.shape[0], dtype=bool)
    seen[order[:p]] = True
    rest = np.flatnonzero(active & ~seen)
    rest = rest[np.argsort(key[rest], kind="stable")]
    order = np.concatenate([order[:p], rest])
    return order, key[order], True


def _exact(
    manifold: Manifold,
    x: np.ndarray,
    samples: np.ndarray,
    idx: np.ndarray,
    tryable: np.ndarray,
    cache: _DistanceCache | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Squared distances of a batch: exact where the Log exists, else the squared chord.

    Returns ``d2`` (k,), ``far`` (k,) bool and ``eta`` (k, n) (zero rows where
    far). Uses and fills ``cache`` at ``x``.
    """
    hit = None
    if cache is not None:
        hit, slots = cache.lookup(idx)
        if hit.all():
            return cache.d2[slots], cache.far[slots], cache.eta[slots]
        if not hit.any():
            hit = None
    todo = slice(None) if hit is None else ~hit
    ti = idx[todo]
    q = samples[ti]
    tr = tryable[todo]
    if tr.all():
        eta, ok = _log_batch(manifold, x, q)
    else:
        eta = np.zeros_like(q)
        ok = np.zeros(q.shape[0], dtype=bool)
        if tr.any():
            eta[tr], ok[tr] = _log_batch(manifold, x, q[tr])
    d2 = np.einsum("ij,ij->i", eta, eta)
    far = ~ok
    if far.any():
        diff = q[far] - x
        d2[far] = np.einsum("ij,ij->i", diff, diff)
    if cache is None:
        return d2, far, eta
    if hit is None:
        cache.store(ti, slots, d2, far, eta)
        return d2, far, eta
    k = idx.shape[0]
    out_d2, out_far, out_eta = np.empty(k), np.empty(k, dtype=bool), np.empty((k, x.shape[0]))
    hs = slots[hit]
    out_d2[hit], out_far[hit], out_eta[hit] = cache.d2[hs], cache.far[hs], cache.eta[hs]
    out_d2[todo], out_far[todo], out_eta[todo] = d2, far, eta
    cache.store(ti, slots[todo], d2, far, eta)  # after reading the hits: storing may evict entries
    return out_d2, out_far, out_eta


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
    sel = _select(manifold, x, samples, _lower_bound_base(_sq(samples)), beta, alpha, True)
    return sel.indices, sel.amounts


def _inputs(manifold: Manifold, x: object, samples: object, beta: object, alpha: object, check: bool):
    if check:
        alpha = _positive(alpha, "alpha")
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
    return _stage_a(manifold, x, np.asarray(v, dtype=np.float64), samples, _lower_bound_base(_sq(samples)),
                    beta, alpha, k_p, k_v)


def _stage_a(manifold, x, v, samples, lb_base, beta, alpha, k_p, k_v, cache=None) -> StageAResult:
    sel = _select(manifold, x, samples, lb_base, beta, alpha, True, cache)
    if sel.indices.shape[0] == 0:
        return _brake(manifold, x, v, k_v)
    eta = sel.eta
    eta_lin = sel.amounts @ eta / sel.amounts.sum()
    rho = float(np.sqrt(np.max(np.einsum("ij,ij->i", eta, eta))))
    return StageAResult(sel.indices, sel.amounts, eta, sel.far, eta_lin, k_p * eta_lin - k_v * v, rho, x.copy(), manifold)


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
        dt = _positive(dt, "dt")
        x = manifold.check_point(x, "x")
        v = manifold.check_tangent(x, v, "v")
        u = manifold.check_tangent(x, u, "u")
    v = np.asarray(v, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    return manifold.exp_transport(x, dt * v + (0.5 * dt * dt) * u, v + dt * u, check=False)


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
    sel = _select(manifold, x, samples, _lower_bound_base(_sq(samples)), beta, alpha, False)
    return sel.indices, sel.amounts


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
        self.alpha = _positive(alpha, "alpha")
        self.dt = _positive(dt, "dt")
        self.capacity = _positive_int(capacity, "capacity")
        samples, weights = _check_samples(manifold, getattr(target, "samples", None), getattr(target, "weights", None))
        self.manifold = manifold
        self.agent_id = int(agent_id)
        self._samples = samples
        self._lb_base = _lower_bound_base(_sq(samples))
        self._ledger = Ledger(agent_id, weights)
        self.lqr = cached_solution(self.alpha, self.dt, horizon, w_f, manifold.dim)
        self._k_p, self._k_v = self.lqr.first_gain_scalars
        self._steps = 0
        self._pending = False
        self._neighbour_versions: list[dict[int, int]] = []
        self._cache = _DistanceCache(samples.shape[0], manifold.ambient_dim)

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
        return self._is_done(self._ledger.belief())

    def _is_done(self, belief: np.ndarray) -> bool:
        return self._steps >= self.capacity or float(belief.sum()) <= MASS_RTOL * self.alpha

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
        belief = self._ledger.belief()
        if self._is_done(belief):
            self._pending = False
            return _brake(m, x, v, self._k_v)
        res = _stage_a(m, x, v, self._samples, self._lb_base, belief, self.alpha, self._k_p, self._k_v, self._cache)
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
        sel = _select(self.manifold, np.asarray(x, dtype=np.float64), self._samples, self._lb_base,
                      self._ledger.belief(), self.alpha, False, self._cache)
        if sel.indices.shape[0] == 0:
            return 0.0
        o = np.argsort(sel.indices)
        self._ledger.record(sel.indices[o], sel.amounts[o], check=False)
        return float(sel.amounts.sum())

    # -------------------------------------------------------------- Stage C
    def outgoing(self) -> LedgerDelta:
        """The delta to broadcast: what the neighbours heard last may lack.

        Built by :meth:`Ledger.delta_for` against the versions the senders of
        the last :meth:`incoming` reported (everything new since the previous
        call when none). Every known agent missing from it gets an empty
        entry (``since = complete = version`` = this ledger's version of it),
        so receivers learn this agent's versions of everyone and need not
        resend what it already holds.
        """
        led = self._ledger
        delta = led.delta_for(self._neighbour_versions)
        extra = {q: ver for q, ver in led.versions().items() if ver > 0 and q not in delta.agents}
        if not extra:
            return delta
        agents = dict(delta.agents)
        for q, ver in extra.items():
            agents[q] = AgentDelta(ver, ver, ver, _EMPTY_I, _EMPTY_F, _EMPTY_I)
        return LedgerDelta(delta.n_samples, agents)

    def incoming(self, deltas: Sequence[LedgerDelta], check: bool = True) -> int:
        """Merge the neighbours' deltas in the given order; remember their versions.

        Parameters
        ----------
        deltas : Sequence[LedgerDelta]
            What the agents in range sent this tick (possibly none).
        check : bool
            Validate each delta's entries (see :meth:`Ledger.merge`).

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
        grown = 0
        versions: list[dict[int, int]] = []
        n = self._ledger.n_samples
        for d in deltas:
            if d.n_samples != n:
                raise ProtocolError(f"deltas: a delta for {d.n_samples} samples, this ledger has {n}")
            versions.append({int(q): int(a.complete) for q, a in d.agents.items()})
            # Version-only entries (no samples, since >= complete) change nothing but the
            # versions just read; merging them would only cost their validation.
            body = {q: a for q, a in d.agents.items() if a.n_entries or a.since < a.complete}
            if len(body) < len(d.agents):
                if not body:
                    continue
                d = LedgerDelta(d.n_samples, body)
            grown += self._ledger.merge(d, check=check)
        self._neighbour_versions = versions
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
    n_samples = _positive_int(n_samples, "n_samples")
    repeats = _positive_int(repeats, "repeats")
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
