"""The world's answers to the setup and admin queries (``setup``, ``status``, ``add``, ``kill``, ``stop``).

:class:`Queries` is a part of :class:`world.world.World`: its methods read
and change the world's state, and each takes the query's payload and
returns the reply's (raising :class:`~rd2oc_swarm.errors.ProtocolError`
for a payload that does not validate, counted, or
:class:`~rd2oc_swarm.errors.ConfigError` for a valid request the world
refuses; both become error replies).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from rd2oc_swarm.errors import ConfigError, ProtocolError
from rd2oc_swarm.wire import messages

if TYPE_CHECKING:
    from .world import World


class Queries:
    """The query handlers of :class:`~world.world.World` (see the module docstring)."""

    def _q_setup(self: World, payload: bytes) -> bytes:
        if self.keyring is None:
            request = messages.decode_setup_request(payload, self.swarm)
        else:
            signer, payload = messages.decode_signed(payload, "setup-request", self.swarm, self.keyring.agent)
            request = messages.decode_setup_request(payload, self.swarm)
            if request.id != signer:
                raise ProtocolError(f"setup request: for agent {request.id}, signed for agent {signer}")
        agent_id = request.id
        if request.run and request.run != self.run_id:
            raise ConfigError(f"agent {agent_id} took part in run {request.run}; this world runs {self.run_id}")
        body = self.core.bodies.get(agent_id)
        if body is not None and body.killed:
            raise ConfigError(f"agent {agent_id} was killed in this run; use another id")
        body = self.core.place(agent_id)
        if not request.run:  # a new process: it holds only what this reply gives it
            self.core.forget_report(agent_id)
        if not body.set_up:
            body.set_up = True
            self.tick_events.append({"event": "setup", "id": agent_id})
        if agent_id in self.tokens and not body.alive:
            body.alive = True
        msg = messages.setup_message(
            self.swarm,
            agent_id,
            self.scenario.source,
            self.core.samples,
            self.core.beta0,
            body.alpha,
            body.capacity,
            self.core.tick,
            self.core.own_row(agent_id),
            self.run_id,
        )
        return self._sign(messages.encode(msg), "setup", agent_id)

    def _sign(self: World, payload: bytes, kind: str, agent_id: int) -> bytes:
        """``payload`` in a signed envelope for agent ``agent_id`` when the world has keys; as is otherwise."""
        if self.keyring is None:
            return payload
        return messages.encode_signed(payload, kind, self.swarm, agent_id, self.keyring.agent(agent_id))

    def _q_status(self: World, payload: bytes) -> bytes:
        messages.decode(payload, messages.StatusRequest, self.swarm, "status request")
        bodies = self.core.bodies.values()
        reply = messages.StatusReply(
            swarm=self.swarm, tick=self.core.tick, mode=self.mode, phase=self.phase,
            agents=[messages.AgentStatus(id=b.id, pid=b.pid, alive=b.alive and not b.killed, misses=b.misses,
                                         x=b.x.tolist(), rejected=b.rejected)
                    for b in bodies if b.set_up or b.joined_at is not None or b.id in self.children],
            rejected_messages=self.rejected_messages, misses=sum(b.misses for b in bodies), late_controls=self.late,
            overruns=self.overruns, steps=self.steps, dt=self.core.dt, run_dir=str(self.run_dir.resolve()),
            world_pid=os.getpid(), signed=self.keyring is not None,
            coverage=min(max(float(1.0 - self.core.team_belief.sum() / self.core.beta0.sum()), 0.0), 1.0),
            # per agent: mass it consumed (the world's mirror of its own row), mass it knows consumed (its report)
            ledgers=[messages.LedgerStatus(id=b.id, own=float(b.consumed.sum()), known=b.known) for b in bodies if b.set_up],
        )  # fmt: skip
        return messages.encode(reply)

    def _q_add(self: World, payload: bytes) -> bytes:
        req = messages.decode(payload, messages.AddRequest, self.swarm, "add")
        if req.at is not None and len(req.at) != self.n:
            raise ProtocolError(f"add.at: expected {self.n} coordinates, got {len(req.at)}")
        if self.phase in ("finishing", "finished"):
            raise ConfigError("the run is ending; no agent can join")
        ids = []
        for _ in range(req.count):
            i = self.core.next_free_id()
            body = self.core.place(i, req.at)
            ids.append(i)
            self.tick_events.append({"event": "add", "id": i, "x": body.x.tolist()})
            if self.spawn_agents:
                self._spawn_agent(i)
        self.log(f"add: agents {ids}" + (f" at {req.at}" if req.at is not None else ""))
        return messages.encode(messages.AddReply(swarm=self.swarm, ids=ids))

    def _q_kill(self: World, payload: bytes) -> bytes:
        ids = messages.decode(payload, messages.KillRequest, self.swarm, "kill").ids
        killed, unknown = [], []
        for i in ids:
            body = self.core.bodies.get(i)
            if body is None or body.killed or not (body.set_up or i in self.children):
                unknown.append(i)
                continue
            self._kill(body)
            killed.append(i)
        return messages.encode(messages.KillReply(swarm=self.swarm, killed=killed, unknown=unknown))

    def _q_stop(self: World, payload: bytes) -> bytes:
        messages.decode(payload, messages.StopRequest, self.swarm, "stop")
        if self.stop_requested is None:
            self.stop_requested = "stop"
            self.log("stop requested")
        return messages.encode(messages.StopReply(swarm=self.swarm))
