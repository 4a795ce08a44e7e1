"""Coverage metrics: the 2-Wasserstein distance (progress of the belief: :mod:`.progress`).

What :func:`w2` computes
------------------------
The agents' time-averaged measure ``mu = sum_i w_i delta_{x_i}`` (every visited
position with weight ``alpha``, or its own weight, normalized to mass 1)
against the target ``nu = sum_j beta_j delta_{q_j}`` (normalized to mass 1):
``W2(mu, nu) = sqrt(min_P sum_ij P_ij c(x_i, q_j))`` over couplings ``P``,
solved exactly by the network simplex (POT's ``ot.emd2``).

Ground cost ``c = d^2``, with ``d`` the geodesic distance where the manifold
gives it and a graph's upper bound elsewhere; with ``support="bins"`` (the
default) every visited position's mass moves to its nearest graph node.
:class:`~rd2oc_swarm.coverage.ground_cost.GroundCost` (its module docstring
says which pairs are exact and how binning bounds the error) computes and
caches those costs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._arrays import as_float_array, check_shape
from ..errors import ConvergenceError, ShapeError
from ..manifolds.base import Manifold
from .ground_cost import GroundCost
from .progress import coverage_progress

__all__ = ["GroundCost", "W2Result", "coverage_progress", "w2", "w2_pair", "w2_result", "w2_static"]


# ---------------------------------------------------------------------- W2
@dataclass(frozen=True)
class W2Result:
    """A 2-Wasserstein distance and how it was computed.

    Attributes
    ----------
    value : float
        ``W2(mu_support, nu)`` (see the module docstring).
    support : str
        ``"bins"`` or ``"points"``.
    n_support : int
        Support points of the agents' measure in the transport problem.
    quantization : float
        Bound on ``|value - W2(mu, nu)|`` from binning (0 for ``"points"``).
    n_fallback : int
        Cost entries that came from the fallback graph in this call.
    """

    value: float
    support: str
    n_support: int
    quantization: float
    n_fallback: int


def _measure_weights(weights: object, m: int, name: str) -> np.ndarray:
    arr = as_float_array(weights, name)
    if arr.ndim == 0:
        if arr <= 0:
            raise ValueError(f"{name}: expected a positive mass per point, got {float(arr)!r}")
        return np.full(m, 1.0 / m)
    check_shape(arr, (m,), name)
    if np.any(arr < 0) or arr.sum() <= 0:
        raise ValueError(f"{name}: expected weights >= 0 with a positive sum")
    return arr / arr.sum()


def _emd2(a: np.ndarray, b: np.ndarray, cost: np.ndarray) -> float:
    try:
        import ot
    except ImportError as exc:  # pragma: no cover - POT is a dependency
        raise ImportError("w2 needs the POT package (pip install POT) for exact optimal transport") from exc
    keep_a, keep_b = a > 0, b > 0
    a, b, cost = a[keep_a], b[keep_b], cost[np.ix_(keep_a, keep_b)]
    a = a / a.sum()
    b = b / b.sum()
    value, log = ot.emd2(a, b, np.ascontiguousarray(cost), numItermax=max(10**6, 50 * a.size * b.size), log=True)
    if log.get("warning"):
        raise ConvergenceError(f"w2: exact transport did not finish: {log['warning']}")
    return math.sqrt(max(float(value), 0.0))


def w2_result(
    manifold: Manifold,
    visited: object,
    visited_weights: object,
    samples: object,
    sample_weights: object,
    *,
    support: str = "bins",
    ground: GroundCost | None = None,
) -> W2Result:
    """2-Wasserstein distance between the agents' time-averaged measure and the target.

    Parameters
    ----------
    manifold : Manifold
    visited : array_like, shape=[M, n]
        Visited positions (all agents, all steps), on the manifold.
    visited_weights : float or array_like, shape=[M]
        Mass per visit: one positive scalar (``alpha``: equal weights) or
        one weight per position; normalized to total mass 1.
    samples : array_like, shape=[N, n]
        Target samples.
    sample_weights : array_like, shape=[N]
        Target weights, normalized to total mass 1.
    support : {"bins", "points"}
        See the module docstring.
    ground : GroundCost, optional
        Reused graph and cached distances; built when not given. Must be
        for the same manifold and samples.

    Returns
    -------
    W2Result
    """
    if support not in ("bins", "points"):
        raise ValueError(f"support: expected 'bins' or 'points', got {support!r}")
    x = manifold.check_point(visited, "visited")
    if x.ndim != 2 or x.shape[0] == 0:
        raise ShapeError(f"visited: expected shape (M, {manifold.ambient_dim}) with M >= 1, got {x.shape}")
    if ground is None:
        ground = GroundCost(manifold, samples)
    else:
        s = as_float_array(samples, "samples")
        if ground.manifold is not manifold or s.shape != ground.samples.shape or not np.array_equal(s, ground.samples):
            raise ValueError("ground: was built for another manifold or other samples")
    a = _measure_weights(visited_weights, x.shape[0], "visited_weights")
    b = _measure_weights(sample_weights, ground.n_samples, "sample_weights")
    before = ground.n_fallback
    if support == "points":
        cost = ground.point_distances(x) ** 2
        value = _emd2(a, b, cost)
        return W2Result(value, support, x.shape[0], 0.0, ground.n_fallback - before)
    node, d = ground.nearest_node(x)
    mass = np.bincount(node, weights=a, minlength=ground.nodes.shape[0])
    occupied = np.flatnonzero(mass > 0)
    cost = ground.node_distances(occupied) ** 2
    value = _emd2(mass[occupied], b, cost)
    quantization = math.sqrt(float(np.sum(a * d**2)))
    return W2Result(value, support, int(occupied.size), quantization, ground.n_fallback - before)


def w2(
    manifold: Manifold,
    visited: object,
    visited_weights: object,
    samples: object,
    sample_weights: object,
    *,
    support: str = "bins",
    ground: GroundCost | None = None,
) -> float:
    """:func:`w2_result`'s value: the 2-Wasserstein distance to the target."""
    return w2_result(manifold, visited, visited_weights, samples, sample_weights, support=support, ground=ground).value


