"""The manifold contract: one base class holds the API and its docstrings.

Conventions (pymanopt's order, geomstats' shapes):

- Points and tangent vectors are *ambient* arrays of shape ``(..., n)`` with
  ``n = ambient_dim``; a tangent vector at ``x`` is orthogonal to the surface
  normal at ``x``.
- The base point comes first: ``exp(x, v)``, ``log(x, y)``,
  ``transport(x, y, w)``.
- Every method broadcasts over leading axes with numpy's rules: one base
  point against many points, many against one, many against many.
- Public methods validate their arguments (shape, finite values, points on
  the manifold, vectors tangent) and raise a :class:`ValueError` subclass from
  :mod:`rd2oc_swarm.errors` naming the argument. Hot loops that already hold
  valid arrays pass ``check=False`` to skip the checks.

Concrete manifolds implement the underscore methods (``_exp``, ``_log``, ...),
which receive float64 arrays already broadcast to a common shape.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from .._arrays import as_float_array, check_last_axis
from ..errors import (
    LogUnavailableError,
    NotTangentError,
    PointNotOnManifoldError,
    ShapeError,
)

#: Default tolerance of :meth:`Manifold.contains`, in length units: the
#: distance off the manifold accepted as "on it".
POINT_ATOL = 1e-8

#: Default tolerance for tangency, relative to ``max(1, |w|)``.
TANGENT_ATOL = 1e-8


_F64 = np.dtype(np.float64)


def _finite_float_array(value: object, name: str) -> np.ndarray:
    """:func:`~rd2oc_swarm._arrays.as_float_array`, cheaper where the input is valid.

    A float64 ndarray is taken as it is, anything else goes through
    ``np.asarray`` once; ``as_float_array`` runs only to raise its message
    (conversion failed, or NaN or infinity somewhere).
    """
    if type(value) is not np.ndarray or value.dtype != _F64:
        try:
            value = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            return as_float_array(value, name)
    if value.ndim == 1 and value.shape[0] <= 8:  # one point: Python floats beat a ufunc call
        finite = all(map(math.isfinite, value.tolist()))
    else:
        finite = bool(np.isfinite(value).all())
    return value if finite else as_float_array(value, name)


def _check_broadcast(*named: tuple[str, np.ndarray]) -> None:
    """Raise :class:`ShapeError` naming the arguments if their shapes do not broadcast."""
    shapes = [np.shape(a) for _, a in named]
    if shapes.count(shapes[0]) == len(shapes):
        return
    try:
        np.broadcast_shapes(*shapes)
    except ValueError:
        found = ", ".join(f"{n} {np.shape(a)}" for n, a in named)
        raise ShapeError(f"{', '.join(n for n, _ in named)}: shapes do not broadcast together: {found}") from None


def _broadcast(*arrays: object) -> tuple[np.ndarray, ...]:
    """float64 arrays broadcast to one shape (the inputs themselves when they already agree)."""
    out = [a if type(a) is np.ndarray and a.dtype == _F64 else np.asarray(a, float) for a in arrays]
    shapes = [a.shape for a in out]
    if shapes.count(shapes[0]) == len(shapes):
        return tuple(out)
    return tuple(np.broadcast_arrays(*out))


class Manifold(ABC):
    """A Riemannian manifold embedded in ``R^n``, with ambient coordinates.

    Attributes
    ----------
    dim : int
        Intrinsic dimension ``d`` (2 for a surface).
    ambient_dim : int
        Dimension ``n`` of the ambient space holding points and vectors.
    log_radius : float
        Geodesic radius within which :meth:`log` is unique and exact: for any
        ``x, y`` with ``dist(x, y) < log_radius`` the minimizing geodesic is
        unique and :meth:`log` returns its initial velocity. ``inf`` where
        ``log`` is defined everywhere.
    """

    dim: int
    ambient_dim: int
    log_radius: float

    # ------------------------------------------------------------------ checks
    def check_point(self, x: object, name: str = "x", atol: float = POINT_ATOL) -> np.ndarray:
        """Return ``x`` as a float64 array of points, or raise.

        Parameters
        ----------
        x : array_like, shape=[..., n]
        name : str
            Argument name used in error messages.

        Raises
        ------
        ShapeError, NonFiniteError, PointNotOnManifoldError
        """
        arr = _finite_float_array(x, name)
        if arr.ndim == 0 or arr.shape[-1] != self.ambient_dim:
            check_last_axis(arr, self.ambient_dim, name)  # raises
        off = self._distance_off(arr)
        # "not <=" so that a NaN distance (a point so large that its square overflows) fails
        if (not float(off) <= atol) if arr.ndim == 1 else not (off <= atol).all():
            idx = np.unravel_index(int(np.argmax(off)), off.shape) if off.ndim else ()
            raise PointNotOnManifoldError(
                f"{name}: point is off {self!r} by {float(np.max(off)):.3g} "
                f"(tolerance {atol:g}) at index {tuple(int(i) for i in idx)}"
            )
        return arr

    def check_tangent(self, x: np.ndarray, w: object, name: str = "v", atol: float = TANGENT_ATOL) -> np.ndarray:
        """Return ``w`` as a float64 array of tangent vectors at ``x``, or raise.

        Parameters
        ----------
        x : ndarray, shape=[..., n]
            Valid base points.
        w : array_like, shape=[..., n]
            Vectors, broadcastable against ``x``.

        Raises
        ------
        ShapeError, NonFiniteError, NotTangentError
        """
        arr = _finite_float_array(w, name)
        if arr.ndim == 0 or arr.shape[-1] != self.ambient_dim:
            check_last_axis(arr, self.ambient_dim, name)  # raises
        normal = self._normal_component(np.asarray(x), arr)
        # |normal| <= atol passes whatever |w| is, since max(1, |w|) >= 1: most calls stop here.
        if (abs(float(normal)) > atol) if np.ndim(normal) == 0 else (np.abs(normal) > atol).any():
            rel = np.abs(normal) / np.maximum(1.0, np.linalg.norm(arr, axis=-1))
            if (rel > atol).any():
                raise NotTangentError(
                    f"{name}: vector is not tangent to {self!r} at its base point: normal "
                    f"component {float(np.max(rel)):.3g} relative to max(1, |{name}|) (tolerance {atol:g})"
                )
        return arr

    # -------------------------------------------------------------- public API
    def contains(self, p: object, atol: float = POINT_ATOL) -> np.ndarray:
        """Whether each point lies on the manifold within ``atol``.

        Parameters
        ----------
        p : array_like, shape=[..., n]
        atol : float
            Accepted distance off the manifold, in length units.

        Returns
        -------
        ndarray of bool, shape=[...]
            False for non-finite points.
        """
        arr = check_last_axis(np.asarray(p, dtype=np.float64), self.ambient_dim, "p")
        finite = np.all(np.isfinite(arr), axis=-1)
        safe = np.where(finite[..., None], arr, 1.0)
        return finite & (self._distance_off(self._nudge(safe)) <= atol)

    def project(self, p: object) -> np.ndarray:
        """Map ambient points onto the manifold (see each manifold for how).

        Parameters
        ----------
        p : array_like, shape=[..., n]

        Returns
        -------
        ndarray, shape=[..., n]
        """
        arr = check_last_axis(as_float_array(p, "p"), self.ambient_dim, "p")
        return self._project(arr)

    def to_tangent(self, x: object, w: object, check: bool = True) -> np.ndarray:
        """Orthogonal projection of ambient vectors onto the tangent space at ``x``.

        Parameters
        ----------
        x : array_like, shape=[..., n]
        w : array_like, shape=[..., n]

        Returns
        -------
        ndarray, shape=[..., n]
        """
        if check:
            x = self.check_point(x, "x")
            w = check_last_axis(as_float_array(w, "w"), self.ambient_dim, "w")
        x, w = _broadcast(x, w)
        return self._to_tangent(x, w)

    def tangent_basis(self, x: object, check: bool = True) -> np.ndarray:
        """An orthonormal basis of the tangent space at ``x``, deterministic in ``x``.

        Parameters
        ----------
        x : array_like, shape=[..., n]

        Returns
        -------
        ndarray, shape=[..., dim, n]
            Row ``i`` is the i-th basis vector. For surfaces the basis is
            right-handed with the outward normal: ``e0 x e1 = normal``.
        """
        if check:
            x = self.check_point(x, "x")
        return self._tangent_basis(np.asarray(x, float))

    def inner(self, x: object, u: object, w: object, check: bool = True) -> np.ndarray:
        """Riemannian inner product of tangent vectors ``u, w`` at ``x``.

        The metric is the one induced by the ambient Euclidean space.

        Parameters
        ----------
        x, u, w : array_like, shape=[..., n]

        Returns
        -------
        ndarray, shape=[...]
        """
        if check:
            x = self.check_point(x, "x")
            u = self.check_tangent(x, u, "u")
            w = self.check_tangent(x, w, "w")
        return np.einsum("...i,...i->...", np.asarray(u, float), np.asarray(w, float))

    def norm(self, x: object, u: object, check: bool = True) -> np.ndarray:
        """Riemannian norm of the tangent vector ``u`` at ``x``.

        Parameters
        ----------
        x, u : array_like, shape=[..., n]

        Returns
        -------
        ndarray, shape=[...]
        """
        if check:
            x = self.check_point(x, "x")
            u = self.check_tangent(x, u, "u")
        ua, xa = np.asarray(u, float), np.asarray(x, float)
        return np.linalg.norm(np.broadcast_to(ua, np.broadcast_shapes(xa.shape, ua.shape)), axis=-1)

    def exp(self, x: object, v: object, check: bool = True) -> np.ndarray:
        """Exponential map: the point ``Exp_x(v)`` reached at t = 1 by the geodesic.

        Parameters
        ----------
        x : array_like, shape=[..., n]
            Base points.
        v : array_like, shape=[..., n]
            Tangent vectors at ``x`` (any length).

        Returns
        -------
        ndarray, shape=[..., n]
        """
        x, v = self._points_and_vectors(x, v, "v", check)
        return self._exp(x, v)

    def log(self, x: object, y: object, check: bool = True, strict: bool = True) -> np.ndarray:
        """Logarithmic map: the tangent vector ``v`` at ``x`` with ``Exp_x(v) = y``.

        ``|v| = dist(x, y)``; ``v`` is the initial velocity of the minimizing
        geodesic from ``x`` to ``y``.

        Parameters
        ----------
        x : array_like, shape=[..., n]
        y : array_like, shape=[..., n]
        strict : bool
            If False, pairs that cannot be solved give NaN vectors instead of
            raising, so one far pair does not spoil a batch.

        Returns
        -------
        ndarray, shape=[..., n]

        Raises
        ------
        LogUnavailableError
            Where the minimizing geodesic cannot be found exactly (beyond
            ``log_radius``, at a cut point, no convergence). Never a wrong
            vector returned silently.
        """
        x, y = self._two_points(x, y, check)
        return self._log(x, y) if strict else self._log_or_nan(x, y)

    def dist(self, x: object, y: object, check: bool = True, strict: bool = True) -> np.ndarray:
        """Geodesic distance, ``|log(x, y)|``.

        Parameters
        ----------
        x, y : array_like, shape=[..., n]
        strict : bool
            If False, NaN where :meth:`log` cannot solve, instead of raising.

        Returns
        -------
        ndarray, shape=[...]

        Raises
        ------
        LogUnavailableError
            As :meth:`log`.
        """
        x, y = self._two_points(x, y, check)
        if strict:
            return self._dist(x, y)
        return np.linalg.norm(self._log_or_nan(x, y), axis=-1)

    def transport(self, x: object, y: object, w: object, check: bool = True) -> np.ndarray:
        """Parallel transport of ``w`` in T_x along the minimizing geodesic to ``y``.

        Parameters
        ----------
        x, y : array_like, shape=[..., n]
        w : array_like, shape=[..., n]
            Tangent vectors at ``x``.

        Returns
        -------
        ndarray, shape=[..., n]
            Tangent vectors at ``y``.

        Raises
        ------
        LogUnavailableError
            As :meth:`log`.
        """
        x, y = self._two_points(x, y, check)
        if check:
            w = self.check_tangent(x, w, "w")
        x, y, w = _broadcast(x, y, w)
        return self._transport_along(x, self._log(x, y), w)

    def transport_along(self, x: object, v: object, w: object, check: bool = True) -> np.ndarray:
        """Parallel transport of ``w`` along ``t -> Exp_x(t v)``, t in [0, 1].

        Parameters
        ----------
        x : array_like, shape=[..., n]
        v : array_like, shape=[..., n]
            Tangent vectors at ``x``: the geodesic's initial velocity.
        w : array_like, shape=[..., n]
            Tangent vectors at ``x`` to transport.

        Returns
        -------
        ndarray, shape=[..., n]
            Tangent vectors at ``Exp_x(v)``.
        """
        xa, va, wa = self._point_and_two_vectors(x, v, w, check)
        return self._transport_along(xa, va, wa)

    def exp_transport(self, x: object, v: object, w: object, check: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``(Exp_x(v), transport_along(x, v, w))`` from one geodesic solve.

        What the paper's update (eq. ``position_update``) needs each step.

        Parameters
        ----------
        x, v, w : array_like, shape=[..., n]

        Returns
        -------
        y : ndarray, shape=[..., n]
        w_y : ndarray, shape=[..., n]
        """
        xa, va, wa = self._point_and_two_vectors(x, v, w, check)
        return self._exp_transport(xa, va, wa)

    def gaussian_curvature(self, x: object, check: bool = True) -> np.ndarray:
        """Gaussian (= sectional, for surfaces) curvature at ``x``.

        Parameters
        ----------
        x : array_like, shape=[..., n]

        Returns
        -------
        ndarray, shape=[...]
        """
        if check:
            x = self.check_point(x, "x")
        return self._gaussian_curvature(np.asarray(x, float))

    def random_uniform(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` points drawn uniformly with respect to the Riemannian area.

        Parameters
        ----------
        n : int
        rng : numpy.random.Generator

        Returns
        -------
        ndarray, shape=[n, ambient_dim]
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
        if not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"n: expected a non-negative integer, got {n!r}")
        return self._random_uniform(int(n), rng)

    @abstractmethod
    def curvature_bound(self) -> float:
        """``kappa >= 0`` with ``|Sec| <= kappa`` everywhere on the manifold."""

    # ----------------------------------------------------- argument plumbing
    def _two_points(self, x: object, y: object, check: bool) -> tuple[np.ndarray, np.ndarray]:
        if check:
            x = self.check_point(x, "x")
            y = self.check_point(y, "y")
            _check_broadcast(("x", x), ("y", y))
        return _broadcast(x, y)  # type: ignore[return-value]

    def _points_and_vectors(self, x: object, v: object, name: str, check: bool) -> tuple[np.ndarray, np.ndarray]:
        if check:
            x = self.check_point(x, "x")
            v = np.asarray(v)
            _check_broadcast(("x", x), (name, v))
            v = self.check_tangent(x, v, name)
        return _broadcast(x, v)  # type: ignore[return-value]

    def _point_and_two_vectors(
        self, x: object, v: object, w: object, check: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if check:
            x = self.check_point(x, "x")
            v, w = np.asarray(v), np.asarray(w)
            _check_broadcast(("x", x), ("v", v), ("w", w))
            v = self.check_tangent(x, v, "v")
            w = self.check_tangent(x, w, "w")
        xa, va, wa = _broadcast(x, v, w)
        return xa, va, wa

    # --------------------------------------------- what a manifold implements
    @abstractmethod
    def _distance_off(self, x: np.ndarray) -> np.ndarray:
        """Distance (or a first-order estimate of it) from ``x`` to the manifold, shape=[...]."""

    def _nudge(self, x: np.ndarray) -> np.ndarray:
        """Hook for :meth:`contains` to avoid singular ambient points (default: identity)."""
        return x

    @abstractmethod
    def _normal_component(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Component of ``w`` along the unit normal at ``x``, shape=[...] (0 for flat space)."""

    @abstractmethod
    def _project(self, p: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _to_tangent(self, x: np.ndarray, w: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _tangent_basis(self, x: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _exp(self, x: np.ndarray, v: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _log(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...

    def _log_or_nan(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``_log`` with NaN rows where it cannot solve; override with a batched version.

        This generic one halves a batch that raises until the failing pairs
        are alone: ``O(failures * log(size))`` calls of ``_log``.
        """
        try:
            return self._log(x, y)
        except LogUnavailableError:
            pass
        n = x.shape[-1]
        xf, yf = x.reshape(-1, n), y.reshape(-1, n)
        out = np.full(xf.shape, np.nan)
        stack = [(0, xf.shape[0], False)]  # (start, stop, worth trying as one batch)
        while stack:
            lo, hi, whole = stack.pop()
            if whole:
                try:
                    out[lo:hi] = self._log(xf[lo:hi], yf[lo:hi])
                    continue
                except LogUnavailableError:
                    pass
            if hi - lo > 1:
                mid = (lo + hi) // 2
                stack.extend(((mid, hi, True), (lo, mid, True)))
        return out.reshape(x.shape)

    def _dist(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self._log(x, y), axis=-1)

    @abstractmethod
    def _transport_along(self, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray: ...

    def _exp_transport(self, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._exp(x, v), self._transport_along(x, v, w)

    @abstractmethod
    def _gaussian_curvature(self, x: np.ndarray) -> np.ndarray: ...

    @abstractmethod
    def _random_uniform(self, n: int, rng: np.random.Generator) -> np.ndarray: ...
