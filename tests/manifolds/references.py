"""Independent reference geometry for the ellipsoid tests (used only by tests).

Nothing here imports the code under test. Three kinds of reference:

- Spheroids (two equal axes ``a = b``): Karney's geodesics, from
  ``geographiclib`` (series, exact to round-off for ``|f| <= 0.02``) or
  ``pygeodesy.GeodesicExact`` (elliptic integrals, exact for large ``|f|``),
  converted to and from ambient coordinates.
- Any ellipsoid ``x^2/a^2 + y^2/b^2 + z^2/c^2 = 1``: an adaptive 8th-order ODE
  solve (scipy ``solve_ivp``, DOP853) of the geodesic and parallel-transport
  equations in ambient coordinates, one geodesic at a time so the error
  control is per geodesic.
- Closed forms: the round sphere, the principal ellipses (which are
  geodesics, with arc length by quadrature), the closest point on the surface
  (Lagrange multiplier root), the area of a latitude/longitude cell.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.integrate import quad, solve_ivp
from scipy.optimize import brentq
from scipy.special import elliprg

#: Tolerances of the reference ODE solve.
ODE_RTOL = 1e-13
ODE_ATOL = 1e-14


# --------------------------------------------------------------- ellipsoid
def axes_array(axes: Sequence[float]) -> np.ndarray:
    """The semi-axes ``(a, b, c)`` as a float array, shape=[3]."""
    return np.asarray(axes, dtype=np.float64).reshape(3)


def unit_normal(axes: Sequence[float], x: np.ndarray) -> np.ndarray:
    """Outward unit normal ``A x / |A x|``.

    Parameters
    ----------
    x : ndarray, shape=[..., 3]

    Returns
    -------
    ndarray, shape=[..., 3]
    """
    g = np.asarray(x, float) / axes_array(axes) ** 2
    return g / np.linalg.norm(g, axis=-1, keepdims=True)


def gaussian_curvature(axes: Sequence[float], x: np.ndarray) -> np.ndarray:
    """``K = 1 / (a^2 b^2 c^2 (x^2/a^4 + y^2/b^4 + z^2/c^4)^2)``, shape=[...]."""
    ax = axes_array(axes)
    s = np.sum(np.asarray(x, float) ** 2 / ax**4, axis=-1)
    return 1.0 / (np.prod(ax**2) * s**2)


def curvature_extremes(axes: Sequence[float]) -> tuple[float, float]:
    """``(K_max, K_min) = (a^2/(b^2 c^2), c^2/(a^2 b^2))`` for sorted axes."""
    a, b, c = sorted(axes_array(axes), reverse=True)
    return a**2 / (b**2 * c**2), c**2 / (a**2 * b**2)


def log_radius(axes: Sequence[float]) -> float:
    """``pi / sqrt(K_max) = pi b c / a`` for sorted axes ``a >= b >= c``."""
    a, b, c = sorted(axes_array(axes), reverse=True)
    return math.pi * b * c / a


def surface_area(axes: Sequence[float]) -> float:
    """``4 pi a b c R_G(1/a^2, 1/b^2, 1/c^2)``."""
    a, b, c = axes_array(axes)
    return float(4.0 * math.pi * a * b * c * elliprg(1 / a**2, 1 / b**2, 1 / c**2))


def radial_points(axes: Sequence[float], directions: np.ndarray) -> np.ndarray:
    """Points of the surface on the rays through ``directions``.

    Parameters
    ----------
    directions : ndarray, shape=[..., 3]
        Non-zero vectors.

    Returns
    -------
    ndarray, shape=[..., 3]
    """
    d = np.asarray(directions, float)
    s = np.sqrt(np.sum(d**2 / axes_array(axes) ** 2, axis=-1, keepdims=True))
    return d / s


def random_points(axes: Sequence[float], n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points on the surface (radial images of Gaussian directions), shape=[n, 3]."""
    return radial_points(axes, rng.standard_normal((n, 3)))


