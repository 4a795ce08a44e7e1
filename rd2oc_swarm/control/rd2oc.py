"""R-D²OC per agent: Stage A (local target, LQR command), the update, Stage B (consume).

The tick order every mode follows is in :mod:`rd2oc_swarm.sim`; one
agent's state lives in :class:`~rd2oc_swarm.control.controller.AgentController`,
and the exact selection both stages share in :mod:`~rd2oc_swarm.control.selection`.

Stage A (paper Sec. II-IV)
--------------------------
Candidates are the samples with ``beta_j > 0``. Each is scored
``dist_g(x, q_j)^2 / beta_j^2`` (exactly: no ``1e-12`` is added to the
denominator as the Euclidean code does; candidates have ``beta_j > 0``, so
there is nothing to guard, and the ``1e-12`` would reorder partially consumed
samples, whose ``beta_j^2`` is of that size). They are taken in increasing
``(score, index)`` order until the running total reaches ``alpha``; the last
one contributes the remainder, and all the remaining mass is taken when it is
below ``alpha``. A remainder below ``MASS_RTOL * alpha`` counts as spent, so
that rounding (``10 x 1/3000`` against ``1/300``) never takes a speck from one
more sample. Then ``eta_j = Log_x(q_j)``, ``eta_lin = sum_j pi_j eta_j /
sum_j pi_j`` and ``u = k_p eta_lin - k_v v`` with ``K_0 = [k_p I, k_v I]``.
With no mass left at all the agent brakes: ``u = -k_v v``, target its own
position (``eta_lin = 0``). The LQR gains are those of the nominal ``alpha``
also when less mass is left (only the last step of a target sees that), so
the gains are solved once per agent.

Stage B consumes ``alpha`` at ``x_{k+1}`` from the samples with
``beta_j > 0`` nearest in geodesic distance (no weight term), spilling into
the next nearest: ``take = min(beta_j, r)``.

Mass per step: the ``alpha`` conventions
----------------------------------------
:func:`alpha_for` gives ``alpha_i``: ``"agent"`` is the paper's
``alpha_i = 1/M_i`` (eq. ``mass``), ``"team"`` is the authors' MATLAB
``alpha = 1/sum_i M_i``. :data:`DEFAULT_ALPHA_CONVENTION` is ``"agent"``: it
is the paper's definition, the one its LQR weights and analysis use, and it
is local: an agent needs only its own capacity, while ``"team"`` needs the
capacity of the whole team, which no agent of a decentralised swarm knows and
which changes when agents join or die at run time. With ``n`` equal agents
``"agent"`` empties the target in ``M/n`` steps, ``"team"`` in ``M`` steps; a
run records the convention it used.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .._arrays import check_positive_real, check_shape
from ..errors import ConfigError
from ..manifolds.base import Manifold
from .bounds import _D2, _EMPTY_I, _ETAS, _FAR, _ROW, _ChordBounds
from .lqr import LQRSolution
from .selection import (
    _EMPTY_B,
    _EMPTY_F,
    _FALSE_1,
    _check_one_point,
    _inputs,
    _select,
    _selection,
)

#: The ``alpha`` conventions :func:`alpha_for` knows.
ALPHA_CONVENTIONS = ("agent", "team")
#: ``"agent"`` (the paper's ``1/M_i``); see the module docstring for why.
DEFAULT_ALPHA_CONVENTION = "agent"


@dataclass(frozen=True, eq=False)
class StageAResult:
    """What Stage A computed at one agent's position ``x``.

    Attributes
    ----------
    indices : ndarray of int64, shape=[k]
        Samples of the local measure, in rank order.
    pi : ndarray, shape=[k]
        Their masses; ``sum pi = min(alpha, remaining mass)``.
    eta : ndarray, shape=[k, n]
        ``Log_x(q_j)`` (the far fallback where ``far``).
    far : ndarray of bool, shape=[k]
        Samples whose Log was unavailable (see :mod:`rd2oc_swarm.control.selection`).
    eta_lin : ndarray, shape=[n]
        ``sum pi_j eta_j / sum pi_j``; 0 when nothing is left.
    u : ndarray, shape=[n]
        ``k_p eta_lin - k_v v``: the covariant acceleration at ``x``.
    rho_max : float
        ``max_j |eta_j|`` (0 when ``k = 0``).
    x : ndarray, shape=[n]
        The base point.
    """

    indices: np.ndarray
    pi: np.ndarray
    eta: np.ndarray
    far: np.ndarray
    eta_lin: np.ndarray
    u: np.ndarray
    rho_max: float
    x: np.ndarray
    manifold: Manifold = field(repr=False, compare=False)

    @property
    def braking(self) -> bool:
        """True when nothing was selected and ``u = -k_v v``."""
        return self.indices.shape[0] == 0

    @property
    def mass(self) -> float:
        """``sum_j pi_j``."""
        return float(self.pi.sum())

    @cached_property
    def q_tilde(self) -> np.ndarray:
        """``Exp_x(eta_lin)``, the virtual target (eq. ``virtual_target``), shape=[n]; computed on first use."""
        return self.manifold.exp(self.x, self.eta_lin, check=False)


def stage_a(
    manifold: Manifold,
    x: object,
    v: object,
    samples: object,
    beta: object,
    alpha: float,
    lqr: LQRSolution,
    *,
    check: bool = True,
) -> StageAResult:
    """Stage A: local measure, tangent-space target and the LQR command ``u = -K_0 y``.

    Parameters
    ----------
    manifold : Manifold
    x : array_like, shape=[n]
    v : array_like, shape=[n]
        Velocity, tangent at ``x``.
    samples : array_like, shape=[N, n]
    beta : array_like, shape=[N]
    alpha : float
        Mass budget ``> 0``.
    lqr : LQRSolution
        Gains for ``d = manifold.dim``; only ``K_0`` is used.
    check : bool
        Validate the arguments.

    Returns
    -------
    StageAResult
    """
    if check:
        x = _check_one_point(manifold, x, "x")
        v = check_shape(manifold.check_tangent(x, v, "v"), (manifold.ambient_dim,), "v")
        if not isinstance(lqr, LQRSolution):
            raise TypeError(f"lqr: expected an LQRSolution, got {type(lqr).__name__}")
        if lqr.d != manifold.dim:
            raise ConfigError(f"lqr: solved for d = {lqr.d}, the manifold has dimension {manifold.dim}")
    xa, qa, ba, a = _inputs(manifold, x, samples, beta, alpha, check)
    k_p, k_v = lqr.first_gain_scalars
    return _stage_a(manifold, xa, np.asarray(v, dtype=np.float64), qa, _ChordBounds(qa), ba, a, k_p, k_v)


def _stage_a(manifold, x, v, samples, bounds, beta, alpha, k_p, k_v, cache=None) -> StageAResult:
    taken, pi = _select(manifold, x, samples, bounds, beta, alpha, True, cache)
    if not taken:
        return _brake(manifold, x, v, k_v)
    if len(taken) == 1 and not taken[0][3][_FAR]:
        # One sample (the usual case): the same arithmetic as below, in Python floats.
        (_, j, _, e), a = taken[0], pi[0]
        el = e[_ETAS][e[_ROW]].tolist()
        eta_lin_l = [(a * t) / a for t in el]
        u = np.array([k_p * t - k_v * w for t, w in zip(eta_lin_l, v.tolist())])
        return StageAResult(
            np.array([j]),
            np.array([a]),
            np.array([el]),
            _FALSE_1,
            np.array(eta_lin_l),
            u,
            math.sqrt(e[_D2]),
            x.copy(),
            manifold,
        )
    indices, amounts, eta, far = _selection(manifold, x, samples, taken, pi)
    eta_lin = amounts @ eta / amounts.sum()
    if any(item[3][_FAR] for item in taken):
        rho = float(np.sqrt(np.max(np.einsum("ij,ij->i", eta, eta))))
    else:  # |eta_j|^2 is the d2 found with it
        rho = math.sqrt(max(item[3][_D2] for item in taken))
    u = np.array([k_p * e - k_v * w for e, w in zip(eta_lin.tolist(), v.tolist())])
    return StageAResult(indices, amounts, eta, far, eta_lin, u, rho, x.copy(), manifold)


def _brake(manifold: Manifold, x: np.ndarray, v: np.ndarray, k_v: float) -> StageAResult:
    n = x.shape[0]
    return StageAResult(_EMPTY_I, _EMPTY_F, np.zeros((0, n)), _EMPTY_B, np.zeros(n), -k_v * v, 0.0, x.copy(), manifold)


# ============================================================== update
def update(
    manifold: Manifold, x: object, v: object, u: object, dt: float, check: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's update (eq. ``position_update``), for any number of agents.

    ``x' = Exp_x(dt v + dt^2/2 u)``, ``v' = P_{x -> x'}(v + dt u)`` along that
    same geodesic, from one :meth:`Manifold.exp_transport` call.

    Parameters
    ----------
    manifold : Manifold
    x : array_like, shape=[..., n]
        Positions.
    v, u : array_like, shape=[..., n]
        Velocities and commands, tangent at ``x``.
    dt : float
        Step, ``> 0``.
    check : bool
        Validate the arguments.

    Returns
    -------
    x_next : ndarray, shape=[..., n]
    v_next : ndarray, shape=[..., n]
    """
    if check:
        dt = check_positive_real(dt, "dt")
        x = manifold.check_point(x, "x")
        v = manifold.check_tangent(x, v, "v")
        u = manifold.check_tangent(x, u, "u")
    v = np.asarray(v, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    h = 0.5 * dt * dt
    if v.ndim == 1 and u.shape == v.shape:  # one agent: the same arithmetic in Python floats
        vl, ul = v.tolist(), u.tolist()
        step = np.array([dt * a + h * b for a, b in zip(vl, ul)])
        vel = np.array([a + dt * b for a, b in zip(vl, ul)])
        return manifold.exp_transport(x, step, vel, check=False)
    return manifold.exp_transport(x, dt * v + h * u, v + dt * u, check=False)


# ============================================================== Stage B
def stage_b(
    manifold: Manifold,
    x_next: object,
    samples: object,
    beta: object,
    alpha: float,
    *,
    check: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Stage B: consume ``alpha`` from the nearest samples with mass left.

    Samples with ``beta_j > 0`` ranked by ``(dist_g(x_next, q_j), j)``;
    ``take = min(beta_j, r)`` until ``r = 0`` or nothing is left. Exact,
    with the far rule (chord order beyond the exact Log), as in Stage A.
    ``beta`` is not changed.

    Parameters
    ----------
    manifold : Manifold
    x_next : array_like, shape=[n]
        Position after the move.
    samples : array_like, shape=[N, n]
    beta : array_like, shape=[N]
    alpha : float
        Mass to consume, ``> 0``.
    check : bool

    Returns
    -------
    indices : ndarray of int64, shape=[k]
        Nearest first.
    taken : ndarray, shape=[k]
        ``0 < taken_j <= beta_j``, summing to ``min(alpha, sum beta)``.
    """
    xa, qa, ba, a = _inputs(manifold, x_next, samples, beta, alpha, check)
    taken, pi = _select(manifold, xa, qa, _ChordBounds(qa), ba, a, False)
    return np.array([item[1] for item in taken], dtype=np.int64), np.array(pi)


# ============================================================== alpha
def alpha_for(convention: str, capacities: Sequence[int], i: int) -> float:
    """Mass per step ``alpha_i`` of agent ``i``.

    Parameters
    ----------
    convention : {"agent", "team"}
        ``"agent"``: ``1 / M_i`` (the paper, eq. ``mass``). ``"team"``:
        ``1 / sum_i M_i`` (the authors' MATLAB code).
        :data:`DEFAULT_ALPHA_CONVENTION` is ``"agent"``.
    capacities : Sequence[int]
        ``M_i``, the number of steps each agent can run, each ``>= 1``.
    i : int
        Index of the agent in ``capacities``.

    Returns
    -------
    float

    Raises
    ------
    ConfigError
        Unknown convention, a capacity that is not a positive integer, ``i``
        out of range.
    """
    if convention not in ALPHA_CONVENTIONS:
        raise ConfigError(f"convention: expected one of {list(ALPHA_CONVENTIONS)}, got {convention!r}")
    caps = list(capacities)
    if not caps:
        raise ConfigError("capacities: expected at least one agent's capacity, got none")
    for j, m in enumerate(caps):
        if isinstance(m, bool) or not isinstance(m, numbers.Integral) or m < 1:
            raise ConfigError(f"capacities[{j}]: expected a positive integer number of steps, got {m!r}")
    if isinstance(i, bool) or not isinstance(i, numbers.Integral) or not 0 <= i < len(caps):
        raise ConfigError(f"i: expected an agent index in [0, {len(caps)}), got {i!r}")
    return 1.0 / int(caps[i]) if convention == "agent" else 1.0 / sum(int(m) for m in caps)
