"""Deterministic orthonormal tangent frames for surfaces in R^3."""

from __future__ import annotations

import numpy as np


def surface_tangent_basis(normal: np.ndarray) -> np.ndarray:
    """An orthonormal tangent basis ``(e0, e1)`` with ``e0 x e1 = normal``.

    ``e0`` is the normalized tangent projection of the coordinate axis least
    aligned with the normal (the first such axis on ties), so the basis is a
    deterministic function of the point.

    Parameters
    ----------
    normal : ndarray, shape=[..., 3]
        Unit normals.

    Returns
    -------
    ndarray, shape=[..., 2, 3]
    """
    axis = np.argmin(np.abs(normal), axis=-1)
    ref = np.zeros_like(normal)
    np.put_along_axis(ref, axis[..., None], 1.0, axis=-1)
    e0 = ref - np.sum(ref * normal, axis=-1, keepdims=True) * normal
    e0 /= np.linalg.norm(e0, axis=-1, keepdims=True)
    e1 = np.cross(normal, e0)
    return np.stack([e0, e1], axis=-2)
