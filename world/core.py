"""The world's bookkeeping for one run, without any networking: bodies, ticks, routing.

:class:`WorldCore` holds ground truth (every agent's position and velocity),
decides who hears whom and integrates the dynamics, with exactly the
simulator's calls (:mod:`rd2oc_swarm.sim`):

- ``build_target`` then ``initial_states`` with ``default_rng(seed)``, in that
  order, so agent ``i < agents`` starts where ``sim.run`` starts it;
- ``alpha_for`` for each initial agent's mass per step;
- per tick, ``neighbours`` at ``x_k`` over the agents taking part, and one
  batched ``update`` over them.

With every agent answering every tick, the positions are therefore those of
``sim.run`` bit for bit. The network shell (:mod:`world.world`) feeds it
controls and presence; this module is what the unit tests drive directly.

Coverage
--------
The coverage of ``sim.run`` comes from ``sim.team_belief`` of the agents'
controllers: each agent's own row of its ledger, what it consumed itself.
The world sees no ledger, but every version of an agent's own row is in the
delta it sends in the tick it consumed (no neighbour can hold that version
yet, so :meth:`~rd2oc_swarm.coverage.ledger.Ledger.delta_for` includes it).
So the world keeps, per agent, a *mirror* of that row, ``Body.consumed``:
each delta's entries of the agent's own row are written into it (a row has
one writer, its agent, and its values only grow, so the largest value seen
per sample is the agent's; a ledger merging the same deltas ends with the
same row), and ``team_belief`` of the mirrors is the simulator's. (Mirroring
the agent's whole ledger would mean merging every delta of a crowd once per
receiver each tick; the agent reports what it knows, ``known``, in its
controls instead.) An agent that left keeps its mirror: what it consumed
stays consumed.

Relaying
--------
As :class:`rd2oc_swarm.sim.Radio` does in process: the deltas of the agents
within range of ``i`` at tick ``k`` go to ``i`` at tick ``k + 1``, joined in
increasing sender id (as the bytes they arrived in: the world never
re-encodes a delta). ``i``'s state of tick ``k`` carries the least of the
latest reports of the agents in range of ``i`` at ``x_k``
(:class:`~rd2oc_swarm.coverage.delta.ReportTable`), those that will hear the
delta ``i`` builds against it, and ``kept``, the version of ``i``'s own row
its mirror holds, so that a delta the world did not get is sent again.

Agents that join later
----------------------
An agent id beyond the scenario's team (added at run time, or an agent
process started by hand with a new id) starts at rest near
``agents.start`` (the scenario's tangent Gaussian, drawn from
``default_rng([seed, 1, id])``, independent of the run's own draws) or at a
given point projected onto the manifold. Its capacity is the largest of the
scenario's; its ``alpha`` is ``1 / capacity`` under the ``agent`` convention
and the team's ``alpha`` under ``team`` (the team's mass budget is not
re-divided while a run goes on).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rd2oc_swarm.control.rd2oc import alpha_for, update
from rd2oc_swarm.coverage.delta import (
    COMPLETE,
    SINCE,
    Delta,
    ReportTable,
    Versions,
    frozen,
    join,
    needed_parts,
    only_parts,
)
from rd2oc_swarm.coverage.progress import coverage_progress
from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.scenario import Scenario
from rd2oc_swarm.sim import (
    belief_from_rows,
    build_target,
    check_runnable,
    initial_states,
    neighbours,
)
from rd2oc_swarm.wire.deltas import EMPTY_DELTA, WireDelta, join_wire, wire_delta

#: Index of the runtime-placement stream in ``default_rng([seed, SPAWN_STREAM, id])``.
SPAWN_STREAM = 1


@dataclass(frozen=True)
class Inbox:
    """What one agent hears with its next state.

    Attributes
    ----------
    heard : list of int
        The senders, increasing.
    delta : WireDelta
        Their deltas joined, as they arrived.
    since : Versions or None
        The least of the reports of the agents in range at the state's tick,
        which will hear the agent's next delta (None: none in range; set by
        :meth:`WorldCore.open_tick`).
    kept : int
        The version of the agent's own row the world's mirror holds.
    """

    heard: list[int]
    delta: WireDelta
    since: Versions | None = None
    kept: int = 0


NOTHING_HEARD = Inbox([], EMPTY_DELTA)


@dataclass
class Body:
    """One agent as the world knows it.

    Attributes
    ----------
    id : int
    x, v : ndarray, shape=[n]
        Ground-truth position and velocity (frozen while the agent is away).
    alpha : float
    capacity : int
    consumed : ndarray, shape=[N]
        The world's mirror of the agent's own ledger row: mass it consumed
        from each sample, in the target's weight unit (see the module docstring).
    stamps : ndarray of int64, shape=[N]
        The agent's version at which each entry of the mirror last grew (0: none).
    kept : int
        The mirror holds every version of the agent's row up to this one.
    set_up : bool
        The agent asked for its setup (its process exists, or did).
    alive : bool
        Its liveliness token exists.
    joined_at : int or None
        The first tick it took part in.
    pid : int
        Process id it reported (0: unknown).
    misses : int
        Ticks it took part in without a control in time.
    killed : bool
        Removed by a kill request; never taken back.
    inbox : Inbox
        What to deliver with its next state.
    late_u : ndarray or None, shape=[n]
        Realtime: a control that arrived after its tick, applied at the next.
    done : bool
        The agent reported it has spent its capacity.
    known : float or None
        The mass it reported knowing consumed (its latest control's ``known``).
    rejected : int
        The states it reported rejecting (its latest control's ``rejected``).
    """

    id: int
    x: np.ndarray
    v: np.ndarray
    alpha: float
    capacity: int
    consumed: np.ndarray
    stamps: np.ndarray
    kept: int = 0
    set_up: bool = False
    alive: bool = False
    joined_at: int | None = None
    pid: int = 0
    misses: int = 0
    killed: bool = False
    inbox: Inbox = field(default_factory=lambda: NOTHING_HEARD)
    late_u: np.ndarray | None = None
    done: bool = False
    known: float | None = None
    rejected: int = 0

    @property
    def active(self) -> bool:
        """Takes part in the next tick: set up, token alive, not killed."""
        return self.set_up and self.alive and not self.killed


def mirror_own_row(body: Body, delta: Delta) -> None:
    """Merge the part of ``body``'s own row that ``delta`` carries into the mirror (``consumed``, ``stamps``, ``kept``).

    Per sample the larger ``(value, stamp)`` is kept, as a ledger does: a
    late delta carrying older values changes nothing. ``kept`` advances
    only over a part that starts at or below it (no version is skipped).
    """
    part = delta.part_of(body.id)
    if part is None:
        return
    row, idx, values, stamps = part
    if idx.shape[0]:
        cur = body.consumed[idx]
        better = (values > cur) | ((values == cur) & (stamps > body.stamps[idx]))
        body.consumed[idx[better]] = values[better]
        body.stamps[idx[better]] = stamps[better]
    if int(row[SINCE]) <= body.kept:
        body.kept = max(body.kept, int(row[COMPLETE]))


def relayed_inbox(senders: list[int], deltas: list[Delta], wires: list[WireDelta], held: Versions | None) -> Inbox:
    """What a receiver that holds ``held`` (its latest report) hears from ``senders``: their deltas joined.

    As the bytes arrived when the receiver needs every part; otherwise only
    the parts it needs (:func:`~rd2oc_swarm.coverage.delta.needed_parts`:
    the same ledger as merging them all), encoded again.
    """
    if len(senders) == 1 and held is None:
        return Inbox(senders, wires[0])
    keep = needed_parts(np.concatenate([d.parts for d in deltas]), held)
    if keep.all():
        return Inbox(senders, join_wire(wires))
    return Inbox(senders, wire_delta(only_parts(join(deltas), keep)))


def mirrored_row(body: Body) -> Delta:
    """The mirror of ``body``'s own row as a delta: one part from version 0 (empty if it consumed nothing).

    The world's setup reply carries it: an agent started again under its id
    begins from it, so it neither consumes its own past again nor reuses a
    version. The part claims every version up to the highest stamp held: a
    version the mirror lacks below it was never delivered, and now never will be.
    """
    idx = np.flatnonzero(body.stamps > 0)
    top = max(body.kept, int(body.stamps.max(initial=0)))
    if top == 0:
        return Delta.empty()
    parts = np.array([[body.id, top, 0, top, idx.shape[0]]], dtype=np.int64)
    return Delta(frozen(parts), frozen(idx.astype(np.int64)), frozen(body.consumed[idx]), frozen(body.stamps[idx]))


@dataclass
class Control:
    """What the world applies for one agent at one tick.

    Attributes
    ----------
    u : ndarray, shape=[n]
        Covariant acceleration, tangent at the agent's ``x_k``.
    delta : Delta or None
        Its outgoing delta (None: none came).
    wire : WireDelta or None
        The same delta as it arrived, for relaying.
    held : Versions or None
        Its report: what its ledger holds.
    relay : bool
        Deliver ``delta`` to the agents in range (False: only the world's
        mirror of the agent's ledger merges it; see :meth:`WorldCore.step`).
    """

    u: np.ndarray
    delta: Delta | None = None
    wire: WireDelta | None = None
    held: Versions | None = None
    relay: bool = True


@dataclass
class TickResult:
    """What one tick did, for the journal and the status.

    Attributes
    ----------
    tick : int
    ids : list of int
        Agents that took part, increasing.
    x, v : ndarray, shape=[m, n]
        Their ``x_k``, ``v_k``.
    u : ndarray, shape=[m, n], or None
        The accelerations applied (None on the final tick).
    missed : list of int
        Took part without a control in time (``u = 0``, or a late one).
    left : list of int
        Took part but left during the tick (not moved, not routed).
    heard : ndarray of int64, shape=[E, 2]
        Pairs of ids ``(i, j)``, ``i < j``, within range at ``x_k``.
    coverage : float
        Coverage progress of the team belief after this tick's consumption.
    belief_idx : ndarray of int64, shape=[c]
    belief_val : ndarray, shape=[c]
        Entries of the team belief that changed during this tick.
    delta_entries : float
        Mean entries per delta received this tick.
    controls : dict
        The controls applied, by agent id (what the journal needs to resume
        the run: their deltas and reports).
    """

    tick: int
    ids: list[int]
    x: np.ndarray
    v: np.ndarray
    u: np.ndarray | None
    missed: list[int]
    left: list[int]
    heard: np.ndarray
    coverage: float
    belief_idx: np.ndarray
    belief_val: np.ndarray
    delta_entries: float
    controls: dict[int, Control] = field(default_factory=dict)


class WorldCore:
    """Ground truth and the tick arithmetic of one run (see the module docstring).

    Parameters
    ----------
    scenario : Scenario

    Raises
    ------
    ConfigError
        If the scenario cannot run on its manifold (communication range).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.manifold = scenario.build_manifold()
        check_runnable(scenario, self.manifold)
        rng = np.random.default_rng(scenario.seed)
        self.target = build_target(scenario, self.manifold, rng)
        x0, v0 = initial_states(scenario, self.manifold, rng)
        self.samples = np.ascontiguousarray(self.target.samples, dtype=np.float64)
        self.beta0 = np.ascontiguousarray(self.target.weights, dtype=np.float64)
        self.n = self.manifold.ambient_dim
        self.dt = scenario.dt
        self.bodies: dict[int, Body] = {}
        for i in range(scenario.agents):
            alpha = alpha_for(scenario.alpha_convention, scenario.capacities, i)
            self.bodies[i] = self._body(i, x0[i], v0[i], alpha, scenario.capacities[i])
        self.tick = 0
        self.team_belief = self.beta0.copy()
        self.reports = ReportTable()
        self._heard: tuple[int, list[int], np.ndarray] | None = None  # (tick, ids, in range at x_k), of open_tick

    # ------------------------------------------------------------- bodies
    def _body(self, i: int, x: np.ndarray, v: np.ndarray, alpha: float, capacity: int) -> Body:
        return Body(
            i,
            np.array(x, dtype=np.float64),
            np.array(v, dtype=np.float64),
            float(alpha),
            int(capacity),
            np.zeros_like(self.beta0),
            np.zeros(self.beta0.shape, dtype=np.int64),
        )

    def late_alpha(self) -> tuple[float, int]:
        """``(alpha, capacity)`` of an agent that was not in the scenario's team."""
        sc = self.scenario
        cap = max(sc.capacities)
        if sc.alpha_convention == "agent":
            return alpha_for("agent", [cap], 0), cap
        return alpha_for(sc.alpha_convention, sc.capacities, 0), cap

    def spawn_point(self, agent_id: int) -> np.ndarray:
        """Where a late agent starts by default, shape=[n] (see the module docstring)."""
        sc = self.scenario
        rng = np.random.default_rng([sc.seed, SPAWN_STREAM, agent_id])
        centre = self.manifold.project(np.asarray(sc.start, dtype=float))
        basis = self.manifold.tangent_basis(centre)
        coeffs = sc.spread * rng.standard_normal(self.manifold.dim)
        return self.manifold.exp(centre, coeffs @ basis)

    def place(self, agent_id: int, at: np.ndarray | None = None) -> Body:
        """The body of ``agent_id``, created at rest (at ``at`` projected, or the spawn rule) if new.

        Raises
        ------
        ConfigError
            If ``at`` has the wrong dimension or does not project onto the manifold.
        """
        body = self.bodies.get(agent_id)
        if body is not None:
            return body
        if at is None:
            x = self.spawn_point(agent_id)
        else:
            at = np.asarray(at, dtype=np.float64)
            if at.shape != (self.n,) or not np.all(np.isfinite(at)):
                raise ConfigError(f"at: expected {self.n} finite coordinates, got shape {at.shape}")
            try:
                x = self.manifold.project(at)
            except ValueError as exc:
                raise ConfigError(f"at: {exc}") from None
            if not np.all(np.isfinite(x)):
                raise ConfigError(f"at: {at.tolist()} has no projection onto the manifold")
        alpha, cap = self.late_alpha()
        body = self._body(agent_id, x, np.zeros(self.n), alpha, cap)
        self.bodies[agent_id] = body
        return body

    def next_free_id(self) -> int:
        """The smallest id above every id this run knows."""
        return max(self.bodies, default=-1) + 1

    def active_ids(self) -> list[int]:
        """Ids that take part in the next tick, increasing."""
        return sorted(i for i, b in self.bodies.items() if b.active)

    def own_row(self, agent_id: int) -> Delta:
        """:func:`mirrored_row` of agent ``agent_id`` (empty for an id this run does not know)."""
        body = self.bodies.get(agent_id)
        return Delta.empty() if body is None else mirrored_row(body)

    def forget_report(self, agent_id: int) -> None:
        """A new process under ``agent_id`` holds only what its setup gave it: its old report no longer holds."""
        self.reports.drop(agent_id)

    # ------------------------------------------------------------- ticks
    def open_tick(self, ids: list[int]) -> dict[int, Inbox]:
        """What goes with each state of this tick: the inbox (emptied from the body), ``since`` and ``kept``.

        ``since`` is the least of the reports of the agents of ``ids`` in
        range of the agent at ``x_k``, those that will hear its delta
        (:meth:`step` routes with the same ranges): an agent that has not
        reported holds nothing; one whose latest report is older than the
        previous tick (it missed that tick) is left out, as its report
        understates what it holds: counting it would make every delta
        around it resend what the others hold already.

        Parameters
        ----------
        ids : list of int
            The agents sent a state this tick, increasing.
        """
        x = np.array([self.bodies[i].x for i in ids]).reshape(len(ids), self.n)
        heard = neighbours(self.manifold, x, self.scenario.comm_range) if ids else np.zeros((0, 0), dtype=bool)
        self._heard = (self.tick, list(ids), heard)
        counted = np.array([not self.reports.stale(i, self.tick - 1) for i in ids], dtype=bool)
        out = {}
        for r, i in enumerate(ids):
            body = self.bodies[i]
            inbox, body.inbox = body.inbox, NOTHING_HEARD
            listeners = [ids[j] for j in np.flatnonzero(heard[r] & counted).tolist()]
            since = self.reports.least(listeners) if listeners else None
            out[i] = Inbox(inbox.heard, inbox.delta, since, body.kept)
        return out

    def _in_range(self, ids: list[int], moving: list[int], x: np.ndarray) -> np.ndarray:
        """Who is in range of whom among ``moving`` (rows of ``ids``), as :meth:`open_tick` found it."""
        cached = self._heard
        if cached is not None and cached[0] == self.tick and cached[1] == ids:
            mv = np.array(moving, dtype=np.intp)
            return cached[2][np.ix_(mv, mv)]
        return neighbours(self.manifold, x[np.array(moving, dtype=np.intp)], self.scenario.comm_range)

    def step(
        self,
        ids: list[int],
        controls: dict[int, Control],
        left: set[int] = frozenset(),
        final: bool = False,
        missed: list[int] | None = None,
    ) -> TickResult:
        """Finish tick ``self.tick``: mirrors, coverage, routing, the update.

        Parameters
        ----------
        ids : list of int
            Agents that took part (were sent a state), increasing.
        controls : dict
            The control applied for each agent that answered (or a late
            one); the others get ``u = 0`` and a miss.
        left : set of int
            Agents that left during the tick: not moved, not routed, no miss.
        final : bool
            The last tick: no routing, no update.
        missed : list of int or None
            Who missed the tick (realtime: also those given a late
            control); None: every agent without a control, except those that left.

        Returns
        -------
        TickResult
        """
        k = self.tick
        m = self.manifold
        bodies = [self.bodies[i] for i in ids]
        x = np.array([b.x for b in bodies]).reshape(len(ids), self.n)
        v = np.array([b.v for b in bodies]).reshape(len(ids), self.n)
        u = np.zeros_like(x)
        if missed is None:
            missed = [i for i in ids if i not in controls and i not in left]
        for i in missed:
            self.bodies[i].misses += 1
        entries = []
        for a, b in enumerate(bodies):
            c = controls.get(b.id)
            if c is not None:
                u[a] = c.u
                if c.delta is not None:
                    mirror_own_row(b, c.delta)
                    entries.append(c.delta.n_entries)
        coverage, changed = self._refresh_belief()
        moving = [a for a, b in enumerate(bodies) if b.id not in left]
        heard_pairs = np.zeros((0, 2), dtype=np.int64)
        if not final and moving:
            mv = np.array(moving, dtype=np.intp)
            heard = self._in_range(ids, moving, x)
            mv_ids = [ids[a] for a in moving]
            relayed = [
                c if c is not None and c.wire is not None and c.relay else None
                for c in (controls.get(i) for i in mv_ids)
            ]
            for i, c in zip(mv_ids, relayed):
                if c is not None and c.held is not None:
                    self.reports.set(i, c.held, k)
            for r, i in enumerate(mv_ids):
                senders = [s for s in np.flatnonzero(heard[r]).tolist() if relayed[s] is not None]
                if senders:
                    heard_ids = [mv_ids[s] for s in senders]
                    self.bodies[i].inbox = relayed_inbox(
                        heard_ids, [relayed[s].delta for s in senders], [relayed[s].wire for s in senders],
                        self.reports.get(i),
                    )  # fmt: skip
            ii, jj = np.nonzero(np.triu(heard, k=1))
            id_of = np.array(mv_ids, dtype=np.int64)
            heard_pairs = np.stack([id_of[ii], id_of[jj]], axis=1)
            x_new, v_new = update(m, x[mv], v[mv], u[mv], self.dt)
            for r, a in enumerate(moving):
                bodies[a].x = x_new[r].copy()
                bodies[a].v = v_new[r].copy()
        for i in ids:
            if self.bodies[i].joined_at is None:
                self.bodies[i].joined_at = k
        result = TickResult(
            tick=k,
            ids=list(ids),
            x=x,
            v=v,
            u=None if final else u,
            missed=list(missed),
            left=sorted(left),
            heard=heard_pairs,
            coverage=coverage,
            belief_idx=changed,
            belief_val=self.team_belief[changed].copy(),
            delta_entries=float(np.mean(entries)) if entries else 0.0,
            controls=dict(controls),
        )
        if not final:
            self.tick = k + 1
        return result

    def _refresh_belief(self) -> tuple[float, np.ndarray]:
        rows = [b.consumed for _, b in sorted(self.bodies.items()) if b.joined_at is not None or b.active]
        belief = belief_from_rows(self.beta0, rows) if rows else self.beta0.copy()
        changed = np.flatnonzero(belief != self.team_belief).astype(np.int64)
        self.team_belief = belief
        return float(coverage_progress(belief, self.beta0)), changed
