"""A world that comes back: its core rebuilt from the run's journal, at the tick that was in flight.

The journal (:mod:`world.recorder`) holds, per tick, the ids present, their
``x_k``, ``v_k``, ``u_k``, who left, missed or was killed, who heard whom, and
every control's delta and report. Replaying it gives the core the world had
after its last whole tick ``k - 1``: every body at ``x_k`` (the same update
of the same arrays), its mirror, ``kept`` and misses, the latest report of
every agent, and the inboxes of tick ``k``. What was in flight at tick ``k``
is lost with the old world: the states of tick ``k`` are sent again, and an
agent that had answered them answers again with the same control
(:meth:`agent.agent.AgentCore.handle`). So with every agent back, the run
goes on exactly as if the world had never died.
"""

from __future__ import annotations

import numpy as np

from rd2oc_swarm.control.rd2oc import update
from rd2oc_swarm.coverage.delta import Delta
from rd2oc_swarm.errors import ConfigError, ProtocolError
from rd2oc_swarm.runs.runlog import Journal, check_resumable, unpack_array
from rd2oc_swarm.scenario import Scenario
from rd2oc_swarm.wire.deltas import WireDelta, WireVersions, delta_from_wire, versions_from_wire

from .core import WorldCore, mirror_own_row, relayed_inbox


def resume_core(scenario: Scenario, journal: Journal) -> WorldCore:
    """The core of ``scenario``'s run after the journal's last tick (see the module docstring).

    Raises
    ------
    ConfigError
        If the run completed, its last tick was final, or a record does not
        read.
    """
    check_resumable(journal, "journal")
    core = WorldCore(scenario)  # no tick yet: the run resumes at tick 0
    n_samples = int(core.samples.shape[0])
    last = journal.ticks[-1] if journal.ticks else None
    for rec in journal.ticks:
        try:
            _replay(core, rec, n_samples, rec is last)
        except (KeyError, TypeError, ValueError, ProtocolError) as exc:
            raise ConfigError(f"journal: tick {rec.get('tick')!r}: {exc}") from None
    core._refresh_belief()
    return core


def _replay(core: WorldCore, rec: dict, n_samples: int, last: bool) -> None:
    k, ids = int(rec["tick"]), [int(i) for i in rec["ids"]]
    x, v = unpack_array(rec["x"], "x").reshape(len(ids), core.n), unpack_array(rec["v"], "v").reshape(len(ids), core.n)
    for ev in rec["events"]:
        i = int(ev["id"])
        if ev["event"] == "join" and i not in core.bodies:
            core.bodies[i] = core._body(i, x[ids.index(i)], np.zeros(core.n), float(ev["alpha"]), int(ev["capacity"]))
        elif ev["event"] == "kill" and i in core.bodies:
            core.bodies[i].killed = True
    for a, i in enumerate(ids):
        body = core.bodies[i]
        body.x, body.v = x[a].copy(), v[a].copy()
        if body.joined_at is None:
            body.joined_at = k
    for i in rec["missed"]:
        core.bodies[int(i)].misses += 1
    left = {int(i) for i in rec["left"]}
    wires: dict[int, tuple[Delta, WireDelta]] = {}
    for c in rec.get("controls", []):
        i = int(c["id"])
        parts, idx, val, stamp = c["delta"]
        wire = WireDelta(parts=parts, idx=idx, val=val, stamp=stamp)
        delta = delta_from_wire(wire, n_samples, one_sender=True, name=f"control {i}")
        mirror_own_row(core.bodies[i], delta)
        if c["relay"] and i not in left:
            wires[i] = (delta, wire)
            if c["held"] is not None:
                held = versions_from_wire(WireVersions(ids=c["held"][0], versions=c["held"][1]), "held")
                core.reports.set(i, held, k)
    core.tick = k
    if not last:
        return
    u = unpack_array(rec["u"], "u").reshape(len(ids), core.n)
    moving = [a for a, i in enumerate(ids) if i not in left]
    if moving:
        mv = np.array(moving, dtype=np.intp)
        x_new, v_new = update(core.manifold, x[mv], v[mv], u[mv], core.dt)
        for r, a in enumerate(moving):
            core.bodies[ids[a]].x = x_new[r].copy()
            core.bodies[ids[a]].v = v_new[r].copy()
    heard: dict[int, set[int]] = {}
    for i, j in unpack_array(rec["heard"], "heard").reshape(-1, 2).tolist():
        heard.setdefault(i, set()).add(j)
        heard.setdefault(j, set()).add(i)
    for i in (ids[a] for a in moving):
        senders = sorted(s for s in heard.get(i, ()) if s in wires)
        if senders:
            core.bodies[i].inbox = relayed_inbox(
                senders, [wires[s][0] for s in senders], [wires[s][1] for s in senders], core.reports.get(i)
            )
    core.tick = k + 1
