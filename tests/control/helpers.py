"""Shared by the control tests: the manifolds, brute-force references, random states and targets."""

from types import SimpleNamespace

import numpy as np

from rd2oc_swarm.control.selection import MASS_RTOL
from rd2oc_swarm.errors import LogUnavailableError
from rd2oc_swarm.manifolds import Ellipsoid, Euclidean, Sphere

MANIFOLDS = {
    "euclidean": lambda: Euclidean(2),
    "sphere": lambda: Sphere(1.7),
    "ellipsoid": lambda: Ellipsoid(3.0, 2.0, 1.0),
}


def reference_dist2(manifold, x, samples):
    """Squared distance by the documented rule, pair by pair: exact where the Log
    exists (chord < log_radius and no LogUnavailableError), else the squared chord."""
    out = np.empty(samples.shape[0])
    for j, q in enumerate(samples):
        chord2 = float(np.sum((q - x) ** 2))
        out[j] = chord2
        if np.sqrt(chord2) >= manifold.log_radius:
            continue
        try:
            out[j] = float(manifold.dist(x, q)) ** 2
        except LogUnavailableError:
            pass
    return out


def reference_selection(manifold, x, samples, beta, alpha, weighted):
    """All candidates' distances, a full sort by (score, index), then the greedy loop."""
    d2 = reference_dist2(manifold, x, samples)
    cand = [j for j in range(len(beta)) if beta[j] > 0]
    score = {j: d2[j] / beta[j] ** 2 if weighted else d2[j] for j in cand}
    ranked = sorted(cand, key=lambda j: (score[j], j))
    remaining, tol = alpha, alpha * MASS_RTOL
    idx, amounts = [], []
    for j in ranked:
        if remaining <= tol:
            break
        take = min(beta[j], remaining)
        remaining -= take
        idx.append(j)
        amounts.append(take)
    return np.array(idx, dtype=np.int64), np.array(amounts)


def assert_same_selection(got, want, alpha):
    (gi, gp), (wi, wp) = got, want
    np.testing.assert_array_equal(gi, wi)
    np.testing.assert_allclose(gp, wp, rtol=0, atol=1e-12 * alpha)


def random_state(manifold, rng, n, pattern, patch):
    """Samples, weights and a position; ``patch`` keeps every sample within half the Log radius."""
    x = manifold.random_uniform(1, rng)[0]
    if patch:
        radius = min(0.5 * manifold.log_radius, 1.0)
        w = manifold.to_tangent(x, rng.standard_normal((n, manifold.ambient_dim)))
        w *= (radius * rng.random(n) / np.maximum(np.linalg.norm(w, axis=-1), 1e-300))[:, None]
        samples = manifold.exp(x, w)
    else:
        samples = manifold.random_uniform(n, rng)
    if pattern == "uniform":
        beta = np.full(n, 1.0 / n)
    elif pattern == "sparse":
        beta = rng.random(n) * (rng.random(n) < 0.6) / n
    elif pattern == "ties":
        # Duplicated samples and weights, and a sample at the agent's own position.
        half = max(1, n // 2)
        samples = np.concatenate([samples[:half], samples[: n - half]])
        samples[0] = x
        beta = np.concatenate([np.full(half, 1.0 / n), np.full(n - half, 1.0 / n)])
    else:  # "partial": few weights, some tiny remainders
        beta = rng.random(n) / n
        beta[rng.random(n) < 0.3] *= 1e-6
    return x, samples, beta


def make_target(manifold, n, rng):
    """``n`` uniform samples of equal weight (total 1)."""
    return SimpleNamespace(samples=manifold.random_uniform(n, rng), weights=np.full(n, 1.0 / n))