def tangent_part(axes: Sequence[float], x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``w`` minus its component along the unit normal at ``x``, shape=[..., 3]."""
    nrm = unit_normal(axes, x)
    return w - np.sum(w * nrm, axis=-1, keepdims=True) * nrm


def random_tangents(
    axes: Sequence[float], x: np.ndarray, lengths: np.ndarray | float, rng: np.random.Generator
) -> np.ndarray:
    """Tangent vectors at ``x`` in uniformly random directions with the given lengths.

    Parameters
    ----------
    x : ndarray, shape=[..., 3]
    lengths : ndarray or float, broadcastable to shape=[...]

    Returns
    -------
    ndarray, shape=[..., 3]
    """
    w = tangent_part(axes, x, rng.standard_normal(np.shape(x)))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    return w * np.asarray(lengths, float)[..., None]


def umbilics(axes: Sequence[float]) -> np.ndarray:
    """The four umbilical points ``(+-a k', 0, +-c k)`` of a sorted triaxial ellipsoid.

    Returns
    -------
    ndarray, shape=[4, 3]
        Rows 0 and 3 are opposite, rows 1 and 2 are opposite.
    """
    a, b, c = axes_array(axes)
    if not a > b > c:
        raise ValueError("umbilics: expected sorted axes a > b > c")
    k = math.sqrt((b * b - c * c) / (a * a - c * c))
    kp = math.sqrt((a * a - b * b) / (a * a - c * c))
    u = np.array([[a * kp, 0.0, c * k], [a * kp, 0.0, -c * k], [-a * kp, 0.0, c * k], [-a * kp, 0.0, -c * k]])
    return radial_points(axes, u)


# ------------------------------------------------------------ reference ODE
def _ode_rhs(axes: np.ndarray, nw: int, jacobi: bool, speed2: float):
    inv2 = 1.0 / axes**2

    def rhs(_t: float, s: np.ndarray) -> np.ndarray:
        x, u = s[0:3], s[3:6]
        g = x * inv2
        g2 = g @ g
        out = np.empty_like(s)
        out[0:3] = u
        out[3:6] = -((u * inv2) @ u / g2) * g
        au = u * inv2
        for k in range(nw):
            w = s[6 + 3 * k : 9 + 3 * k]
            out[6 + 3 * k : 9 + 3 * k] = -((w @ au) / g2) * g
        j = 6 + 3 * nw
        out[j] = math.sqrt(u @ u)
        if jacobi:
            kx = 1.0 / (np.prod(axes**2) * ((x * x) @ (inv2 * inv2)) ** 2)
            out[j + 1] = s[j + 2]
            out[j + 2] = -kx * speed2 * s[j + 1]
        return out

    return rhs


def ode_geodesic(
    axes: Sequence[float],
    x: np.ndarray,
    v: np.ndarray,
    ws: np.ndarray | None = None,
    jacobi: bool = False,
    t_eval: np.ndarray | None = None,
    rtol: float = ODE_RTOL,
    atol: float = ODE_ATOL,
) -> dict[str, np.ndarray]:
    """Integrate one geodesic ``t -> Exp_x(t v)``, ``t in [0, 1]``, with transported vectors.

    Solves ``x'' = -(x'^T A x' / |A x|^2) A x`` and, for each ``w``,
    ``W' = -((W^T A x') / |A x|^2) A x``; also the arc length and, with
    ``jacobi``, the normal Jacobi field ``m'' = -K |v|^2 m``, ``m(0) = 0``,
    ``m'(0) = 1`` (its zeros in ``(0, 1]`` are conjugate points).

    Parameters
    ----------
    x : ndarray, shape=[3]
    v : ndarray, shape=[3]
    ws : ndarray, shape=[k, 3], optional
        Tangent vectors at ``x`` to transport.
    t_eval : ndarray, shape=[m], optional
        Times at which ``m`` (the Jacobi scalar) is also returned.

    Returns
    -------
    dict
        ``y`` shape=[3], ``velocity`` shape=[3], ``ws`` shape=[k, 3],
        ``length`` float, and with ``jacobi``: ``m`` shape=[m] at ``t_eval``
        (or the solver's steps) and ``m_end``.
    """
    ax = axes_array(axes)
    x = np.asarray(x, float).reshape(3)
    v = np.asarray(v, float).reshape(3)
    ws = np.zeros((0, 3)) if ws is None else np.asarray(ws, float).reshape(-1, 3)
    nw = ws.shape[0]
    s0 = np.concatenate([x, v, ws.ravel(), [0.0], [0.0, 1.0] if jacobi else []])
    if t_eval is not None and t_eval[-1] != 1.0:
        raise ValueError("t_eval must end at 1.0")
    if not np.any(v):
        return {"y": x.copy(), "velocity": v.copy(), "ws": ws.copy(), "length": 0.0, "m": np.zeros(0), "m_end": 0.0}
    sol = solve_ivp(
        _ode_rhs(ax, nw, jacobi, float(v @ v)),
        (0.0, 1.0),
        s0,
        method="DOP853",
        rtol=rtol,
        atol=atol,
        t_eval=t_eval,
    )
    if not sol.success:
        raise RuntimeError(f"reference ODE failed: {sol.message}")
    end = sol.y[:, -1]
    j = 6 + 3 * nw
    out = {"y": end[0:3], "velocity": end[3:6], "ws": end[6:j].reshape(nw, 3), "length": float(end[j])}
    if jacobi:
        out["m"] = sol.y[j + 1]
        out["m_end"] = float(end[j + 1])
    return out


def ode_exp(axes: Sequence[float], x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``Exp_x(v)`` for a batch, one ODE solve each.

    Parameters
    ----------
    x, v : ndarray, shape=[..., 3]

    Returns
    -------
    ndarray, shape=[..., 3]
    """
    x, v = np.broadcast_arrays(np.asarray(x, float), np.asarray(v, float))
    flat = [ode_geodesic(axes, xi, vi)["y"] for xi, vi in zip(x.reshape(-1, 3), v.reshape(-1, 3))]
    return np.asarray(flat).reshape(x.shape)


def ode_exp_transport(
    axes: Sequence[float], x: np.ndarray, v: np.ndarray, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(Exp_x(v), transport of w along it)`` for a batch.

    Parameters
    ----------
    x, v, w : ndarray, shape=[..., 3]

    Returns
    -------
    y, w_y : ndarray, shape=[..., 3]
    """
    x, v, w = np.broadcast_arrays(np.asarray(x, float), np.asarray(v, float), np.asarray(w, float))
    ys, wys = [], []
    for xi, vi, wi in zip(x.reshape(-1, 3), v.reshape(-1, 3), w.reshape(-1, 3)):
        r = ode_geodesic(axes, xi, vi, wi[None])
        ys.append(r["y"])
        wys.append(r["ws"][0])
    return np.asarray(ys).reshape(x.shape), np.asarray(wys).reshape(x.shape)


# ------------------------------------------------------------------ sphere
def sphere_exp(r: float, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``Exp_x(v) = cos(|v|/r) x + r sin(|v|/r) v/|v|`` on the sphere of radius ``r``, shape=[..., 3]."""
    t = np.linalg.norm(v, axis=-1, keepdims=True)
    safe = np.where(t > 0, t, 1.0)
    return np.cos(t / r) * x + np.where(t > 0, r * np.sin(t / r) / safe, 1.0) * v


def sphere_log(r: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``Log_x(y)`` on the sphere of radius ``r`` (not at antipodes), shape=[..., 3]."""
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    d = y - np.sum(x * y, axis=-1, keepdims=True) / r**2 * x
    nd = np.linalg.norm(d, axis=-1, keepdims=True)
    theta = np.arctan2(nd, np.sum(x * y, axis=-1, keepdims=True) / r)
    return np.where(nd > 0, r * theta * d / np.where(nd > 0, nd, 1.0), 0.0)


def sphere_transport(r: float, x: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Parallel transport of ``w`` along ``t -> Exp_x(t v)`` on the sphere of radius ``r``.

    The component along ``v`` rotates in the plane ``(x, v)``; the
    component normal to ``v`` is constant.

    Parameters
    ----------
    x, v, w : ndarray, shape=[..., 3]

    Returns
    -------
    ndarray, shape=[..., 3]
    """
    x, v, w = np.broadcast_arrays(np.asarray(x, float), np.asarray(v, float), np.asarray(w, float))
    t = np.linalg.norm(v, axis=-1, keepdims=True)
    e = v / np.where(t > 0, t, 1.0)
    alpha = np.sum(w * e, axis=-1, keepdims=True)
    theta = t / r
    return w - alpha * e + alpha * (np.cos(theta) * e - np.sin(theta) * x / r)


# ---------------------------------------------------------------- spheroid
def spheroid_solver(a: float, c: float, exact: bool = False):
    """Karney's geodesic solver for the spheroid with equatorial radius ``a`` and polar semi-axis ``c``.

    ``f = (a - c) / a``, negative for a prolate spheroid. ``exact`` selects
    ``pygeodesy.GeodesicExact`` (needed for ``|f| > 0.02``), otherwise
    ``geographiclib.geodesic.Geodesic``.
    """
    f = (a - c) / a
    if exact:
        from pygeodesy import GeodesicExact

        return GeodesicExact(a, f)
    from geographiclib.geodesic import Geodesic

    return Geodesic(a, f)


def spheroid_lat_lon(a: float, c: float, x: np.ndarray) -> tuple[float, float]:
    """Geodetic latitude and longitude (degrees) of a point of the spheroid, shape=[3]."""
    x0, x1, x2 = (float(t) for t in x)
    lon = math.degrees(math.atan2(x1, x0))
    lat = math.degrees(math.atan2(a * a * x2, c * c * math.hypot(x0, x1)))
    return lat, lon


def spheroid_point(a: float, c: float, lat: float, lon: float) -> np.ndarray:
    """The point of the spheroid at geodetic ``lat``, ``lon`` (degrees), shape=[3]."""
    phi, lam = math.radians(lat), math.radians(lon)
    beta = math.atan2(c * math.sin(phi), a * math.cos(phi))
    return np.array([a * math.cos(beta) * math.cos(lam), a * math.cos(beta) * math.sin(lam), c * math.sin(beta)])


def spheroid_frame(lat: float, lon: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit ``(north, east, up)`` at geodetic ``lat``, ``lon`` (degrees); ``east x north = up``.

    At a pole, ``north`` is the limit along the meridian ``lon``, which is
    how Karney's solvers read azimuths there.
    """
    phi, lam = math.radians(lat), math.radians(lon)
    sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
    north = np.array([-sp * cl, -sp * sl, cp])
    east = np.array([-sl, cl, 0.0])
    up = np.array([cp * cl, cp * sl, sp])
    return north, east, up


def _rotate_into(t1: np.ndarray, up1: np.ndarray, t2: np.ndarray, up2: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Carry ``w`` from the frame ``(t1, up1 x t1)`` to ``(t2, up2 x t2)`` keeping its coordinates."""
    alpha = w @ t1
    beta = w @ np.cross(up1, t1)
    return alpha * t2 + beta * np.cross(up2, t2)


def spheroid_exp_transport(
    a: float, c: float, x: np.ndarray, v: np.ndarray, ws: np.ndarray | None = None, exact: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Exp_x(v)``, the end velocity and the transported ``ws``, from Karney's direct problem.

    Parameters
    ----------
    x, v : ndarray, shape=[3]
    ws : ndarray, shape=[k, 3], optional
        Tangent vectors at ``x``.

    Returns
    -------
    y : ndarray, shape=[3]
    velocity : ndarray, shape=[3]
        ``|v|`` times the unit tangent at ``y``.
    ws_y : ndarray, shape=[k, 3]
    """
    geod = spheroid_solver(a, c, exact)
    ws = np.zeros((0, 3)) if ws is None else np.asarray(ws, float).reshape(-1, 3)
    lat1, lon1 = spheroid_lat_lon(a, c, x)
    north1, east1, up1 = spheroid_frame(lat1, lon1)
    s12 = float(np.linalg.norm(v))
    if s12 == 0.0:
        return np.asarray(x, float).copy(), np.zeros(3), ws.copy()
    azi1 = math.degrees(math.atan2(float(v @ east1), float(v @ north1)))
    r = geod.Direct(lat1, lon1, azi1, s12, geod.STANDARD | geod.LONG_UNROLL)
    y = spheroid_point(a, c, r["lat2"], r["lon2"])
    north2, east2, up2 = spheroid_frame(r["lat2"], r["lon2"])
    t1 = v / s12
    t2 = math.cos(math.radians(r["azi2"])) * north2 + math.sin(math.radians(r["azi2"])) * east2
    ws_y = np.array([_rotate_into(t1, up1, t2, up2, w) for w in ws]).reshape(-1, 3)
    return y, s12 * t2, ws_y


def spheroid_log(a: float, c: float, x: np.ndarray, y: np.ndarray, exact: bool = False) -> np.ndarray:
    """``Log_x(y)`` (initial velocity of the shortest geodesic) from Karney's inverse problem, shape=[3]."""
    geod = spheroid_solver(a, c, exact)
    lat1, lon1 = spheroid_lat_lon(a, c, x)
    lat2, lon2 = spheroid_lat_lon(a, c, y)
    r = geod.Inverse(lat1, lon1, lat2, lon2)
    north1, east1, _ = spheroid_frame(lat1, lon1)
    azi = math.radians(r["azi1"])
    return r["s12"] * (math.cos(azi) * north1 + math.sin(azi) * east1)


def spheroid_dist(a: float, c: float, x: np.ndarray, y: np.ndarray, exact: bool = False) -> float:
    """Shortest geodesic distance on the spheroid."""
    geod = spheroid_solver(a, c, exact)
    lat1, lon1 = spheroid_lat_lon(a, c, x)
    lat2, lon2 = spheroid_lat_lon(a, c, y)
    return float(geod.Inverse(lat1, lon1, lat2, lon2, geod.DISTANCE)["s12"])


# ------------------------------------------------------ principal ellipses
def ellipse_arc_point(p: float, q: float, s: float) -> tuple[float, float]:
    """The point ``(p cos t, q sin t)`` at arc length ``s`` from ``(p, 0)`` counter-clockwise.

    Arc length by adaptive quadrature, inverted by Brent's method; ``s`` may
    exceed one perimeter.
    """

    def arc(t: float) -> float:
        return quad(
            lambda u: math.hypot(p * math.sin(u), q * math.cos(u)), 0.0, t, epsabs=1e-14, epsrel=1e-13, limit=200
        )[0]

    rest = math.fmod(s, arc(2 * math.pi))
    t = brentq(lambda t: arc(t) - rest, 0.0, 2 * math.pi, xtol=1e-15)
    return p * math.cos(t), q * math.sin(t)


# ------------------------------------------------------------ closest point
def closest_point(axes: Sequence[float], p: np.ndarray) -> np.ndarray:
    """The point of the surface closest to ``p``, for ``p`` off the medial surface.

    ``y_i = a_i^2 p_i / (a_i^2 + t)`` where ``t`` is the largest root of
    ``sum a_i^2 p_i^2 / (a_i^2 + t)^2 = 1``, on ``t > -min a_i^2``.

    Parameters
    ----------
    p : ndarray, shape=[3]

    Returns
    -------
    ndarray, shape=[3]
    """
    ax2 = axes_array(axes) ** 2
    p = np.asarray(p, float)

    def g(t: float) -> float:
        return float(np.sum(ax2 * p**2 / (ax2 + t) ** 2)) - 1.0

    lo = -ax2.min()
    hi = max(1.0, float(np.linalg.norm(p)) * math.sqrt(ax2.max()))
    step = 1e-3 * ax2.min()
    lo_t = lo + step
    while g(lo_t) < 0:
        step /= 10
        lo_t = lo + step
    t = brentq(g, lo_t, hi, xtol=1e-18, maxiter=500)
    return ax2 * p / (ax2 + t)


# --------------------------------------------------------------------- area
def area_cell(axes: Sequence[float], cos_theta: tuple[float, float], phi: tuple[float, float]) -> float:
    """Area of ``{(a sin t cos f, b sin t sin f, c cos t) : cos t in cos_theta, f in phi}``.

    With ``u = cos t``: ``dA = sqrt(b^2 c^2 (1-u^2) cos^2 f + a^2 c^2 (1-u^2) sin^2 f + a^2 b^2 u^2) du df``.
    """
    a, b, c = axes_array(axes)

    def integrand(f: float, u: float) -> float:
        s2 = 1.0 - u * u
        return math.sqrt(
            b * b * c * c * s2 * math.cos(f) ** 2 + a * a * c * c * s2 * math.sin(f) ** 2 + a * a * b * b * u * u
        )

    from scipy.integrate import dblquad

    return float(dblquad(integrand, cos_theta[0], cos_theta[1], phi[0], phi[1], epsabs=1e-11, epsrel=1e-11)[0])
