"""The round sphere of radius ``r`` in R^3, in closed form."""

from __future__ import annotations

import math

import numpy as np

from ..errors import LogUnavailableError, ManifoldError
from ._frames import surface_tangent_basis
from .base import Manifold

#: Within this distance (relative to the radius) of the antipode the
#: direction of the minimizing geodesic is undetermined to 1e-10, and
#: :meth:`Sphere.log` raises instead of guessing.
ANTIPODE_GUARD = 1e-7


def _sinc(t: np.ndarray) -> np.ndarray:
    """``sin(t) / t`` with its Taylor series near 0."""
    small = np.abs(t) < 1e-4
    safe = np.where(small, 1.0, t)
    return np.where(small, 1.0 - t * t / 6.0, np.sin(safe) / safe)


class Sphere(Manifold):
    """The sphere ``|x| = radius`` in R^3 with the induced metric.

    Parameters
    ----------
    radius : float
        Positive, finite.

    Notes
    -----
    ``log`` is unique except at the antipode, so ``log_radius = pi * radius``;
    it raises :class:`~rd2oc_swarm.errors.LogUnavailableError` within
    ``ANTIPODE_GUARD * radius`` of the antipode.
    """

    dim = 2
    ambient_dim = 3

    def __init__(self, radius: float = 1.0) -> None:
        if not isinstance(radius, (int, float, np.floating, np.integer)) or not math.isfinite(radius) or radius <= 0:
            raise ManifoldError(f"radius: expected a positive finite number, got {radius!r}")
        self.radius = float(radius)
        self.log_radius = math.pi * self.radius

    def __repr__(self) -> str:
        return f"Sphere(radius={self.radius:g})"

    def curvature_bound(self) -> float:
        return 1.0 / self.radius**2

    def _distance_off(self, x: np.ndarray) -> np.ndarray:
        return np.abs(np.linalg.norm(x, axis=-1) - self.radius)

    def _normal_component(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.sum(x * w, axis=-1) / np.linalg.norm(x, axis=-1)

    def _project(self, p: np.ndarray) -> np.ndarray:
        """Radial projection ``r p / |p|`` (the closest point); the centre has none."""
        norm = np.linalg.norm(p, axis=-1, keepdims=True)
        if np.any(norm == 0):
            raise ManifoldError("p: the sphere's centre has no closest point on the sphere")
        return self.radius * p / norm

    def _to_tangent(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        return w - np.sum(x * w, axis=-1, keepdims=True) * x / self.radius**2

    def _tangent_basis(self, x: np.ndarray) -> np.ndarray:
        return surface_tangent_basis(x / self.radius)

    def _exp(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        t = np.linalg.norm(v, axis=-1, keepdims=True) / self.radius
        return np.cos(t) * x + _sinc(t) * v

    def _log(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r = self.radius
        c = np.sum(x * y, axis=-1, keepdims=True) / r**2
        w = y - c * x
        s = np.linalg.norm(w, axis=-1, keepdims=True) / r
        near_antipode = (c < 0) & (s < ANTIPODE_GUARD)
        if np.any(near_antipode):
            idx = np.argwhere(near_antipode[..., 0])[0]
            raise LogUnavailableError(
                f"y: antipodal (within {ANTIPODE_GUARD:g} r) to x at index {tuple(int(i) for i in idx)}: "
                "the minimizing geodesic is not unique"
            )
        theta = np.arctan2(s, c)
        # theta / s -> 1 as s -> 0 on the near side (c > 0).
        ratio = np.where(s > 1e-8, theta / np.where(s > 1e-8, s, 1.0), 1.0 + s * s / 6.0)
        return ratio * w

    def _transport_along(self, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        speed = np.linalg.norm(v, axis=-1, keepdims=True)
        moving = speed > 0
        e = np.where(moving, v / np.where(moving, speed, 1.0), 0.0)
        t = speed / self.radius
        u = x / self.radius
        along = np.sum(w * e, axis=-1, keepdims=True)
        return w + along * ((np.cos(t) - 1.0) * e - np.sin(t) * u)

    def _gaussian_curvature(self, x: np.ndarray) -> np.ndarray:
        return np.full(x.shape[:-1], 1.0 / self.radius**2)

    def _random_uniform(self, n: int, rng: np.random.Generator) -> np.ndarray:
        g = rng.standard_normal((n, 3))
        return self.radius * g / np.linalg.norm(g, axis=-1, keepdims=True)
