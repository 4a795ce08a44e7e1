"""One agent's method state, driven the same way by the simulator and by an agent process."""

from __future__ import annotations

from typing import Any

import numpy as np

from .._arrays import check_positive_int, check_positive_real, check_shape
from ..coverage.delta import Delta, Versions
from ..coverage.ledger import Ledger
from ..manifolds.base import Manifold
from .bounds import _ChordBounds, _DistanceCache
from .lqr import cached_solution
from .rd2oc import StageAResult, _brake, _stage_a
from .selection import MASS_RTOL, _check_one_point, _check_samples, _select


class AgentController:
    """One agent's method state: its ledger, gains, step counter and distance bounds.

    The in-process simulator and the distributed agent process both drive it,
    in the tick order of :mod:`rd2oc_swarm.sim`: :meth:`incoming` (Stage C:
    what the neighbours sent), :meth:`consume` (Stage B at ``x_k``, once per
    active plan), :meth:`plan` (Stage A at ``x_k``), :meth:`outgoing` (the
    delta to share, with :meth:`held` as its report). The agent is :attr:`done` after ``capacity``
    active plans or when its belief holds no mass; from then on :meth:`plan`
    brakes and :meth:`consume` takes nothing.

    Parameters
    ----------
    agent_id : int
        Owner id of the ledger.
    manifold : Manifold
    target : object
        Has ``samples`` (shape=[N, n], on ``manifold``) and ``weights``
        (shape=[N], ``>= 0``), e.g. :class:`rd2oc_swarm.coverage.targets.Target`.
    alpha : float
        Mass per step (see :func:`~rd2oc_swarm.control.rd2oc.alpha_for`).
    dt : float
        Step.
    horizon : int
        LQR horizon ``T``.
    w_f : float
        Terminal weight factor.
    capacity : int
        ``M_i``: active steps before the agent is done.
    """

    def __init__(
        self,
        agent_id: int,
        manifold: Manifold,
        target: Any,
        alpha: float,
        dt: float,
        horizon: int,
        w_f: float,
        capacity: int,
    ) -> None:
        if not isinstance(manifold, Manifold):
            raise TypeError(f"manifold: expected a Manifold, got {type(manifold).__name__}")
        self.alpha = check_positive_real(alpha, "alpha")
        self.dt = check_positive_real(dt, "dt")
        self.capacity = check_positive_int(capacity, "capacity")
        samples, weights = _check_samples(manifold, getattr(target, "samples", None), getattr(target, "weights", None))
        self.manifold = manifold
        self.agent_id = int(agent_id)
        self._samples = samples
        self._bounds = _ChordBounds(samples)
        self._ledger = Ledger(agent_id, weights)
        self.lqr = cached_solution(self.alpha, self.dt, horizon, w_f, manifold.dim)
        self._k_p, self._k_v = self.lqr.first_gain_scalars
        self._steps = 0
        self._pending = False
        self._mass_at, self._mass = -1, 0.0  # the belief's total mass, at ledger.changes == _mass_at
        self._cache = _DistanceCache(samples.shape[0], float(weights.max()) if weights.shape[0] else 0.0)

    # -------------------------------------------------------------- state
    @property
    def ledger(self) -> Ledger:
        """The Stage C ledger (owner ``agent_id``)."""
        return self._ledger

    @property
    def belief(self) -> np.ndarray:
        """Remaining mass per sample as this agent believes it, shape=[N] (a copy)."""
        return self._ledger.belief()

    @property
    def steps(self) -> int:
        """Active (non-braking) steps planned so far."""
        return self._steps

    @property
    def mass(self) -> float:
        """Total remaining mass of the belief (summed again only after the ledger changed)."""
        changes = self._ledger.changes
        if changes != self._mass_at:
            self._mass_at, self._mass = changes, float(self._ledger.belief_view.sum())
        return self._mass

    @property
    def done(self) -> bool:
        """``steps >= capacity``, or the belief holds no more than ``MASS_RTOL * alpha``."""
        return self._steps >= self.capacity or self.mass <= MASS_RTOL * self.alpha

    # -------------------------------------------------------------- method
    def plan(self, x: object, v: object, check: bool = True) -> StageAResult:
        """Stage A at ``(x, v)`` on the current belief; a done agent brakes (``u = -k_v v``).

        Parameters
        ----------
        x, v : array_like, shape=[n]
        check : bool
            Validate ``x`` and ``v``.

        Returns
        -------
        StageAResult
        """
        m = self.manifold
        if check:
            x = _check_one_point(m, x, "x")
            v = check_shape(m.check_tangent(x, v, "v"), (m.ambient_dim,), "v")
        x = np.asarray(x, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        if self.done:
            self._pending = False
            return _brake(m, x, v, self._k_v)
        belief = self._ledger.belief_view
        res = _stage_a(m, x, v, self._samples, self._bounds, belief, self.alpha, self._k_p, self._k_v, self._cache)
        self._steps += 1
        self._pending = True
        return res

    def consume(self, x: object, check: bool = True) -> float:
        """Stage B at the new position, once per active :meth:`plan`; records into the ledger.

        Parameters
        ----------
        x : array_like, shape=[n]
            Position after the update.
        check : bool

        Returns
        -------
        float
            Mass taken (0 after a braking plan, or without one).
        """
        if check:
            x = _check_one_point(self.manifold, x, "x")
        if not self._pending:
            return 0.0
        self._pending = False
        taken, pi = _select(
            self.manifold,
            np.asarray(x, dtype=np.float64),
            self._samples,
            self._bounds,
            self._ledger.belief_view,
            self.alpha,
            False,
            self._cache,
        )
        if not taken:
            return 0.0
        if len(taken) == 1:
            self._ledger.record_one(taken[0][1], pi[0])
            return pi[0]
        by_index = sorted(zip([item[1] for item in taken], pi))
        self._ledger.record(np.array([j for j, _ in by_index]), np.array([a for _, a in by_index]), check=False)
        return float(np.array(pi).sum())

    # -------------------------------------------------------------- Stage C
    def outgoing(self, since: Versions | None, kept: int | None = None) -> Delta:
        """The delta to broadcast (:meth:`Ledger.delta_for`).

        Parameters
        ----------
        since : Versions or None
            The least versions that the agents which will hear this delta
            last reported (:func:`~rd2oc_swarm.coverage.delta.least_versions`
            of their :meth:`held`; empty where one has not reported); None
            when no agent will hear it.
        kept : int or None
            The version of this agent's own row the world holds (None: all
            it was sent).
        """
        return self._ledger.delta_for(since, kept)

    def held(self) -> Versions:
        """What this agent's ledger holds of everyone: the report that goes with its delta."""
        return self._ledger.held()

    def incoming(self, delta: Delta, check: bool = True) -> int:
        """Merge what the neighbours sent (one delta, or several joined into an inbox).

        Parameters
        ----------
        delta : Delta
        check : bool
            Hold it to the ledger's rules first
            (:func:`~rd2oc_swarm.coverage.delta.check_delta`); nothing is
            merged if it breaks one.

        Returns
        -------
        int
            Entries whose value grew.

        Raises
        ------
        LedgerError
        """
        return self._ledger.merge(delta, check=check)
