"""The weighted Riemannian barycenter (Frechet mean) of the paper's eq. ``barycenter``."""

from __future__ import annotations

import numpy as np

from .._arrays import as_float_array, check_shape
from ..errors import ConvergenceError
from .base import Manifold


def riemannian_barycenter(
    manifold: Manifold,
    points: object,
    weights: object | None = None,
    x0: object | None = None,
    tol: float = 1e-12,
    max_iter: int = 200,
) -> np.ndarray:
    """Minimizer of ``F(z) = 1/2 sum_j w_j dist(z, q_j)^2`` near ``x0``.

    Riemannian gradient descent with the natural step,
    ``z <- Exp_z(sum_j w_j Log_z(q_j) / sum_j w_j)``: the Karcher fixed point
    iteration. ``grad F(z) = -sum_j w_j Log_z(q_j)``, and near a
    nondegenerate minimum the iteration contracts at a rate of order
    ``kappa * rho^2`` (spread ``rho``), so a few iterations reach round-off
    for the local clusters D²OC uses.

    Parameters
    ----------
    manifold : Manifold
    points : array_like, shape=[N, n]
    weights : array_like, shape=[N], optional
        Non-negative, not all zero; uniform by default.
    x0 : array_like, shape=[n], optional
        Starting point; the point of largest weight by default.
    tol : float
        Stop when the step ``|sum_j w_j Log_z(q_j)| / sum_j w_j`` (the
        gradient's norm over the total weight) is below ``tol``, in length units.
    max_iter : int

    Returns
    -------
    ndarray, shape=[n]

    Raises
    ------
    ConvergenceError
        If the step is still above ``tol`` after ``max_iter`` iterations.
    LogUnavailableError
        If a point is beyond the manifold's ``log_radius`` from an iterate.
    """
    pts = manifold.check_point(points, "points")
    check_shape(pts, (None, manifold.ambient_dim), "points")
    if pts.shape[0] == 0:
        raise ValueError("points: expected at least one point, got none")
    if weights is None:
        w = np.full(pts.shape[0], 1.0 / pts.shape[0])
    else:
        w = check_shape(as_float_array(weights, "weights"), (pts.shape[0],), "weights")
        if np.any(w < 0) or not np.any(w > 0):
            raise ValueError("weights: expected non-negative weights, not all zero")
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: expected a positive finite number, got {tol!r}")
    z = pts[int(np.argmax(w))] if x0 is None else manifold.check_point(x0, "x0")
    total = float(np.sum(w))
    step_norm = np.inf
    for _ in range(max_iter):
        step = np.einsum("j,jn->n", w, manifold.log(z, pts, check=False)) / total
        step_norm = float(np.linalg.norm(step))
        if step_norm < tol:
            return z
        z = manifold.exp(z, step, check=False)
    raise ConvergenceError(
        f"riemannian_barycenter: step still {step_norm:.3g} after {max_iter} iterations (tol {tol:g})"
    )
