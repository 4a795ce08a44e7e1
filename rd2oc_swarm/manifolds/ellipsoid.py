"""The ellipsoid ``x^2/a^2 + y^2/b^2 + z^2/c^2 = 1``: triaxial, spheroid or sphere.

Geodesics, parallel transport and the reduced length are integrated by the
compiled kernel (``_geodesic.c`` through :mod:`._kernel`): a fixed-step
8th-order Runge-Kutta (the DOP853 tableau) whose step count grows with the
geodesic's length and the surface's largest principal curvature. ``log`` is
Newton shooting on top of it. Every shape goes through the same general code.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import LogUnavailableError, ManifoldError
from . import _kernel
from ._frames import surface_tangent_basis
from .base import Manifold

#: Largest ambient angle (radians) a geodesic may turn in one integration step:
#: steps per unit length = largest principal curvature / STEP_ANGLE. 0.1 keeps
#: the error of Exp near 1e-13 of the size (measured against scipy's DOP853 at
#: rtol 1e-13 and against the kernel at 1/3 of the step) up to lengths of a few
#: times the size, and below about 1e-12 up to 8 times.
STEP_ANGLE = 0.1

#: Newton shooting accepts ``|Exp_x(v) - y| <= LOG_TOL_REL * |y - x| + LOG_TOL_ABS * scale``
#: (``scale`` the longest semi-axis; the absolute part is a round-off floor).
LOG_TOL_REL = 1e-13
LOG_TOL_ABS = 64 * np.finfo(float).eps

#: Newton shooting uses a quarter of the steps until its residual is below
#: this fraction of the chord, then the full count.
LOG_SWITCH_REL = 1e-7

#: Newton iterations per pair, coarse and full together.
LOG_MAX_ITER = 40

_LOG_REASONS = {
    _kernel.LOG_CHORD_FAR: "the chord |y - x| = {chord:.6g} is already at least log_radius = {radius:.6g}, "
    "so the geodesic distance is too",
    _kernel.LOG_DEGENERATE: "y - x (chord {chord:.6g}) is normal to the surface at x: no direction to shoot in "
    "(y is near the cut locus of x)",
    _kernel.LOG_NO_CONVERGENCE: "Newton shooting did not converge (chord {chord:.6g}, log_radius {radius:.6g})",
    _kernel.LOG_NOT_MINIMIZING: "the geodesic found (length {length:.6g}) is past a conjugate point "
    "(reduced length <= 0), so it is not minimizing",
    _kernel.LOG_TOO_LONG: "the geodesic found has length {length:.6g}, not below log_radius = {radius:.6g} "
    "(y is most likely farther than log_radius)",
    _kernel.LOG_FAR: "the distance is at least {bound:.6g} (a lower bound from the inscribed sphere), "
    "already not below log_radius = {radius:.6g}",
}


def _flat(arr: np.ndarray) -> np.ndarray:
    """``arr`` as a C-contiguous float64 array of shape ``(N, 3)`` (a copy only if needed)."""
    return np.ascontiguousarray(arr, dtype=np.float64).reshape(-1, 3)


class Ellipsoid(Manifold):
    """The ellipsoid with semi-axes ``a, b, c`` along x, y, z, with the induced metric.

    Parameters
    ----------
    a, b, c : float
        Positive, finite semi-axes, in any order. ``a = b = c`` is a sphere,
        two equal axes a spheroid; all go through the same code.

    Attributes
    ----------
    a, b, c : float
        The semi-axes.
    axes : ndarray, shape=[3]
        ``(a, b, c)``.
    log_radius : float
        ``pi / sqrt(K_max) = pi * s1 * s2 / s0`` for the sorted semi-axes
        ``s0 >= s1 >= s2``. Within it the minimizing geodesic is unique, and
        Newton shooting from the chord finds it.

    Notes
    -----
    Geodesics are integrated in ambient coordinates with ``n = ceil(|v| kappa
    / STEP_ANGLE)`` equal steps of an 8th-order Runge-Kutta, ``kappa = s0 /
    s2^2`` the largest principal curvature: the error stays near 1e-13 of the
    size for geodesics up to several times ``log_radius``, and ``exp``
    accepts any length. After the last step the end point gets one Newton
    step along the normal onto the surface and the end vectors lose their
    normal component (corrections of the size of the integration error).

    :meth:`log` is Newton shooting from the chord (see ``_geodesic.c``), with
    a continuation from ``x`` towards ``y`` as a fallback. A vector is
    returned only when ``|Exp_x(v) - y| <= 1e-13 |y - x|`` plus a round-off
    floor (measured, or bounded through the quadratic convergence of the last
    Newton correction), the reduced length is positive (no conjugate point)
    and ``|v| < log_radius``; inside that radius the geodesic is then the
    unique minimizing one. Otherwise it raises
    :class:`~rd2oc_swarm.errors.LogUnavailableError`, saying why: the chord
    ``|y - x|`` or a sharper lower bound of the distance (from the inscribed
    sphere of radius ``min(a, b, c)``, see ``_kernel.lower_bound``) is
    already at least ``log_radius`` (then no shooting is tried), the chord is
    normal to the surface, no convergence, past a conjugate point, or longer
    than ``log_radius``. Pairs that fail stop early: Newton gives up when it
    stops reducing its residual, or when it is close enough to convergence
    that the end is known to be unacceptable.
    """

    dim = 2
    ambient_dim = 3

    def __init__(self, a: float, b: float, c: float) -> None:
        axes = []
        for name, value in (("a", a), ("b", b), ("c", c)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ManifoldError(f"{name}: expected a positive finite semi-axis, got {value!r}")
            if not math.isfinite(value) or value <= 0:
                raise ManifoldError(f"{name}: expected a positive finite semi-axis, got {value!r}")
            axes.append(float(value))
        self.a, self.b, self.c = axes
        self.axes = np.array(axes)
        self.axes.flags.writeable = False
        self._A = 1.0 / self.axes**2
        self._A2 = self._A**2
        self._A_floats = tuple(float(t) for t in self._A)
        self._A2_floats = tuple(float(t) for t in self._A2)
        self._detA = float(np.prod(self._A))
        s0, s1, s2 = sorted(axes, reverse=True)
        self._scale = s0
        self._kmax_gauss = s0**2 / (s1**2 * s2**2)
        self.log_radius = math.pi * s1 * s2 / s0
        self._params = _kernel.params(
            (float(axes[0]), float(axes[1]), float(axes[2])),
            step_angle=STEP_ANGLE,
            log_radius=self.log_radius,
            tol_rel=LOG_TOL_REL,
            tol_abs=LOG_TOL_ABS * s0,
            switch_rel=LOG_SWITCH_REL,
            max_iter=LOG_MAX_ITER,
        )

    def __repr__(self) -> str:
        return f"Ellipsoid(a={self.a:g}, b={self.b:g}, c={self.c:g})"

    def curvature_bound(self) -> float:
        """``K_max = s0^2 / (s1^2 s2^2)`` for sorted semi-axes, at the ends of the longest axis."""
        return self._kmax_gauss

    # ------------------------------------------------------------ pointwise
    # Written with matmuls against the axis vectors: for the small arrays of a
    # single agent, numpy's call overhead is most of the cost. The checks of a
    # single point (shape (3,), what validation sees most) use Python floats.
    def _distance_off(self, x: np.ndarray) -> np.ndarray:
        """First-order distance ``|x^T A x - 1| / (2 |A x|)`` (huge at the centre)."""
        if x.shape == (3,):
            x0, x1, x2 = x.tolist()
            A0, A1, A2 = self._A_floats
            B0, B1, B2 = self._A2_floats
            q0, q1, q2 = x0 * x0, x1 * x1, x2 * x2
            f = q0 * A0 + q1 * A1 + q2 * A2 - 1.0
            g = q0 * B0 + q1 * B1 + q2 * B2
            return np.asarray(abs(f) / (2.0 * math.sqrt(max(g, 1e-300))))
        xx = x * x
        return np.abs(xx @ self._A - 1.0) / (2.0 * np.sqrt(np.maximum(xx @ self._A2, 1e-300)))

    def _unit_normal(self, x: np.ndarray) -> np.ndarray:
        g = x * self._A
        return g / np.sqrt((x * x) @ self._A2)[..., None]

    def _normal_component(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        if x.shape == (3,) and w.shape == (3,):
            x0, x1, x2 = x.tolist()
            w0, w1, w2 = w.tolist()
            A0, A1, A2 = self._A_floats
            B0, B1, B2 = self._A2_floats
            return np.asarray(
                (x0 * w0 * A0 + x1 * w1 * A1 + x2 * w2 * A2) / math.sqrt(x0 * x0 * B0 + x1 * x1 * B1 + x2 * x2 * B2)
            )
        return ((x * w) @ self._A) / np.sqrt((x * x) @ self._A2)

    def _to_tangent(self, x: np.ndarray, w: np.ndarray) -> np.ndarray:
        n = self._unit_normal(x)
        return w - np.sum(n * w, axis=-1, keepdims=True) * n

    def _tangent_basis(self, x: np.ndarray) -> np.ndarray:
        return surface_tangent_basis(self._unit_normal(x))

    def _gaussian_curvature(self, x: np.ndarray) -> np.ndarray:
        """``det(A) / |A x|^4``."""
        gg = (x * x) @ self._A2
        return self._detA / (gg * gg)

    def _project(self, p: np.ndarray) -> np.ndarray:
        """The closest point of the ellipsoid to each ``p``.

        The closest point is ``x = (I + t A)^-1 p``, ``x_i = a_i^2 p_i / (a_i^2 + t)``,
        with ``t`` the root of ``F = sum_i (a_i p_i / (a_i^2 + t))^2 - 1`` in
        ``t > -m``, ``m = min_i a_i^2``. The unknown is ``u = t + m > 0`` (so
        that ``a_i^2 + t = (a_i^2 - m) + u`` keeps its digits when the root is
        near the pole). ``F`` is convex and decreasing in ``u``, so Newton
        started left of the root, at ``u = max(0, max_i (a_i |p_i| - a_i^2 + m))``
        where ``F >= 0``, climbs to it monotonically; it stops when ``u`` stops
        growing.

        Where ``p`` has no component along the shortest axis (or axes) and
        ``F(u = 0) <= 0`` (inside, near the plane of the longer axes), the
        root is ``u = 0``: the longer coordinates are ``a_i^2 p_i / (a_i^2 - m)``
        and the shortest-axis coordinate takes what the constraint leaves, on
        the positive side of the last shortest axis. So the centre maps to the
        positive pole of the (last) shortest axis, ``(0, 0, c)`` when ``c`` is
        the shortest.
        """
        shape = p.shape
        flat = p.reshape(-1, 3)
        q = np.abs(flat)
        ax = self.axes
        a2 = ax * ax
        m = float(a2.min())
        d = a2 - m
        short = d == 0.0
        k = int(np.flatnonzero(short)[-1])
        aq = ax * q
        # u = 0 (pole case): no shortest-axis component and F(0) <= 0
        no_short = np.all(q[:, short] == 0.0, axis=1)
        d_safe = np.where(short, 1.0, d)
        f0 = np.sum(np.where(short, 0.0, aq / d_safe) ** 2, axis=1) - 1.0
        pole = no_short & (f0 <= 0.0)

        u = np.maximum(np.max(aq - d, axis=1), 0.0)
        u[pole] = 1.0  # any positive value: these rows are overwritten below
        for _ in range(100):
            den = d + u[:, None]
            r = aq / den
            f = np.sum(r * r, axis=1) - 1.0
            df = -2.0 * np.sum(r * r / den, axis=1)
            u_new = u - f / np.where(df < 0.0, df, -1.0)  # df = 0 only on pole rows (p = 0)
            moved = u_new > u
            if not moved.any():
                break
            u = np.where(moved, u_new, u)
        x = a2 * q / (d + u[:, None])
        if pole.any():
            xp = np.where(short, 0.0, a2 * q[pole] / d_safe)
            rest = 1.0 - np.sum((xp / ax) ** 2, axis=1)
            xp[:, k] = ax[k] * np.sqrt(np.maximum(rest, 0.0))
            x[pole] = xp
        return np.copysign(x, flat).reshape(shape)

    # ------------------------------------------------------------ geodesics
    def _exp(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        return _kernel.exp(self._params, _flat(x), _flat(v)).reshape(x.shape)

    def _transport_along(self, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        return _kernel.transport(self._params, _flat(x), _flat(v), _flat(w)).reshape(x.shape)

    def _exp_transport(self, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, wy = _kernel.exp_transport(self._params, _flat(x), _flat(v), _flat(w))
        return y.reshape(x.shape), wy.reshape(x.shape)

    def _log(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        xf, yf = _flat(x), _flat(y)
        v, status, bad = _kernel.log(self._params, xf, yf)
        if bad:
            raise self._log_error(xf, yf, v, status, x.shape[:-1])
        return v.reshape(x.shape)

    def _log_or_nan(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        v, status, bad = _kernel.log(self._params, _flat(x), _flat(y))
        if bad:
            v[status != _kernel.LOG_OK] = np.nan
        return v.reshape(x.shape)

    def _log_error(
        self, x: np.ndarray, y: np.ndarray, v: np.ndarray, status: np.ndarray, shape: tuple[int, ...]
    ) -> LogUnavailableError:
        failed = np.flatnonzero(status)
        i = int(failed[0])
        idx = tuple(int(j) for j in np.unravel_index(i, shape)) if shape else ()
        code = int(status[i])
        reason = _LOG_REASONS[code].format(
            chord=float(np.linalg.norm(y[i] - x[i])),
            length=float(np.linalg.norm(v[i])),
            radius=self.log_radius,
            bound=float(_kernel.lower_bound(self._params, x[i : i + 1], y[i : i + 1])[0])
            if code == _kernel.LOG_FAR
            else 0.0,
        )
        more = f" ({failed.size} of {status.size} pairs failed)" if failed.size > 1 else ""
        return LogUnavailableError(f"y: no exact log on {self!r} at index {idx}: {reason}{more}")

    # -------------------------------------------------------------- sampling
    def _random_uniform(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Area-uniform by rejection (Williamson 1987): ``u`` uniform on the unit
        sphere, ``r = u * axes``, kept with probability ``s_min * |u / axes|``."""
        out = np.empty((n, 3))
        s_min = float(self.axes.min())
        filled = 0
        while filled < n:
            m = max(64, int(1.6 * (n - filled)) + 16)
            u = rng.standard_normal((m, 3))
            u /= np.linalg.norm(u, axis=1, keepdims=True)
            keep = rng.random(m) < s_min * np.linalg.norm(u / self.axes, axis=1)
            r = (u[keep] * self.axes)[: n - filled]
            out[filled : filled + len(r)] = r
            filled += len(r)
        return out
