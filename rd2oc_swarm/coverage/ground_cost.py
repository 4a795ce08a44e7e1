"""The ground cost of :mod:`rd2oc_swarm.coverage.metrics`: squared geodesic distances, exact or bounded.

Ground cost ``c = d^2``, with ``d`` the geodesic distance where the manifold
gives it (:meth:`Manifold.dist`, exact within its ``log_radius``; asked for
in batches with ``strict=False``, NaN where it has no answer). Elsewhere
-- pairs where ``dist`` gives none (where the strict form raises
:class:`~rd2oc_swarm.errors.LogUnavailableError`), or whose chord is already
``>= log_radius`` -- ``d`` is the length of the
shortest path in a graph: the nodes are the target samples plus, on a
manifold with finite ``log_radius``, ``n_helpers`` area-uniform points (fixed
seed), each joined to its ``k`` nearest neighbours (chord) by an edge of
exact geodesic length; a point that is not a node joins through its ``k``
nearest nodes. A path of geodesic pieces is never shorter than the geodesic,
so the fallback is an upper bound of the true distance.

Which pairs are solved exactly: if ``dist`` solves the pairs of longest chord
(a probe), every pair with chord ``< log_radius`` is tried (a sphere: all of
them succeed but near-antipodal ones). Otherwise (an ellipsoid, where long
pairs fail and a failed solve is costly) the graph bound ``D >= d`` chooses:
pairs with ``D < log_radius`` are within the radius and solved; pairs with
``D < (1 + margin) log_radius`` are tried, where ``margin`` is
``MARGIN_FACTOR`` times the largest relative excess ``D / d - 1`` seen on
solved pairs longer than ``log_radius / 2`` (at least ``EXACT_MARGIN``);
beyond that the bound is used. So the cost equals the geodesic one wherever
``dist`` is exact, unless the graph overestimates a pair by more than that
margin.

Support of ``mu`` (``support=``):

- ``"points"``: every visited position is a support point; ``M x N`` costs.
- ``"bins"`` (default): each visited position's mass moves to the graph node
  nearest to it in chord distance (a sample or a helper: Voronoi binning),
  so the cost matrix has at most ``N + n_helpers`` rows whatever ``M`` is,
  and those rows are cached in :class:`GroundCost` across calls. The value is
  ``W2(mu_binned, nu)``; by the triangle inequality it is within
  ``sqrt(sum_i w_i d(x_i, node_i)^2)`` of ``W2(mu, nu)``, which
  :func:`~rd2oc_swarm.coverage.metrics.w2_result` reports as ``quantization``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from ..errors import LogUnavailableError, ManifoldError, ShapeError
from ..manifolds.base import Manifold

__all__ = ["GroundCost"]

#: Default number of area-uniform helper nodes on manifolds with finite log_radius.
N_HELPERS = 512
#: Default neighbours per node in the fallback graph.
K_NEIGHBOURS = 64
#: Exact distances are tried for pairs the graph puts within (1 + EXACT_MARGIN) * log_radius.
EXACT_MARGIN = 0.05
#: The margin is at least this multiple of the largest relative excess of the graph seen.
MARGIN_FACTOR = 1.5
#: Longest-chord pairs probed before trying every pair directly.
PROBE = 256
#: Largest batch passed to one :meth:`Manifold.dist` call (bounds temporary memory).
MAX_CHUNK = 1 << 16
#: Seed of the helper nodes (the metric is deterministic).
HELPER_SEED = 20240611


class GroundCost:
    """Geodesic distances from points to a fixed set of target samples, with a graph fallback.

    Build one per (manifold, samples) and pass it to :func:`w2` to reuse the
    graph and the cached rows across calls (the module docstring says what
    is computed); :func:`w2_pair` does that for ``w2`` and ``w2_static``. It
    holds up to three ``V x N`` float64 tables (``V`` nodes), filled row by
    row as nodes are used.

    :meth:`prefetch` computes ahead, for nodes that will be asked for, what
    their rows need first (graph rows, and the exact distances of the pairs
    the graph puts within ``log_radius``); the later rows come out exactly
    as without it (a memo: each exact distance is the manifold's value for
    its pair, whatever batch computed it), only sooner.

    Parameters
    ----------
    manifold : Manifold
    samples : array_like, shape=[N, n]
        Target samples, on the manifold.
    k : int
        Neighbours per node in the fallback graph (doubled until the graph
        is connected).
    n_helpers : int
        Area-uniform helper nodes, used only where ``log_radius`` is finite.

    Attributes
    ----------
    samples : ndarray, shape=[N, n]
    nodes : ndarray, shape=[V, n]
        The samples (first ``N`` rows), then the helpers.
    n_fallback : int
        Distances so far that came from the graph instead of ``dist``.
    margin : float
        Exact distances are tried for pairs the graph puts below
        ``(1 + margin) * log_radius``: ``EXACT_MARGIN``, raised to ``MARGIN_FACTOR`` times the
        largest relative excess of the graph seen on pairs longer than
        ``log_radius / 2``.
    """

    def __init__(
        self, manifold: Manifold, samples: object, *, k: int = K_NEIGHBOURS, n_helpers: int = N_HELPERS
    ) -> None:
        self.manifold = manifold
        s = manifold.check_point(samples, "samples")
        if s.ndim != 2 or s.shape[0] == 0:
            raise ShapeError(f"samples: expected shape (N, {manifold.ambient_dim}) with N >= 1, got {s.shape}")
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"k: expected a positive integer, got {k!r}")
        if isinstance(n_helpers, bool) or not isinstance(n_helpers, (int, np.integer)) or n_helpers < 0:
            raise ValueError(f"n_helpers: expected a non-negative integer, got {n_helpers!r}")
        self.samples = s.copy()
        self.samples.flags.writeable = False
        self.k = int(k)
        radius = float(manifold.log_radius)
        self._radius = radius
        if math.isfinite(radius) and n_helpers > 0:
            helpers = manifold.random_uniform(int(n_helpers), np.random.default_rng(HELPER_SEED))
            self.nodes = np.concatenate([self.samples, helpers])
        else:
            self.nodes = self.samples
        self.nodes.flags.writeable = False
        self.n_samples = int(s.shape[0])
        self.n_fallback = 0
        self.margin = EXACT_MARGIN
        self._probe_failed = False
        self._tree = cKDTree(self.nodes)
        self._graph = None
        v = self.nodes.shape[0]
        # Lazily filled (V, N) tables: graph distances, and final distances, node -> sample.
        self._graph_rows = np.empty((v, self.n_samples))
        self._have_graph = np.zeros(v, dtype=bool)
        self._rows = np.empty((v, self.n_samples))
        self._have_rows = np.zeros(v, dtype=bool)
        # Exact distances node -> sample computed ahead by prefetch() (made on first use).
        self._memo: np.ndarray | None = None
        self._have_memo: np.ndarray | None = None
        self._prefetched = np.zeros(v, dtype=bool)
        self._ahead_margin = EXACT_MARGIN  # prefetch()'s own margin (self.margin is node_distances' alone)

    # ------------------------------------------------------- exact pieces
    def exact_pairs(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Geodesic distance of paired points, NaN where the manifold gives none.

        Pairs whose chord is below ``log_radius`` go, in batches of up to
        ``MAX_CHUNK``, to ``Manifold.dist(check=False, strict=False)``
        (NaN where it has no answer); the others are NaN without a try.

        Parameters
        ----------
        x, y : ndarray, shape=[P, n]
            Valid points.

        Returns
        -------
        ndarray, shape=[P]
        """
        out = np.full(x.shape[0], np.nan)
        todo = np.arange(x.shape[0])
        if math.isfinite(self._radius):
            todo = todo[np.linalg.norm(x - y, axis=1) < self._radius]
        for start in range(0, todo.size, MAX_CHUNK):
            part = todo[start : start + MAX_CHUNK]
            out[part] = self.manifold.dist(x[part], y[part], check=False, strict=False)
        return out

    # -------------------------------------------------------------- graph
    def _build_graph(self):
        """kNN graph of the nodes (chord neighbours, exact geodesic edge lengths), symmetric CSR."""
        v = self.nodes.shape[0]
        k = min(self.k, v - 1)
        while True:
            if k < 1:
                return csr_matrix((v, v))
            _, nn = self._tree.query(self.nodes, k=k + 1)
            a = np.repeat(np.arange(v), k + 1)
            b = nn.ravel()
            keep = a != b
            lo, hi = np.minimum(a, b)[keep], np.maximum(a, b)[keep]
            pairs = np.unique(np.stack([lo, hi], axis=1), axis=0)
            d = self.exact_pairs(self.nodes[pairs[:, 0]], self.nodes[pairs[:, 1]])
            good = np.isfinite(d)
            # csgraph drops explicit zeros; a tiny positive length keeps duplicate points joined.
            w = np.maximum(d[good], 1e-300)
            i, j = pairs[good, 0], pairs[good, 1]
            graph = csr_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(v, v))
            n_comp, _ = connected_components(graph, directed=False)
            if n_comp == 1 or k >= v - 1:
                return graph
            k = min(2 * k, v - 1)

    def _graph_from_nodes(self, sources: np.ndarray) -> np.ndarray:
        """Shortest-path lengths from nodes to every sample (cached), shape=[len(sources), N]."""
        need = np.unique(sources[~self._have_graph[sources]])
        if need.size:
            if self._graph is None:
                self._graph = self._build_graph()
            self._graph_rows[need] = dijkstra(self._graph, directed=True, indices=need)[:, : self.n_samples]
            self._have_graph[need] = True
        return self._graph_rows[sources]

    def _graph_from_points(self, x: np.ndarray) -> np.ndarray:
        """``min_s d(x, s) + D_graph(s, q_j)`` over the ``k`` nearest nodes ``s`` of each point, shape=[M, N]."""
        k = min(self.k, self.nodes.shape[0])
        _, nn = self._tree.query(x, k=k)
        nn = np.asarray(nn, dtype=np.intp).reshape(x.shape[0], k)
        d = self.exact_pairs(np.repeat(x, k, axis=0), self.nodes[nn.ravel()]).reshape(x.shape[0], k)
        d[np.isnan(d)] = np.inf
        out = np.empty((x.shape[0], self.n_samples))
        block = max(1, 2**21 // (k * self.n_samples))
        for start in range(0, x.shape[0], block):
            sl = slice(start, start + block)
            rows = self._graph_from_nodes(nn[sl].ravel()).reshape(-1, k, self.n_samples)
            out[sl] = np.min(d[sl, :, None] + rows, axis=1)
        return out

    def _graph_bound(self, x: np.ndarray, node_ids: np.ndarray | None) -> np.ndarray:
        return self._graph_from_nodes(node_ids) if node_ids is not None else self._graph_from_points(x)

    # ------------------------------------------------------------ matrices
    def _matrix(self, x: np.ndarray, node_ids: np.ndarray | None) -> np.ndarray:
        """Distances from points ``x`` (nodes ``node_ids`` when given) to every sample, shape=[M, N]."""
        r = self._radius
        chord = cdist(x, self.samples)
        out = np.full(chord.shape, np.nan)
        bound = None
        if not math.isfinite(r):
            ii, jj = np.indices(chord.shape).reshape(2, -1)
            out[ii, jj] = self.exact_pairs(x[ii], self.samples[jj])
        elif self._optimistic(x, chord):
            ii, jj = np.nonzero(chord < r)
            out[ii, jj] = self._exact(x, node_ids, ii, jj)
        else:
            bound = self._graph_bound(x, node_ids)
            ii, jj, d, self.margin = self._within_bound(x, node_ids, chord, bound, self.margin)
            out[ii, jj] = d
        bad = np.isnan(out)
        if bad.any():
            rows = np.flatnonzero(bad.any(axis=1))
            via = (
                bound[rows]
                if bound is not None
                else self._graph_bound(x[rows], None if node_ids is None else node_ids[rows])
            )
            out[rows] = np.where(bad[rows], via, out[rows])
            self.n_fallback += int(bad.sum())
        if not np.all(np.isfinite(out)):
            raise ManifoldError(
                f"no path between some points and samples on {self.manifold!r}: the fallback graph is "
                f"disconnected (raise k={self.k} or the number of helpers)"
            )
        return out

    def _exact(self, x: np.ndarray, node_ids: np.ndarray | None, ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
        """``exact_pairs(x[ii], samples[jj])``, taken from the prefetched memo where it has the pair."""
        if node_ids is None or self._memo is None or self._have_memo is None:
            return self.exact_pairs(x[ii], self.samples[jj])
        nodes = node_ids[ii]
        have = self._have_memo[nodes, jj]
        out = self._memo[nodes, jj]
        if not have.all():
            miss = ~have
            out[miss] = self.exact_pairs(x[ii[miss]], self.samples[jj[miss]])
        return out

    def prefetch(self, node_ids: object) -> int:
        """Compute ahead what :meth:`node_distances` of these nodes will need first.

        Their graph rows, and the exact distances of the pairs they make with
        the samples that the graph puts within ``log_radius`` (the pairs
        every node's row computes first when the longest pairs fail: an
        ellipsoid), then within ``(1 + m) log_radius``, ``m`` the margin the
        prefetched rows alone give (at most the one a later call gives for
        rows that include these). Nothing else changes: the rows, the margin
        and the fallbacks of later calls come out as without it. Does
        nothing where ``log_radius`` is infinite (no graph). Not thread-safe:
        call it only while nothing else uses this object.

        Parameters
        ----------
        node_ids : array_like of int, shape=[R]
            Indices into :attr:`nodes`.

        Returns
        -------
        int
            The nodes newly prefetched.
        """
        r = self._radius
        ids = np.unique(np.asarray(node_ids, dtype=np.intp).reshape(-1))
        if not math.isfinite(r) or ids.size == 0:
            return 0
        ids = ids[~self._prefetched[ids] & ~self._have_rows[ids]]
        if ids.size == 0:
            return 0
        x = self.nodes[ids]
        ii, jj, d, self._ahead_margin = self._within_bound(
            x, ids, cdist(x, self.samples), self._graph_from_nodes(ids), self._ahead_margin
        )
        self._remember(ids[ii], jj, d)
        self._prefetched[ids] = True
        return int(ids.size)

    def _within_bound(
        self, x: np.ndarray, node_ids: np.ndarray | None, chord: np.ndarray, bound: np.ndarray, margin: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """The exact distances of the graph path: ``(ii, jj, d, margin')`` for the pairs ``(x[ii], samples[jj])``.

        First the pairs the graph puts within ``log_radius`` (``d <= bound``:
        they are within it), which raise ``margin`` to ``margin'``; then the
        rest of those that may be within it, the graph's excess being at most
        about ``margin'``: ``bound < (1 + margin') log_radius``. ``chord`` and
        ``bound`` have shape [len(x), N].
        """
        r = self._radius
        ii, jj = np.nonzero((chord < r) & (bound < r))
        d = self._exact(x, node_ids, ii, jj)
        margin = self._raised_margin(margin, bound[ii, jj], d)
        i2, j2 = np.nonzero((chord < r) & (bound >= r) & (bound < (1.0 + margin) * r))
        d2 = self._exact(x, node_ids, i2, j2)
        return np.concatenate([ii, i2]), np.concatenate([jj, j2]), np.concatenate([d, d2]), margin

    def _raised_margin(self, margin: float, bound: np.ndarray, d: np.ndarray) -> float:
        """``margin`` raised to ``MARGIN_FACTOR`` times the graph's largest relative excess ``bound / d - 1``
        over the solved pairs longer than ``log_radius / 2``."""
        long = np.isfinite(d) & (d >= 0.5 * self._radius)
        if not long.any():
            return margin
        return max(margin, MARGIN_FACTOR * (float(np.max(bound[long] / d[long])) - 1.0))

    def _remember(self, nodes: np.ndarray, jj: np.ndarray, d: np.ndarray) -> None:
        if self._memo is None or self._have_memo is None:
            self._memo = np.empty((self.nodes.shape[0], self.n_samples))
            self._have_memo = np.zeros((self.nodes.shape[0], self.n_samples), dtype=bool)
        memo, have = self._memo, self._have_memo
        memo[nodes, jj] = d
        have[nodes, jj] = True

    def _optimistic(self, x: np.ndarray, chord: np.ndarray) -> bool:
        """Whether ``dist`` solves the longest-chord candidate pairs (then it likely solves all).

        True on a sphere, where only near-antipodal pairs fail: every pair is
        then tried directly and the graph is built only if some fail. False
        where long pairs fail (an ellipsoid beyond ``log_radius``): pairs are
        then tried in the order and within the bound the graph gives, so the
        costly failing solves stay few.
        """
        if self._probe_failed:
            return False
        cand = np.flatnonzero(chord.ravel() < self._radius)
        if cand.size == 0:
            return False
        probe = cand[np.argsort(chord.ravel()[cand])[-PROBE:]]
        i, j = np.unravel_index(probe, chord.shape)
        try:
            self.manifold.dist(x[i], self.samples[j], check=False)
        except LogUnavailableError:
            self._probe_failed = True
            return False
        return True

    def node_distances(self, node_ids: object) -> np.ndarray:
        """Distances from graph nodes to every sample (cached per node).

        Parameters
        ----------
        node_ids : array_like of int, shape=[R]
            Indices into :attr:`nodes`.

        Returns
        -------
        ndarray, shape=[R, N]
        """
        ids = np.asarray(node_ids, dtype=np.intp).reshape(-1)
        need = np.unique(ids[~self._have_rows[ids]])
        if need.size:
            self._rows[need] = self._matrix(self.nodes[need], need)
            self._have_rows[need] = True
        return self._rows[ids]

    def point_distances(self, points: object) -> np.ndarray:
        """Distances from arbitrary points on the manifold to every sample (not cached).

        Parameters
        ----------
        points : array_like, shape=[M, n]

        Returns
        -------
        ndarray, shape=[M, N]
        """
        x = self.manifold.check_point(points, "points")
        if x.ndim != 2:
            raise ShapeError(f"points: expected shape (M, {self.manifold.ambient_dim}), got {x.shape}")
        return self._matrix(x, None)

    def node_index(self, points: np.ndarray) -> np.ndarray:
        """The node nearest (chord) to each point: the bins of :func:`w2_result`.

        Parameters
        ----------
        points : ndarray, shape=[M, n]

        Returns
        -------
        ndarray of int, shape=[M]
        """
        _, idx = self._tree.query(points, k=1)
        return np.asarray(idx, dtype=np.intp).reshape(-1)

    def nearest_node(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The node nearest (chord) to each point, and the distance to it.

        The distance is geodesic where the manifold gives it, else the
        graph's upper bound (through a sample).

        Parameters
        ----------
        points : ndarray, shape=[M, n]
            Valid points.

        Returns
        -------
        nodes : ndarray of int, shape=[M]
        dist : ndarray, shape=[M]
        """
        idx = self.node_index(points)
        d = self.exact_pairs(points, self.nodes[idx])
        bad = np.flatnonzero(np.isnan(d))
        if bad.size:
            # x -> sample j -> node: both legs bounded through the graph.
            via = self._graph_from_points(points[bad])
            back = self._graph_from_nodes(idx[bad])
            d[bad] = np.min(via + back, axis=1)
            self.n_fallback += int(bad.size)
        return idx, d
