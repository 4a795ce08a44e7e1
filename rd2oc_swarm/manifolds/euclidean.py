"""Flat space ``R^d``: the Euclidean D²OC special case."""

from __future__ import annotations

import numpy as np

from ..errors import ManifoldError
from .base import Manifold


class Euclidean(Manifold):
    """``R^dim`` with the standard metric; exp is addition, transport the identity.

    Parameters
    ----------
    dim : int
        Dimension (intrinsic = ambient).
    """

    def __init__(self, dim: int = 2) -> None:
        if not isinstance(dim, (int, np.integer)) or isinstance(dim, bool) or dim < 1:
            raise ManifoldError(f"dim: expected a positive integer, got {dim!r}")
        self.dim = int(dim)
        self.ambient_dim = int(dim)
        self.log_radius = float("inf")

    def __repr__(self) -> str:
        return f"Euclidean(dim={self.dim})"

    def curvature_bound(self) -> float:
        return 0.0

    def _distance_off(self, x: np.ndarray) -> np.ndarray:
        return np.zeros(x.shape[:-1])

    def _normal_component(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.zeros(np.broadcast_shapes(x.shape, w.shape)[:-1])

    def _project(self, p: np.ndarray) -> np.ndarray:
        """Every point of ``R^d`` is on the manifold: the identity (a copy)."""
        return p.copy()

    def _to_tangent(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        return w.copy()

    def _tangent_basis(self, x: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.eye(self.dim), x.shape[:-1] + (self.dim, self.dim)).copy()

    def _exp(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return x + v

    def _log(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return y - x

    def _transport_along(self, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        return w.copy()

    def _gaussian_curvature(self, x: np.ndarray) -> np.ndarray:
        return np.zeros(x.shape[:-1])

    def _random_uniform(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``R^d`` has infinite area: uniform on the unit cube ``[0, 1]^d`` instead."""
        return rng.random((n, self.dim))