def w2_static(
    manifold: Manifold,
    starts: object,
    samples: object,
    weights: object,
    *,
    ground: GroundCost | None = None,
) -> float:
    """W2 of agents that never leave their start: equal mass at each start.

    The trivial baseline: ``w2(manifold, starts, 1.0, samples, weights,
    support="points")``.

    Parameters
    ----------
    starts : array_like, shape=[n_agents, n]
    samples : array_like, shape=[N, n]
    weights : array_like, shape=[N]
    """
    return w2(manifold, starts, 1.0, samples, weights, support="points", ground=ground)


def w2_pair(
    manifold: Manifold,
    visited: object,
    visited_weights: object,
    starts: object,
    samples: object,
    sample_weights: object,
    *,
    support: str = "bins",
    ground: GroundCost | None = None,
) -> tuple[float, float]:
    """``(w2, w2_static)`` of one run from one :class:`GroundCost` (its graph built once).

    The same values as ``w2(manifold, visited, visited_weights, samples,
    sample_weights, support=support, ground=g)`` followed by
    ``w2_static(manifold, starts, samples, sample_weights, ground=g)`` with one
    shared ``g``: the second call reuses the graph, the cached rows and the
    exact-distance margin of the first (a wider margin only makes more
    entries exact).

    Parameters
    ----------
    manifold : Manifold
    visited : array_like, shape=[M, n]
        Visited positions (all agents, all steps).
    visited_weights : float or array_like, shape=[M]
        Mass per visit (see :func:`w2_result`).
    starts : array_like, shape=[n_agents, n]
        The agents' initial positions, for ``w2_static``.
    samples : array_like, shape=[N, n]
    sample_weights : array_like, shape=[N]
    support : {"bins", "points"}
        Support of the visited measure in ``w2`` (``w2_static`` always uses the points).
    ground : GroundCost, optional
        Built when not given.

    Returns
    -------
    w2 : float
    w2_static : float
    """
    if ground is None:
        ground = GroundCost(manifold, samples)
    moving = w2(manifold, visited, visited_weights, samples, sample_weights, support=support, ground=ground)
    static = w2_static(manifold, starts, samples, sample_weights, ground=ground)
    return moving, static
