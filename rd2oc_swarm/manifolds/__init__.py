"""Manifolds with exact Exp, Log, parallel transport and geodesic distance.

See :class:`~rd2oc_swarm.manifolds.base.Manifold` for the contract shared by
all of them.
"""

from .barycenter import riemannian_barycenter
from .base import Manifold
from .ellipsoid import Ellipsoid
from .euclidean import Euclidean
from .sphere import Sphere

__all__ = ["Manifold", "Euclidean", "Sphere", "Ellipsoid", "riemannian_barycenter"]
